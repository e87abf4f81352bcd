"""What the LiDAR rays meet besides the traffic: buildings and poles around the intersection, cars
parked along the kerbs, and the ground with its paint.

All of it is part of the scene (a function of the layout, and of (name, seed) for the parked cars),
so the labels' visibility and the point clouds come from the same world. Buildings and poles are
structures, never labelled; parked cars are agents like any other (static, labelled when seen;
how many per arm: ``SceneSpec.parked_per_arm``).
Reflectivities are in (0, 1]; the sensor model turns them into 0-255 intensities.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry import transform_points
from .layout import ARMS, IntersectionLayout
from .polyline import Polyline
from .traffic import STATIC, AgentSpec

ASPHALT, SIDEWALK, PAINT = 0.08, 0.2, 0.55
BUILDING, POLE = 0.25, 0.4
# per class, the middle of the agents' spread (each agent is scaled by 0.7-1.3 of it)
AGENT_REFLECTIVITY = {"car": 0.3, "bicycle": 0.3, "pedestrian": 0.2, "traffic_cone": 0.8}
PAINT_WIDTH = 0.15
DASH, DASH_PERIOD = 3.0, 9.0     # lane dividers: 3 m of paint every 9 m
ZEBRA, ZEBRA_PERIOD = 0.5, 1.0   # crosswalk stripes across the arm


@dataclass(frozen=True)
class Structures:
    """Static boxes ``(S, 7)`` in the world frame with their reflectivity ``(S,)``."""

    boxes: np.ndarray
    reflectivity: np.ndarray

    @staticmethod
    def joined(parts: list["Structures"]) -> "Structures":
        return Structures(np.concatenate([p.boxes for p in parts]), np.concatenate([p.reflectivity for p in parts]))


def structures(layout: IntersectionLayout, pole_xy: np.ndarray | None = None) -> Structures:
    """A building on each corner, set back behind the sidewalks (one behind the roadside unit's
    pole: the north-west corner's unless ``pole_xy``, a unit's world position, is on another, where
    the blocks turn round by quarter turns), and street-light poles at the corners and along the arms."""
    h = layout.road_half
    back = h + 5.0   # pedestrians reach road_half + 3 m at the crosswalks
    # local (x_min, x_max, y_min, y_max, height); the north-east one clear of the pole's view down the east arm
    blocks = [(back, 40.0, 19.0, 45.0, 15.0), (back, 45.0, -40.0, -back, 10.0),
              (-40.0, -back, -45.0, -back, 18.0), (-45.0, -25.0, 25.0, 45.0, 12.0)]
    boxes = [((x0 + x1) / 2, (y0 + y1) / 2, z / 2, x1 - x0, y1 - y0, z, 0.0) for x0, x1, y0, y1, z in blocks]
    refl = [BUILDING] * len(boxes)
    pole = 0.3
    spots = [(sx * (h + 2.5), sy * (layout.crosswalk_far + 2.0)) for sx in (-1, 1) for sy in (-1, 1)]
    for arm in ARMS:  # on the outbound side (right, facing outward), clear of the parked cars
        u = np.array(ARMS[arm])
        n = np.array([-u[1], u[0]])
        spots += [tuple(r * u - (h + 2.5) * n) for r in (40.0, 70.0, 100.0)]
    boxes += [(x, y, 3.5, pole, pole, 7.0, 0.0) for x, y in spots]
    refl += [POLE] * len(spots)
    local = np.array(boxes)
    turn = 0.0 if pole_xy is None else _quarter_turns_to(layout, pole_xy) * np.pi / 2
    c, s = np.cos(turn), np.sin(turn)
    world = local.copy()
    world[:, :2] = layout.to_world(local[:, :2] @ np.array([[c, s], [-s, c]]))
    world[:, 2] += layout.origin[2]
    world[:, 6] += layout.rotation + turn
    return Structures(world, np.array(refl))


def _quarter_turns_to(layout: IntersectionLayout, pole_xy: np.ndarray) -> int:
    """The quarter turns about the junction that take its north-west corner to the pole's."""
    x, y = transform_points(np.linalg.inv(layout.T_local_world), np.asarray(pole_xy, float).reshape(1, 2))[0]
    return {(-1, 1): 0, (-1, -1): 1, (1, -1): 2, (1, 1): 3}[(1 if x >= 0 else -1, 1 if y >= 0 else -1)]


