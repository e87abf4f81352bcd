"""The messages that cross the wire, as frozen dataclasses that validate themselves.

Every check raises :class:`WireError` with a :class:`Reason`, so a receiver can count what it
rejects by cause. The same checks guard the sender (nothing invalid is ever encoded) and the
receiver (the codec builds these classes from what it decodes).
"""
from __future__ import annotations

import enum
import reprlib
import re
from dataclasses import dataclass, field, make_dataclass, replace
from typing import ClassVar

import numpy as np

from scenarios.classes import CLASSES

SCHEMA_VERSION = 6  # 2: lanes carry element ids; 3: dense maps travel as zstd frames; 4: the raw point cloud;
# 5: the detector backbone's BEV features; 6: boxes carry their velocities, and where2comm's sparse BEV cells
PRECISIONS = ("float32", "float16", "uint8")  # occupancy precisions, highest first; each is p0's dtype name
QUERY_PRECISIONS = ("float32", "float16", "int8")  # query precisions, highest first; int8 with a scale per row

# Hard limits: they bound what a hostile or broken sender can make a receiver allocate or compute.
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024  # a dense early-fusion map of 200 x 200 x 64 float32 is 10 MB
MAX_AGENTS = 512
MAX_LANES = 256
MAX_QUERY_DIM = 1024
OCCUPANCY_SHAPE = (200, 200)
MAX_SENDER_LEN = 64
MAX_FEATURE_CHANNELS = 128
MAX_POINTS = 1 << 20  # a roadside scan of occluded-crossing is about 61 k points; 7 bytes a point, 7.3 MB here
# rows or columns of a BEV feature map (the lidar backend's is 64 x 64): what it may inflate to, 128 channels of
# 256 x 256 float16, is 16 MiB, within the payload's limit
MAX_BEV_CELLS = 256

LANE_CLASSES = ("lane", "crosswalk")
_MAX_INT = 2**63 - 1  # seq and t_i fit int64, so that receivers can do time arithmetic in numpy
_MAX_FLOW = float(np.finfo(np.float32).max) / 2  # headroom for rounding p1_scale to float32


# A frame names the fusion mode it was built for (``models.fusion_modes``, where each mode says
# which channels its frames carry); the wire only checks the name's form, so that a new mode needs
# nothing of the wire's. Without a name, a frame is the paper's sparse-dense hybrid.
DEFAULT_FUSION = "univ2x"
FUSION_NAME = re.compile(r"[a-z][a-z0-9_-]{0,31}")


class Reason(str, enum.Enum):
    """Why a message was rejected."""

    MALFORMED = "malformed"  # not msgpack, not a map, trailing bytes, ext types, nested too deep
    TOO_LARGE = "too_large"  # payload over MAX_PAYLOAD_BYTES, checked before unpacking
    VERSION = "version"
    KIND = "kind"
    MISSING_FIELD = "missing_field"
    UNKNOWN_FIELD = "unknown_field"
    FIELD_TYPE = "field_type"  # wrong Python / msgpack type
    DTYPE = "dtype"
    SHAPE = "shape"  # wrong ndim or size, sizes that disagree between fields, data of the wrong length
    NON_FINITE = "non_finite"
    LIMIT = "limit"  # a count, length or value outside its hard bounds
    PROBABILITY = "probability"  # a probability outside [0, 1]


class WireError(ValueError):
    """A message that is not valid; ``detail`` names the field, e.g. ``agents.queries: ...``."""

    def __init__(self, reason: Reason, detail: str):
        super().__init__(reason, detail)  # both in args, so that the error pickles
        self.reason = reason
        self.detail = detail

    def __str__(self) -> str:
        return f"{self.detail} [{self.reason.value}]"


def check_type(field: str, value: object, expected: type) -> None:
    """Raise FIELD_TYPE unless ``value`` is an ``expected`` (a bool never passes for an int)."""
    if not isinstance(value, expected) or (isinstance(value, bool) and expected is not bool):
        raise WireError(Reason.FIELD_TYPE, f"{field}: expected {expected.__name__}, got {type(value).__name__}")


