"""The fusion modes as plug-ins: a mode is one module of this package (a ``base.FusionMode``
with its unit's ``Sender`` and its vehicle's ``Fuser``) and one line here. Its name is what
``--fusion`` takes and what its frames say they are (``HybridFrame.fusion``)."""
from __future__ import annotations

import importlib

from .base import (CELL_THRESHOLD, STAGES, Fused, Fuser, FusionMode, Refusal, Sender, Stopwatch, UnitSide, UnitView,
                   VehicleSide, occupancy_of)

# one line a mode, its module's name, in the order the bench's fusion suite and the evidence list them
_MODULES = (
    "none",
    "late",
    "early",
    "feature",
    "univ2x",
    "where2comm",
)
MODES: dict[str, FusionMode] = {mode.name: mode for mode in
                                (importlib.import_module(f"{__name__}.{module}").MODE for module in _MODULES)}
DEFAULT = "univ2x"
SENDING = tuple(name for name, mode in MODES.items() if mode.sends)   # what a unit's --fusion takes


def mode(name: str) -> FusionMode:
    """The mode ``name`` names; a ValueError listing the modes where it names none."""
    if name not in MODES:
        raise ValueError(f"unknown fusion mode {name!r} (modes: {', '.join(MODES)})")
    return MODES[name]


__all__ = ["CELL_THRESHOLD", "DEFAULT", "MODES", "SENDING", "STAGES", "Fused", "Fuser", "FusionMode", "Refusal",
           "Sender", "Stopwatch", "UnitSide", "UnitView", "VehicleSide", "mode", "occupancy_of"]
