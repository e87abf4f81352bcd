"""Late fusion, time-compensated as DAIR-V2X's TCLF: the unit sends its decoded boxes with their
tracked velocities; the vehicle moves each box along its velocity over the frame's age to
``t_v``, takes them through ``T_inf_veh`` into its frame, leaves out the unit's box of the ego,
and matches them to its own (Hungarian on centre distance): a matched pair keeps the vehicle's
box, the rest join with a lowered score. The occupancy is the vehicle's own of the fused boxes:
boxes alone crossed the wire."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from models.detections import Detections
from models.fusion import LATE_SCORE_FACTOR, fuse_agents, remove_ego, spatial_sync, temporal_sync
from models.perception import SensorFrame
from protocol.messages import BoxChannel, Channel, HybridFrame

from .base import Fused, Fuser, FusionMode, Sender, Stopwatch, UnitView, occupancy_of


def box_channel(detections: Detections) -> dict[str, Channel]:
    """The unit's tracked detections as the ``boxes`` channel (none where it detected nothing)."""
    if not len(detections):
        return {}
    return {"boxes": BoxChannel(detections.boxes.astype(np.float32), detections.velocities.astype(np.float32),
                                detections.track_ids.astype(np.int32), detections.scores.astype(np.float32),
                                detections.classes.astype(np.uint8))}


class BoxSender(Sender):
    def channels(self, detections: Detections, kept: object, T_inf_world: np.ndarray) -> dict[str, Channel]:
        return box_channel(detections)


def sent_boxes(frame: HybridFrame) -> Detections:
    """A unit's boxes as it sent them, in its frame at its capture time."""
    if frame.boxes is None:
        return Detections.empty()
    b = frame.boxes
    return Detections(b.boxes.astype(np.float64), b.velocities.astype(np.float64), b.scores.astype(np.float64),
                      b.classes.astype(np.int64), b.track_ids.astype(np.int64))


def synced_boxes(fuser: Fuser, sensor: SensorFrame, unit: UnitView) -> Detections | None:
    """A unit's sent boxes moved along their velocities to ``t_v``, in its frame (None: it sent none)."""
    return None if unit.frame.boxes is None else temporal_sync(sent_boxes(unit.frame), fuser.dt_s(sensor, unit))


class BoxFuser(Fuser):
    unit_rows = synced_boxes

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        if not units:
            return alone
        detections = alone.detections
        for unit in units:
            theirs = remove_ego(spatial_sync(temporal_sync(sent_boxes(unit.frame), self.dt_s(sensor, unit)),
                                             unit.T_inf_veh))
            detections = fuse_agents(detections, theirs, merge_matched=False, unmatched_score=LATE_SCORE_FACTOR)
        clock.lap("fuse")
        occupancy = occupancy_of(self.side.occupancy, detections, self.side.perception, sensor)
        clock.lap("occupancy")
        return replace(alone, detections=detections, occupancy=occupancy)


class LateFusion(FusionMode):
    name = "late"
    summary = "the unit's decoded boxes with their tracked velocities"
    channels = ("boxes",)
    SENDER = BoxSender
    FUSER = BoxFuser


MODE = LateFusion()