def _check_range(field: str, values: np.ndarray, low: float, high: float, reason: Reason) -> None:
    if values.size and (values.min() < low or values.max() > high):
        raise WireError(reason, f"{field}: values in [{values.min()}, {values.max()}], allowed [{low}, {high}]")


@dataclass(frozen=True)
class Dim:
    """A named array dimension: the fields of one record that use it agree on its size, within [low, high]."""

    name: str
    low: int
    high: int


@dataclass(frozen=True)
class ArraySpec:
    """The dtypes (as numpy writes them, little-endian) and shape one array field may have,
    whether its data travels zstd-compressed (dense maps that are mostly empty), whether it may
    be absent (nil), and which field holds its per-row scales when it travels as int8."""

    dtypes: tuple[str, ...]
    shape: tuple[int | Dim, ...]
    compressed: bool = False
    optional: bool = False
    scaled_by: str | None = None

    def check_shape(self, field: str, shape: tuple[int, ...], sizes: dict[str, int]) -> None:
        """Check a shape alone, so that a decoder can refuse a declared shape before allocating.

        ``sizes`` holds the sizes of the dimensions bound so far in this record, and gains this field's.
        """
        if len(shape) != len(self.shape):
            raise WireError(Reason.SHAPE, f"{field}: shape {shape}, expected {len(self.shape)} dimensions")
        for size, dim in zip(shape, self.shape):
            if isinstance(dim, int):
                if size != dim:
                    raise WireError(Reason.SHAPE, f"{field}: shape {shape}, expected {self.shape}")
            elif size > dim.high:
                raise WireError(Reason.LIMIT, f"{field}: {size} {dim.name}, over the limit of {dim.high}")
            elif size < dim.low:
                raise WireError(Reason.SHAPE, f"{field}: {size} {dim.name}, at least {dim.low} needed")
            elif sizes.setdefault(dim.name, size) != size:
                raise WireError(Reason.SHAPE, f"{field}: {size} {dim.name}, other fields have {sizes[dim.name]}")

    def check_dtype(self, field: str, dtype: str) -> None:
        if dtype not in self.dtypes:
            raise WireError(Reason.DTYPE, f"{field}: dtype {reprlib.repr(dtype)} not allowed, only {self.dtypes}")

    def check(self, field: str, value: object, sizes: dict[str, int]) -> None:
        check_type(field, value, np.ndarray)
        self.check_dtype(field, value.dtype.str)
        self.check_shape(field, value.shape, sizes)
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise WireError(Reason.NON_FINITE, f"{field}: holds NaN or infinity")


_QUERY_DTYPES = ("<f4", "<f2", "|i1")
_QUERY_PRECISION = {"<f4": "float32", "<f2": "float16", "|i1": "int8"}
_QUERY_DIM = Dim("query dimensions", 1, MAX_QUERY_DIM)
_AGENTS = Dim("agents", 0, MAX_AGENTS)
_LANES = Dim("lanes", 0, MAX_LANES)
_FLOW_BASIS = Dim("flow basis dimensions", 1, MAX_QUERY_DIM)
_POINTS = Dim("points", 0, MAX_POINTS)


def quantise_rows(values: np.ndarray, precision: str) -> tuple[np.ndarray, np.ndarray | None]:
    """Rows at one of QUERY_PRECISIONS, and their scales: int8 holds each row as steps of its
    largest magnitude / 127 (the scale), so the error is at most half a step of that row."""
    if precision == "float32":
        return values.astype(np.float32), None
    if precision == "float16":
        return values.astype(np.float16), None
    if precision == "int8":
        peak = np.abs(values).max(axis=1) if values.size else np.zeros(len(values))
        scales = np.where(peak > 0, peak / 127, 1.0).astype(np.float32)
        return np.rint(values / scales[:, None]).astype(np.int8), scales
    raise ValueError(f"precision {precision!r} is not one of {QUERY_PRECISIONS}")
