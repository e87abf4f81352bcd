"""The held-out figures of the exported graphs as the nodes run them: car AP and AP per class,
the detected cars' headings, and P0's occupancy IoU, per kind of frame."""
from __future__ import annotations

from typing import Callable

import numpy as np

from evaluation.detection import DetectionSuite
from evaluation.occupancy import OccupancyAccumulator
from models.fusion import coverage_in_vehicle, warp_features_to_vehicle
from models.lidar.detector import BevDetector, fusion_context
from models.lidar.heads import MIN_SCORE, centre_confidence, decode
from models.lidar.occupancy import p0_map
from models.lidar.raster import RASTERS
from models.perception.lidar import track_along_motion
from models.tracker import MultiObjectTracker
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import BEV_GRIDS, INFRASTRUCTURE, VEHICLE
from scenarios.geometry import wrap_angle

from .frames import FUSED, Frames

CAR = CLASS_INDEX["car"]
HEADING_GATE_M = 1.0              # a detected car this close to a labelled one is scored on its heading
HEADING_WITHIN_DEG, HEADING_FLIPPED_DEG = 15.0, 165.0


def car_heading_errors(boxes: np.ndarray, classes: np.ndarray, truth_boxes: np.ndarray,
                       truth_classes: np.ndarray) -> np.ndarray:
    """The heading error (degrees, 0 to 180) of each detected car whose centre lies within
    ``HEADING_GATE_M`` of a labelled car's, against the nearest one."""
    cars, truth = boxes[classes == CAR], truth_boxes[truth_classes == CAR]
    if not len(cars) or not len(truth):
        return np.zeros(0)
    distance = np.hypot(*(cars[:, None, :2] - truth[None, :, :2]).transpose(2, 0, 1))
    nearest = distance.argmin(axis=1)
    matched = distance[np.arange(len(cars)), nearest] <= HEADING_GATE_M
    return np.degrees(np.abs(wrap_angle(cars[matched, 6] - truth[nearest[matched], 6])))


def heading_shares(errors_deg: np.ndarray) -> dict:
    """How many cars were scored, and the shares of them within ``HEADING_WITHIN_DEG`` of their
    label, flipped (over ``HEADING_FLIPPED_DEG``) and in between."""
    n = len(errors_deg)
    within, flipped = int((errors_deg <= HEADING_WITHIN_DEG).sum()), int((errors_deg > HEADING_FLIPPED_DEG).sum())
    shares = {"within_15": within, "flipped_over_165": flipped, "in_between": n - within - flipped}
    return {"cars": n, **{name: round(count / max(n, 1), 3) for name, count in shares.items()}}


OutputsFn = Callable[[Frames, int], tuple[np.ndarray, np.ndarray]]


def graph_outputs(detector: BevDetector, sparse: bool = False) -> OutputsFn:
    """The exported graphs as the nodes run them, as a function of a frame (``Frames`` and its index)
    to its ``(HEADS, R, C)`` maps and ``(OCCUPANCY_LOGITS, R, C)`` occupancy logits; a ``FUSED``
    frame's with its unit's map warped in by ``models.fusion`` and fused by the fusion graph, as
    the vehicle's feature fusion does: the whole map, or with ``sparse`` only the cells where2comm
    sends at its default threshold (its heads' confidence at least their own of an object)."""

    def of(part: Frames, k: int) -> tuple[np.ndarray, np.ndarray]:
        features = detector.features(part.rasters[k].astype(np.float32) / 255.0)
        if part.kind == FUSED:
            theirs = detector.features(part.unit_rasters[k].astype(np.float32) / 255.0)
            sent = (centre_confidence(detector.heads(theirs)) >= MIN_SCORE).astype(np.float32) if sparse \
                else np.ones(theirs.shape[1:], np.float32)
            T_inf_veh, unit_grid, own_grid = part.T_inf_veh[k], RASTERS[INFRASTRUCTURE].output, RASTERS[VEHICLE].output
            features = detector.fuse(features, warp_features_to_vehicle(theirs * sent, T_inf_veh, unit_grid, own_grid),
                                     coverage_in_vehicle(sent, T_inf_veh, unit_grid, own_grid),
                                     fusion_context(T_inf_veh, part.ages_s[k]))
        return detector.heads(features), detector.occupancy(features)
    return of


def held_out_ap(outputs_of: OutputsFn, frames: list[Frames]) -> dict:
    """Per kind of frame (each side's own, merged, fused) over every frame of ``frames``: car AP and
    AP per class (BEV IoU 0.5) of the decoded peaks of ``outputs_of`` against each frame's labels,
    the heading of the detected cars matched to a labelled one (``car_heading_errors``,
    ``heading_shares``), raw and turned along its track's motion as the backend does
    (``track_along_motion``, each part's frames through a tracker of its own), and the occupancy
    IoU near and far (``evaluation.occupancy``) of P0 in the side's occupancy grid."""
    suites: dict[str, DetectionSuite] = {}
    errors: dict[str, dict[str, list[np.ndarray]]] = {}
    occupancy: dict[str, OccupancyAccumulator] = {}
    for part in frames:
        suite = suites.setdefault(part.kind, DetectionSuite())
        kind_errors = errors.setdefault(part.kind, {"raw": [], "along_motion": []})
        grid = BEV_GRIDS[part.side]
        accumulator = occupancy.setdefault(part.kind, OccupancyAccumulator(grid))
        tracker = MultiObjectTracker()
        for k in range(len(part)):
            heads, logits = outputs_of(part, k)
            peaks = decode(heads, RASTERS[part.side], part.grounds[k])
            suite.add_frame(peaks.boxes, peaks.scores, peaks.classes, part.boxes[k], part.classes[k])
            turned, *_ = track_along_motion(tracker, peaks.boxes, peaks.classes, part.poses[k], part.t_us[k])
            for name, boxes in (("raw", peaks.boxes), ("along_motion", turned)):
                kind_errors[name].append(car_heading_errors(boxes, peaks.classes, part.boxes[k], part.classes[k]))
            accumulator.add_frame(p0_map(logits, RASTERS[part.side], grid), part.boxes[k])
    return {kind: {"car_ap": summary["car_ap"], "ap_by_class": summary["ap_by_class"],
                   "frames": sum(len(f) for f in frames if f.kind == kind),
                   "car_heading": {name: heading_shares(np.concatenate(e)) for name, e in errors[kind].items()},
                   "occupancy_p0": {key: occupancy[kind].summary()[key] for key in ("iou_near", "iou_far")}}
            for kind, summary in ((kind, suite.summary()) for kind, suite in suites.items())}


def held_out_figures(detector: BevDetector, frames: list[Frames]) -> dict:
    """``held_out_ap`` of every kind of frame as the nodes run them, and of the fused frames again
    with their unit sending as where2comm does (``fused_sparse``)."""
    figures = held_out_ap(graph_outputs(detector), frames)
    fused = [part for part in frames if part.kind == FUSED]
    if fused:
        figures["fused_sparse"] = held_out_ap(graph_outputs(detector, sparse=True), fused)[FUSED]
    return figures
