"""LiDAR ray casting, vectorised: what a scan of boxes over a flat ground returns.

A sensor is a grid of rays, beams (elevations) by columns (azimuths), from the origin of its
level frame (x forward, y left, z up). The ground is solved in closed form, ``t = -height /
d_z``, once per sensor. Each box is tested only against the rays of its own angular window
(the beams between its lowest and highest elevation, the columns across its footprint), with
the slab test in the box's frame; a depth buffer keeps the nearest hit of every ray. Returns
then get range noise (truncated Gaussian), random dropout, a fading of weak returns with range
(dark asphalt at grazing incidence goes first, as on the real sensors) and an intensity from
the surface's reflectivity and incidence.

Every box is hit on a surface ``margin`` metres inside it (an agent's shape is smaller than its
labelled box, as an annotator's box encloses the points): a return moved by the range noise,
which is clipped below that margin, stays inside the box, so a box's points are those on it.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..geometry import inside_box

# how far inside its labelled box an agent's surface is: more than every model's range_clip plus
# the storage rounding, so that a noisy return off an agent stays inside its box
AGENT_MARGIN = 0.06
INTENSITY_SCALE = 255.0   # intensities are stored 0-255, as on the data set
# coordinates are stored on a 1/256 m grid (3.9 mm, a fifth of the range noise, near the real sensors'
# distance resolution): the low bits of a float32 then hold zeros, which the files' LZF compresses
COORDINATE_STEP = 1.0 / 256.0
_FADE_REFLECTIVITY = 0.1  # reference_range is where a 10 % reflector at normal incidence fades


@dataclass(frozen=True)
class LidarModel:
    """A scan pattern: beam elevations (degrees, ascending), ``columns`` azimuths evenly over
    ``azimuth_fov`` degrees centred on +x, and the sensor's noise."""

    name: str
    elevations_deg: tuple[float, ...]
    azimuth_fov_deg: float
    columns: int
    max_range: float
    reference_range: float      # metres at which a 10 % reflector at normal incidence fades out
    min_range: float = 0.5
    range_sigma: float = 0.02   # metres
    range_clip: float = 0.05    # the noise never moves a return further than this
    dropout: float = 0.03       # share of returns lost at random

    def __post_init__(self):
        el = np.asarray(self.elevations_deg)
        if len(el) == 0 or (np.diff(el) <= 0).any() or el.min() <= -90 or el.max() >= 90:
            raise ValueError(f"{self.name}: elevations must be ascending, inside (-90, 90) degrees")
        if not (self.columns > 0 and 0 < self.azimuth_fov_deg <= 360 and 0 < self.min_range < self.max_range):
            raise ValueError(f"{self.name}: bad columns, field of view or ranges")
        if not 0 <= self.range_clip < AGENT_MARGIN - COORDINATE_STEP or not 0 <= self.dropout < 1:
            raise ValueError(f"{self.name}: bad noise parameters")

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.elevations_deg), self.columns

    @property
    def spinning(self) -> bool:
        return self.azimuth_fov_deg >= 360.0

    @property
    def azimuth_step(self) -> float:
        return np.deg2rad(self.azimuth_fov_deg) / self.columns

    @property
    def azimuth_start(self) -> float:
        return -np.deg2rad(self.azimuth_fov_deg) / 2.0

    @functools.cached_property
    def elevations(self) -> np.ndarray:
        return np.deg2rad(np.asarray(self.elevations_deg, dtype=np.float64))

    @functools.cached_property
    def elevation_cos(self) -> np.ndarray:
        return np.cos(self.elevations)

    @functools.cached_property
    def elevation_sin(self) -> np.ndarray:
        return np.sin(self.elevations)

    @functools.cached_property
    def azimuths(self) -> np.ndarray:
        return self.azimuth_start + (np.arange(self.columns) + 0.5) * self.azimuth_step

    @functools.cached_property
    def directions(self) -> np.ndarray:
        """Unit ray directions ``(beams, columns, 3)``."""
        ce, se = np.cos(self.elevations)[:, None], np.sin(self.elevations)[:, None]
        ca, sa = np.cos(self.azimuths)[None, :], np.sin(self.azimuths)[None, :]
        return np.stack(np.broadcast_arrays(ce * ca, ce * sa, se), axis=-1)