_MAX_SCALE = 1e30


def _row_scales(rows: Dim) -> ArraySpec:
    """The per-row scales of an int8 field: present exactly when it is int8."""
    return ArraySpec(("<f4",), (rows,), optional=True)


# what agent queries and late-fusion boxes both carry per object
_SCORED_OBJECTS = {
    "track_ids": ArraySpec(("<i4",), (_AGENTS,)),
    "scores": ArraySpec(("<f4",), (_AGENTS,)),
    "classes": ArraySpec(("|u1",), (_AGENTS,)),  # index into scenarios.classes.CLASSES
}


ROWS, WHOLE = "rows", "whole"   # how a channel is cut: row by row, or whole or not at all


class Channel:
    """What every channel shares: its name on the wire, its array fields, and how the budget
    (``protocol.budget``) and the link corruption (``vehicle_node.link``) cut it: ``SENT`` is
    ``ROWS`` (a channel of one row per object, a ``RowChannel``) or ``WHOLE``; ``PRECISIONS``
    are its precision steps, finest first, where the budget may coarsen it (none: sent as built).

    Channels and frames compare by identity (``eq=False``): value equality over arrays would raise.
    """

    NAME: ClassVar[str]
    ARRAYS: ClassVar[dict[str, ArraySpec]]
    SENT: ClassVar[str] = WHOLE
    PRECISIONS: ClassVar[tuple[str, ...]] = ()

    def _check_arrays(self) -> None:
        sizes: dict[str, int] = {}
        for name, spec in self.ARRAYS.items():
            if getattr(self, name) is not None or not spec.optional:
                spec.check(f"{self.NAME}.{name}", getattr(self, name), sizes)
        for name, spec in self.ARRAYS.items():
            if spec.scaled_by is not None:
                value, scales, field = (getattr(self, name), getattr(self, spec.scaled_by),
                                        f"{self.NAME}.{spec.scaled_by}")
                if (value is not None and value.dtype == np.int8) != (scales is not None):
                    raise WireError(Reason.DTYPE, f"{field}: int8 {name} need their scales, and only they have them")
                if scales is not None:
                    _check_range(field, scales, np.finfo(np.float32).tiny, _MAX_SCALE, Reason.LIMIT)

    def values(self, name: str) -> np.ndarray | None:
        """An array field as float32, int8 rows multiplied back by their scales."""
        value = getattr(self, name)
        if value is None or value.dtype != np.int8:
            return None if value is None else value.astype(np.float32)
        return value.astype(np.float32) * getattr(self, self.ARRAYS[name].scaled_by)[:, None]

    def _check_scored_objects(self) -> None:
        """Agent queries and boxes: scores are probabilities, classes index CLASSES."""
        _check_range(f"{self.NAME}.scores", self.scores, 0.0, 1.0, Reason.PROBABILITY)
        _check_range(f"{self.NAME}.classes", self.classes, 0, len(CLASSES) - 1, Reason.LIMIT)


class RowChannel(Channel):
    """A channel whose every array field holds one row per object: agent, lane or box."""

    SENT: ClassVar[str] = ROWS

    @property
    def rows(self) -> int:
        return len(getattr(self, next(iter(self.ARRAYS))))

    def take(self, rows: slice | np.ndarray) -> "RowChannel":
        """Those rows of every field, validated again as a channel of their own."""
        return replace(self, **{name: getattr(self, name)[rows] for name in self.ARRAYS
                                if getattr(self, name) is not None})

    def quantised(self, precision: str) -> "RowChannel":
        """The channel with every scalable field (queries, flow) at ``precision``, one of QUERY_PRECISIONS."""
        changes = {}
        for name, spec in self.ARRAYS.items():
            if spec.scaled_by is not None and getattr(self, name) is not None:
                changes[name], changes[spec.scaled_by] = quantise_rows(self.values(name), precision)
        return replace(self, **changes)

    @property
    def query_precision(self) -> str | None:
        """The one of QUERY_PRECISIONS its queries travel in (None for a channel of boxes)."""
        queries = getattr(self, "queries", None)
        return None if queries is None else _QUERY_PRECISION[queries.dtype.str]


