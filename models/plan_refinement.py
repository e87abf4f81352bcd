"""The refinement of a plan's waypoints against the fused occupancy, the fused agents' motion and
the drivable area (``PlanRefiner``; nothing in it is learned). It minimises, by
Levenberg-Marquardt on the residuals with their analytic Jacobian (``scipy.optimize.least_squares``),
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
from typing import Callable

import cv2
import numpy as np
from scipy.optimize import least_squares

from scenarios.geometry import BevGrid

from .detections import Detections
from .fusion import EGO_FOOTPRINT
from .occupancy import footprint_map
from .planner import OCCUPIED, STEP_S, STEPS, TIMES_S

# the points half way from each waypoint's predecessor (the ego now, for the first) to it
HALF_WAY = 0.5 * (np.eye(STEPS) + np.eye(STEPS, k=-1))
CRASH_MIX = np.concatenate([np.eye(STEPS), HALF_WAY])   # crash-checked positions per waypoint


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

    def refine(self, plan: np.ndarray, occupancy: np.ndarray, dets: Detections,
               drivable: np.ndarray | None) -> np.ndarray:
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
                crash.append((*_hinge_rows((reach - sd[:n, 0]).reshape(2 * STEPS, 3),
                                           -g[:n, 0].reshape(2 * STEPS, 3, 2),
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
        return (self.circle_offsets_m[None, :, None] * forward[:, None, :],
                np.stack([np.zeros_like(forward)] + corners, axis=1))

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
        depth = (_signed_distance(drivable[rows, cols], sub.cell) if drivable is not None
                 else np.full(occupied.shape, 1e3))
        return _Fields(np.stack([clearance, depth], axis=-1), sub)
