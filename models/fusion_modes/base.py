"""What a fusion mode is: its frames' channels, the unit's side (a ``Sender``) and the vehicle's
(a ``Fuser``), and what it asks of both nodes' perception. The nodes, the intake, the bench and
the evidence ask the mode; none of them names one.
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import ClassVar

import numpy as np

from models.detections import Detections
from models.fusion import TrackHandover, match, remove_ego
from models.learned.occupancy import LearnedOccupancy
from models.lidar.heads import MIN_SCORE
from models.mapping import MapElements
from models.perception import BevFeatures, Perception, SensorFrame, has_bev_features, require_bev_features
from protocol.messages import Channel, HybridFrame
from scenarios.dataset import Dataset
from scenarios.geometry import VEHICLE_GRID, PoseHistory

from .placement import UNCONFIRMED, Placement, placement
from .trust import WHOLE, AgeTrust, Trust


class Stopwatch:
    """Laps of a vehicle frame's stages (``STAGES``), each the time since the last lap, summed by stage."""

    def __init__(self):
        self.ms: dict[str, float] = {}
        self._last = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.ms[stage] = self.ms.get(stage, 0.0) + (now - self._last) * 1e3
        self._last = now


CELL_THRESHOLD = MIN_SCORE   # where2comm's default: the heads' own threshold of an object
STAGES = ("perception", "sync", "match", "fuse", "occupancy", "plan")  # match: univ2x's, the others' is in fuse


@dataclass(frozen=True)
class UnitView:
    """One roadside unit's frame as a vehicle frame uses it, with the unit's pose chain to the
    vehicle at ``t_v``."""

    frame: HybridFrame
    T_inf_veh: np.ndarray
    # the ego's pose at the frame's capture time in the vehicle frame at t_v (from the vehicle's
    # own pose history): where the unit saw the ego; None where the vehicle holds no history
    T_ego_then: np.ndarray | None = None

    @property
    def sender(self) -> str:
        return self.frame.sender

    def with_ego_at_capture(self, poses: PoseHistory, T_veh_world: np.ndarray) -> UnitView:
        then = poses.seen_from(self.frame.t_i, T_veh_world)
        return self if then is None else replace(self, T_ego_then=then)

    def placed(self, where: Placement) -> UnitView:
        """The unit's frame where the vehicle's estimate of its pose error puts it."""
        return replace(self, T_inf_veh=where.correction @ self.T_inf_veh) if where.confirmed else self


@dataclass(frozen=True)
class Fused:
    """What a fusion mode makes of the vehicle's own perception and the units' frames."""

    detections: Detections
    from_infra: np.ndarray | None    # None: told apart by the vehicle's own track ids
    lanes: MapElements
    occupancy: np.ndarray            # P(t_v), vehicle grid
    seen_free_cells: int = 0         # infrastructure-occupied cells the ego's own sensor sees empty


@dataclass(frozen=True)
class Refusal:
    """Why the vehicle does not use a frame: the reason it is counted under, and what the console says once."""

    reason: str
    message: str


@dataclass(frozen=True, kw_only=True)
class UnitSide:
    """What a roadside unit's sender works with."""

    dataset: Dataset
    sequence: str | None
    seed: int
    perception: Perception           # the unit's own, in its virtual LiDAR frame
    feature_channels: int            # early fusion's rendered map (a backend without points)
    compact_flow: bool = False       # the query flow as its coefficients in the flow basis (under a budget)
    cell_threshold: float = CELL_THRESHOLD   # the confidence a BEV cell needs to be sent (where2comm)
    say: Callable[[str], None] = print