@dataclass(frozen=True, eq=False)
class AgentChannel(RowChannel):
    """Sparse agent queries of the infrastructure's tracked agents, one row per agent."""

    NAME: ClassVar[str] = "agents"
    PRECISIONS: ClassVar[tuple[str, ...]] = QUERY_PRECISIONS
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "queries": ArraySpec(_QUERY_DTYPES, (_AGENTS, _QUERY_DIM), scaled_by="query_scales"),
        "ref_points": ArraySpec(("<f4",), (_AGENTS, 3)),  # metres, infrastructure frame
        **_SCORED_OBJECTS,
        "query_scales": _row_scales(_AGENTS),
        # the query flow, per second: Q(t) = Q(t_i) + (t - t_i) flow
        "flow": ArraySpec(_QUERY_DTYPES, (_AGENTS, _QUERY_DIM), optional=True, scaled_by="flow_scales"),
        "flow_scales": _row_scales(_AGENTS),
        # or, instead, the flow's coefficients in the shipped flow basis (models.learned.queries)
        "flow_coefficients": ArraySpec(_QUERY_DTYPES, (_AGENTS, _FLOW_BASIS), optional=True,
                                       scaled_by="flow_coefficient_scales"),
        "flow_coefficient_scales": _row_scales(_AGENTS),
    }

    queries: np.ndarray
    ref_points: np.ndarray
    track_ids: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    query_scales: np.ndarray | None = None
    flow: np.ndarray | None = None
    flow_scales: np.ndarray | None = None
    flow_coefficients: np.ndarray | None = None
    flow_coefficient_scales: np.ndarray | None = None

    def __post_init__(self) -> None:
        self._check_arrays()
        self._check_scored_objects()
        if self.flow is not None and self.flow_coefficients is not None:
            raise WireError(Reason.UNKNOWN_FIELD, "agents.flow_coefficients: the flow travels one way, not both")

    def without_flow(self) -> "AgentChannel":
        return replace(self, flow=None, flow_scales=None, flow_coefficients=None, flow_coefficient_scales=None)

    @property
    def has_flow(self) -> bool:
        return self.flow is not None or self.flow_coefficients is not None


@dataclass(frozen=True, eq=False)
class LaneChannel(RowChannel):
    """Sparse lane queries of the map elements the infrastructure sees, one row per element."""

    NAME: ClassVar[str] = "lanes"
    PRECISIONS: ClassVar[tuple[str, ...]] = QUERY_PRECISIONS
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "queries": ArraySpec(_QUERY_DTYPES, (_LANES, _QUERY_DIM), scaled_by="query_scales"),
        "ref_points": ArraySpec(("<f4",), (_LANES, 2)),  # metres, infrastructure frame; the geometry is in the query
        "classes": ArraySpec(("|u1",), (_LANES,)),  # index into LANE_CLASSES
        # the element's identity, the same in every frame: a receiver holds the elements it was sent
        "element_ids": ArraySpec(("<i4",), (_LANES,)),
        "query_scales": _row_scales(_LANES),
    }

    queries: np.ndarray
    ref_points: np.ndarray
    classes: np.ndarray
    element_ids: np.ndarray
    query_scales: np.ndarray | None = None

    def __post_init__(self) -> None:
        self._check_arrays()
        _check_range("lanes.classes", self.classes, 0, len(LANE_CLASSES) - 1, Reason.LIMIT)
        _check_range("lanes.element_ids", self.element_ids, 0, np.iinfo(np.int32).max, Reason.LIMIT)
        if len(np.unique(self.element_ids)) != len(self.element_ids):
            raise WireError(Reason.LIMIT, "lanes.element_ids: an element id appears twice")


