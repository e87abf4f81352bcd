"""Late fusion: the unit sends its decoded boxes; the vehicle takes them as captured through
``T_inf_veh`` into its frame (no latency compensation: a box has no flow), leaves out the unit's
box of the ego, and matches them to its own (Hungarian on centre distance): a matched pair keeps
the vehicle's box, the rest join with a lowered score. The occupancy is the vehicle's own of the
fused boxes: boxes alone crossed the wire."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from models.detections import Detections
from models.fusion import LATE_SCORE_FACTOR, fuse_agents, remove_ego, spatial_sync
from models.perception import SensorFrame
from protocol.messages import BoxChannel, Channel, HybridFrame

from .base import Fused, Fuser, FusionMode, Sender, Stopwatch, UnitView, occupancy_of


class BoxSender(Sender):
    def channels(self, detections: Detections, kept: object, T_inf_world: np.ndarray) -> dict[str, Channel]:
        if not len(detections):
            return {}
        return {"boxes": BoxChannel(detections.boxes.astype(np.float32), detections.track_ids.astype(np.int32),
                                    detections.scores.astype(np.float32), detections.classes.astype(np.uint8))}


def unit_boxes(frame: HybridFrame, T_inf_veh: np.ndarray) -> Detections:
    """A unit's boxes in the vehicle frame, as they were captured, the ego removed."""
    if frame.boxes is None:
        return Detections.empty()
    b = frame.boxes
    agents = Detections(b.boxes.astype(np.float64), np.zeros((len(b.boxes), 2)), b.scores.astype(np.float64),
                        b.classes.astype(np.int64), b.track_ids.astype(np.int64))
    return remove_ego(spatial_sync(agents, T_inf_veh))


class BoxFuser(Fuser):
    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        if not units:
            return alone
        detections = alone.detections
        for unit in units:
            detections = fuse_agents(detections, unit_boxes(unit.frame, unit.T_inf_veh), merge_matched=False,
                                     unmatched_score=LATE_SCORE_FACTOR)
        clock.lap("fuse")
        occupancy = occupancy_of(self.side.occupancy, detections, self.side.perception, sensor)
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)


class LateFusion(FusionMode):
    name = "late"
    summary = "the unit's decoded boxes"
    channels = ("boxes",)
    SENDER = BoxSender
    FUSER = BoxFuser


MODE = LateFusion()