def parked_cars(rng: np.random.Generator, layout: IntersectionLayout, per_arm: tuple[int, int]) -> list[AgentSpec]:
    """``per_arm`` (lowest, highest) cars parked along the inbound kerb of each arm, away from the
    crosswalks and clear of the lanes, the cones and the poles."""
    cars = []
    for arm in ARMS:
        for r in sorted(rng.uniform(32.0, 100.0, int(rng.integers(per_arm[0], per_arm[1] + 1)))):
            length, width, height = (float(v * np.clip(1 + 0.05 * rng.standard_normal(), 0.85, 1.15))
                                     for v in (4.5, 1.85, 1.5))
            lateral = layout.road_half + 0.4 + width / 2
            a = layout.local_point(arm, r + 0.5, lateral)   # facing the junction, as the inbound traffic
            b = layout.local_point(arm, r, lateral)
            cars.append(AgentSpec("Car", STATIC, (length, width, height), Polyline(np.stack([a, b])), 0.0, 0.0))
    # the same arm's cars keep apart
    keep = []
    for car in cars:
        xy = car.path.pose(0.0)[0]
        if all(np.linalg.norm(xy - k.path.pose(0.0)[0]) > 7.0 for k in keep):
            keep.append(car)
    return keep


class GroundPaint:
    """The ground's reflectivity: asphalt on the road, paler sidewalks, and paint (lane lines,
    dashed dividers, zebra crosswalks) brighter than both; of several junctions, each point's
    nearest one's."""

    def __init__(self, junctions: tuple[IntersectionLayout, ...]):
        self.junctions = junctions
        self.T_world_locals = [np.linalg.inv(j.T_local_world) for j in junctions]

    def reflectivity(self, xy_world: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy_world, dtype=np.float64)
        locals_ = [transform_points(T, xy) for T in self.T_world_locals]
        nearest = np.argmin([np.abs(local).max(axis=1) for local in locals_], axis=0)
        out = np.zeros(len(xy))
        for k, (junction, local) in enumerate(zip(self.junctions, locals_)):
            mine = nearest == k
            out[mine] = self._of(junction, local[mine])
        return out

    @staticmethod
    def _of(lay: IntersectionLayout, local: np.ndarray) -> np.ndarray:
        ax, ay = np.abs(local[:, 0]), np.abs(local[:, 1])
        along = np.maximum(ax, ay)                       # out along the nearest arm
        lateral = np.where(ay >= ax, local[:, 0], local[:, 1])  # across it
        off = np.abs(lateral)
        road = np.minimum(ax, ay) <= lay.road_half
        out = np.where(road, ASPHALT, SIDEWALK)
        on_arm = road & (along > lay.crosswalk_far + 0.5)
        half = PAINT_WIDTH / 2
        lines = ((off < 0.1 + half) & (off > 0.1 - half)) | (np.abs(off - (lay.road_half - 0.2)) < half)
        dashed = np.zeros_like(off, bool)
        for k in range(1, lay.lanes_per_direction):
            dashed |= np.abs(off - k * lay.lane_width) < half
        dashed &= (along % DASH_PERIOD) < DASH
        crosswalk = ((along >= lay.crosswalk_near) & (along <= lay.crosswalk_far) & (off <= lay.road_half)
                     & ((lateral % ZEBRA_PERIOD) < ZEBRA))
        return np.where((on_arm & (lines | dashed)) | crosswalk, PAINT, out)