@dataclass(frozen=True, eq=False)
class OccupancyChannel(Channel):
    """The dense occupancy map over the infrastructure's BEV grid and its linear flow: P(t) = P0 + t * P1.

    ``p0`` is a probability, stored as float or as uint8 holding value / 255; ``p1`` is per second,
    stored as ``p1 * p1_scale`` whatever its dtype (int8 needs the scale; floats keep the default 1.0).
    """

    NAME: ClassVar[str] = "occupancy"
    PRECISIONS: ClassVar[tuple[str, ...]] = PRECISIONS
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "p0": ArraySpec(("<f4", "<f2", "|u1"), OCCUPANCY_SHAPE, compressed=True),
        "p1": ArraySpec(("<f4", "<f2", "|i1"), OCCUPANCY_SHAPE, compressed=True),
    }

    p0: np.ndarray
    p1: np.ndarray
    p1_scale: float = 1.0

    def __post_init__(self) -> None:
        self._check_arrays()
        if self.p0.dtype.kind == "f":
            _check_range("occupancy.p0", self.p0, 0.0, 1.0, Reason.PROBABILITY)
        check_type("occupancy.p1_scale", self.p1_scale, float)
        peak = max(-float(self.p1.min()), float(self.p1.max()))
        if not peak * abs(self.p1_scale) <= _MAX_FLOW:  # written so that a NaN scale fails too
            raise WireError(Reason.NON_FINITE, f"occupancy.p1_scale: {self.p1_scale} makes the flow non-finite")

    @classmethod
    def quantised(cls, p0: np.ndarray, p1: np.ndarray, precision: str) -> OccupancyChannel:
        """The map at one of PRECISIONS; uint8 stores p0 * 255 and p1 as int8 steps of max|p1| / 127."""
        full = cls(p0, p1)  # validates the input before any cast can wrap or overflow unseen
        if precision == "float32":
            return full
        if precision == "float16":
            return cls(p0.astype(np.float16), p1.astype(np.float16))
        if precision == "uint8":
            peak = float(np.abs(p1).max())
            scale = peak / 127 if peak > 0 else 1.0
            return cls(np.rint(p0 * 255).astype(np.uint8), np.rint(p1 / scale).astype(np.int8), scale)
        raise ValueError(f"precision {precision!r} is not one of {PRECISIONS}")

    @property
    def precision(self) -> str:
        """The one of PRECISIONS that p0 travels in."""
        return self.p0.dtype.name

    def probability(self) -> np.ndarray:
        """P0 as float32 in [0, 1]."""
        if self.p0.dtype == np.uint8:
            return self.p0 / np.float32(255)
        return self.p0.astype(np.float32)

    def flow(self) -> np.ndarray:
        """P1 as float32, per second."""
        return self.p1.astype(np.float32) * np.float32(self.p1_scale)

    def at(self, dt_s: float) -> np.ndarray:
        """P(dt_s) = clip(P0 + dt_s * P1, 0, 1), dt_s seconds after capture, float32."""
        return np.clip(self.probability() + np.float32(dt_s) * self.flow(), 0.0, 1.0)


@dataclass(frozen=True, eq=False)
class BoxChannel(RowChannel):
    """Late fusion: the infrastructure's decoded boxes, one row per object, in its frame, with
    their tracked velocities (what the receiver moves them by to its own time)."""

    NAME: ClassVar[str] = "boxes"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "boxes": ArraySpec(("<f4",), (_AGENTS, 7)),  # (x, y, z, l, w, h, yaw), metres and radians
        "velocities": ArraySpec(("<f4",), (_AGENTS, 2)),  # (vx, vy), metres per second
        **_SCORED_OBJECTS,
    }

    boxes: np.ndarray
    velocities: np.ndarray
    track_ids: np.ndarray
    scores: np.ndarray
    classes: np.ndarray

    def __post_init__(self) -> None:
        self._check_arrays()
        self._check_scored_objects()


