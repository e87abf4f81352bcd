"""A cache of a backend's output frame by frame, for runs that perceive the same frames again:
the points of a sweep (``v2x-bench``) replay one scene with the same perception each time.

What a backend gives for a frame is determined by what it is (its class, its ``fingerprint()``:
the weights; the source of the project's modules it runs; the numerical libraries' versions and
threads), the frame (its cloud's bytes, capture time, pose and side) and, through its tracker,
every frame before it in the run. So the key of frame k is a chain,
``key_k = H(key_{k-1}, frame k)`` from ``key_{-1} = H(the backend)``: it names the whole sequence
up to frame k, and a run hits exactly where it perceives what an earlier run perceived, in the
same order from its first frame. An entry holds the frame's detections, its obstacles, P0 of its
features where the backend has an occupancy head (``p0``; the cells above 0 and their values),
and the backend's state after it (``state()``: the tracker's and the counts), so that a run whose frames
part from the cached ones goes on with the backend as if it had perceived every frame itself.

Entries are files of raw arrays under a JSON header (read without pickles, ``_pack``) under
``cache_dir()``, written atomically: runs side by side that write one entry write the same bytes.
A broken entry is a miss.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import types
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Protocol

import numpy as np

from scenarios.dataset import BEV_GRIDS
from scenarios.resolve import cache_home

from ..detections import Detections
from .base import Perception, SensorFrame

FORMAT = 2                    # of the entries (2: with P0); a new one starts a new chain
MAGIC = b"v2x perception cache 1\n"
CACHE_ENV = "V2X_PERCEPTION_CACHE"
PROJECT_PACKAGES = ("models", "scenarios", "protocol")   # whose source a backend's output depends on
LIBRARIES = ("numpy", "opencv-python-headless", "opencv-python", "scipy")
_DETECTIONS = ("boxes", "velocities", "scores", "classes", "track_ids", "features")


def cache_dir() -> Path:
    """``$V2X_PERCEPTION_CACHE``, else ``perception`` beside the scene cache's folder."""
    return Path(os.environ[CACHE_ENV]) if CACHE_ENV in os.environ else cache_home() / "perception"


