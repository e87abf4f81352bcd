"""The ``results`` backend: per-frame 3-D detections that an external detector wrote.

    --perception results:DIR        DIR/<frame_id>.json, the side's own frame ids

Each file is a list of objects in the data set's label schema (``type``, ``3d_dimensions``,
``3d_location``, ``rotation``, in the side's sensor frame) plus ``score`` in [0, 1], an optional
``track_id`` (an integer or a string, unique in the frame) and an optional ``velocity``
(``{"x", "y"}``, m/s over the ground in the sensor frame's axes). Where an object has no
``track_id`` the tracker (``models.tracker``) assigns one, and where it has no ``velocity`` the
tracker's filter gives it. ``DIR/obstacles/<frame_id>.json``, where present, lists the boxes the
sensor got returns from (label schema, no score); without it the frame's detections are its
obstacles. DIR may name ``{side}`` and ``{scene}``, filled in per node (``results:out/{side}``
serves both nodes, and a sweep over scenes, from one argument).

A frame without a file has no detections and is counted; a malformed file is said on the
console with its name and the field, counted, and its frame has no detections: the run goes on.
``python -m models.perceive`` writes this format from any backend.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, ClassVar

import numpy as np

from scenarios.classes import CLASS_INDEX, class_of
from scenarios.errors import DatasetError
from scenarios.geometry import transform_points
from scenarios.jsonfields import get, load_json, number
from scenarios.labels import box_of

from ..detections import Detections
from ..tracker import MultiObjectTracker
from .base import PerceptionError, PerceptionSource, SensorFrame

OBSTACLES_DIR = "obstacles"
NAMED_PROBLEMS = 5   # malformed files said on the console by name; further ones are only counted


@dataclass(frozen=True)
class ResultsFrame:
    """One file's detections: ``track_ids`` -1 and ``velocities`` NaN where the file gave none."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    track_ids: np.ndarray
    velocities: np.ndarray


def read_results(path: Path, id_of) -> ResultsFrame:
    """One detections file; ``id_of`` turns a file's ``track_id`` into an integer id."""
    data = load_json(path)
    if not isinstance(data, list):
        raise DatasetError(path, None, f"expected a list of objects, got {type(data).__name__}")
    rows = []
    for i, obj in enumerate(data):
        where = f"[{i}]"
        category = class_of(str(get(obj, "type", path, f"{where}.type")))
        if category is None:
            continue  # a type the project does not report, as in the labels
        box = box_of(obj, path, where)
        if np.any(box[3:6] <= 0.0):
            raise DatasetError(path, f"{where}.3d_dimensions", "sizes must be > 0")
        score = number(get(obj, "score", path, f"{where}.score"), path, f"{where}.score")
        if not 0.0 <= score <= 1.0:
            raise DatasetError(path, f"{where}.score", f"must be in [0, 1], got {score}")
        track = -1 if obj.get("track_id") is None else id_of(obj["track_id"], path, f"{where}.track_id")
        velocity = obj.get("velocity")
        v = (np.nan, np.nan) if velocity is None else \
            tuple(number(get(velocity, k, path, f"{where}.velocity.{k}"), path, f"{where}.velocity.{k}") for k in "xy")
        rows.append((box, score, CLASS_INDEX[category], track, v))
    ids = [r[3] for r in rows if r[3] >= 0]
    if len(set(ids)) != len(ids):
        raise DatasetError(path, "track_id", "repeats within the frame")
    return ResultsFrame(np.array([r[0] for r in rows], np.float64).reshape(-1, 7),
                        np.array([r[1] for r in rows], np.float64), np.array([r[2] for r in rows], np.int64),
                        np.array([r[3] for r in rows], np.int64),
                        np.array([r[4] for r in rows], np.float64).reshape(-1, 2))


@dataclass
class FileIds:
    """A file's ``track_id`` as an integer: itself where it is a non-negative integer (or its
    digits), otherwise a number of its own, the same for the same string all run long."""

    named: dict = field(default_factory=dict)
    next_id: int = 1 << 41

    def __call__(self, value, path: Path, where: str) -> int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise DatasetError(path, where, f"expected an integer or a string, got {value!r}")
        if isinstance(value, int) or value.strip().isdigit():
            out = int(value)
            if out < 0:
                raise DatasetError(path, where, f"must be >= 0, got {value!r}")
            return out
        if value not in self.named:
            self.named[value] = self.next_id
            self.next_id += 1
        return self.named[value]


