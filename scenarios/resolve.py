"""What a ``--scene`` value names: a built-in scene (generated on demand) or a data-set root.

    NAME[:SEED][@Ss]      built-in scene, seed 0 by default, cached; ``@6s`` its first 6 seconds
                          only (the same agents and traffic: for runs where length does not matter)
    PATH | PATH:SEQUENCE  data-set root, its first sequence by default

A built-in scene is generated with both sides' point clouds, unless ``V2X_SCENE_POINTCLOUDS=0``
asks for its labels alone (the same labels; for runs whose perception reads none, such as the
``emulated`` backend's, which is what the default ``auto`` perception then runs): a cached root
with clouds serves both, one without only the latter.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from .dataset import Dataset
from .synthetic.writer import GENERATOR_VERSION, METADATA_FILE, SCENE_NAMES, generate


class SceneError(ValueError):
    """A ``--scene`` value that names nothing usable."""


@dataclass(frozen=True)
class ResolvedScene:
    name: str          # what the value said, for keys and reports
    root: Path
    sequence: str | None

    def open(self) -> Dataset:
        return Dataset(self.root)

    def for_vehicle(self, vehicle_id: str) -> "ResolvedScene":
        """The scene as vehicle ``vehicle_id`` replays it: ``veh-<k>`` is the root's k-th vehicle
        sequence (a root with several connected vehicles); any other id drives this sequence."""
        k = _numbered(vehicle_id, "veh")
        if k is None:
            return self
        sequences = sorted(self.open().sequences, key=str)
        if k >= len(sequences):
            raise SceneError(f"scene {self.name!r} has {len(sequences)} vehicle sequence(s) "
                             f"(veh-0 to veh-{len(sequences) - 1}), not {vehicle_id!r}")
        return ResolvedScene(self.name, self.root, sequences[k])

    def unit_sequence(self, rsu_id: str) -> str | None:
        """The infrastructure sequence roadside unit ``rsu_id`` replays: ``rsu-<k>`` is the k-th
        unit the vehicle sequence is paired with; where there is one unit, any id names it."""
        units = self.open().units(self.sequence)
        if len(units) == 1:
            return units[0]
        k = _numbered(rsu_id, "rsu")
        if k is None or k >= len(units):
            raise SceneError(f"scene {self.name!r} has {len(units)} roadside units "
                             f"({', '.join(f'rsu-{i}' for i in range(len(units)))}), not {rsu_id!r}")
        return units[k]


def _numbered(node_id: str, prefix: str) -> int | None:
    """k of an id ``<prefix>-<k>``, else None."""
    match = re.fullmatch(rf"{prefix}-(\d+)", node_id)
    return int(match.group(1)) if match else None


def cache_home() -> Path:
    """Where the project's caches lie (scenes, and ``models.perception.cache``'s): ``v2x-runtime``
    under ``$XDG_CACHE_HOME``, else under ``~/.cache``."""
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "v2x-runtime"


def cache_dir() -> Path:
    if "V2X_SCENE_CACHE" in os.environ:
        return Path(os.environ["V2X_SCENE_CACHE"])
    return cache_home() / "scenes"


POINTCLOUDS_ENV = "V2X_SCENE_POINTCLOUDS"


def pointclouds_wanted() -> bool:
    """Whether built-in scenes are generated with their point clouds (``V2X_SCENE_POINTCLOUDS``, default 1)."""
    return os.environ.get(POINTCLOUDS_ENV, "1").strip() not in ("0", "false", "no")


def _complete(root: Path) -> bool:
    try:
        return json.loads((root / METADATA_FILE).read_text()).get("version") == GENERATOR_VERSION
    except (OSError, json.JSONDecodeError):
        return False


@contextlib.contextmanager
def _generating(root: Path):
    """Held while ``root`` is generated: a process (or thread) resolving the same scene meanwhile
    waits for it and takes its result instead of generating it a second time."""
    with open(root.parent / f".{root.name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield


def _cached_scene(name: str, seed: int, first_s: float | None, pointclouds: bool) -> Path:
    part = "" if first_s is None else f"-first{first_s:g}s"
    with_clouds = cache_dir() / f"{name}-seed{seed}{part}-v{GENERATOR_VERSION}"
    if _complete(with_clouds):
        return with_clouds
    root = with_clouds if pointclouds else with_clouds.with_name(with_clouds.name + "-labels")
    if _complete(root):
        return root
    root.parent.mkdir(parents=True, exist_ok=True)
    with _generating(root):
        if _complete(root):
            return root
        # generated beside the cache entry and renamed: a process killed midway leaves no half scene
        staging = Path(tempfile.mkdtemp(prefix=f".{root.name}-", dir=root.parent))
        try:
            generate(name, seed, staging, first_s, pointclouds)
            shutil.rmtree(root, ignore_errors=True)  # a broken entry
            os.rename(staging, root)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    return root


def _first_seconds(value: str, text: str) -> float:
    try:
        if not text.endswith("s"):
            raise ValueError
        return float(text[:-1])
    except ValueError:
        raise SceneError(f"scene {value!r}: {text!r} is not a number of seconds (use NAME@6s)") from None


def resolve_scene(value: str, pointclouds: bool | None = None) -> ResolvedScene:
    """``value`` as a scene; a built-in one generated with its point clouds if ``pointclouds``
    (default: as ``V2X_SCENE_POINTCLOUDS`` says)."""
    builtin, at, seconds = value.partition("@")
    name, sep, tail = builtin.partition(":")
    if name in SCENE_NAMES:
        try:
            seed = int(tail) if sep else 0
        except ValueError:
            raise SceneError(f"scene {value!r}: seed {tail!r} is not an integer (use NAME:SEED)") from None
        if seed < 0:
            raise SceneError(f"scene {value!r}: seed must be >= 0")
        first_s = _first_seconds(value, seconds) if at else None
        try:
            root = _cached_scene(name, seed, first_s, pointclouds_wanted() if pointclouds is None else pointclouds)
        except ValueError as e:  # the generator's: seconds outside the scene
            raise SceneError(f"scene {value!r}: {e}") from None
        # several connected vehicles: the first vehicle's sequence (veh-0), whichever captured first
        return ResolvedScene(value, root, min(Dataset(root).sequences))
    if _named_root(value) is None:
        raise SceneError(f"scene {value!r} is neither a built-in scene ({', '.join(sorted(SCENE_NAMES))}, "
                         f"optionally NAME:SEED, and @Ss for its first S seconds) nor a data-set root (a folder with "
                         f"cooperative/data_info.json, optionally PATH:SEQUENCE)")
    root, sequences = resolve_root(value)
    return ResolvedScene(value, root, sequences[0] if sequences else None)


def _named_root(value: str) -> tuple[Path, str | None] | None:
    """The data-set root ``value`` names and the sequence it names after a colon (None: none named);
    None where it names no root. A colon belongs to the path where the whole value is a root."""
    name, sep, tail = value.rpartition(":")
    candidates = [(Path(value), None)] + ([(Path(name), tail)] if sep else [])
    return next(((root, sequence) for root, sequence in candidates
                 if (root / "cooperative" / "data_info.json").is_file()), None)


def resolve_root(value: str) -> tuple[Path, list[str | None]]:
    """A data-set root ``PATH`` or ``PATH:SEQUENCE`` (never a built-in scene) and the sequences the
    value asks for: the one it names, else every sequence of the root in time order."""
    named = _named_root(value)
    if named is None:
        raise SceneError(f"{value!r} is not a data-set root (a folder with cooperative/data_info.json, "
                         f"optionally PATH:SEQUENCE)")
    root, sequence = named
    sequences = Dataset(root).sequences
    if sequence is None:
        return root, sequences
    if sequence not in sequences:
        raise SceneError(f"scene {value!r}: no sequence {sequence!r} in {root} "
                         f"(sequences: {', '.join(str(s) for s in sequences)})")
    return root, [sequence]
