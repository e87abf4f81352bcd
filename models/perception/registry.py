"""The perception backends by name: a new backend is one module of this package with a
``build(source, arg)`` and one line here. A backend's module is imported only when it is built,
so that naming one on a command line costs nothing (a learned backend's framework included).

``auto``, the default, is no backend of its own: ``lidar`` where the side's frames have their
point clouds, else ``emulated`` (``concrete``, the one place of that rule). A run resolves it once
its data set is open (``resolve_backend``), before it reads a backend's class attributes."""
from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable

from scenarios.dataset import Dataset

from .base import Perception, PerceptionError, PerceptionSource
from .cache import CACHE_ENV, CachedPerception, cacheable

BACKENDS = {
    "emulated": "emulated",   # the side's labels through a seeded noise model
    "results": "results",     # an external detector's per-frame files: results:DIR
    "lidar": "lidar",         # the learned BEV detector on the frame's point cloud, then the tracker
}
AUTO = "auto"   # WITH_POINTS where the side's frames have their point clouds, else WITHOUT_POINTS
WITH_POINTS, WITHOUT_POINTS = "lidar", "emulated"
DEFAULT = AUTO


def split(value: str) -> tuple[str, str | None]:
    """``NAME[:ARG]`` checked against the registry (the argument is checked when built)."""
    name, sep, arg = value.partition(":")
    if name == AUTO and sep:
        raise PerceptionError(f"--perception {value!r}: {AUTO} takes no argument")
    if name not in BACKENDS and name != AUTO:
        raise PerceptionError(f"--perception {value!r}: unknown backend {name!r} "
                              f"(backends: {AUTO}, {', '.join(BACKENDS)})")
    return name, arg if sep else None


def concrete(value: str, has_points: bool) -> str:
    """The backend ``value`` runs as on frames with their point clouds (``has_points``) or without:
    ``auto`` is WITH_POINTS or WITHOUT_POINTS, a named backend itself."""
    split(value)
    if value != AUTO:
        return value
    return WITH_POINTS if has_points else WITHOUT_POINTS


def resolve_backend(value: str, dataset: Dataset, side: str, say: Callable[[str], None] | None = None) -> str:
    """``concrete`` for ``side`` of ``dataset``, by its first frame's cloud (a data set ships the
    clouds of all its frames or of none); ``say`` is told which ``auto`` became, and why."""
    first = next(iter(dataset.frames[side].values()), None)
    has_points = first is not None and dataset.has_points(first)
    chosen = concrete(value, has_points)
    if value == AUTO and say is not None:
        say(f"--perception {AUTO}: {chosen} for the {side} side "
            f"(its frames {'have' if has_points else 'have no'} point clouds)")
    return chosen


def backend_class(value: str) -> type[Perception]:
    """The class of the backend ``value`` names, for its class attributes (``reads_points``,
    ``weights_stack``) before one is built: its module's ``BACKEND``."""
    name, _ = split(value)
    if name == AUTO:
        raise PerceptionError(f"--perception {AUTO} is {WITH_POINTS} or {WITHOUT_POINTS} by the data set's point "
                              "clouds: resolve it (resolve_backend) before reading a backend's attributes")
    return importlib.import_module(f"{__package__}.{BACKENDS[name]}").BACKEND


def needs_points(value: str) -> bool:
    """Whether ``value`` reads its frames' point clouds whatever the data set has: a backend that
    reads points (``auto`` takes what is there)."""
    return split(value)[0] != AUTO and backend_class(value).reads_points


def has_bev_features(value: str) -> bool:
    """Whether the ``--perception`` value names a backend with a BEV detector's stages
    (``base.BevStages``: its class has ``feature_channels``); nothing is built."""
    return isinstance(getattr(backend_class(value), "feature_channels", None), int)


def can_cache(value: str) -> bool:
    """Whether the backend ``value`` names goes behind the perception cache (``cache.cacheable``)."""
    return cacheable(backend_class(value))


def require_bev_features(value: str, why: str) -> None:
    """A ``PerceptionError`` saying ``why`` they are needed unless ``has_bev_features(value)``;
    ``auto`` passes until it is resolved (the nodes check what it became once their data set is open)."""
    if split(value)[0] != AUTO and not has_bev_features(value):
        with_them = [name for name in BACKENDS if has_bev_features(name)]
        raise PerceptionError(f"{why} needs a perception backend with a BEV detector "
                              f"({', '.join(with_them)}), and --perception {value!r} has none")


def build_perception(value: str, source: PerceptionSource, cached: bool = False) -> Perception:
    """The backend ``value`` names (``auto`` resolved for the source's side, said to its ``say``);
    ``cached``: behind the perception cache (``cache.CachedPerception``) where the backend can be
    cached (else as it is, which ``source.say`` tells)."""
    value = resolve_backend(value, source.dataset, source.side, source.say)
    name, arg = split(value)
    build = importlib.import_module(f"{__package__}.{BACKENDS[name]}").build
    try:
        backend = build(source, arg)
    except ValueError as e:
        raise PerceptionError(f"--perception {value!r}: {e}") from None
    if not cached:
        return backend
    if not cacheable(type(backend)):
        source.say(f"the {name} backend is not cached (--perception-cache): it perceives every frame")
        return backend
    return CachedPerception(backend)


def add_perception_argument(parser: argparse.ArgumentParser, flag: str = "--perception",
                            default: str = DEFAULT) -> None:
    """``--perception NAME[:ARG]`` (or ``flag``), checked against the registry as it is parsed."""
    def checked(value: str) -> str:
        try:
            split(value)
        except PerceptionError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return value
    parser.add_argument(flag, dest="perception", type=checked, default=default, metavar="NAME[:ARG]",
                        help=f"perception backend: {AUTO}, {', '.join(BACKENDS)} ({AUTO}: {WITH_POINTS} where the "
                             f"frames have their point clouds, else {WITHOUT_POINTS}; results:DIR reads an external "
                             "detector's per-frame files, DIR may name {side} and {scene}; default: %(default)s)")


def add_perception_cache_argument(parser: argparse.ArgumentParser) -> None:
    """``--perception-cache``: a node's own perception through the perception cache."""
    parser.add_argument("--perception-cache", action="store_true",
                        help="take each frame's perception from the perception cache where an earlier run perceived "
                             f"the same frames, store it where not (${CACHE_ENV}, else perception/ beside the scene "
                             "cache); the report's compute times then leave out what was taken. For sweeps over one "
                             "scene; not under --fusion feature")