class CacheableBackend(Perception, Protocol):
    def fingerprint(self) -> str:
        """What its output depends on beside the frames and the code: its weights."""
        ...

    def state(self) -> dict[str, np.ndarray]:
        """What carries over from one frame to the next, as arrays."""
        ...

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Back to a ``state()``."""
        ...


def cacheable(backend_class: type) -> bool:
    return all(callable(getattr(backend_class, name, None)) for name in ("fingerprint", "state", "restore"))


def _project_modules(module: types.ModuleType) -> list[types.ModuleType]:
    """``module`` and every module of ``PROJECT_PACKAGES`` it uses, transitively (by what each
    module's namespace holds: modules, and the functions and classes it imported)."""
    seen: dict[str, types.ModuleType] = {}
    todo = [module]
    while todo:
        current = todo.pop()
        if current.__name__ in seen:
            continue
        seen[current.__name__] = current
        for value in vars(current).values():
            name = value.__name__ if isinstance(value, types.ModuleType) else getattr(value, "__module__", None)
            if isinstance(name, str) and name.split(".")[0] in PROJECT_PACKAGES and name in sys.modules:
                todo.append(sys.modules[name])
    return sorted(seen.values(), key=lambda m: m.__name__)


def _library_versions() -> list[str]:
    versions = []
    for name in LIBRARIES:
        try:
            versions.append(f"{name} {version(name)}")
        except PackageNotFoundError:
            pass
    if "cv2" in sys.modules:   # a convolution's sums may be split by thread
        versions.append(f"cv2 threads {sys.modules['cv2'].getNumThreads()}")
    return versions


def backend_key(backend: CacheableBackend) -> str:
    """The chain's start: what the backend is (class, weights, code, libraries)."""
    cls = type(backend)
    digest = hashlib.sha256(f"perception cache {FORMAT}\n{cls.__module__}.{cls.__qualname__}\n"
                            f"{backend.fingerprint()}\n".encode())
    for module in _project_modules(sys.modules[cls.__module__]):
        source = getattr(module, "__file__", None)
        digest.update(module.__name__.encode() + (Path(source).read_bytes() if source else b""))
    digest.update("\n".join(_library_versions()).encode())
    return digest.hexdigest()


def frame_key(previous: str, frame: SensorFrame) -> str:
    """The chain's next link: ``previous`` and what the backend reads of ``frame``."""
    digest = hashlib.sha256(previous.encode())
    digest.update(f"{frame.side} {frame.t_us}".encode())
    digest.update(np.ascontiguousarray(frame.T_sensor_world, np.float64).tobytes())
    if frame.points is not None:
        points = np.ascontiguousarray(frame.points)
        digest.update(f"points {points.dtype.str} {points.shape}".encode() + points.tobytes())
    elif frame.pointcloud_path is not None and frame.pointcloud_path.is_file():
        digest.update(b"file " + frame.pointcloud_path.read_bytes())
    else:
        frame.cloud()   # raises the DatasetError naming what is missing
    return digest.hexdigest()


def _pack(arrays: dict[str, np.ndarray]) -> bytes:
    """``MAGIC``, the header's length (8 bytes), a JSON header (name: dtype, shape, offset), the arrays' bytes:
    one read and no zip to take apart (an ``.npz`` of the same arrays reads ten times slower)."""
    header, offset = {}, 0
    for name, array in arrays.items():
        header[name] = (array.dtype.str, array.shape, offset)
        offset += array.nbytes
    text = json.dumps(header).encode()
    return b"".join([MAGIC, len(text).to_bytes(8, "little"), text,
                     *(np.ascontiguousarray(a).tobytes() for a in arrays.values())])


def _read(path: Path) -> dict[str, np.ndarray] | None:
    """An entry's arrays (writable), or None for none yet or a broken one."""
    try:
        data = bytearray(path.read_bytes())
        if not data.startswith(MAGIC):
            return None
        size = int.from_bytes(data[len(MAGIC):len(MAGIC) + 8], "little")
        start = len(MAGIC) + 8 + size
        header = json.loads(data[len(MAGIC) + 8:start])
        arrays = {}
        for name, (dtype, shape, offset) in header.items():
            dtype = np.dtype(dtype)
            arrays[name] = np.frombuffer(data, dtype, int(np.prod(shape)), start + offset).reshape(shape)
        return arrays
    except (OSError, ValueError, TypeError, KeyError):   # ValueError: json's too, and a short buffer's
        return None


def _write(path: Path, arrays: dict[str, np.ndarray]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = path.with_name(f".{path.name}.{os.getpid()}")
    staging.write_bytes(_pack(arrays))
    os.replace(staging, path)


class CachedPerception:
    """``backend``, each frame's output taken from the cache where the run so far is one the cache
    has seen, else perceived and stored. ``summary()`` adds how many frames were hits and misses."""

    reads_points: bool
    weights_stack: str

    def __init__(self, backend: CacheableBackend, root: Path | None = None):
        self.backend, self.root = backend, root or cache_dir()
        self.reads_points, self.weights_stack = backend.reads_points, backend.weights_stack
        self._key = backend_key(backend)
        self._unseen_state: dict[str, np.ndarray] | None = None   # after the last hit: the backend has not got it
        self._obstacles: tuple[str, np.ndarray] | None = None     # the last frame's (frame_id, boxes)
        self._p0: tuple[str, np.ndarray | None, np.ndarray | None] = ("", None, None)   # (frame_id, cells, values)
        self.hits = self.misses = 0

    def _path(self, key: str) -> Path:
        return self.root / key[:2] / key

    def read(self, frame: SensorFrame) -> SensorFrame:
        return self.backend.read(frame)

    def perceive(self, frame: SensorFrame) -> Detections:
        self._key = frame_key(self._key, frame)
        entry = _read(self._path(self._key))
        if entry is not None:
            self.hits += 1
            self._unseen_state = {k.partition("/")[2]: v for k, v in entry.items() if k.startswith("state/")}
            self._obstacles = (frame.frame_id, entry["obstacles"])
            self._p0 = (frame.frame_id, entry.get("p0/cells"), entry.get("p0/values"))
            return Detections(*(entry[f"detections/{name}"] for name in _DETECTIONS[:-1]),
                              features=entry.get("detections/features"))
        self.misses += 1
        self._catch_up()
        detections = self.backend.perceive(frame)
        obstacles = self.backend.obstacles(frame)   # cheap beside perceive, and what a later run may ask
        self._obstacles = (frame.frame_id, obstacles)
        arrays = {f"detections/{name}": getattr(detections, name) for name in _DETECTIONS
                  if getattr(detections, name) is not None}
        if hasattr(self.backend, "p0"):   # sparse: the cells the map holds above 0
            p0 = self.backend.p0(frame).reshape(-1)
            cells = np.flatnonzero(p0).astype(np.int32)
            arrays.update({"p0/cells": cells, "p0/values": p0[cells]})
            self._p0 = (frame.frame_id, cells, p0[cells])
        _write(self._path(self._key), {**arrays, "obstacles": obstacles,
                                       **{f"state/{k}": v for k, v in self.backend.state().items()}})
        return detections

    def p0(self, frame: SensorFrame) -> np.ndarray:
        """The backend's ``p0`` of the frame perceived last (``frame``)."""
        frame_id, cells, values = self._p0
        if frame_id != frame.frame_id or cells is None:
            raise ValueError(f"no P0 cached for frame {frame.frame_id} (the last perceived: {frame_id}, or a backend "
                             "without an occupancy head)")
        grid = BEV_GRIDS[frame.side]
        p0 = np.zeros(grid.shape[0] * grid.shape[1], np.float32)
        p0[cells] = values
        return p0.reshape(grid.shape)

    def obstacles(self, frame: SensorFrame) -> np.ndarray:
        if self._obstacles is not None and self._obstacles[0] == frame.frame_id:
            return self._obstacles[1].copy()
        return self.backend.obstacles(frame)

    def summary(self) -> dict:
        self._catch_up()
        return {**self.backend.summary(), "cache": {"hits": self.hits, "misses": self.misses}}

    def _catch_up(self) -> None:
        """The backend told the state of the frames it was spared."""
        if self._unseen_state is not None:
            self.backend.restore(self._unseen_state)
            self._unseen_state = None
