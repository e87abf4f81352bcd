"""The perception backends by name: a new backend is one module of this package with a
``build(source, arg)`` and one line here. A backend's module is imported only when it is built,
so that naming one on a command line costs nothing (a learned backend's framework included)."""
from __future__ import annotations

import argparse
import importlib
from collections.abc import Callable

from protocol.messages import Fusion

from .base import Perception, PerceptionError, PerceptionSource
from .cache import CACHE_ENV, CachedPerception, cacheable

BACKENDS = {
    "emulated": "emulated",   # the side's labels through a seeded noise model
    "results": "results",     # an external detector's per-frame files: results:DIR
    "lidar": "lidar",         # the learned BEV detector on the frame's point cloud, then the tracker
}
DEFAULT = "emulated"
# the backends whose detections are decoded from a BEV feature map, their stages apart (base.BevStages):
# what feature fusion sends and fuses
def split(value: str) -> tuple[str, str | None]:
    """``NAME[:ARG]`` checked against the registry (the argument is checked when built)."""
    name, sep, arg = value.partition(":")
    if name not in BACKENDS:
        raise PerceptionError(f"--perception {value!r}: unknown backend {name!r} (backends: {', '.join(BACKENDS)})")
    return name, arg if sep else None


def has_bev_features(value: str) -> bool:
    """Whether the ``--perception`` value names a backend with a BEV detector's stages
    (``base.BevStages``: its class has ``feature_channels``); nothing is built."""
    return isinstance(getattr(backend_class(value), "feature_channels", None), int)


def can_cache(value: str) -> bool:
    """Whether the backend ``value`` names goes behind the perception cache (``cache.cacheable``)."""
    return cacheable(backend_class(value))


def require_bev_features(value: str, why: str) -> None:
    """A ``PerceptionError`` saying ``why`` they are needed unless ``has_bev_features(value)``."""
    if not has_bev_features(value):
        with_them = [name for name in BACKENDS if has_bev_features(name)]
        raise PerceptionError(f"{why} needs a perception backend with a BEV detector "
                              f"({', '.join(with_them)}), and --perception {value!r} has none")


def build_perception(value: str, source: PerceptionSource, cached: bool = False) -> Perception:
    """The backend ``value`` names; ``cached``: behind the perception cache (``cache.CachedPerception``)
    where the backend can be cached (else as it is, which ``source.say`` tells)."""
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


def backend_class(value: str) -> type[Perception]:
    """The class of the backend ``value`` names, for its class attributes (``reads_points``,
    ``weights_stack``) before one is built: its module's ``BACKEND``."""
    name, _ = split(value)
    return importlib.import_module(f"{__package__}.{BACKENDS[name]}").BACKEND


def add_perception_argument(parser: argparse.ArgumentParser, flag: str = "--perception") -> None:
    """``--perception NAME[:ARG]`` (or ``flag``), checked against the registry as it is parsed."""
    def checked(value: str) -> str:
        try:
            split(value)
        except PerceptionError as e:
            raise argparse.ArgumentTypeError(str(e)) from None
        return value
    parser.add_argument(flag, dest="perception", type=checked, default=DEFAULT, metavar="NAME[:ARG]",
                        help=f"perception backend: {', '.join(BACKENDS)} (results:DIR reads an external "
                             "detector's per-frame files, DIR may name {side} and {scene}; default: %(default)s)")


def uses_perception_cache(asked: bool, fusion: Fusion, say: Callable[[str], None]) -> bool:
    """Whether a node's own perception goes through the cache: where ``--perception-cache`` asks,
    but under feature fusion, which needs the backbone's features of every frame (``say`` tells so)."""
    if asked and fusion == Fusion.FEATURE:
        say("--perception-cache is not used under --fusion feature: it needs the backbone's features of every frame")
        return False
    return asked


def add_perception_cache_argument(parser: argparse.ArgumentParser) -> None:
    """``--perception-cache``: a node's own perception through the perception cache."""
    parser.add_argument("--perception-cache", action="store_true",
                        help="take each frame's perception from the perception cache where an earlier run perceived "
                             f"the same frames, store it where not (${CACHE_ENV}, else perception/ beside the scene "
                             "cache); the report's compute times then leave out what was taken. For sweeps over one "
                             "scene; not under --fusion feature")
