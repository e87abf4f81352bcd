"""The learned planner: a network imitating the expert, then a refinement of its waypoints
against the fused occupancy, the fused agents' motion and the drivable area.

The network plans along a reference path, the mapped route the driving command picks (the one
``BaselinePlanner`` follows), and outputs per waypoint how far along that path the ego is, so
that what it learns is the speed profile (following, yielding, stopping, bends), not how roads
run. It reads the ego's speed, acceleration and yaw rate from its past poses, the command, the
path's shape ahead, every fused agent and map element in path coordinates (each encoded by a
small MLP and max-pooled, as a set), and the binary fused occupancy sampled along a corridor
around the path. Offsets across the path were learned too at first, and dropped: on held-out
seeds they cost L2, collisions and off-road against keeping to the path (see the report).

The refinement (``PlanRefiner``) then minimises, by Levenberg-Marquardt on the residuals with
their analytic Jacobian (``scipy.optimize.least_squares``),
    sum_k  w_back |back_k|^2 + w_ahead |ahead_k|^2 + w_across |across_k|^2   stay with the plan
         + w_smooth |change of its second difference|^2
         + w_crash  sum_j relu(r + gap - sd_k(c_kj))^2        the ego's circles clear at t_k
         + w_road   sum_p relu(road_gap - sd_road(p_kp))^2    footprint corners and centre on the road
where c_kj are three circles covering the ego footprint at waypoint k (heading along the plan),
sd_k the signed distance to what is occupied at t_k: each moving agent's box moved along its
velocity (agents behind the ego are its followers and left out), and the fused occupied cells
no moving agent explains (parked cars, what only the occupancy map holds); sd_road is the
signed distance to the edge of the HD map's drivable raster. A plan with nothing to correct is
returned unchanged; one still colliding after the first solve is solved again from a braking
start and the cheaper answer kept. Levenberg-Marquardt rather than L-BFGS-B: the cost is a sum
of squares, and on this shared 2-core machine L-BFGS-B's BLAS calls made it 7 to 30 times
slower (OpenBLAS threads) than MINPACK's ``lm``, which uses none.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import torch
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from torch import nn

from scenarios.classes import CLASSES
from scenarios.ego import COMMANDS
from scenarios.geometry import BevGrid, invert, transform_points
from scenarios.maps import HDMap

from ..detections import Detections
from ..fusion import EGO_FOOTPRINT
from ..mapping import LANE, MapElements
from ..occupancy import footprint_map
from ..planner import STEP_S, STEPS, BaselinePlanner
from . import weights

GROUP = "planner"
TIMES_S = STEP_S * np.arange(1, STEPS + 1)
PATH_STEP_M, PATH_SAMPLES = 1.0, 81          # the reference path: 80 m from the ego, a point a metre
CURVE_AT_M = np.arange(5.0, 55.0, 5.0)       # where the path's heading is read (bends ahead)
OFFSET_AT_M = np.array([10.0, 20.0, 30.0, 40.0])
CORRIDOR_AHEAD_M = np.arange(1.0, 41.0)
CORRIDOR_ACROSS_M = np.array([-2.5, -1.25, 0.0, 1.25, 2.5])
OCCUPIED = 0.5
MAX_AGENTS, MAX_ELEMENTS = 32, 32
SCENE_AHEAD_M, SCENE_BEHIND_M, SCENE_ACROSS_M = 70.0, 10.0, 25.0
ELEMENT_POINTS = (0, 5, 10, 15, 19)
S_SCALE, D_SCALE, V_SCALE, SIZE_SCALE = 40.0, 10.0, 10.0, 5.0
EGO_FEATURES = 3 + len(COMMANDS) + len(CURVE_AT_M) + len(OFFSET_AT_M) + len(CORRIDOR_ACROSS_M)
AGENT_FEATURES = 12 + len(CLASSES) + 1
ELEMENT_FEATURES = 2 + 2 * len(ELEMENT_POINTS) + 2
CORRIDOR_FEATURES = len(CORRIDOR_AHEAD_M) * len(CORRIDOR_ACROSS_M)
# the points half way from each waypoint's predecessor (the ego now, for the first) to it
HALF_WAY = 0.5 * (np.eye(STEPS) + np.eye(STEPS, k=-1))
CRASH_MIX = np.concatenate([np.eye(STEPS), HALF_WAY])   # crash-checked positions per waypoint
ALONG_SCALE_M = 5.0       # the network's along-path output is a residual on constant speed, in these units


@dataclass(frozen=True)
class ReferencePath:
    """A path in the vehicle frame sampled every ``PATH_STEP_M`` from the ego, with unit tangents."""

    points: np.ndarray     # (S, 2)
    tangents: np.ndarray   # (S, 2)

    @classmethod
    def through(cls, polyline: np.ndarray) -> "ReferencePath":
        """Resampled by arc length, straight on along the last tangent past the polyline's end."""
        seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-6])
        polyline, seg = polyline[keep], seg[seg > 1e-6]
        if len(polyline) < 2:
            polyline, seg = np.array([[0.0, 0.0], [1.0, 0.0]]), np.array([1.0])
        s = np.concatenate([[0.0], np.cumsum(seg)])
        wanted = PATH_STEP_M * np.arange(PATH_SAMPLES)
        inside = np.minimum(wanted, s[-1])
        points = np.column_stack([np.interp(inside, s, polyline[:, 0]), np.interp(inside, s, polyline[:, 1])])
        last = (polyline[-1] - polyline[-2]) / seg[-1]
        points += np.maximum(wanted - s[-1], 0.0)[:, None] * last
        tangents = np.gradient(points, axis=0)
        return cls(points, tangents / np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-9))

    def to_path_frame(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length along and signed offset across (left positive) of points ``(N, 2)``."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        nearest = cKDTree(self.points).query(xy)[1]
        rel = xy - self.points[nearest]
        t = self.tangents[nearest]
        along = (rel * t).sum(1)
        # within the path a point projects onto its nearest sample's span; past either end, on and on
        inner = (nearest > 0) & (nearest < len(self.points) - 1)
        along = np.where(inner, np.clip(along, -PATH_STEP_M / 2, PATH_STEP_M / 2), along)
        return PATH_STEP_M * nearest + along, t[:, 0] * rel[:, 1] - t[:, 1] * rel[:, 0]

    def frame_at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points and unit tangents at arc lengths ``s`` (extrapolated past either end)."""
        s = np.asarray(s, np.float64)
        grid_s = PATH_STEP_M * np.arange(len(self.points))
        inside = np.clip(s, 0.0, grid_s[-1])
        points = np.column_stack([np.interp(inside, grid_s, self.points[:, 0]),
                                  np.interp(inside, grid_s, self.points[:, 1])])
        tangents = np.column_stack([np.interp(inside, grid_s, self.tangents[:, 0]),
                                    np.interp(inside, grid_s, self.tangents[:, 1])])
        tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-9)
        return points + (s - inside)[:, None] * tangents, tangents


@dataclass(frozen=True)
class EgoState:
    speed: float        # m/s, over the whole history, as the baseline reads it
    acceleration: float  # m/s^2, from the speeds of the history's two halves
    yaw_rate: float     # rad/s


def ego_state(history: np.ndarray, history_us: np.ndarray) -> EgoState:
    if len(history) < 2:
        return EgoState(0.0, 0.0, 0.0)
    local = np.array([transform_points(invert(history[-1]), T[:2, 3][None])[0] for T in history])
    t = (np.asarray(history_us, np.float64) - history_us[-1]) / 1e6
    span = max(t[-1] - t[0], 1e-3)
    speed = float(np.linalg.norm(local[-1] - local[0]) / span)
    mid = len(local) // 2
    early = np.linalg.norm(local[mid] - local[0]) / max(t[mid] - t[0], 1e-3)
    late = np.linalg.norm(local[-1] - local[mid]) / max(t[-1] - t[mid], 1e-3)
    yaw = np.arctan2(history[0][1, 0], history[0][0, 0]) - np.arctan2(history[-1][1, 0], history[-1][0, 0])
    return EgoState(speed, float((late - early) / (span / 2)), float(-np.arctan2(np.sin(yaw), np.cos(yaw)) / span))


def _corridor(path: ReferencePath, occupancy: np.ndarray, grid: BevGrid) -> np.ndarray:
    """(ahead, across) binary fused occupancy around the path (0 outside the grid)."""
    points, tangents = path.frame_at(CORRIDOR_AHEAD_M)
    normals = np.column_stack([-tangents[:, 1], tangents[:, 0]])
    probes = points[:, None, :] + CORRIDOR_ACROSS_M[None, :, None] * normals[:, None, :]
    pix = np.floor(grid.to_pixels(probes)).astype(np.int64)
    rows, cols = grid.shape
    inside = (pix[..., 0] >= 0) & (pix[..., 0] < cols) & (pix[..., 1] >= 0) & (pix[..., 1] < rows)
    out = np.zeros(inside.shape, np.float32)
    out[inside] = occupancy[pix[..., 1][inside], pix[..., 0][inside]] >= OCCUPIED
    return out


@dataclass(frozen=True)
class PlannerInputs:
    """One frame's network inputs, padded; ``agents`` and ``elements`` rows beyond the masks are 0."""

    ego: np.ndarray            # (EGO_FEATURES,)
    agents: np.ndarray         # (MAX_AGENTS, AGENT_FEATURES)
    agent_mask: np.ndarray     # (MAX_AGENTS,)
    elements: np.ndarray       # (MAX_ELEMENTS, ELEMENT_FEATURES)
    element_mask: np.ndarray   # (MAX_ELEMENTS,)
    corridor: np.ndarray       # (CORRIDOR_FEATURES,)
    speed: float


def _padded(rows: np.ndarray, order: np.ndarray, size: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    out, mask = np.zeros((size, width), np.float32), np.zeros(size, np.float32)
    keep = order[:size]
    out[:len(keep)], mask[:len(keep)] = rows[keep], 1.0
    return out, mask


def _in_scene(s: np.ndarray, d: np.ndarray) -> np.ndarray:
    return (s >= -SCENE_BEHIND_M) & (s <= SCENE_AHEAD_M) & (np.abs(d) <= SCENE_ACROSS_M)


def _agent_rows(path: ReferencePath, dets: Detections) -> tuple[np.ndarray, np.ndarray]:
    if len(dets) == 0:
        return np.zeros((0, AGENT_FEATURES)), np.zeros(0, np.int64)
    s, d = path.to_path_frame(dets.boxes[:, :2])
    _, tangent = path.frame_at(s)
    v_along = (dets.velocities * tangent).sum(1)
    v_across = tangent[:, 0] * dets.velocities[:, 1] - tangent[:, 1] * dets.velocities[:, 0]
    heading = dets.boxes[:, 6] - np.arctan2(tangent[:, 1], tangent[:, 0])
    rows = np.column_stack([s / S_SCALE, d / D_SCALE, v_along / V_SCALE, v_across / V_SCALE,
                            np.cos(heading), np.sin(heading), dets.boxes[:, 3] / SIZE_SCALE,
                            dets.boxes[:, 4] / SIZE_SCALE, (s + 2 * v_along) / S_SCALE, (d + 2 * v_across) / D_SCALE,
                            (s + 4 * v_along) / S_SCALE, (d + 4 * v_across) / D_SCALE,
                            np.eye(len(CLASSES))[dets.classes], dets.scores])
    near = np.flatnonzero(_in_scene(s, d) | _in_scene(s + 4 * v_along, d + 4 * v_across))
    return rows, near[np.argsort(np.abs(d[near]) + 0.2 * np.abs(s[near]), kind="stable")]


def _element_rows(path: ReferencePath, lanes: MapElements) -> tuple[np.ndarray, np.ndarray]:
    if len(lanes) == 0:
        return np.zeros((0, ELEMENT_FEATURES)), np.zeros(0, np.int64)
    m, p = lanes.polylines.shape[:2]
    s, d = (a.reshape(m, p) for a in path.to_path_frame(lanes.polylines.reshape(-1, 2)))
    closest = np.argmin(np.abs(d), axis=1)
    picked = list(ELEMENT_POINTS)
    rows = np.column_stack([lanes.classes == LANE, lanes.classes != LANE, s[:, picked] / S_SCALE, d[:, picked] / D_SCALE,
                            s[np.arange(m), closest] / S_SCALE, d[np.arange(m), closest] / D_SCALE])
    near = np.flatnonzero(_in_scene(s, d).any(axis=1))
    return rows, near[np.argsort(np.abs(d[near, closest[near]]), kind="stable")]


def planner_inputs(path: ReferencePath, ego: EgoState, command: str, occupancy: np.ndarray, grid: BevGrid,
                   dets: Detections, lanes: MapElements) -> PlannerInputs:
    _, tangents = path.frame_at(CURVE_AT_M)
    offsets, _ = path.frame_at(OFFSET_AT_M)
    corridor = _corridor(path, occupancy, grid)
    blocked = corridor.any(axis=0)
    first_blocked = np.where(blocked, CORRIDOR_AHEAD_M[np.argmax(corridor, axis=0)], CORRIDOR_AHEAD_M[-1] + 10.0)
    ego_row = np.concatenate([[ego.speed / V_SCALE, ego.acceleration / 3.0, ego.yaw_rate],
                              np.array(COMMANDS) == command, np.arctan2(tangents[:, 1], tangents[:, 0]),
                              offsets[:, 1] / D_SCALE, first_blocked / S_SCALE]).astype(np.float32)
    agents, agent_mask = _padded(*_agent_rows(path, dets), MAX_AGENTS, AGENT_FEATURES)
    elements, element_mask = _padded(*_element_rows(path, lanes), MAX_ELEMENTS, ELEMENT_FEATURES)
    return PlannerInputs(ego_row, agents, agent_mask, elements, element_mask, corridor.reshape(-1), ego.speed)


def _mlp(*sizes: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


def _pooled(encoder: nn.Module, rows: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Max over the set's rows; an empty set pools to zeros."""
    encoded = torch.relu(encoder(rows))
    return (encoded * mask[..., None]).max(dim=1).values


class PlannerNet(nn.Module):
    """Batched inputs -> (B, STEPS) arc lengths along the reference path."""

    def __init__(self, hidden: int = 128):
        super().__init__()
        self.agents = _mlp(AGENT_FEATURES, 64, 64)
        self.elements = _mlp(ELEMENT_FEATURES, 32, 32)
        self.corridor = _mlp(CORRIDOR_FEATURES, 64)
        self.head = _mlp(EGO_FEATURES + 64 + 32 + 64, hidden, hidden, STEPS)

    def forward(self, ego, agents, agent_mask, elements, element_mask, corridor, speed):
        scene = torch.cat([ego, _pooled(self.agents, agents, agent_mask),
                           _pooled(self.elements, elements, element_mask), torch.relu(self.corridor(corridor))], dim=1)
        along = speed[:, None] * torch.as_tensor(TIMES_S, dtype=torch.float32) + ALONG_SCALE_M * self.head(scene)
        # the ego never backs up: each waypoint at least as far along as the one before
        return torch.cummax(torch.relu(along), dim=1).values


def batch(inputs: list[PlannerInputs]) -> dict[str, torch.Tensor]:
    return {name: torch.from_numpy(np.stack([getattr(i, name) for i in inputs]).astype(np.float32))
            for name in ("ego", "agents", "agent_mask", "elements", "element_mask", "corridor", "speed")}


def _headings(plan: np.ndarray, min_step_m: float = 0.1) -> np.ndarray:
    """Heading at each waypoint along the plan from the previous one (0 at the start; kept over
    steps too short to have a direction), as the planning metric places the footprint."""
    step = np.diff(np.concatenate([np.zeros((1, 2)), plan]), axis=0)
    valid = np.hypot(step[:, 0], step[:, 1]) >= min_step_m
    heading = np.concatenate([[0.0], np.arctan2(step[:, 1], step[:, 0])])
    latest = np.maximum.accumulate(np.where(valid, np.arange(1, len(plan) + 1), 0))  # 0: none yet
    return heading[latest]


def _signed_distance(mask: np.ndarray, cell: float) -> np.ndarray:
    """Metres from each cell centre to the mask's edge: positive inside the mask, negative outside."""
    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    outside = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    # cv2 measures to the nearest cell of the other kind; the edge lies half a cell before it
    return (np.where(mask, inside - 0.5, 0.5 - outside) * cell).astype(np.float64)


@dataclass(frozen=True)
class _Fields:
    """Fields over a grid, stacked (H, W, C), with bilinear values and gradients at metric points."""

    values: np.ndarray
    grid: BevGrid

    def at(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, C) values and (N, C, 2) gradients."""
        rows, cols = self.values.shape[:2]
        pix = self.grid.to_pixels(xy) - 0.5
        c0 = np.clip(np.floor(pix[:, 0]).astype(np.int64), 0, cols - 2)
        r0 = np.clip(np.floor(pix[:, 1]).astype(np.int64), 0, rows - 2)
        fc, fr = np.clip(pix[:, :1] - c0[:, None], 0, 1), np.clip(pix[:, 1:] - r0[:, None], 0, 1)
        v00, v01 = self.values[r0, c0], self.values[r0, c0 + 1]
        v10, v11 = self.values[r0 + 1, c0], self.values[r0 + 1, c0 + 1]
        value = (1 - fr) * ((1 - fc) * v00 + fc * v01) + fr * ((1 - fc) * v10 + fc * v11)
        d_col = (1 - fr) * (v01 - v00) + fr * (v11 - v10)
        d_row = (1 - fc) * (v10 - v00) + fc * (v11 - v01)
        return value, np.stack([d_col, d_row], axis=-1) / self.grid.cell


def _window(grid: BevGrid, xy: np.ndarray, margin_m: float) -> tuple[slice, slice, BevGrid]:
    """The cells of ``grid`` within ``margin_m`` of the points' bounding box (at least 2 x 2)."""
    rows, cols = grid.shape
    lo = np.floor(grid.to_pixels(xy.min(axis=0) - margin_m)).astype(int)
    hi = np.ceil(grid.to_pixels(xy.max(axis=0) + margin_m)).astype(int)
    c0, r0 = np.clip(lo, 0, [cols - 2, rows - 2])
    c1, r1 = np.clip(hi, [c0 + 2, r0 + 2], [cols, rows])
    sub = BevGrid(grid.x_min + c0 * grid.cell, grid.x_min + c1 * grid.cell,
                  grid.y_min + r0 * grid.cell, grid.y_min + r1 * grid.cell, grid.cell)
    return slice(r0, r1), slice(c0, c1), sub


def _hinge_rows(violation: np.ndarray, d_violation: np.ndarray, weight: float,
                mix: np.ndarray) -> tuple[np.ndarray, Callable[[], np.ndarray]]:
    """Residuals sqrt(weight) relu(violation) of (P, n) violations at P positions, and (built only
    when asked for, as the solver asks less often) their Jacobian (P n, 2 K) from ``d_violation``
    (P, n, 2), the violations' gradients per position, and ``mix`` (P, K), how much each position
    moves with each waypoint."""
    scale = np.sqrt(weight)

    def jacobian() -> np.ndarray:
        per_position = scale * (violation > 0)[..., None] * d_violation                    # (P, n, 2)
        rows, cols = np.nonzero(mix)
        out = np.zeros((mix.shape[0], violation.shape[1], mix.shape[1], 2))
        out[rows, :, cols, :] = mix[rows, cols][:, None, None] * per_position[rows]
        return out.reshape(violation.size, -1)

    return scale * np.maximum(violation, 0.0).reshape(-1), jacobian


def _box_signed_distance(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance (positive outside) of points ``(..., 2)`` to boxes ``(..., 7)`` broadcast
    against them, and its gradient with respect to the points."""
    c, s = np.cos(boxes[..., 6]), np.sin(boxes[..., 6])
    rel = points - boxes[..., :2]
    local = np.stack([rel[..., 0] * c + rel[..., 1] * s, -rel[..., 0] * s + rel[..., 1] * c], axis=-1)
    excess = np.abs(local) - boxes[..., 3:5] / 2
    outside = np.maximum(excess, 0.0)
    norm = np.linalg.norm(outside, axis=-1)
    is_out = norm > 0
    # outside: along the vector from the nearest point; inside: out through the nearest side
    grad_local = np.where(is_out[..., None], outside / np.maximum(norm, 1e-12)[..., None],
                          np.eye(2)[np.argmax(excess, axis=-1)]) * np.sign(local + 1e-12)
    value = np.where(is_out, norm, excess.max(axis=-1))
    grad = np.stack([grad_local[..., 0] * c - grad_local[..., 1] * s, grad_local[..., 0] * s + grad_local[..., 1] * c],
                    axis=-1)
    return value, grad


@dataclass
class PlanRefiner:
    """Moves the waypoints off obstacles and onto the road, as little as the cost allows."""

    grid: BevGrid
    back_weight: float = 1.0       # per m^2 a waypoint moves back along the plan's heading
    ahead_weight: float = 4.0      # ... ahead: braking is cheaper than speeding past
    across_weight: float = 5.0     # ... across it: braking is cheaper than swerving
    smooth_weight: float = 5.0     # per m^2 of change in the plan's second differences
    crash_weight: float = 30.0
    road_weight: float = 30.0
    crash_gap_m: float = 0.3
    road_gap_m: float = 0.25
    moving_mps: float = 1.0
    min_score: float = 0.3
    search_m: float = 2.0          # obstacles and road edges this far from the plan are seen
    circle_offsets_m: np.ndarray = field(default_factory=lambda: np.array([-1.35, 0.0, 1.35]))
    circle_radius_m: float = 1.15
    max_evaluations: int = 8

    def refine(self, plan: np.ndarray, occupancy: np.ndarray, dets: Detections, drivable: np.ndarray | None) -> np.ndarray:
        headings = _headings(plan)
        forward = np.column_stack([np.cos(headings), np.sin(headings)])
        left = np.column_stack([-forward[:, 1], forward[:, 0]])
        reach = self.circle_radius_m + self.crash_gap_m
        near_at, near_boxes = self._moving_boxes(plan, dets, reach)
        fields = self._fields(plan, occupancy, dets, drivable)
        steady = self._steady_rows(forward, left)
        along_rows = steady[:STEPS] / np.sqrt(self.back_weight)  # unit rows: the displacement along the heading
        anchor = plan.reshape(-1).astype(np.float64)

        def obstacle_rows(w: np.ndarray) -> tuple[list, list]:  # of (residuals, Jacobian) pairs
            """Crash and road residuals with their Jacobians; the footprint turns with the plan,
            its turning left out of the Jacobian (a Gauss-Newton step of the positions alone).
            Crashes are checked at the waypoints and half way to each, so that no obstacle fits
            between two of them; the road, as the metric does, at the waypoints."""
            circles, probes = self._footprint_offsets(w)
            at = np.concatenate([w, HALF_WAY @ w])                                             # (2K, 2)
            centres = at[:, None, :] + np.concatenate([circles, circles])                      # (2K, 3, 2)
            crash, road = [], []
            if len(near_boxes):
                sd, g = _box_signed_distance(centres[near_at], near_boxes[:, None, :])          # (pairs, 3)
                crash.append((*_hinge_rows(reach - sd, -g, self.crash_weight, CRASH_MIX[near_at]),
                              np.repeat(near_at, 3)))
            if fields is not None:
                # channel 0: clearance from static obstacles at the circles; 1: depth inside the road at the probes
                points = np.concatenate([centres.reshape(-1, 2), (w[:, None, :] + probes).reshape(-1, 2)])
                sd, g = fields.at(points)
                n = centres.shape[0] * 3
                crash.append((*_hinge_rows((reach - sd[:n, 0]).reshape(2 * STEPS, 3), -g[:n, 0].reshape(2 * STEPS, 3, 2),
                                           self.crash_weight, CRASH_MIX), np.repeat(np.arange(2 * STEPS), 3)))
                road.append(_hinge_rows((self.road_gap_m - sd[n:, 1]).reshape(STEPS, 5), -g[n:, 1].reshape(STEPS, 5, 2),
                                        self.road_weight, np.eye(STEPS)))
            return crash, road

        def residuals(x: np.ndarray) -> tuple[np.ndarray, Callable[[], np.ndarray]]:
            change = x - anchor
            # moving ahead costs ahead_weight in all: back_weight is in the steady rows already
            ahead = np.sqrt(self.ahead_weight - self.back_weight) * along_rows * (along_rows @ change > 0)[:, None]
            crash, road = obstacle_rows(x.reshape(STEPS, 2))
            rows = [(steady @ change, lambda: steady), (ahead @ change, lambda: ahead)] + [c[:2] for c in crash] + road
            return np.concatenate([r for r, _ in rows]), lambda: np.concatenate([j() for _, j in rows])

        crash, road = obstacle_rows(plan)
        if not any(c[0].any() for c in crash + road):
            return plan
        refined = self._solve(residuals, anchor)
        colliding = self._colliding(crash, 0.0)
        # the soft cost leaves circles a little inside their gap: only deeper is a collision
        if len(colliding) and len(self._colliding(obstacle_rows(refined.reshape(STEPS, 2))[0], self.crash_gap_m)):
            # pushed from the plan the ego may end up straddling an obstacle, or past it (the cost is
            # blind to an obstacle until a circle touches it, so a solve from a braking start jumps
            # it too): the other candidate is the plan stopped at its last waypoint before the
            # first conflict, kept as it is. The one that collides less wins, the cheaper of two
            # that collide alike
            stopped = plan.copy()
            stopped[colliding[0]:] = plan[colliding[0] - 1] if colliding[0] else 0.0
            refined = min((refined, stopped.reshape(-1)), key=lambda x: (
                len(self._colliding(obstacle_rows(x.reshape(STEPS, 2))[0], self.crash_gap_m)),
                float((residuals(x)[0] ** 2).sum())))
        return refined.reshape(STEPS, 2)

    def _colliding(self, crash: list, depth_m: float) -> np.ndarray:
        """Waypoints at or on the way to which a circle is more than ``depth_m`` inside its gap."""
        limit = np.sqrt(self.crash_weight) * depth_m
        deep = [position[r > limit] for r, _, position in crash]
        return np.unique(np.concatenate(deep) % STEPS) if deep else np.zeros(0, np.int64)

    def _solve(self, residuals, start: np.ndarray) -> np.ndarray:
        last: dict[str, tuple] = {}

        def evaluated(x: np.ndarray) -> tuple[np.ndarray, Callable[[], np.ndarray]]:
            if "x" not in last or not np.array_equal(last["x"], x):
                last["x"], last["rj"] = x.copy(), residuals(x)
            return last["rj"]

        return least_squares(lambda x: evaluated(x)[0], start, jac=lambda x: evaluated(x)[1](), method="lm",
                             max_nfev=self.max_evaluations).x

    def _footprint_offsets(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """From each waypoint, heading along the plan: the centres of the circles covering the ego
        (K, 3, 2), and its centre and four corners (K, 5, 2), as the metric places the footprint."""
        headings = _headings(w)
        forward = np.column_stack([np.cos(headings), np.sin(headings)])
        left = np.column_stack([-forward[:, 1], forward[:, 0]])
        half_l, half_w = EGO_FOOTPRINT[0] / 2, EGO_FOOTPRINT[1] / 2
        corners = [a * half_l * forward + b * half_w * left for a, b in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        return self.circle_offsets_m[None, :, None] * forward[:, None, :], np.stack([np.zeros_like(forward)] + corners, axis=1)

    def _steady_rows(self, forward: np.ndarray, left: np.ndarray) -> np.ndarray:
        """The linear residuals' Jacobian: moving along the plan, across it, and bending it."""
        eye = np.eye(STEPS)
        along = np.sqrt(self.back_weight) * (eye[:, :, None] * forward[None, :, :]).reshape(STEPS, -1)
        across = np.sqrt(self.across_weight) * (eye[:, :, None] * left[None, :, :]).reshape(STEPS, -1)
        # bend j = w[j+1] - 2 w[j] + w[j-1]; the ego now, w[-1], is fixed and drops out of the change
        second = (np.eye(STEPS, k=1) - 2 * eye + np.eye(STEPS, k=-1))[:-1]
        bend = np.sqrt(self.smooth_weight) * np.kron(second, np.eye(2))
        return np.concatenate([along, across, bend])

    def _moving_boxes(self, plan: np.ndarray, dets: Detections, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """The moving agents near the plan, each moved to the time of a checked position (the
        waypoints, then the half-way points) it comes near: (pairs,) position and (pairs, 7) box.
        Agents behind the ego are left out: they follow it, and give way to it."""
        keep = (dets.scores >= self.min_score) & (np.hypot(*dets.velocities.T) >= self.moving_mps) \
            & (dets.boxes[:, 0] >= -EGO_FOOTPRINT[0] / 2)
        moving = dets.subset(keep)
        if len(moving) == 0:
            return np.zeros(0, np.int64), np.zeros((0, 7))
        later = np.stack([moving.moved(t).boxes for t in np.concatenate([TIMES_S, TIMES_S - STEP_S / 2])])  # (2K, A, 7)
        radius = np.hypot(later[..., 3], later[..., 4]) / 2
        gap = np.linalg.norm(later[..., :2] - (CRASH_MIX @ plan)[:, None, :], axis=-1) - radius
        position, agent = np.nonzero(gap <= reach + self.search_m + np.abs(self.circle_offsets_m).max())
        return position, later[position, agent]

    def _fields(self, plan: np.ndarray, occupancy: np.ndarray, dets: Detections,
                drivable: np.ndarray | None) -> _Fields | None:
        """Clearance from the occupied cells no moving agent explains (those are followed in time
        instead) and depth inside the drivable area, over the cells the refined plan can reach."""
        rows, cols, sub = _window(self.grid, plan, self.search_m + EGO_FOOTPRINT[0])
        occupied = occupancy[rows, cols] >= OCCUPIED
        moving = dets.subset(np.hypot(*dets.velocities.T) >= self.moving_mps)
        if len(moving) and occupied.any():
            widened = moving.boxes.copy()
            widened[:, 3:5] += 1.0
            occupied &= footprint_map(widened, np.ones(len(moving)), sub) == 0
        if not occupied.any() and drivable is None:
            return None
        clearance = -_signed_distance(occupied, sub.cell) if occupied.any() else np.full(occupied.shape, 1e3)
        depth = _signed_distance(drivable[rows, cols], sub.cell) if drivable is not None else np.full(occupied.shape, 1e3)
        return _Fields(np.stack([clearance, depth], axis=-1), sub)


@dataclass
class LearnedPlanner:
    """``plan`` takes what ``BaselinePlanner.plan`` takes, plus the fused agents and lanes."""

    hd_map: HDMap | None
    grid: BevGrid
    net: PlannerNet = field(default_factory=PlannerNet)
    refine: bool = True

    def __post_init__(self):
        self.net.eval()
        self.refiner = PlanRefiner(self.grid)
        self._routes = BaselinePlanner(self.hd_map, self.grid) if self.hd_map is not None else None

    @classmethod
    def load(cls, hd_map: HDMap | None, grid: BevGrid, directory: Path | None = None, refine: bool = True) -> "LearnedPlanner":
        net = PlannerNet()
        weights.load_into(GROUP, {"net": net}, directory)
        return cls(hd_map, grid, net, refine)

    def reference_path(self, T_now: np.ndarray, command: str) -> ReferencePath:
        """The route ``BaselinePlanner`` follows, in the vehicle frame from the ego on; straight on off the map."""
        route = self._routes.route(T_now, command) if self._routes is not None else None
        if route is None:
            return ReferencePath.through(np.array([[0.0, 0.0], [1.0, 0.0]]))
        local = transform_points(invert(T_now), route)
        return ReferencePath.through(np.concatenate([[[0.0, 0.0]], local[np.argmax(local[:, 0] > 0.0):]]))

    def inputs(self, history, history_us, command, occupancy, detections, lanes) -> tuple[ReferencePath, PlannerInputs]:
        path = self.reference_path(history[-1], command)
        return path, planner_inputs(path, ego_state(history, history_us), command, occupancy, self.grid,
                                    detections, lanes)

    def network_plan(self, path: ReferencePath, inputs: PlannerInputs) -> np.ndarray:
        with torch.inference_mode():
            along = self.net(**batch([inputs]))[0].numpy().astype(np.float64)
        return path.frame_at(along)[0]

    def plan(self, history: np.ndarray, history_us: np.ndarray, command: str, occupancy: np.ndarray,
             detections: Detections, lanes: MapElements) -> np.ndarray:
        """(10, 2) waypoints at 0.5 s steps in the vehicle frame now; ``history`` (K, 4, 4) world poses."""
        path, inputs = self.inputs(history, history_us, command, occupancy, detections, lanes)
        plan = self.network_plan(path, inputs)
        if not self.refine:
            return plan
        drivable = self.hd_map.rasterize(invert(history[-1]), self.grid)["drivable"] if self.hd_map is not None else None
        return self.refiner.refine(plan, occupancy, detections, drivable)
