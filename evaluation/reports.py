"""The two nodes' reports as data classes: ``VehicleReport`` (what a vehicle's run did, on the wire,
in its fusion and planning, and how well) and ``InfraReport`` (what a roadside unit captured, sent
and cut). ``--report PATH`` writes one as JSON: the keys and nesting of its fields, plus
``schema_version``; ``from_json`` reads it back, and refuses one of another schema version, or
with a field missing, unknown or of the wrong type, with a ``ReportError`` naming the field.

Here rather than beside the nodes that build them (``vehicle_node.report``, ``infra_node.report``):
the sweeps, the evidence and the fleet runs that read them stand below the nodes in the import
layers (pyproject's ``[tool.importlinter]``), and the vehicle's holds the metrics this package scores.

    report = VehicleReport.from_json(Path("out/run.vehicle.json").read_text())
    report.metrics.detection.car_ap, report.wire.bps, report.latency_ms.p95
"""
from __future__ import annotations

import functools
import json
import math
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, ClassVar, Self

from models.fusion_modes import MODES
from protocol.process import percentiles
from protocol.spec import CLOCKS
from scenarios.skips import REASONS

# 1: the first versioned reports; the keys of the unversioned ones, plus schema_version
# 2: ``skipped`` in both: what of the data-set root the replay left out, by side and reason
# 3: ``metrics.detection.car_ap_own_labels``: the vehicle's output against its own labels; ``fusion_mlp``
# 4: ``age_trust`` and ``trust_by_unit``: how far the vehicle trusted each unit's frames for their age;
#    ``pose_correction`` and ``placement_by_unit``: where it estimated each unit's pose to be
SCHEMA_VERSION = 4


class ReportError(ValueError):
    """A report that cannot be read or built: its field, and what is wrong with it."""


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _decode(kind, value, where: str):
    """``value`` (as JSON gives it) as a value of type ``kind``, or a ReportError naming ``where``."""
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        (kind,) = (a for a in args if a is not type(None))
        return _decode(kind, value, where)
    if origin is dict:
        _expect(value, dict, where)
        return {k: _decode(args[1], v, f"{where}.{k}") for k, v in value.items()}
    if origin is list:
        _expect(value, list, where)
        return [_decode(args[0], v, f"{where}[{i}]") for i, v in enumerate(value)]
    if kind is Any:
        return value
    if issubclass(kind, _Record):
        return kind.from_dict(value, where)
    # JSON writes a float without a fraction (0.0) as one, but a hand-written report may say 0
    _expect(value, (int, float) if kind is float else kind, where)
    return value


def _expect(value, kind, where: str) -> None:
    # bool is an int to isinstance; a count of True is no count
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise ReportError(f"{where} is {value!r}, not {names}")


def _encode(value):
    if isinstance(value, _Record):
        return value.to_dict()
    if isinstance(value, dict):
        return {k: _encode(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_encode(v) for v in value]
    return value


def _negative_counts(value) -> bool:
    if isinstance(value, dict):
        return any(_negative_counts(v) for v in value.values())
    return value is not None and value < 0   # (None: a count there was nothing to count of)


class _Record:
    """A part of a report: a frozen data class whose dict is its fields' (``to_dict``, ``from_dict``)."""

    COUNTS: ClassVar[tuple[str, ...]] = ()   # fields that count something (an int, or a dict of them): never < 0
    FLATTENED: ClassVar[str | None] = None   # a dict field whose entries sit beside the other fields' keys
    OPTIONAL: ClassVar[tuple[str, ...]] = ()   # fields (None by default) that are written only when set

    def __post_init__(self) -> None:
        negative = [name for name in self.COUNTS if _negative_counts(getattr(self, name))]
        if negative:
            raise ReportError(f"{type(self).__name__}: {', '.join(negative)} below 0, yet counting something")

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            value = _encode(getattr(self, f.name))
            if f.name in self.OPTIONAL and value is None:
                continue
            if f.name == self.FLATTENED:
                out.update(value)
            else:
                out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict, where: str | None = None) -> Self:
        where = where or cls.__name__
        _expect(data, dict, where)
        kinds = _field_types(cls)
        named = [f.name for f in fields(cls) if f.name != cls.FLATTENED
                 and not (f.name in cls.OPTIONAL and f.name not in data)]
        missing = [name for name in named if name not in data]
        if missing:
            raise ReportError(f"{where}: no {', '.join(missing)}")
        values = {name: _decode(kinds[name], data[name], f"{where}.{name}") for name in named}
        rest = {k: v for k, v in data.items() if k not in values}
        if cls.FLATTENED is not None:
            values[cls.FLATTENED] = _decode(kinds[cls.FLATTENED], rest, where)
        elif rest:
            raise ReportError(f"{where}: unknown {', '.join(rest)}")
        try:
            return cls(**values)
        except ReportError as e:
            raise ReportError(f"{where}: {e}") from None


