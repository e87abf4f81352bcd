"""The perception backends by name: a new backend is one module of this package with a
``build(source, arg)`` and one line here. A backend's module is imported only when it is built,
so that naming one on a command line costs nothing (a learned backend's framework included)."""
from __future__ import annotations

import argparse
import importlib

from .base import Perception, PerceptionError, PerceptionSource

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


def require_bev_features(value: str, why: str) -> None:
    """A ``PerceptionError`` saying ``why`` they are needed unless ``has_bev_features(value)``."""
    if not has_bev_features(value):
        with_them = [name for name in BACKENDS if has_bev_features(name)]
        raise PerceptionError(f"{why} needs a perception backend with a BEV detector "
                              f"({', '.join(with_them)}), and --perception {value!r} has none")


def build_perception(value: str, source: PerceptionSource) -> Perception:
    name, arg = split(value)
    build = importlib.import_module(f"{__package__}.{BACKENDS[name]}").build
    try:
        return build(source, arg)
    except ValueError as e:
        raise PerceptionError(f"--perception {value!r}: {e}") from None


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
