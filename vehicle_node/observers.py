"""What watches a vehicle's replay frame by frame: the per-frame dump (``--dump``) and the
bird's-eye-view video (``--video``). Each is given every scored frame (``FrameDone``) and closed
when the replay ends, however it ends; a new one is a class with those two methods."""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from evaluation.render import BevVideo, FrameView
from evaluation.ground_truth import FrameTruth
from protocol.messages import HybridFrame

from .pipeline import FrameResult


@dataclass(frozen=True)
class FrameDone:
    """One vehicle frame as scored: its index and time, the fused result, the units' frames it
    used, the metrics' per-frame record (None where the frame has no labels) and its truth."""

    k: int
    t_v: int
    scene_s: float                  # seconds since the scene's time zero, the clock of the report's outages
    since_first_us: int             # since the sequence's first frame
    fusion: str
    result: FrameResult
    used: list[HybridFrame]
    record: dict | None
    truth: FrameTruth | None
    bps: float                      # what the wire carried so far, per second of the replay


class FrameObserver(Protocol):
    def frame_done(self, frame: FrameDone) -> None: ...

    def close(self) -> None: ...


class Dump:
    """One JSON line per scored frame: its metrics' record, its scene time and the units' sequence numbers."""

    def __init__(self, path: Path):
        self._file = open(path, "w")

    def frame_done(self, frame: FrameDone) -> None:
        if frame.record is None:
            return
        self._file.write(json.dumps({**frame.record, "scene_s": frame.scene_s,
                                     "infra_seq": frame.used[0].seq if frame.used else None,
                                     "infra_seqs": {h.sender: h.seq for h in frame.used}}) + "\n")

    def close(self) -> None:
        self._file.close()


class Video:
    """The bird's-eye view of every frame, with its truth where it has some."""

    def __init__(self, path: Path):
        self._video = BevVideo(path)

    def frame_done(self, frame: FrameDone) -> None:
        result, truth = frame.result, frame.truth
        # the freshest unit's age
        latency = (frame.t_v - max(h.t_i for h in frame.used)) / 1e3 if frame.used else None
        self._video.add(FrameView(frame.since_first_us, frame.fusion, result.own, result.detections,
                                  result.from_infra, truth.boxes if truth else np.zeros((0, 7)), result.occupancy,
                                  result.lanes, result.plan, truth.expert if truth else None, frame.bps, latency))

    def close(self) -> None:
        self._video.close()
