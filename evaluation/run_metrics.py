"""Every metric of one vehicle run, accumulated frame by frame, and the per-frame dump record.

Detection and tracking are scored within the vehicle grid (|x|, |y| <= 50 m); planning on the
frames whose recorded future covers the 5 s horizon. What a data set cannot score (tracking
without track ids in its labels; mapping and off-road without a map, as on DAIR-V2X-C) is None,
and its section's ``unavailable`` says why.
"""
from __future__ import annotations

import numpy as np

from scenarios.classes import CLASS_INDEX
from scenarios.classes import CLASSES
from scenarios.dataset import Dataset
from scenarios.geometry import VEHICLE_GRID
from scenarios.skips import SkipLedger

from .detection import DetectionSuite, HeadingErrorAccumulator
from .ground_truth import SequenceTruth
from .mapping import MappingAccumulator, rasterize_elements
from .occupancy import OccupancyAccumulator
from .planning import PlanningAccumulator
from .tracking import TrackingAccumulator

CAR = CLASS_INDEX["car"]
NO_TRACK_IDS = "the ground truth has no track ids"
NO_MAP = "the data set has no map"


def _in_grid(boxes: np.ndarray) -> np.ndarray:
    g = VEHICLE_GRID
    return (boxes[:, 0] >= g.x_min) & (boxes[:, 0] <= g.x_max) & (boxes[:, 1] >= g.y_min) & (boxes[:, 1] <= g.y_max)


def _objects(boxes, classes, ids, scores=None) -> list[dict]:
    out = []
    for i, box in enumerate(boxes):
        item = {"box": [round(float(v), 4) for v in box], "class": CLASSES[int(classes[i])],
                "track_id": None if ids[i] is None else str(ids[i])}
        if scores is not None:
            item["score"] = round(float(scores[i]), 4)
        out.append(item)
    return out


class RunMetrics:
    def __init__(self, dataset: Dataset, sequence: str | None, skips: SkipLedger | None = None):
        self.truth = SequenceTruth(dataset, sequence, skips)
        self.detection = DetectionSuite()
        self.own_labels = DetectionSuite()   # a control: against what the vehicle's own sensor has returns on
        self.infra_heading = HeadingErrorAccumulator()   # cars the vehicle has only from the infrastructure
        self.tracking = TrackingAccumulator()
        self.mapping = MappingAccumulator()
        self.occupancy = OccupancyAccumulator()
        self.planning = PlanningAccumulator()
        self.tracking_unavailable: str | None = None

    def add(self, k: int, t_v: int, result) -> dict | None:
        """Score frame ``k``'s result; returns its dump record (None without ground truth)."""
        truth = self.truth.at(k)
        if truth is None:
            return None
        det = result.detections
        keep, gt_keep = _in_grid(det.boxes), _in_grid(truth.boxes)
        self.detection.add_frame(det.boxes[keep], det.scores[keep], det.classes[keep],
                                 truth.boxes[gt_keep], truth.classes[gt_keep])
        if truth.own_boxes is not None:
            own_keep = _in_grid(truth.own_boxes)
            self.own_labels.add_frame(det.boxes[keep], det.scores[keep], det.classes[keep],
                                      truth.own_boxes[own_keep], truth.own_classes[own_keep])
        cars, gt_cars = keep & (det.classes == CAR), gt_keep & (truth.classes == CAR)
        self.infra_heading.add_frame(det.boxes[cars & result.from_infra], truth.boxes[gt_cars])
        gt_ids = [truth.track_ids[i] for i in np.flatnonzero(gt_cars)]
        if not all(gt_ids):  # an object without an id (None, or an empty string) cannot be tracked
            self.tracking_unavailable = NO_TRACK_IDS
        if self.tracking_unavailable is None:
            self.tracking.add_frame(truth.boxes[gt_cars], gt_ids, det.boxes[cars], det.scores[cars],
                                    det.track_ids[cars])
        self.occupancy.add_frame(result.occupancy, truth.boxes)
        if truth.map_masks is not None:
            self.mapping.add_frame(rasterize_elements(result.lanes, VEHICLE_GRID), truth.map_masks)
        if truth.expert is not None:
            self.planning.add_frame(result.plan, truth.expert, truth.future_boxes, truth.drivable)
        return {"t_v": t_v,
                "detections": _objects(det.boxes, det.classes, det.track_ids, det.scores),
                "ground_truth": _objects(truth.boxes, truth.classes, truth.track_ids),
                "plan": np.round(result.plan, 4).tolist(),
                "expert": None if truth.expert is None else np.round(truth.expert, 4).tolist()}

    def summary(self) -> dict:
        tracking = self.tracking.summary()
        if self.tracking_unavailable is not None:  # the figures of no frames: each None
            tracking = {**TrackingAccumulator().summary(), "unavailable": self.tracking_unavailable}
        mapping, planning = self.mapping.summary(), self.planning.summary()
        if self.truth.hd_map is None:
            mapping["unavailable"] = f"{NO_MAP}: no lanes or crosswalks, neither perceived nor to score"
            planning["unavailable"] = f"offroad_rate: {NO_MAP}, so no drivable area"
        return {"detection": {**self.detection.summary(), "car_ap_own_labels": self.own_labels.summary()["car_ap"],
                              "infra_heading_error": self.infra_heading.summary()},
                "tracking": tracking, "mapping": mapping, "occupancy": self.occupancy.summary(), "planning": planning}