@dataclass(frozen=True, eq=False)
class FeatureChannel(Channel):
    """Early fusion: a dense BEV feature map over the infrastructure's grid, sent as it is."""

    NAME: ClassVar[str] = "features"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "features": ArraySpec(("<f4",), (*OCCUPANCY_SHAPE, Dim("feature channels", 1, MAX_FEATURE_CHANNELS))),
    }

    features: np.ndarray

    def __post_init__(self) -> None:
        self._check_arrays()


POINT_STEP_M = 0.01  # the coordinates' quantisation step: at most 5 mm off per axis, a quarter of the range noise
POINT_REACH_M = float(np.iinfo(np.int16).max) * POINT_STEP_M  # what int16 steps reach, each way: 327.67 m


@dataclass(frozen=True, eq=False)
class PointChannel(Channel):
    """Early fusion: the raw point cloud, in the sender's sensor frame: each point's x, y, z in
    int16 steps of ``POINT_STEP_M`` and its intensity (0-255) in a byte, 7 bytes a point before
    compression instead of the 16 of float32. :meth:`of_cloud` quantises, :meth:`cloud` is its
    inverse. The coordinates travel as three planes (all x, then all y, then all z), which zstd
    packs to 61 % where rows of x y z pack to 78 % (``python bench/points.py``)."""

    NAME: ClassVar[str] = "points"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "xyz": ArraySpec(("<i2",), (3, _POINTS), compressed=True),
        "intensity": ArraySpec(("|u1",), (_POINTS,), compressed=True),
    }

    xyz: np.ndarray
    intensity: np.ndarray

    def __post_init__(self) -> None:
        self._check_arrays()

    @classmethod
    def of_cloud(cls, points: np.ndarray) -> PointChannel:
        """An ``(N, 4)`` cloud ``x y z intensity`` (metres; intensity 0-255, clipped to it) on the
        wire's grid; a coordinate beyond ``POINT_REACH_M`` or not finite is refused, never wrapped."""
        check_type("points", points, np.ndarray)
        if points.ndim != 2 or points.shape[1] != 4:
            raise WireError(Reason.SHAPE, f"points: shape {points.shape}, expected (N, 4) x y z intensity")
        if not np.isfinite(points).all():
            raise WireError(Reason.NON_FINITE, "points: holds NaN or infinity")
        steps = np.rint(points[:, :3] / POINT_STEP_M)
        _check_range("points.xyz", steps, -np.iinfo(np.int16).max, np.iinfo(np.int16).max, Reason.LIMIT)
        return cls(np.ascontiguousarray(steps.T.astype(np.int16)),
                   np.rint(np.clip(points[:, 3], 0, 255)).astype(np.uint8))

    @property
    def count(self) -> int:
        return len(self.intensity)

    def cloud(self) -> np.ndarray:
        """The ``(N, 4)`` float32 cloud ``x y z intensity`` back from the wire's grid."""
        out = np.empty((self.count, 4), np.float32)
        out[:, :3] = self.xyz.T * np.float32(POINT_STEP_M)
        out[:, 3] = self.intensity
        return out


_FLOAT16_MAX = float(np.finfo(np.float16).max)


