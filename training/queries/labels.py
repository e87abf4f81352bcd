"""What the traces do not keep of the labels: track ids per frame, which infrastructure track
each vehicle track is, and true velocities from the static infrastructure's labels."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from training.samples import SceneTrace


@dataclass(frozen=True)
class TrackLabels:
    """What the traces do not keep: the label track ids of each frame (aligned with
    ``SideTrace.truth_boxes``) and which infrastructure track each vehicle track is."""

    vehicle: list[list[str]]
    infra: list[list[str]]
    infra_of_vehicle: dict[str, str]
    vehicle_of_infra: dict[str, str]


def track_labels(trace: SceneTrace) -> TrackLabels:
    dataset, sequence = trace.dataset, trace.sequence

    def ids(side: str, frames: int) -> list[list[str]]:
        return [[o.track_id for o in dataset.labels(f).objects if o.category is not None]
                for f in dataset.sequence_frames(side, sequence)[:frames]]

    link = {}
    for pair in dataset.sequence_pairs(sequence):
        for o in dataset.cooperative_labels(pair).objects:
            if o.veh_track_id not in (None, "-1") and o.inf_track_id not in (None, "-1"):
                link[o.veh_track_id] = o.inf_track_id
    return TrackLabels(ids(VEHICLE, len(trace.vehicle.t_us)), ids(INFRASTRUCTURE, len(trace.infra.t_us)), link,
                       {inf: veh for veh, inf in link.items()})


def infra_label_velocity(trace: SceneTrace, labels: TrackLabels, j: int, track: str) -> np.ndarray | None:
    """True ground velocity (infrastructure frame, m/s) of a labelled track at infrastructure
    frame ``j``: a central difference of its labels (the sensor is static, so this is exact)."""
    def centre(k: int) -> np.ndarray | None:
        if 0 <= k < len(labels.infra) and track in labels.infra[k]:
            return trace.infra.truth_boxes[k][labels.infra[k].index(track), :2]
        return None
    before, after = (j - 1, centre(j - 1)), (j + 1, centre(j + 1))
    if before[1] is None:
        before = (j, centre(j))
    if after[1] is None:
        after = (j, centre(j))
    if before[1] is None or after[1] is None or before[0] == after[0]:
        return None
    return (after[1] - before[1]) / ((trace.infra.t_us[after[0]] - trace.infra.t_us[before[0]]) / 1e6)


def same_object(trace: SceneTrace, labels: TrackLabels, k: int, v: int, j: int, i: int) -> bool:
    """Vehicle detection ``v`` of frame ``k`` and infrastructure detection ``i`` of frame ``j`` see
    one labelled object."""
    tv, ti = trace.vehicle.truth_of[k][v], trace.infra.truth_of[j][i]
    return tv >= 0 and ti >= 0 and labels.infra_of_vehicle.get(labels.vehicle[k][tv]) == labels.infra[j][ti]