class Sender:
    """The unit's side of a mode: what it keeps of every perceived capture (``keep``: tracking and
    the query flow need them all) and the channels it builds of a published one."""

    query_modules = None   # the learned query codecs its frames are encoded with, if any

    def __init__(self, side: UnitSide):
        self.side = side

    def keep(self, sensor: SensorFrame, detections: Detections) -> object:
        return None

    def channels(self, detections: Detections, kept: object, T_inf_world: np.ndarray) -> dict[str, Channel]:
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True)
class VehicleSide:
    """What a vehicle's fuser works with."""

    perception: Perception           # the vehicle's own, in its LiDAR frame
    occupancy: LearnedOccupancy
    weights: Path                    # the perception stack's weights folder
    # the second instance of the vehicle's backend a mode runs on the fused input (``FusionMode.union_perception``)
    union_perception: Perception | None = None
    flow: bool = True                # latency compensation, every mode's (off: --no-flow)
    rotation_aware: bool = True      # univ2x rotation-aware query transform (off: --no-rotation-aware)
    fusion_mlp: bool = False         # univ2x learned agent fusion of matched pairs (on: --fusion-mlp)
    age_trust: bool = True           # a unit's frame trusted by its age (trust.AgeTrust; off: --no-age-trust)
    pose_correction: bool = True     # a unit's pose error corrected (placement; off: --no-pose-correction)
    perception_name: str = ""        # the backend's --perception value, for what the console says


def occupancy_of(occupancy: LearnedOccupancy, detections: Detections, perception: Perception, sensor: SensorFrame,
                 features: BevFeatures | None = None) -> np.ndarray:
    """The vehicle's P0 of ``detections``. Where the occupancy heads take P0 (``takes_p0``), it is
    the detector's occupancy head's of ``features``, by default of ``perception``'s own of
    ``sensor`` (``p0``: the perception cache keeps it)."""
    p0 = None
    if occupancy.takes_p0:
        p0 = perception.p0(sensor) if features is None else perception.occupancy(features, VEHICLE_GRID)
    return occupancy.occupancy_now(detections, VEHICLE_GRID, p0)


class Fuser:
    """The vehicle's side of a mode: what it makes of its own perception (``alone``) and the
    units' frames, sequentially in the units' order; with none, ``alone`` as it is."""

    query_modules = None   # the learned query codecs it decodes with, if any
    # how it moves a unit's frame to t_v, which decides how long the frame is trusted (trust.MEASURED_AS)
    synchronised_by: ClassVar[str | None] = "velocity"

    def __init__(self, side: VehicleSide):
        self.side = side
        self.age_trust = AgeTrust.measured(side.weights, self.synchronised_by, side.flow) if side.age_trust else None

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        return alone

    def dt_s(self, sensor: SensorFrame, unit: UnitView) -> float:
        """How far a unit's frame is synchronised forward: its age at ``t_v`` (0 with the latency
        compensation off: every mode's, so that ``--no-flow`` compares them all without it)."""
        return (sensor.t_us - unit.frame.t_i) / 1e6 if self.side.flow else 0.0

    def trust(self, sensor: SensorFrame, unit: UnitView) -> Trust:
        """How far a unit's frame is trusted at ``t_v`` for its age (whole under --no-age-trust)."""
        return WHOLE if self.age_trust is None else self.age_trust((sensor.t_us - unit.frame.t_i) / 1e6)

    def unit_rows(self, sensor: SensorFrame, unit: UnitView) -> Detections | None:
        """The unit's objects as its frame gives them, synchronised to ``t_v``, in its own frame:
        what its placement is estimated from (None: its frame holds no rows)."""
        return None

    def placement(self, sensor: SensorFrame, own: Detections, unit: UnitView) -> Placement:
        """Where the unit's frame is, from its rows and the vehicle's ``own`` detections of the same
        objects (``placement.placement``; unconfirmed without rows or under --no-pose-correction)."""
        rows = self.unit_rows(sensor, unit) if self.side.pose_correction else None
        if rows is None or not len(rows):
            return UNCONFIRMED
        return placement(own, remove_ego(rows.transformed(unit.T_inf_veh)))

    def refusal(self, frame: HybridFrame) -> Refusal | None:
        """Why this vehicle cannot use ``frame``, a frame of its mode, if it cannot."""
        return None