class _Report(_Record):
    """A whole report: its JSON carries the schema version it was written in, and what of the
    data-set root its node left out (``skipped``: side -> reason -> count, every reason of
    ``scenarios.skips.REASONS``)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        reasons = {side: sorted(counts) for side, counts in self.skipped.items()}
        if reasons != {side: sorted(r) for side, r in REASONS.items()}:
            raise ReportError(f"{type(self).__name__}: skipped has {reasons}, not every reason of each side "
                              f"(scenarios.skips.REASONS)")
        if self.clock not in CLOCKS:
            raise ReportError(f"{type(self).__name__}: clock {self.clock!r} is not one of {CLOCKS}")
        if self.fusion not in MODES:
            raise ReportError(f"{type(self).__name__}: fusion {self.fusion!r} is not one of {tuple(MODES)}")

    def to_dict(self) -> dict:
        return {"schema_version": SCHEMA_VERSION, **super().to_dict()}

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: dict, where: str | None = None) -> Self:
        where = where or cls.__name__
        _expect(data, dict, where)
        if "schema_version" not in data:
            raise ReportError(f"{where}: no schema_version (not a report, or one written before reports had one)")
        version = data["schema_version"]
        if version != SCHEMA_VERSION:
            raise ReportError(f"{where}: schema version {version!r}; this code reads version {SCHEMA_VERSION} only")
        return super().from_dict({k: v for k, v in data.items() if k != "schema_version"}, where)

    @classmethod
    def from_json(cls, text: str | bytes) -> Self:
        try:
            data = json.loads(text)
        except ValueError as e:
            raise ReportError(f"{cls.__name__}: not JSON ({e})") from None
        return cls.from_dict(data)


EXTREMES = {"min": min, "max": max}


class _Summary(_Record):
    """Figures of a run's values, each named as its field: ``pQ`` their percentile Q
    (``protocol.process.percentiles``), ``min``, ``max``; None where there were no values."""

    @classmethod
    def of(cls, values: Sequence[float]) -> Self:
        names = [f.name for f in fields(cls)]
        extremes = {name: EXTREMES[name](values, default=None) for name in names if name in EXTREMES}
        return cls(**percentiles(values, *(int(name[1:]) for name in names if name not in EXTREMES)), **extremes)


# --- the parts both reports have ---------------------------------------------------------------
@dataclass(frozen=True)
class Percentiles(_Summary):
    """Of some timings, ms."""

    p50: float | None
    p95: float | None


# --- the vehicle's ----------------------------------------------------------------------------
@dataclass(frozen=True)
class Frames(_Record):
    vehicle: int          # processed
    in_sequence: int
    with_infra: int       # that used a unit's frame
    without_infra: int

    COUNTS = ("vehicle", "in_sequence", "with_infra", "without_infra")

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.with_infra + self.without_infra != self.vehicle or self.vehicle > self.in_sequence:
            raise ReportError(f"Frames: {self.with_infra} with and {self.without_infra} without infrastructure "
                              f"are not the {self.vehicle} processed, of {self.in_sequence} in the sequence")


@dataclass(frozen=True)
class MessageBytes(_Summary):
    p50: float | None
    max: int | None


@dataclass(frozen=True)
class SenderWire(_Record):
    """What one unit's frames did on the vehicle's wire."""

    messages_received: int
    bytes_received: int
    bps: float
    messages_lost: int
    messages_rejected: dict[str, int]   # by reason
    frames_used: int
    latency_ms: Percentiles

    COUNTS = ("messages_received", "bytes_received", "messages_lost", "messages_rejected", "frames_used")


@dataclass(frozen=True)
class Wire(_Record):
    messages_arrived: int
    messages_received: int
    messages_lost: int
    messages_rejected: dict[str, int]   # by reason
    bytes_received: int
    scene_seconds: float                # that the processed frames span: what bps is over
    bps: float
    bps_by_channel: dict[str, float]
    bytes_by_channel: dict[str, int]
    bytes_per_message: MessageBytes
    channels_rejected: dict[str, dict[str, int]]   # channel -> reason -> count
    inbox_overflowed: int
    held_overflowed: int
    by_sender: dict[str, SenderWire]    # by rsu id

    COUNTS = ("messages_arrived", "messages_received", "messages_lost", "messages_rejected", "bytes_received",
              "bytes_by_channel", "channels_rejected", "inbox_overflowed", "held_overflowed")


@dataclass(frozen=True)
class Arrival(_Record):
    """A unit's frame on the vehicle's wall clock, µs."""

    seq: int
    arrived_wall_us: int    # zenoh's callback
    decoded_wall_us: int

    COUNTS = ("seq",)


@dataclass(frozen=True)
class Plausibility(_Record):
    counts: dict[str, int]   # by check (vehicle_node.plausibility.PLAUSIBILITY_COUNTS)
    occupancy_cells_seen_free: int   # of the infrastructure's occupancy, cells the ego saw empty

    COUNTS = ("counts", "occupancy_cells_seen_free")
    FLATTENED = "counts"


@dataclass(frozen=True)
class Link(_Record):
    """The link model the vehicle ran under (vehicle_node.link), and what it did."""

    authenticated: bool
    latency_ms: float
    jitter_ms: float
    drop: float
    burst: int
    duplicate: float
    seed: int
    messages_dropped: int
    bytes_dropped: int
    outages: list[list[float | None]]   # [start, end] scene seconds; end None where it lasted to the end

    COUNTS = ("messages_dropped", "bytes_dropped")


@dataclass(frozen=True)
class LaneCounts(_Summary):
    """Map elements of the infrastructure's a frame used."""

    p50: float | None
    min: int | None
    max: int | None


