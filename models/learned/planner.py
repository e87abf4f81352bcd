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

The plan is then refined against obstacles and the road (``models.plan_refinement``).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from scenarios.classes import CLASSES
from scenarios.ego import COMMANDS
from scenarios.geometry import BevGrid, invert, transform_points
from scenarios.maps import HDMap

from ..detections import Detections
from ..mapping import LANE, MapElements
from ..plan_refinement import PlanRefiner
from ..planner import OCCUPIED, TIMES_S, BaselinePlanner
from . import weights
from .nets import NUMPY, Params, mlp

GROUP = "planner"
PATH_STEP_M, PATH_SAMPLES = 1.0, 81          # the reference path: 80 m from the ego, a point a metre
CURVE_AT_M = np.arange(5.0, 55.0, 5.0)       # where the path's heading is read (bends ahead)
OFFSET_AT_M = np.array([10.0, 20.0, 30.0, 40.0])
CORRIDOR_AHEAD_M = np.arange(1.0, 41.0)
CORRIDOR_ACROSS_M = np.array([-2.5, -1.25, 0.0, 1.25, 2.5])
MAX_AGENTS, MAX_ELEMENTS = 32, 32
SCENE_AHEAD_M, SCENE_BEHIND_M, SCENE_ACROSS_M = 70.0, 10.0, 25.0
ELEMENT_POINTS = (0, 5, 10, 15, 19)
S_SCALE, D_SCALE, V_SCALE, SIZE_SCALE = 40.0, 10.0, 10.0, 5.0
EGO_FEATURES = 3 + len(COMMANDS) + len(CURVE_AT_M) + len(OFFSET_AT_M) + len(CORRIDOR_ACROSS_M)
AGENT_FEATURES = 12 + len(CLASSES) + 1
ELEMENT_FEATURES = 2 + 2 * len(ELEMENT_POINTS) + 2
CORRIDOR_FEATURES = len(CORRIDOR_AHEAD_M) * len(CORRIDOR_ACROSS_M)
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
    rows = np.column_stack([lanes.classes == LANE, lanes.classes != LANE,
                            s[:, picked] / S_SCALE, d[:, picked] / D_SCALE,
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


INPUTS = ("ego", "agents", "agent_mask", "elements", "element_mask", "corridor", "speed")
# linear layers of each set encoder and of the head (``trainable.PlannerNet`` holds their sizes)
AGENT_LAYERS, ELEMENT_LAYERS, CORRIDOR_LAYERS, HEAD_LAYERS = 2, 2, 1, 3


def _pooled(ops, p, rows, mask, layers: int):
    """Max over the set's rows; an empty set pools to zeros."""
    encoded = ops.relu(mlp(ops, p, rows, layers, ops.relu))
    return ops.max_over(encoded * mask[..., None], 1)


def plan_along(ops, p, ego, agents, agent_mask, elements, element_mask, corridor, speed):
    """The forward pass (``nets``): batched inputs -> (B, STEPS) arc lengths along the reference path."""
    scene = ops.cat([ego, _pooled(ops, p.agents, agents, agent_mask, AGENT_LAYERS),
                     _pooled(ops, p.elements, elements, element_mask, ELEMENT_LAYERS),
                     ops.relu(mlp(ops, p.corridor, corridor, CORRIDOR_LAYERS, ops.relu))])
    along = speed[:, None] * ops.array(TIMES_S) + ALONG_SCALE_M * mlp(ops, p.head, scene, HEAD_LAYERS, ops.relu)
    # the ego never backs up: each waypoint at least as far along as the one before
    return ops.cummax(ops.relu(along), 1)


def batch(inputs: list[PlannerInputs]) -> dict[str, np.ndarray]:
    return {name: np.stack([getattr(i, name) for i in inputs]).astype(np.float32) for name in INPUTS}


def _probes(p: dict[str, Params]) -> list[weights.Probe]:
    zeros = {"ego": (EGO_FEATURES,), "agents": (MAX_AGENTS, AGENT_FEATURES), "agent_mask": (MAX_AGENTS,),
             "elements": (MAX_ELEMENTS, ELEMENT_FEATURES), "element_mask": (MAX_ELEMENTS,),
             "corridor": (CORRIDOR_FEATURES,), "speed": ()}
    inputs = {name: np.zeros((1, *shape), np.float32) for name, shape in zeros.items()}
    return [("net", lambda: plan_along(NUMPY, p["net"], **inputs), len(TIMES_S))]


@dataclass
class LearnedPlanner:
    """``plan`` takes what ``BaselinePlanner.plan`` takes, plus the fused agents and lanes."""

    hd_map: HDMap | None
    grid: BevGrid
    net: Params | None = None    # None: only the inputs and the reference path, never a plan
    refine: bool = True

    def __post_init__(self):
        self.refiner = PlanRefiner(self.grid)
        self._routes = BaselinePlanner(self.hd_map, self.grid) if self.hd_map is not None else None

    @classmethod
    def load(cls, hd_map: HDMap | None, grid: BevGrid, directory: Path | None = None,
             refine: bool = True) -> "LearnedPlanner":
        return cls(hd_map, grid, weights.read_params(GROUP, ["net"], _probes, directory)[0]["net"], refine)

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
        if self.net is None:
            raise ValueError("this LearnedPlanner has no network: LearnedPlanner.load gives it the shipped one")
        along = plan_along(NUMPY, self.net, **batch([inputs]))[0].astype(np.float64)
        return path.frame_at(along)[0]

    def plan(self, history: np.ndarray, history_us: np.ndarray, command: str, occupancy: np.ndarray,
             detections: Detections, lanes: MapElements) -> np.ndarray:
        """(10, 2) waypoints at 0.5 s steps in the vehicle frame now; ``history`` (K, 4, 4) world poses."""
        path, inputs = self.inputs(history, history_us, command, occupancy, detections, lanes)
        plan = self.network_plan(path, inputs)
        if not self.refine:
            return plan
        drivable = (self.hd_map.rasterize(invert(history[-1]), self.grid)["drivable"]
                    if self.hd_map is not None else None)
        return self.refiner.refine(plan, occupancy, detections, drivable)
