"""Feature fusion (the paper's BEV feature baseline): the unit sends its detector backbone's BEV
features of the frame; the vehicle warps them into its grid through ``T_inf_veh`` and fuses them
with its own backbone features by its backend's learned fusion (``BevStages.fuse_features``: for
the lidar backend F-Cooper's maxout plus a learned correction that is told the unit's yaw, the
map's age and where the map has cells, trained end to end with the detector on fused maps at the
run's ages), then decodes them with the same heads on the vehicle's ground (a second instance
of its backend, for its tracker)."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from models.detections import Detections
from models.fusion import coverage_in_vehicle, warp_features_to_vehicle
from models.perception import Perception, SensorFrame
from protocol.messages import BevFeatureChannel, Channel, HybridFrame
from scenarios.dataset import INFRASTRUCTURE, VEHICLE

from .base import Fused, FusedIds, Fuser, FusionMode, Refusal, Sender, Stopwatch, UnitView, occupancy_of


class BackboneSender(Sender):
    def keep(self, sensor: SensorFrame, detections: Detections) -> np.ndarray:
        return self.side.perception.features(sensor).features   # the backbone ran once, for the detections

    def channels(self, detections: Detections, kept: np.ndarray, T_inf_world: np.ndarray) -> dict[str, Channel]:
        return {"bev_features": BevFeatureChannel.of_features(kept)}


class BackboneFuser(Fuser):
    synchronised_by = None   # its map is not moved: the learned fusion is told its age

    def __init__(self, side):
        super().__init__(side)
        self.ids = FusedIds()
        perception = side.perception
        # the unit's map as this vehicle's detector reads it: its channels over the unit's output grid
        self.unit_shape = (perception.feature_channels, *perception.feature_grid(INFRASTRUCTURE).shape)

    def unit_map(self, frame: HybridFrame) -> tuple[np.ndarray, np.ndarray] | None:
        """The ``(C, rows, cols)`` map a unit's frame carries over its output grid and where it has
        the unit's cells (1, else 0), None if none."""
        if frame.bev_features is None:
            return None
        return frame.bev_features.values("features"), np.ones(self.unit_shape[1:], np.float32)

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        sent = [(unit, self.unit_map(unit.frame)) for unit in units]
        sent = [(unit, unit_map) for unit, unit_map in sent if unit_map is not None]
        if not sent:
            return self.ids.alone(alone)
        perception, union = self.side.perception, self.side.union_perception
        own = perception.features(sensor)   # already run, for the vehicle's own detections
        unit_grid, own_grid = (perception.feature_grid(side) for side in (INFRASTRUCTURE, VEHICLE))
        fused = own
        for unit, (unit_map, cells) in sent:
            warped = warp_features_to_vehicle(unit_map, unit.T_inf_veh, unit_grid, own_grid)
            coverage = coverage_in_vehicle(cells, unit.T_inf_veh, unit_grid, own_grid)
            clock.lap("sync")
            fused = perception.fuse_features(fused, warped, coverage, unit.T_inf_veh, self.dt_s(sensor, unit))
            clock.lap("fuse")
        detected = union.detect(sensor, fused)
        clock.lap("perception")
        detections, from_infra = self.ids.assign(detected, alone.detections)
        clock.lap("fuse")
        occupancy = occupancy_of(self.side.occupancy, detections, union, sensor, fused)
        clock.lap("occupancy")
        return replace(alone, detections=detections, from_infra=from_infra, occupancy=occupancy)

    def refusal(self, frame: HybridFrame) -> Refusal | None:
        # a map of other channels or cells than the detector's heads read would be fused as if it were one
        bev = frame.bev_features
        if bev is not None and bev.features.shape != self.unit_shape:
            return Refusal("bev_features_shape", f"{frame.sender} sends BEV features of shape {bev.features.shape}, "
                                                 f"but this vehicle's detector reads a unit's as {self.unit_shape}: "
                                                 "not using them")
        return None


class FeatureFusion(FusionMode):
    name = "feature"
    summary = "the detector backbone's BEV features (a backend with a BEV detector)"
    channels = ("bev_features",)
    SENDER = BackboneSender
    FUSER = BackboneFuser
    needs_bev_features = True
    caches_perception = False   # the backbone's features of every frame are needed, which the cache does not keep

    def union_perception(self, perception: Perception) -> bool:
        return True

    def sent_with(self, perception: str) -> str:
        return "BEV features"


MODE = FeatureFusion()
