"""No fusion: the vehicle drives on its own perception and uses nothing from the wire (what it
receives is still taken in and counted)."""
from __future__ import annotations

from .base import FusionMode


class NoFusion(FusionMode):
    name = "none"
    summary = "the vehicle's own perception only"

    @property
    def infra_args(self) -> tuple[str, ...]:
        return ("--budget-bps", "0")   # a unit that sends nothing: the vehicle's clock is the same as with one


MODE = NoFusion()