@dataclass(frozen=True, eq=False)
class BevFeatureChannel(Channel):
    """Feature fusion (F-Cooper's, the paper's BEV feature baseline): the sender's detector
    backbone output of the frame, ``(C, rows, cols)`` over its side's output grid, as float16
    (half a float16 step off) in a zstd frame: after the backbone's last ReLU many of the values
    are exactly 0, which zstd packs well.
    :meth:`of_features` casts, :meth:`values` is its inverse."""

    NAME: ClassVar[str] = "bev_features"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "features": ArraySpec(("<f2",), (Dim("feature channels", 1, MAX_FEATURE_CHANNELS), Dim("feature rows", 1,
                                         MAX_BEV_CELLS), Dim("feature columns", 1, MAX_BEV_CELLS)), compressed=True),
    }

    features: np.ndarray

    def __post_init__(self) -> None:
        self._check_arrays()

    @classmethod
    def of_features(cls, features: np.ndarray) -> BevFeatureChannel:
        """A ``(C, rows, cols)`` float map at float16, clipped to its range (beyond it would be
        infinite); a map that is not finite is refused."""
        check_type("bev_features", features, np.ndarray)
        if not np.isfinite(features).all():
            raise WireError(Reason.NON_FINITE, "bev_features: holds NaN or infinity")
        return cls(np.clip(features, -_FLOAT16_MAX, _FLOAT16_MAX).astype(np.float16))


_CELLS = Dim("cells", 0, MAX_BEV_CELLS * MAX_BEV_CELLS)


@dataclass(frozen=True, eq=False)
class BevCellChannel(RowChannel):
    """Where2comm: the cells of the sender's detector backbone BEV map where its own detection
    confidence reached its threshold, one row per cell: the cell's flat index ``row * cols +
    col`` over its side's output grid, that confidence (a budget keeps the most confident
    cells), and its ``C`` features as float16 (:meth:`of_cells` casts, ``values`` is its inverse)."""

    NAME: ClassVar[str] = "bev_cells"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {
        "cells": ArraySpec(("<i4",), (_CELLS,)),
        "scores": ArraySpec(("<f4",), (_CELLS,)),
        "features": ArraySpec(("<f2",), (_CELLS, Dim("feature channels", 1, MAX_FEATURE_CHANNELS))),
    }

    cells: np.ndarray
    scores: np.ndarray
    features: np.ndarray

    def __post_init__(self) -> None:
        self._check_arrays()
        _check_range("bev_cells.cells", self.cells, 0, MAX_BEV_CELLS * MAX_BEV_CELLS - 1, Reason.LIMIT)
        _check_range("bev_cells.scores", self.scores, 0.0, 1.0, Reason.PROBABILITY)
        if len(np.unique(self.cells)) != len(self.cells):
            raise WireError(Reason.LIMIT, "bev_cells.cells: a cell appears twice")

    @classmethod
    def of_cells(cls, cells: np.ndarray, scores: np.ndarray, features: np.ndarray) -> BevCellChannel:
        """Cells ``(N,)``, their confidences ``(N,)`` and ``(N, C)`` float features at float16,
        clipped to its range; features that are not finite are refused."""
        check_type("bev_cells.features", features, np.ndarray)
        if not np.isfinite(features).all():
            raise WireError(Reason.NON_FINITE, "bev_cells.features: holds NaN or infinity")
        return cls(np.asarray(cells, np.int32), np.asarray(scores, np.float32),
                   np.clip(features, -_FLOAT16_MAX, _FLOAT16_MAX).astype(np.float16))


# The channels, one line each: a hybrid frame has a field for each, and the codec, the budget and
# the link corruption take each one as its class says. A frame carries those of its fusion mode only.
CHANNEL_TYPES: dict[str, type[Channel]] = {cls.NAME: cls for cls in (
    AgentChannel,
    LaneChannel,
    OccupancyChannel,
    BoxChannel,
    FeatureChannel,
    PointChannel,
    BevFeatureChannel,
    BevCellChannel,
)}
CHANNELS = tuple(CHANNEL_TYPES)


