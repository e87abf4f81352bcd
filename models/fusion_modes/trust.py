"""How far the vehicle trusts a unit's frame, for its age: every mode's guard, so that a slow
link moves the car towards what it perceives alone rather than below it.

A mode synchronises a unit's frame to ``t_v`` over its age (``Fuser.synchronised_by``: along
the learned query flow, along the tracked velocities, or not at all), and its learned parts
were trained on frames up to ``TRAINED_AGE_S`` old. Past that, a unit's row is less and less
likely to lie where its object now is. How much less is measured on the held-out traces at
ages from 0.1 to 3 s, for each way of synchronising (``training.json``:
``groups.queries.evaluation.flow.by_age``, written by ``python -m training --group queries``):
the share of the unit's rows that still count as a detection of their object (BEV IoU 0.5
with its label, the car AP's criterion), and the p95 of their centre error. Two trusts follow
(``Trust``), each 1 where the mode's own synchronisation is at ``TRAINED_AGE_S`` or younger:

- ``rows``, of what only the units saw (their rows' scores, their occupancy): the share at the
  frame's age over the share at ``TRAINED_AGE_S``, the odds that a row of that age is right
  against one of the ages the fusion learned to score;
- ``pairs``, of a row both saw: how far its box is moved from the vehicle's fresh detection
  towards the fused one (its score goes by ``rows``). It is the weight an inverse-variance
  mean gives the unit's row, relative to its weight at ``TRAINED_AGE_S``:
  ``(s0^2 + sT^2) / (s0^2 + s^2)``, with ``s0`` a fresh detection's centre error (the youngest
  age measured), ``sT`` the unit's at ``TRAINED_AGE_S`` and ``s`` at the frame's age. A stale
  row pulls a fresh one off its object long before it stops being worth adding on its own, so
  this one falls faster.

A frame left as captured (``--no-flow``) is measured as captured, against the same
references. Neither trust rises with age, and both fall to 0 over ``FADE_S`` past the oldest
age measured.
"""
from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.detections import Detections
from models.fusion import match
from models.learned.weights import WeightsError
from scenarios.geometry import wrap_angle

TRAINED_AGE_S = 0.5   # the fusion and the flow learned frames 0 to 5 frames (0.1 s each) old
# how a mode synchronises (Fuser.synchronised_by; None: not at all) -> its way in the measurement
MEASURED_AS = {"query flow": "learned_flow", "velocity": "interim_velocity", None: "no_sync"}
FADE_S = 1.0   # past the oldest age measured, the trust falls to 0 over this


@dataclass(frozen=True)
class Trust:
    """How far one vehicle frame trusts the units' data, each in [0, 1]."""

    rows: float    # what only the units saw: their rows' scores and their occupancy
    pairs: float   # a row both saw, from the vehicle's own detection towards the fused one

    def __post_init__(self):
        if not (0.0 <= self.rows <= 1.0 and 0.0 <= self.pairs <= 1.0):
            raise ValueError(f"Trust({self.rows}, {self.pairs}): each must lie in [0, 1]")

    @property
    def whole(self) -> bool:
        return self.rows == self.pairs == 1.0


WHOLE = Trust(1.0, 1.0)


def most(trusts: Iterable[Trust]) -> Trust:
    """The most any of ``trusts`` gives, each on its own; whole where there is none."""
    trusts = list(trusts)
    return Trust(max(t.rows for t in trusts), max(t.pairs for t in trusts)) if trusts else WHOLE