@dataclass(frozen=True)
class Latency(_Summary):
    """t_v - t_i of the unit's frames the vehicle's frames used, ms."""

    p50: float | None
    p95: float | None
    max: float | None


@dataclass(frozen=True)
class UnitTrust(_Record):
    """How far the vehicle trusted one unit's fused frames for their age (``models.fusion_modes.
    trust``), each in [0, 1] and 1 up to the ages its fusion learned: ``rows`` what only the
    unit saw, ``pairs`` the rows both saw."""

    rows_p50: float | None
    rows_min: float | None
    pairs_p50: float | None
    pairs_min: float | None
    frames: int          # fused
    trusted_less: int    # of them, not trusted whole

    COUNTS = ("frames", "trusted_less")

    @classmethod
    def of(cls, trusts: Sequence) -> Self:
        """Of a unit's frames' ``Trust``s."""
        rows, pairs = [t.rows for t in trusts], [t.pairs for t in trusts]
        return cls(rows_p50=percentiles(rows, 50)["p50"], rows_min=min(rows, default=None),
                   pairs_p50=percentiles(pairs, 50)["p50"], pairs_min=min(pairs, default=None),
                   frames=len(trusts), trusted_less=sum(not t.whole for t in trusts))


@dataclass(frozen=True)
class UnitPlacement(_Record):
    """The vehicle's estimates of one unit's pose (``models.fusion_modes.placement``): the
    medians of the shift (m, the vehicle's frame) and of the turn's size (degrees) over the
    frames it corrected, and of the pairs a confirmed frame's fit rested on."""

    shift_m_p50: float | None
    turn_deg_p50: float | None
    pairs_p50: float | None
    frames: int                  # fused
    confirmed: int               # of them, placed by the objects both saw
    corrected: int               # of those, moved off where the chain put it

    COUNTS = ("frames", "confirmed", "corrected")

    @classmethod
    def of(cls, placements: Sequence) -> Self:
        """Of a unit's frames' ``Placement``s."""
        confirmed = [p for p in placements if p.confirmed]
        corrected = [p for p in confirmed if p.corrected]
        return cls(shift_m_p50=percentiles([float(math.hypot(*p.shift_m)) for p in corrected], 50)["p50"],
                   turn_deg_p50=percentiles([abs(p.turn_deg) for p in corrected], 50)["p50"],
                   pairs_p50=percentiles([p.pairs for p in confirmed], 50)["p50"],
                   frames=len(placements), confirmed=len(confirmed), corrected=len(corrected))


@dataclass(frozen=True)
class VehicleCompute(_Record):
    vehicle_frame: Percentiles
    fusion_and_planning: Percentiles   # the frame less the vehicle's own perception
    stages: dict[str, Percentiles]     # by pipeline stage (vehicle_node.pipeline.STAGES)

    FLATTENED = "stages"


@dataclass(frozen=True)
class HeadingErrors(_Record):
    """Headings of the unit's agents the vehicle took, against their labels (docs/metrics.md)."""

    matched: int
    mean_deg: float | None
    median_deg: float | None

    COUNTS = ("matched",)


@dataclass(frozen=True)
class Detection(_Record):
    car_ap: float | None
    car_ap_3d: float | None
    car_recall: float | None
    car_gt: int
    ap_by_class: dict[str, float | None]        # by class name (scenarios.classes)
    car_ap_by_range: dict[str, float | None]    # by range bin, "0-30" m ... (evaluation.detection.CAR_RANGES_M)
    car_ap_own_labels: float | None             # against the vehicle's own labels, not the cooperative ones
    infra_heading_error: HeadingErrors

    COUNTS = ("car_gt",)


