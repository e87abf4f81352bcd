"""What the infrastructure sends for one capture: its perception heads' output, as its fusion
mode's sender builds it (``models.fusion_modes``), in a hybrid frame."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models import bev_features
from models.detections import Detections
from models.fusion_modes import CELL_THRESHOLD, DEFAULT, Sender, UnitSide, mode
from models.perception import Perception, SensorFrame, read_sensor
from protocol.messages import HybridFrame
from scenarios.dataset import Dataset, SideFrame
from scenarios.skips import SkipLedger

from . import CONSOLE


@dataclass(frozen=True)
class Capture:
    """One perceived infrastructure frame: its detections by descending score, the sensor pose,
    and what the mode's sender kept of it."""

    detections: Detections
    T_inf_world: np.ndarray
    kept: object = None


@dataclass
class HybridProducer:
    """Runs the perception heads on every infrastructure frame (tracking and the query flow need
    them all) and builds the full-precision frame for the ones that are published."""

    dataset: Dataset
    sequence: str | None
    rsu_id: str
    seed: int
    perception: Perception       # the unit's own, in its virtual LiDAR frame
    fusion: str = DEFAULT
    feature_channels: int = bev_features.DEFAULT_CHANNELS
    compact_flow: bool = False   # the query flow as its coefficients in the flow basis (an eighth of the bytes)
    cell_threshold: float = CELL_THRESHOLD   # where2comm's: the confidence a BEV cell needs to be sent
    sender: Sender = field(init=False)

    def __post_init__(self):
        self.mode = mode(self.fusion)
        self.sender = self.mode.sender(UnitSide(dataset=self.dataset, sequence=self.sequence, seed=self.seed,
                                                perception=self.perception, feature_channels=self.feature_channels,
                                                compact_flow=self.compact_flow, cell_threshold=self.cell_threshold,
                                                say=CONSOLE.say))

    def perceive(self, frame: SideFrame, skips: SkipLedger | None = None) -> Capture | None:
        """The frame perceived; where what its backend perceives it from (its cloud, its labels)
        cannot be read, None, counted on ``skips`` (that frame then has nothing of the unit's, and
        its tracks miss it as a detector's would), or without ``skips`` the ``DatasetError`` naming
        the file."""
        sensor = read_sensor(self.perception, SensorFrame.of(self.dataset, frame), skips)   # once, for the wire too
        if sensor.blind:
            return None
        dets = self.perception.perceive(sensor)
        dets = dets.subset(np.argsort(-dets.scores, kind="stable"))
        return Capture(dets, sensor.T_sensor_world, self.sender.keep(sensor, dets))

    def frame(self, seq: int, frame: SideFrame, capture: Capture) -> HybridFrame:
        return HybridFrame(self.rsu_id, seq, frame.pointcloud_timestamp, capture.T_inf_world, fusion=self.mode.name,
                           **self.sender.channels(capture.detections, capture.kept, capture.T_inf_world))
