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
from models.fusion import INFRA_ONLY_SCORE_FACTOR, TrackHandover, fuse_agents, remove_ego, spatial_sync, temporal_sync
from models.perception import SensorFrame
from protocol.messages import BoxChannel, Channel, HybridFrame

from .base import Fused, Fuser, FusionMode, Sender, Stopwatch, UnitView, VehicleSide, occupancy_of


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

    def __init__(self, side: VehicleSide):
        super().__init__(side)
        self.handover = TrackHandover()

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        """Each unit's boxes fused into what the units before it left; every row keeps the track it
        holds of each source (-1: none), from which the handover gives it its id, so that two
        units' tracks never show under one id."""
        detections = alone.detections
        tracks: dict = {None: detections.track_ids.astype(np.int64)}   # None: the vehicle's
        for unit in units:
            theirs = remove_ego(spatial_sync(self.unit_rows(sensor, unit) or Detections.empty(), unit.T_inf_veh))
            detections, rows = fuse_agents(detections, theirs, merge_matched=False,
                                           unmatched_score=INFRA_ONLY_SCORE_FACTOR)
            tracks = {source: np.append(ids, np.full(len(detections) - len(ids), -1)) for source, ids in tracks.items()}
            tracks[unit.sender] = np.append(theirs.track_ids.astype(np.int64), -1)[rows]   # row -1: none
        clock.lap("fuse")
        occupancy = occupancy_of(self.side.occupancy, detections, self.side.perception, sensor)
        clock.lap("occupancy")
        vehicle = tracks.pop(None)
        return replace(alone, detections=replace(detections, track_ids=self.handover.ids(vehicle, tracks)),
                       from_infra=vehicle < 0, occupancy=occupancy)


class LateFusion(FusionMode):
    name = "late"
    summary = "the unit's decoded boxes with their tracked velocities"
    channels = ("boxes",)
    SENDER = BoxSender
    FUSER = BoxFuser


MODE = LateFusion()