@functools.lru_cache(maxsize=8)
def _ground(model: LidarModel, height: float) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the ground plane ``height`` below the sensor along every ray (inf where it
    never gets there within range), and the cosine of its incidence."""
    dz = model.directions[..., 2]
    with np.errstate(divide="ignore"):
        t = np.where(dz < 0, -height / dz, np.inf)
    t[t > model.max_range] = np.inf
    t.setflags(write=False)
    cos = np.abs(dz)
    cos.setflags(write=False)
    return t, cos


@dataclass(frozen=True)
class Scan:
    """One sweep: the returns and, per box, what the rays made of it."""

    points: np.ndarray       # (M, 4) float32 x y z intensity in the sensor frame
    in_box: np.ndarray       # (N,) returns inside each box (whatever surface they came from)
    silhouette: np.ndarray   # (N,) rays that the box's surface covers within range, were it alone
    first_hit: np.ndarray    # (N,) of those, rays on which it is the nearest surface
    truncated: np.ndarray    # (N,) bool: its window leaves the field of view

    @property
    def hit_share(self) -> np.ndarray:
        """The share of each box's silhouette that its sensor hit (0 where it has none)."""
        return np.where(self.silhouette > 0, self.first_hit / np.maximum(self.silhouette, 1), 0.0)


@dataclass(frozen=True)
class _Window:
    """A box's rays: beams by columns, both contiguous (a window across the back of a spinning
    sensor comes in two), so that every buffer is read and written through views."""

    rows: slice
    cols: slice
    truncated: bool


def _windows(model: LidarModel, boxes: np.ndarray) -> list[list[_Window]]:
    """The rays that can meet each box ``(N, 7)`` (sensor frame); none where none can, or where
    the sensor stands inside its footprint (the box carrying it)."""
    x, y, z, length, width, height, yaw = boxes.T
    c, s = np.cos(yaw), np.sin(yaw)
    # the sensor in each box's frame, and its horizontal distance to the footprint
    qx = np.maximum(np.abs(x * c + y * s) - length / 2, 0.0)
    qy = np.maximum(np.abs(-x * s + y * c) - width / 2, 0.0)
    d_min = np.hypot(qx, qy)
    corners = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], dtype=np.float64)
    hl, hw = (length / 2)[:, None], (width / 2)[:, None]
    cx = x[:, None] + corners[:, 0] * hl * c[:, None] - corners[:, 1] * hw * s[:, None]
    cy = y[:, None] + corners[:, 0] * hl * s[:, None] + corners[:, 1] * hw * c[:, None]
    d_max = np.hypot(cx, cy).max(axis=1)
    centre = np.arctan2(y, x)
    rel = (np.arctan2(cy, cx) - centre[:, None] + np.pi) % (2 * np.pi) - np.pi
    lo, hi = centre + rel.min(axis=1), centre + rel.max(axis=1)
    z_lo, z_hi = z - height / 2, z + height / 2
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, d_min, d_max))
    el_lo = np.arctan2(z_lo, np.where(z_lo < 0, d_min, d_max))
    e0 = np.searchsorted(model.elevations, el_lo, side="left")
    e1 = np.searchsorted(model.elevations, el_hi, side="right")
    step, start = model.azimuth_step, model.azimuth_start
    j0 = np.ceil((lo - start) / step - 0.5).astype(np.int64)
    j1 = np.floor((hi - start) / step - 0.5).astype(np.int64)
    usable = (d_min > 0.0) & (d_min <= model.max_range) & (e1 > e0) & (j1 >= j0)
    out: list[list[_Window]] = [[] for _ in range(len(boxes))]
    columns = model.columns
    turn = int(round(2 * np.pi / step))  # columns in a full turn
    for i in np.flatnonzero(usable):
        rows = slice(int(e0[i]), int(e1[i]))
        if model.spinning:
            a0, a1 = int(j0[i]) % columns, int(j0[i]) % columns + int(j1[i] - j0[i])
            out[i] = [_Window(rows, slice(a0, min(a1, columns - 1) + 1), False)]
            if a1 >= columns:
                out[i].append(_Window(rows, slice(0, a1 - columns + 1), False))
            continue
        # a limited field of view: the window's columns may lie a turn away
        for k in (0, -turn, turn):
            a0, a1 = int(j0[i]) + k, int(j1[i]) + k
            if a1 >= 0 and a0 < columns:
                out[i] = [_Window(rows, slice(max(a0, 0), min(a1, columns - 1) + 1), a0 < 0 or a1 >= columns)]
                break
    return out


