"""The baseline planner: follow the mapped route the driving command picks, at the ego's
current speed, and stop short of the first occupied cell on the way.

Inputs are only what planning may read: the ego's past poses, the command, the map and the
fused occupancy. Output: 10 waypoints at 0.5 s steps, (x, y) in the vehicle frame now.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenarios.geometry import BevGrid, invert, transform_points, wrap_angle
from scenarios.maps import HDMap

from .fusion import EGO_FOOTPRINT
from .mapping import resample

STEPS, STEP_S = 10, 0.5
TIMES_S = STEP_S * np.arange(1, STEPS + 1)   # the waypoints' times ahead of now
HISTORY_FRAMES = 6  # the past poses a planner reads the ego's speed from (0.5 s at 10 Hz)
CORRIDOR_HALF_WIDTH = 1.2
OCCUPIED = 0.5
STOP_GAP_M = 2.0
TURN = {"left": "LEFT", "right": "RIGHT", "straight": "NONE"}


@dataclass
class BaselinePlanner:
    hd_map: HDMap
    grid: BevGrid
    horizon_m: float = 80.0

    def route(self, T_veh_world: np.ndarray, command: str) -> np.ndarray | None:
        """World polyline of the lanes ahead, from the lane the ego is on."""
        xy, heading = T_veh_world[:2, 3], np.arctan2(T_veh_world[1, 0], T_veh_world[0, 0])
        best, best_cost = None, np.inf
        for lane in self.hd_map.lanes.values():
            line = (lane.centerline if lane.centerline is not None
                    else 0.5 * (resample(lane.left_boundary) + resample(lane.right_boundary)))
            d = np.linalg.norm(line - xy, axis=1)
            k = int(np.argmin(d))
            seg = line[min(k + 1, len(line) - 1)] - line[max(k - 1, 0)]
            turn = abs(wrap_angle(np.arctan2(seg[1], seg[0]) - heading))
            if d[k] < 3.0 and turn < np.pi / 4 and d[k] + 2 * turn < best_cost:
                best, best_cost = (lane, k), d[k] + 2 * turn
        if best is None:
            return None
        lane, k = best
        pieces = [(lane.centerline if lane.centerline is not None else resample(lane.left_boundary))[k:]]
        length = 0.0
        while lane.successors and length < self.horizon_m:
            options = [self.hd_map.lanes[s] for s in lane.successors if s in self.hd_map.lanes]
            if not options:
                break
            lane = next((o for o in options if o.turn_direction == TURN[command]), options[0])
            line = lane.centerline if lane.centerline is not None else resample(lane.left_boundary)
            pieces.append(line)
            length += float(np.linalg.norm(np.diff(line, axis=0), axis=1).sum())
        return np.concatenate(pieces)

    def plan(self, history: np.ndarray, history_us: np.ndarray, command: str, occupancy: np.ndarray) -> np.ndarray:
        """``history`` (K, 4, 4) past LiDAR world poses ending with the current one."""
        T_now = history[-1]
        speed = 0.0
        if len(history) > 1:
            dt = (history_us[-1] - history_us[0]) / 1e6
            speed = float(np.linalg.norm(history[-1][:2, 3] - history[0][:2, 3]) / max(dt, 1e-3))
        route = self.route(T_now, command)
        t = STEP_S * np.arange(1, STEPS + 1)
        if route is None:  # off the map: keep going straight
            return np.column_stack([speed * t, np.zeros(STEPS)])
        local = transform_points(invert(T_now), route)
        local = local[np.argmax(local[:, 0] > 0.0):]  # from the ego onwards
        local = np.concatenate([[[0.0, 0.0]], local])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(local, axis=0), axis=1))])
        stop = self._first_blocked(local, s, occupancy)
        travel = np.minimum(speed * t, max(stop - EGO_FOOTPRINT[0] / 2 - STOP_GAP_M, 0.0))
        return np.column_stack([np.interp(travel, s, local[:, 0]), np.interp(travel, s, local[:, 1])])

    def _first_blocked(self, path: np.ndarray, s: np.ndarray, occupancy: np.ndarray) -> float:
        """Arc length of the first occupied cell in the corridor along ``path`` (inf if none)."""
        probe_s = np.arange(EGO_FOOTPRINT[0] / 2, min(s[-1], 60.0), 0.5)
        if len(probe_s) == 0:
            return np.inf
        centre = np.column_stack([np.interp(probe_s, s, path[:, 0]), np.interp(probe_s, s, path[:, 1])])
        tangent = np.gradient(centre, axis=0)
        normal = (np.column_stack([-tangent[:, 1], tangent[:, 0]])
                  / np.maximum(np.linalg.norm(tangent, axis=1), 1e-9)[:, None])
        offsets = np.linspace(-CORRIDOR_HALF_WIDTH, CORRIDOR_HALF_WIDTH, 5)
        probes = centre[:, None, :] + offsets[None, :, None] * normal[:, None, :]
        pix = np.floor(self.grid.to_pixels(probes)).astype(int)
        rows, cols = self.grid.shape
        inside = (pix[..., 0] >= 0) & (pix[..., 0] < cols) & (pix[..., 1] >= 0) & (pix[..., 1] < rows)
        values = np.zeros(inside.shape)
        values[inside] = occupancy[pix[..., 1][inside], pix[..., 0][inside]]
        blocked = (values >= OCCUPIED).any(axis=1)
        return float(probe_s[np.argmax(blocked)]) if blocked.any() else np.inf