@dataclass(frozen=True)
class AgeTrust:
    """The two trusts of a unit's frame of a given age, from the measured shares still detecting
    their object (``detected``) and centre errors (``centre_p95_m``) at ``age_s``, against the
    mode's own synchronisation's share and error at ``TRAINED_AGE_S`` (``reference_detected``,
    ``reference_error_m``) and a fresh detection's error (``fresh_error_m``)."""

    age_s: tuple[float, ...]
    detected: tuple[float, ...]
    centre_p95_m: tuple[float, ...]
    reference_detected: float
    reference_error_m: float
    fresh_error_m: float

    def __post_init__(self):
        n = len(self.age_s)
        if n < 2 or np.any(np.diff(self.age_s) <= 0) or len(self.detected) != n or len(self.centre_p95_m) != n:
            raise ValueError(f"AgeTrust: ages {self.age_s} must rise and have a share and an error each "
                             f"({len(self.detected)} and {len(self.centre_p95_m)} given)")
        if not (0.0 < self.reference_detected <= 1.0 and self.reference_error_m > 0 and self.fresh_error_m > 0):
            raise ValueError(f"AgeTrust: references {self.reference_detected}, {self.reference_error_m} m and "
                             f"{self.fresh_error_m} m must be positive (the share at most 1)")

    @classmethod
    def measured(cls, weights: Path, synchronised_by: str | None, flow: bool = True) -> AgeTrust:
        """The trust measured for the weights in ``weights`` (their ``training.json``), of a mode
        that synchronises as ``synchronised_by`` says, or with that turned off (``flow`` False:
        its frames as captured, against what its synchronisation keeps)."""
        path = weights / "training.json"
        try:
            by_age = json.loads(path.read_text())["groups"]["queries"]["evaluation"]["flow"]["by_age"]
            ages = tuple(by_age["age_s"])
            if not ages[0] <= TRAINED_AGE_S <= ages[-1]:
                raise ValueError(f"ages {ages} do not span {TRAINED_AGE_S} s")
            own, used = MEASURED_AS[synchronised_by], MEASURED_AS[synchronised_by if flow else None]
            shares, errors = by_age["detected"], by_age["centre_p95_m"]
            return cls(ages, tuple(shares[used]), tuple(errors[used]),
                       reference_detected=float(np.interp(TRAINED_AGE_S, ages, np.minimum.accumulate(shares[own]))),
                       reference_error_m=float(np.interp(TRAINED_AGE_S, ages, np.maximum.accumulate(errors[own]))),
                       fresh_error_m=float(errors[own][0]))
        except (OSError, ValueError, KeyError, TypeError, IndexError) as e:
            raise WeightsError(path, f"no flow measured by age to trust a unit's frame by ({type(e).__name__}: {e}; "
                                     "python -m training --group queries measures it, --no-age-trust fuses without)") \
                from None

    def __call__(self, age_s: float) -> Trust:
        share = np.interp(age_s, self.age_s, np.minimum.accumulate(self.detected))
        error = np.interp(age_s, self.age_s, np.maximum.accumulate(self.centre_p95_m))
        fade = float(np.clip((self.age_s[-1] + FADE_S - age_s) / FADE_S, 0.0, 1.0))
        fresh = self.fresh_error_m ** 2
        return Trust(float(np.clip(fade * share / self.reference_detected, 0.0, 1.0)),
                     float(np.clip(fade * (fresh + self.reference_error_m ** 2) / (fresh + error ** 2), 0.0, 1.0)))


def guarded(detections: Detections, from_infra: np.ndarray, occupancy: np.ndarray, own: Detections,
            own_occupancy: np.ndarray, trust: Trust) -> tuple[Detections, np.ndarray]:
    """The fused ``detections`` and ``occupancy`` moved towards the vehicle's ``own`` by ``trust``:
    the units' rows (``from_infra``) scored ``trust.rows`` times as high; each other row matched
    to the vehicle's own detection of it moved from that towards itself by ``trust.pairs``
    (centre, size, heading, velocity), its score by ``trust.rows`` (that a unit's row still lies
    within the gate of the vehicle's is evidence of the object, however far it pulls the box);
    the occupancy from the vehicle's own towards the fused by ``trust.rows``."""
    if trust.whole:
        return detections, occupancy
    boxes, velocities, scores = detections.boxes.copy(), detections.velocities.copy(), detections.scores.copy()
    scores[from_infra] *= trust.rows
    seen, t = np.flatnonzero(~from_infra), trust.pairs
    for f, o in match(detections.subset(seen), own):
        row = seen[f]
        boxes[row, :6] = own.boxes[o, :6] + t * (boxes[row, :6] - own.boxes[o, :6])
        boxes[row, 6] = wrap_angle(own.boxes[o, 6] + t * wrap_angle(boxes[row, 6] - own.boxes[o, 6]))
        velocities[row] = own.velocities[o] + t * (velocities[row] - own.velocities[o])
        scores[row] = own.scores[o] + trust.rows * (scores[row] - own.scores[o])
    moved = Detections(boxes, velocities, scores, detections.classes, detections.track_ids, detections.features)
    return moved, own_occupancy + np.float32(trust.rows) * (occupancy - own_occupancy)