def _slab(model: LidarModel, win: _Window, box: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance along each ray of the window into the box's surface (``margin`` inside it,
    the bottom on the box's), inf where it misses; and the cosine of incidence there. Written out
    per axis: most windows are small, and numpy's overhead per call is then the cost."""
    x, y, z, length, width, height, yaw = box
    c, s = np.cos(yaw), np.sin(yaw)
    hx, hy, hz = length / 2 - margin, width / 2 - margin, height / 2 - margin / 2
    ox, oy, oz = -(x * c + y * s), -(-x * s + y * c), -(z - margin / 2)
    ce, se = model.elevation_cos[win.rows, None], model.elevation_sin[win.rows, None]
    az = model.azimuths[None, win.cols] - yaw
    dx, dy = ce * np.cos(az), ce * np.sin(az)
    with np.errstate(divide="ignore", invalid="ignore"):
        ax, bx = (-hx - ox) / dx, (hx - ox) / dx
        ay, by = (-hy - oy) / dy, (hy - oy) / dy
        az_, bz = (-hz - oz) / se, (hz - oz) / se
    nx, ny, nz = np.minimum(ax, bx), np.minimum(ay, by), np.minimum(az_, bz)
    t_near = np.maximum(np.maximum(nx, ny), nz)
    t_far = np.minimum(np.minimum(np.maximum(ax, bx), np.maximum(ay, by)), np.maximum(az_, bz))
    hit = (t_far >= t_near) & (t_near > 0) & (t_near <= model.max_range)
    cos = np.where(t_near == nx, np.abs(dx), np.where(t_near == ny, np.abs(dy), np.abs(se)))
    return np.where(hit, t_near, np.inf), cos


def _overlap(a: _Window, b: _Window) -> _Window | None:
    rows = slice(max(a.rows.start, b.rows.start), min(a.rows.stop, b.rows.stop))
    cols = slice(max(a.cols.start, b.cols.start), min(a.cols.stop, b.cols.stop))
    return _Window(rows, cols, b.truncated) if rows.stop > rows.start and cols.stop > cols.start else None


def _within(region: _Window, win: _Window) -> tuple[slice, slice]:
    """``win`` (inside ``region``) in the region's own indices."""
    r0, c0 = region.rows.start, region.cols.start
    return slice(win.rows.start - r0, win.rows.stop - r0), slice(win.cols.start - c0, win.cols.stop - c0)


@dataclass(frozen=True)
class _Returns:
    """What the rays of a region gave: the kept returns (their rays in the region's flat indices,
    coordinates on the storage grid, reflectivity and incidence) and every box's covered rays."""

    owner: np.ndarray        # (rows, cols) nearest box, -1 for the ground
    rays: np.ndarray
    xyz: np.ndarray
    reflectivity: np.ndarray
    incidence: np.ndarray
    covers: dict[int, list[tuple[tuple[slice, slice], np.ndarray]]]


def _trace(model: LidarModel, height: float, boxes: np.ndarray, margins: np.ndarray, reflectivity: np.ndarray,
           ground_reflectivity: Callable[[np.ndarray], np.ndarray], parts: list[tuple[int, _Window]],
           region: _Window, chance: np.ndarray, noise: np.ndarray) -> _Returns:
    """Every ray of ``region``: its nearest surface (the boxes' ``parts`` in box order, the nearer
    winning, the first of equals), then its noise, fading and dropout. Each ray's outcome depends on
    that ray alone, so a region gives for its rays what the whole grid gives for them."""
    ground_t, ground_cos = _ground(model, height)
    full = (region.rows, region.cols)
    depth, cos = ground_t[full].copy(), ground_cos[full].copy()
    owner = np.full(depth.shape, -1, np.int32)
    covers: dict[int, list[tuple[tuple[slice, slice], np.ndarray]]] = {}
    for i, part in parts:
        win = _overlap(region, part)
        if win is None:
            continue
        t, face_cos = _slab(model, win, boxes[i], float(margins[i]))
        ix = _within(region, win)
        closer = t < depth[ix]
        if closer.any():
            np.copyto(depth[ix], t, where=closer)
            np.copyto(cos[ix], face_cos, where=closer)
            owner[ix][closer] = i
        covers.setdefault(i, []).append((ix, np.isfinite(t)))
    rays = np.flatnonzero((depth >= model.min_range) & np.isfinite(depth))
    t, who, inc = depth.ravel()[rays], owner.ravel()[rays], cos.ravel()[rays]
    dirs = model.directions[full].reshape(-1, 3)[rays]
    refl = np.empty(len(t))
    on_ground = who < 0
    refl[~on_ground] = reflectivity[who[~on_ground]]
    if on_ground.any():
        refl[on_ground] = ground_reflectivity(dirs[on_ground, :2] * t[on_ground, None])
    # weak returns fade with range: the 10 % reflector at normal incidence at reference_range
    fade = model.reference_range * np.sqrt(np.maximum(refl * inc, 1e-6) / _FADE_REFLECTIVITY)
    kept = chance[full].ravel()[rays] < (1.0 - model.dropout) / (1.0 + (t / fade) ** 6)
    noisy = t + np.clip(model.range_sigma * noise[full].ravel()[rays], -model.range_clip, model.range_clip)
    # on the storage grid, float32 holds them exactly: the per-box figures are the files'
    xyz = np.round(dirs[kept] * noisy[kept, None] / COORDINATE_STEP) * COORDINATE_STEP
    return _Returns(owner, rays[kept], xyz, refl[kept], inc[kept], covers)


def cast(model: LidarModel, height: float, boxes: np.ndarray, reflectivity: np.ndarray, margins: np.ndarray,
         ground_reflectivity: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
         with_points: bool = True, targets: int | None = None, reach: float = np.inf) -> Scan:
    """Scan boxes ``(N, 7)`` in the sensor frame over the ground ``height`` below the sensor.

    ``reflectivity`` (N,) in (0, 1] per box, ``margins`` (N,) how far inside its box each box's
    surface is, ``ground_reflectivity`` maps ground points ``(M, 2)`` (sensor frame) to theirs.
    The figures are for the first ``targets`` boxes (all by default; the rest only occlude) within
    ``reach`` (the others' are zero). ``with_points=False`` traces only the rays of those targets'
    windows and leaves ``points`` empty: every ray's draws are made either way, and a ray's outcome
    is its own, so the figures are the same as with the points.
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    reflectivity = np.asarray(reflectivity, dtype=np.float64)
    n = len(boxes)
    targets = n if targets is None else targets
    height = float(height)
    windows = _windows(model, boxes)
    parts = [(i, w) for i, ws in enumerate(windows) for w in ws]
    chance = rng.random(model.shape, dtype=np.float32)
    noise = rng.standard_normal(model.shape, dtype=np.float32)
    in_box, silhouette, first_hit = np.zeros(n, np.int64), np.zeros(n, np.int64), np.zeros(n, np.int64)
    truncated = np.zeros(n, bool)
    far = np.hypot(boxes[:, 0], boxes[:, 1]) - np.hypot(boxes[:, 3], boxes[:, 4]) / 2 > reach
    counted = np.flatnonzero(~far[:targets])

    def count(i: int, region: _Window, got: _Returns) -> None:
        """Box ``i``'s figures over the region's rays."""
        slot = np.full(got.owner.shape, -1, np.int64)    # each kept return's row in got.xyz
        slot.ravel()[got.rays] = np.arange(len(got.rays))
        for ix, covered in got.covers.get(i, []):
            silhouette[i] += int(covered.sum())
            first_hit[i] += int((covered & (got.owner[ix] == i)).sum())
            mine = slot[ix].ravel()
            in_box[i] += int(inside_box(boxes[i], got.xyz[mine[mine >= 0]]).sum())

    if with_points:
        whole = _Window(slice(0, model.shape[0]), slice(0, model.shape[1]), False)
        got = _trace(model, height, boxes, margins, reflectivity, ground_reflectivity, parts, whole, chance, noise)
        points = np.empty((len(got.rays), 4), np.float32)
        points[:, :3] = got.xyz
        glow = INTENSITY_SCALE * got.reflectivity * (0.35 + 0.65 * got.incidence)
        points[:, 3] = np.clip(np.round(glow + rng.normal(0.0, 1.5, len(got.rays))), 0.0, INTENSITY_SCALE)
        for i in counted:
            count(i, whole, got)
    else:
        points = np.zeros((0, 4), np.float32)
        bounds = np.array([[w.rows.start, w.rows.stop, w.cols.start, w.cols.stop] for _, w in parts]).reshape(-1, 4)
        for i in counted:
            for region in windows[i]:
                meets = ((bounds[:, 0] < region.rows.stop) & (bounds[:, 1] > region.rows.start)
                         & (bounds[:, 2] < region.cols.stop) & (bounds[:, 3] > region.cols.start))
                near = [parts[k] for k in np.flatnonzero(meets)]
                got = _trace(model, height, boxes, margins, reflectivity, ground_reflectivity, near, region,
                             chance, noise)
                count(i, region, got)
    for i in counted:
        truncated[i] = any(w.truncated for w in windows[i])
    return Scan(points, in_box, silhouette, first_hit, truncated)


# The vehicle's roof LiDAR, Pandar40P-like: 40 beams from -25 to +15 degrees, a third of a degree
# apart from -6 to +2 (the horizon, where the traffic is), coarser above and below; 0.2 degrees in
# azimuth at 10 Hz (1800 columns), 200 m.
PANDAR40 = LidarModel(
    "vehicle-roof-40", tuple(sorted([15.0, 11.0, 8.0, 5.0, 3.0, 2.0]
                                    + [round(2.0 - k / 3.0, 4) for k in range(1, 25)]
                                    + [-7.0, -8.0, -9.0, -10.0, -11.0, -12.0, -13.0, -14.0, -19.0, -25.0])),
    azimuth_fov_deg=360.0, columns=1800, max_range=200.0, reference_range=200.0)
# The roadside LiDAR on its pole: 300 beams over 40 degrees (-32 to +8 in its level, virtual
# LiDAR frame: the unit is pitched down at the junction), 100 degrees of azimuth in 0.4 degree
# steps, 280 m.
ROADSIDE300 = LidarModel(
    "roadside-300", tuple(np.round(np.linspace(-32.0, 8.0, 300), 5)), azimuth_fov_deg=100.0, columns=250,
    max_range=280.0, reference_range=240.0)
