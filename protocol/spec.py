"""What the infrastructure's queryable answers with: while it gets ready (generates its scene,
loads its weights), what it is doing (``Preparing``); then the replay spec: which scene, the
timeline the two sides share, the infrastructure's calibration, and which query modules its
queries are made with. JSON, validated on arrival (``answer_of``)."""
from __future__ import annotations

import json
from dataclasses import MISSING, asdict, dataclass

import numpy as np

from .messages import Reason, WireError

CLOCKS = ("realtime", "lockstep")
LOCKSTEP_LEAD_US = 2_000_000  # lockstep: how far in scene time the infrastructure may run ahead of the slowest vehicle


@dataclass(frozen=True)
class ReplaySpec:
    scene: str
    sequence: str | None
    rsu_id: str
    clock: str
    rate: float
    hz: float
    t0_us: int                     # scene time zero: the first capture of either side
    epoch_wall_us: int | None      # wall time (µs since the epoch) of t0; None until the replay starts
    T_inf_world: list[list[float]]
    # univ2x: the fingerprint of the query modules (``QueryModules.fingerprint``) the agent and lane
    # queries are encoded with; a vehicle decodes them only with the same ones. None: no queries sent
    query_modules: str | None = None

    def __post_init__(self):
        if self.clock not in CLOCKS:
            raise WireError(Reason.FIELD_TYPE, f"spec.clock: {self.clock!r} not one of {CLOCKS}")
        if self.query_modules is not None and not isinstance(self.query_modules, str):
            raise WireError(Reason.FIELD_TYPE, "spec.query_modules: expected a string or null")
        if not (self.rate > 0 and self.hz > 0):
            raise WireError(Reason.FIELD_TYPE, "spec.rate and spec.hz must be > 0")
        T = np.asarray(self.T_inf_world, dtype=float)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise WireError(Reason.SHAPE, "spec.T_inf_world: expected a finite 4x4 matrix")

    def to_json(self) -> bytes:
        return json.dumps(asdict(self)).encode()

    @classmethod
    def from_json(cls, payload: bytes) -> "ReplaySpec":
        return cls.of_fields(_json_object(payload, "spec"))

    @classmethod
    def of_fields(cls, fields: dict) -> "ReplaySpec":
        expected = set(cls.__dataclass_fields__)
        required = {name for name, f in cls.__dataclass_fields__.items() if f.default is MISSING}
        if missing := required - set(fields):
            raise WireError(Reason.MISSING_FIELD, f"spec: missing {sorted(missing)}")
        if extra := set(fields) - expected:
            raise WireError(Reason.UNKNOWN_FIELD, f"spec: unknown {sorted(extra)}")
        try:
            return cls(**fields)
        except (TypeError, ValueError) as e:
            raise WireError(Reason.FIELD_TYPE, f"spec: {e}") from None


MAX_PREPARING_CHARS = 200


@dataclass(frozen=True)
class Preparing:
    """A unit that is getting ready to replay ``scene``, and what it is doing (for the console)."""

    scene: str
    rsu_id: str
    doing: str

    def __post_init__(self):
        for name in ("scene", "rsu_id", "doing"):
            if not isinstance(getattr(self, name), str) or not 0 < len(getattr(self, name)) <= MAX_PREPARING_CHARS:
                raise WireError(Reason.FIELD_TYPE, f"preparing.{name}: expected a string of 1 to {MAX_PREPARING_CHARS} "
                                                   "characters")

    def to_json(self) -> bytes:
        return json.dumps({"preparing": asdict(self)}).encode()


def answer_of(payload: bytes) -> ReplaySpec | Preparing:
    """What a spec queryable answered: a ``Preparing`` (``{"preparing": {...}}``) or a ``ReplaySpec``."""
    fields = _json_object(payload, "spec")
    if set(fields) != {"preparing"}:
        return ReplaySpec.of_fields(fields)
    preparing = fields["preparing"]
    if not isinstance(preparing, dict) or set(preparing) != set(Preparing.__dataclass_fields__):
        raise WireError(Reason.FIELD_TYPE, f"preparing: expected an object of {sorted(Preparing.__dataclass_fields__)}")
    return Preparing(**preparing)


def _json_object(payload: bytes, what: str) -> dict:
    try:
        fields = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as e:
        raise WireError(Reason.MALFORMED, f"{what}: not JSON ({e})") from None
    if not isinstance(fields, dict):
        raise WireError(Reason.MALFORMED, f"{what}: not a JSON object")
    return fields