@dataclass(frozen=True, eq=False)  # a generated __eq__ here would call frames equal by their header alone
class Message:
    """What every message carries: who sent it, its sequence number and its capture time ``t_i`` (µs)."""

    KIND: ClassVar[str]
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {}  # the fields that travel as arrays, as in Channel

    sender: str
    seq: int
    t_i: int

    def __post_init__(self) -> None:
        check_type("sender", self.sender, str)
        if not 0 < len(self.sender) <= MAX_SENDER_LEN:
            raise WireError(Reason.LIMIT, f"sender: {len(self.sender)} characters, 1 to {MAX_SENDER_LEN} allowed")
        for name in ("seq", "t_i"):
            value = getattr(self, name)
            check_type(name, value, int)
            if not 0 <= value <= _MAX_INT:
                raise WireError(Reason.LIMIT, f"{name}: {value} outside [0, {_MAX_INT}]")


class _HybridFrame(Message):
    """What the generated :data:`HybridFrame` does beyond its fields."""

    KIND: ClassVar[str] = "hybrid"
    ARRAYS: ClassVar[dict[str, ArraySpec]] = {"T_inf_world": ArraySpec(("<f8",), (4, 4))}

    def __post_init__(self) -> None:
        super().__post_init__()
        self.ARRAYS["T_inf_world"].check("T_inf_world", self.T_inf_world, {})
        if not np.array_equal(self.T_inf_world[3], (0.0, 0.0, 0.0, 1.0)):
            raise WireError(Reason.LIMIT, f"T_inf_world: last row {self.T_inf_world[3]}, must be [0, 0, 0, 1]")
        check_type("fusion", self.fusion, str)
        if not FUSION_NAME.fullmatch(self.fusion):
            raise WireError(Reason.KIND, f"fusion: {reprlib.repr(self.fusion)} is not a fusion mode's name")
        for name, cls in CHANNEL_TYPES.items():
            if getattr(self, name) is not None:
                check_type(name, getattr(self, name), cls)

    def channels(self) -> dict[str, Channel]:
        """The channels it carries, by name, in the order of CHANNEL_TYPES."""
        return {name: channel for name in CHANNEL_TYPES if (channel := getattr(self, name)) is not None}

    def quantised(self, query_precision: str, occupancy_precision: str) -> "HybridFrame":
        """The frame with its queries and flow at ``query_precision`` (one of QUERY_PRECISIONS) and
        its occupancy map at ``occupancy_precision`` (one of PRECISIONS)."""
        rows = {name: channel.quantised(query_precision) for name in ("agents", "lanes")
                if (channel := getattr(self, name)) is not None}
        occupancy = None if self.occupancy is None else \
            OccupancyChannel.quantised(self.occupancy.probability(), self.occupancy.flow(), occupancy_precision)
        return replace(self, **rows, occupancy=occupancy)


# Its fields are made from CHANNEL_TYPES, so that a new channel is its class and a line there.
# ``eq=False``: a generated __eq__ would call frames equal by their header alone.
HybridFrame = make_dataclass(
    "HybridFrame",
    [("T_inf_world", np.ndarray),
     *((name, cls | None, field(default=None)) for name, cls in CHANNEL_TYPES.items()),
     ("fusion", str, field(default=DEFAULT_FUSION))],
    bases=(_HybridFrame,), frozen=True, eq=False)
HybridFrame.__module__ = __name__  # (pickles and reprs name this module)
HybridFrame.__doc__ = """One infrastructure capture: the header, the pose ``T_inf_world``, one optional
field per channel of CHANNEL_TYPES (None: not carried) and ``fusion``, the name of the fusion
mode it was built for (which says what channels it may carry: ``models.fusion_modes``)."""


@dataclass(frozen=True)
class Tick(Message):
    """The infrastructure's clock, sent on a side key for every capture, even when the budget sent nothing.

    ``seq`` is that capture's hybrid-frame sequence number (it counts captures, published or not);
    ``final`` marks the end of the replay.
    """

    KIND: ClassVar[str] = "tick"

    published: bool
    final: bool

    def __post_init__(self) -> None:
        super().__post_init__()
        check_type("published", self.published, bool)
        check_type("final", self.final, bool)