@dataclass
class ResultsPerception:
    reads_points: ClassVar[bool] = False   # it reads another detector's files
    weights_stack: ClassVar[str] = "emulated"   # boxes without features, as the emulated backend gives
    directory: Path
    say: Callable[[str], None] = print
    tracker: MultiObjectTracker = field(default_factory=MultiObjectTracker)
    counts: dict = field(default_factory=lambda: {"frames": 0, "frames_missing": 0, "frames_malformed": 0,
                                                  "obstacle_files_malformed": 0, "detections": 0, "ids_from_file": 0,
                                                  "ids_from_tracker": 0})

    def __post_init__(self):
        self._ids = FileIds()
        self._last: tuple[str, np.ndarray] | None = None   # the last frame's detection boxes

    def read(self, frame: SensorFrame) -> SensorFrame:
        return frame   # a missing or malformed detections file is a frame without detections, counted

    def perceive(self, frame: SensorFrame) -> Detections:
        self.counts["frames"] += 1
        parsed = self._read(self.directory / f"{frame.frame_id}.json", frame)
        if parsed is None:
            parsed = ResultsFrame(np.zeros((0, 7)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64),
                                  np.zeros((0, 2)))
        world_xy = transform_points(frame.T_sensor_world, parsed.boxes[:, :3])[:, :2]
        ids, world_velocity = self.tracker.update(frame.t_us, world_xy, parsed.classes, parsed.track_ids)
        velocities = np.where(np.isnan(parsed.velocities), world_velocity @ frame.T_sensor_world[:2, :2],
                              parsed.velocities)
        given = int((parsed.track_ids >= 0).sum())
        self.counts["detections"] += len(ids)
        self.counts["ids_from_file"] += given
        self.counts["ids_from_tracker"] += len(ids) - given
        self._last = (frame.frame_id, parsed.boxes)
        return Detections(parsed.boxes, velocities, parsed.scores, parsed.classes, ids)

    def obstacles(self, frame: SensorFrame) -> np.ndarray:
        path = self.directory / OBSTACLES_DIR / f"{frame.frame_id}.json"
        if path.is_file():
            try:
                data = load_json(path)
                if not isinstance(data, list):
                    raise DatasetError(path, None, f"expected a list of objects, got {type(data).__name__}")
                return np.array([box_of(obj, path, f"[{i}]") for i, obj in enumerate(data)], np.float64).reshape(-1, 7)
            except DatasetError as e:
                self._malformed(e, "obstacle_files_malformed")
        if self._last is not None and self._last[0] == frame.frame_id:
            return self._last[1]
        return np.zeros((0, 7))

    def summary(self) -> dict:
        return {"backend": "results", "directory": str(self.directory), **self.counts}

    def _read(self, path: Path, frame: SensorFrame) -> ResultsFrame | None:
        if not path.is_file():
            if not self.counts["frames_missing"]:
                self.say(f"no detections file for {frame.side} frame {frame.frame_id} in {self.directory} "
                         f"(such frames have no detections; further ones are only counted)")
            self.counts["frames_missing"] += 1
            return None
        try:
            return read_results(path, self._ids)
        except DatasetError as e:
            self._malformed(e, "frames_malformed")
            return None

    def _malformed(self, error: DatasetError, count: str) -> None:
        self.counts[count] += 1
        if self.counts[count] <= NAMED_PROBLEMS:
            more = " (further ones are only counted)" if self.counts[count] == NAMED_PROBLEMS else ""
            self.say(f"ignoring a malformed file: {error}{more}")


BACKEND = ResultsPerception   # what build gives: the registry reads its class attributes


def build(source: PerceptionSource, arg: str | None) -> ResultsPerception:
    if not arg:
        raise PerceptionError("the results backend needs a directory: --perception results:DIR")
    try:
        directory = Path(arg.format(side=source.side, scene=source.scene))
    except (KeyError, IndexError, ValueError) as e:
        raise PerceptionError(f"results:{arg}: only {{side}} and {{scene}} may be filled in ({e})") from None
    if not directory.is_dir():
        raise PerceptionError(f"results:{arg}: {directory} is not a directory")
    return ResultsPerception(directory, source.say)
