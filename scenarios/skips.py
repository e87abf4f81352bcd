"""What a replay leaves out of a data-set root, and why: the one vocabulary of reasons (``Skip``),
which side's files each applies to (``REASONS``), and the ledger a node counts them on
(``SkipLedger``), telling its operator of the first of each side's reason once.

A bad file never ends a replay but for the one fatal case, a sequence's static calibration
unreadable at its start (``Dataset.keep_posed_frames``); what each other one gets is in
docs/data.md ("Bad files").
"""
from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum

from .errors import DatasetError

COOPERATIVE = "cooperative"   # the pairing records and the cooperative labels, beside the two sides


class Skip(StrEnum):
    SENSOR = "sensor_unreadable"             # what a frame is perceived from (its cloud, its labels) unreadable
    CALIBRATION = "calibration_unreadable"   # a frame's calibration missing or unreadable
    RECORD = "record_malformed"              # a side's data_info.json record with a malformed field
    PAIR = "pair_malformed"                  # a pairing record malformed, or naming a frame no side has
    LABELS = "labels_unreadable"             # a vehicle frame's cooperative labels missing or unreadable


# what each reason costs, as the operator is told it
EFFECTS = {
    Skip.SENSOR: "that frame has no detections from that side",
    Skip.CALIBRATION: "that frame is skipped by its side",
    Skip.RECORD: "that frame is left out",
    Skip.PAIR: "that pair is left out",
    Skip.LABELS: "that frame is left out of the metrics, its detection and fusion as usual",
}

# the reasons each side's files can be left out for (the keys of a report's ``skipped``)
REASONS: dict[str, tuple[Skip, ...]] = {
    "vehicle": (Skip.SENSOR, Skip.CALIBRATION, Skip.RECORD),
    "infrastructure": (Skip.SENSOR, Skip.CALIBRATION, Skip.RECORD),
    COOPERATIVE: (Skip.PAIR, Skip.LABELS),
}


@dataclass(frozen=True)
class Skipped:
    """One thing left out: whose, why, and the error naming the file."""

    side: str
    reason: Skip
    error: DatasetError


@dataclass
class SkipLedger:
    """What one node left out, by side and reason; the first of each side's reason is said (with
    the file and what was wrong), the others only counted."""

    say: Callable[[str], None]
    counts: dict[str, dict[str, int]] = field(
        default_factory=lambda: {side: dict.fromkeys(reasons, 0) for side, reasons in REASONS.items()})

    def skip(self, side: str, reason: Skip, error: DatasetError) -> None:
        if reason not in REASONS[side]:
            raise ValueError(f"{side} files are never left out as {reason}")
        if not self.counts[side][reason]:
            self.say(f"{side} {reason.value.replace('_', ' ')}: {error}; {EFFECTS[reason]} "
                     f"(further ones are only counted)")
        self.counts[side][reason] += 1

    def took(self, skipped: Iterable[Skipped]) -> None:
        """What the reader left out on its own (``Dataset.skipped``)."""
        for s in skipped:
            self.skip(s.side, s.reason, s.error)