class FusedIds:
    """Ids kept through fusion for the detections a mode's own decoder makes of fused input (its
    second backend's, which tracks them): a handover (``TrackHandover``) of the vehicle's own
    track, where a detection matches one of the vehicle's own, and of the union's track, so an
    object keeps its id when one side's track of it takes over from the other's, and through
    frames with no unit's data."""

    UNION = "union"   # the union tracker's ids, as the handover holds them

    def __init__(self):
        self.handover = TrackHandover()

    def assign(self, detected: Detections, own: Detections) -> tuple[Detections, np.ndarray]:
        """``detected`` with the ids it is shown under, and which of them the vehicle had no match for."""
        vehicle = np.full(len(detected), -1, np.int64)
        for d, o in match(detected, own):
            vehicle[d] = own.track_ids[o]
        ids = self.handover.ids(vehicle, {self.UNION: detected.track_ids.astype(np.int64)})
        return replace(detected, track_ids=ids), vehicle < 0

    def alone(self, alone: Fused) -> Fused:
        """A frame fused of nothing: the vehicle's own detections under the ids shown for them."""
        own = alone.detections
        ids = self.handover.ids(own.track_ids.astype(np.int64), np.full(len(own), -1, np.int64))
        return replace(alone, detections=replace(own, track_ids=ids), from_infra=np.zeros(len(own), bool))


class FusionMode:
    """One cooperation strategy, both sides of it. ``channels``: what its frames may carry, in the
    budget's order of priority (``protocol.budget.select``); ``SENDER`` None: it sends nothing."""

    name: ClassVar[str]
    summary: ClassVar[str]            # what crosses the wire, for --help
    channels: ClassVar[tuple[str, ...]] = ()
    SENDER: ClassVar[type[Sender] | None] = None
    FUSER: ClassVar[type[Fuser]] = Fuser
    needs_bev_features: ClassVar[bool] = False   # it sends or fuses the detector backbone's features
    caches_perception: ClassVar[bool] = True     # a node's own perception may go through the perception cache

    @property
    def sends(self) -> bool:
        return self.SENDER is not None

    def sender(self, side: UnitSide) -> Sender:
        return self.SENDER(side)

    def fuser(self, side: VehicleSide) -> Fuser:
        return self.FUSER(side)

    def union_perception(self, perception: Perception) -> bool:
        """Whether the vehicle runs a second instance of its backend on the fused input (its own
        tracker, which sees each fused frame once)."""
        return False

    def available(self, perception: str) -> bool:
        """Whether the mode runs with the backend ``perception`` names (resolved, not ``auto``)."""
        return not self.needs_bev_features or has_bev_features(perception)

    def require_backend(self, perception: str) -> None:
        """A ``PerceptionError`` where the backend ``perception`` names cannot run this mode
        (``auto`` passes until it is resolved: the nodes check again once their data set is open)."""
        if self.needs_bev_features:
            require_bev_features(perception, f"--fusion {self.name} (it sends and fuses the detector backbone's "
                                             "features)")

    def uses_perception_cache(self, asked: bool, say: Callable[[str], None]) -> bool:
        """Whether a node's own perception goes through the cache: where ``--perception-cache``
        asks, unless the mode needs what the cache does not keep (``say`` tells so)."""
        if asked and not self.caches_perception:
            say(f"--perception-cache is not used under --fusion {self.name}: it needs the backbone's features "
                "of every frame")
            return False
        return asked

    def malformed(self, frame: HybridFrame) -> str | None:
        """What makes ``frame``, a frame of this mode, not one (a channel of another mode's): None if nothing."""
        other = [name for name in frame.channels() if name not in self.channels]
        return f"{', '.join(other)}: not a channel of a {self.name} frame" if other else None

    def sent_with(self, perception: str) -> str | None:
        """What the mode sends with the backend ``perception`` names, where tables should say it."""
        return None

    @property
    def infra_args(self) -> tuple[str, ...]:
        """The infra-node's flags of the mode's point in the bench's fusion suite."""
        return ("--fusion", self.name)

    @property
    def vehicle_args(self) -> tuple[str, ...]:
        """The vehicle-node's flags of that point."""
        return ("--fusion", self.name)

