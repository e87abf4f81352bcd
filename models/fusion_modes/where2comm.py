"""Where2comm (Hu et al., NeurIPS 2022), the field's sparse baseline: the unit sends only the
cells of its detector backbone's BEV map where its own heads are confident an object's centre
lies (the largest class heat at least ``UnitSide.cell_threshold``, by default the heads' own
threshold of an object), as sparse cells with their
indices, most confident first (a byte budget keeps the most confident); the vehicle puts them
back on the unit's grid, zero elsewhere, and fuses them as feature fusion does, its learned
fusion told where the map has the unit's cells (those sent). The detector's fused training maps
are sent this way half the time. Its bytes fall with the threshold; at 0 it
sends every cell, as feature fusion does."""
from __future__ import annotations

import numpy as np

from models.detections import Detections
from models.perception import BevFeatures, SensorFrame
from protocol.messages import BevCellChannel, Channel, HybridFrame

from .base import Refusal, Sender
from .feature import BackboneFuser, FeatureFusion

class CellSender(Sender):
    def keep(self, sensor: SensorFrame, detections: Detections) -> BevFeatures:
        return self.side.perception.features(sensor)   # the backbone ran once, for the detections

    def channels(self, detections: Detections, kept: BevFeatures, T_inf_world: np.ndarray) -> dict[str, Channel]:
        features, confidence = kept.features, self.side.perception.confidence(kept)   # of published frames only
        cells = np.flatnonzero(confidence.ravel() >= self.side.cell_threshold)
        if not len(cells):
            return {}
        cells = cells[np.argsort(-confidence.ravel()[cells], kind="stable")]
        return {"bev_cells": BevCellChannel.of_cells(cells, confidence.ravel()[cells],
                                                     features.reshape(len(features), -1)[:, cells].T)}


class CellFuser(BackboneFuser):
    def unit_map(self, frame: HybridFrame) -> tuple[np.ndarray, np.ndarray] | None:
        sent = frame.bev_cells
        if sent is None:
            return None
        channels, rows, cols = self.unit_shape
        dense, cells = np.zeros((channels, rows * cols), np.float32), np.zeros(rows * cols, np.float32)
        dense[:, sent.cells] = sent.values("features").T
        cells[sent.cells] = 1.0
        return dense.reshape(self.unit_shape), cells.reshape(rows, cols)

    def refusal(self, frame: HybridFrame) -> Refusal | None:
        # cells of another grid or other channels than the detector's heads read would be fused as if they were
        sent = frame.bev_cells
        channels, rows, cols = self.unit_shape
        if sent is not None and (sent.features.shape[1] != channels or (sent.rows and sent.cells.max() >= rows * cols)):
            return Refusal("bev_cells_shape", f"{frame.sender} sends BEV cells of {sent.features.shape[1]} channels "
                                              f"up to cell {sent.cells.max() if sent.rows else 0}, but this "
                                              f"vehicle's detector reads a unit's {rows} x {cols} cells of {channels} "
                                              "channels: not using them")
        return None


class Where2comm(FeatureFusion):
    name = "where2comm"
    summary = "the cells of the detector backbone's BEV features its own heads are confident in, sparse"
    channels = ("bev_cells",)
    SENDER = CellSender
    FUSER = CellFuser

    def sent_with(self, perception: str) -> str:
        return "confident BEV cells"


MODE = Where2comm()