@dataclass(frozen=True)
class Tracking(_Record):
    amota: float | None
    amotp: float | None
    mota: float | None
    motp: float | None
    ids: int | None
    convention: str
    unavailable: str | None = None   # why there are no figures (ground truth without track ids)

    COUNTS = ("ids",)
    OPTIONAL = ("unavailable",)


@dataclass(frozen=True)
class Mapping(_Record):
    iou_lane: float | None
    iou_crosswalk: float | None
    unavailable: str | None = None   # why (a data set without a map)

    OPTIONAL = ("unavailable",)


@dataclass(frozen=True)
class Occupancy(_Record):
    iou_near: float | None
    iou_far: float | None


@dataclass(frozen=True)
class Planning(_Record):
    """Each figure by horizon ("2.5s", "3.5s", "4.5s") and their mean ("avg")."""

    l2_m: dict[str, float | None]
    collision_rate: dict[str, float | None]   # per cent
    offroad_rate: dict[str, float | None]     # per cent
    unavailable: str | None = None            # what is not scored, and why

    OPTIONAL = ("unavailable",)


@dataclass(frozen=True)
class Metrics(_Record):
    """The run's scores, as the metric modules give them (evaluation.run_metrics; docs/metrics.md)."""

    detection: Detection
    tracking: Tracking
    mapping: Mapping
    occupancy: Occupancy
    planning: Planning


@dataclass(frozen=True)
class NotCounted(_Record):
    frames_without_infra: int
    frames_not_processed: int
    messages_rejected: int
    frames_without_ground_truth: int

    COUNTS = ("frames_without_infra", "frames_not_processed", "messages_rejected", "frames_without_ground_truth")


@dataclass(frozen=True)
class VehicleReport(_Report):
    scene: str
    sequence: str | None
    fusion: str   # a fusion mode's name (models.fusion_modes)
    clock: str
    flow: bool
    rotation_aware: bool
    fusion_mlp: bool
    age_trust: bool   # units' frames trusted by their age (--no-age-trust: not)
    pose_correction: bool   # units' pose errors corrected (--no-pose-correction: not)
    perception: dict[str, Any]   # the backend's own summary (models.perception)
    interrupted: bool
    frames: Frames
    wire: Wire
    arrivals: dict[str, list[Arrival]]   # by rsu id
    plausibility: Plausibility
    link: Link
    infra_lanes: LaneCounts
    trust_by_unit: dict[str, UnitTrust]   # by rsu id
    placement_by_unit: dict[str, UnitPlacement]   # by rsu id
    latency_ms: Latency
    compute_ms: VehicleCompute
    metrics: Metrics
    not_counted: NotCounted
    skipped: dict[str, dict[str, int]]   # side -> reason (scenarios.skips.Skip) -> count

    COUNTS = ("skipped",)


# --- a roadside unit's --------------------------------------------------------------------------
@dataclass(frozen=True)
class InfraCompute(_Record):
    perceive: Percentiles       # every capture's perception heads
    infra_frame: Percentiles    # a published capture's: perception, building, budget, encode
    publish: Percentiles        # a slot's puts (its frame, if any, and its tick), wall time
    publish_cpu: Percentiles    # the same, CPU time of the replay's thread


@dataclass(frozen=True)
class SentFrame(_Record):
    seq: int
    t_i: int
    bytes: int
    wall_us: int   # as put

    COUNTS = ("seq", "bytes")


@dataclass(frozen=True)
class InfraReport(_Report):
    scene: str
    sequence: str | None
    rsu_id: str
    clock: str
    fusion: str   # a fusion mode's name (models.fusion_modes)
    perception: dict[str, Any]   # the backend's own summary (models.perception)
    signed: bool
    hz: float
    budget_bps: float | None
    budget_burst: float
    captures: int
    messages_sent: int
    ticks_sent: int
    bytes_sent: int
    bytes_by_channel: dict[str, int]
    bps: float
    budget_cut: dict[str, int]   # what the budget cut, by channel, and whole frames
    lanes_refreshed: int
    occupancy_precision: dict[str, int]   # frames sent at each precision ("cut": none)
    query_precision: dict[str, int]
    compute_ms: InfraCompute
    sent: list[SentFrame]
    skipped: dict[str, dict[str, int]]   # side -> reason (scenarios.skips.Skip) -> count

    COUNTS = ("captures", "messages_sent", "ticks_sent", "bytes_sent", "bytes_by_channel", "budget_cut",
              "lanes_refreshed", "occupancy_precision", "query_precision", "skipped")


def skipped_row(skipped: dict[str, dict[str, int]]) -> str:
    """A report's ``skipped`` as an operator's summary row: what was left out, else none."""
    left_out = [f"{side} {reason} {n}" for side, counts in skipped.items() for reason, n in counts.items() if n]
    return ", ".join(left_out) or "nothing"
