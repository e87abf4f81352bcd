"""A four-arm signal-free intersection: lanes, crosswalks, junction, and the routes through it.

Built in a local frame (x east, y north, origin at the junction centre) and
placed in the world by ``T_local_world``; right-hand traffic, two lanes each way.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..geometry import transform_points, yaw_transform
from ..maps import Area, HDMap, Lane
from .polyline import Polyline, bezier

ARMS = {"S": (0.0, -1.0), "E": (1.0, 0.0), "N": (0.0, 1.0), "W": (-1.0, 0.0)}  # outward unit vectors


def _rot90(v: np.ndarray) -> np.ndarray:
    return np.array([-v[1], v[0]])


@dataclass(frozen=True)
class IntersectionLayout:
    lane_width: float = 3.5
    lanes_per_direction: int = 2
    arm_length: float = 120.0
    junction_half: float = 16.0  # connectors run inside |x|, |y| <= this
    crosswalk_near: float = 17.0
    crosswalk_far: float = 21.0
    # world placement, in the range of the real data set's world coordinates
    origin: tuple[float, float, float] = (2636.19, 1745.02, 21.44)
    rotation: float = 0.35
    T_local_world: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        object.__setattr__(self, "T_local_world", yaw_transform(*self.origin, self.rotation))

    @property
    def road_half(self) -> float:
        return self.lane_width * self.lanes_per_direction

    def lateral(self, k: int) -> float:
        return self.lane_width * (k + 0.5)

    @property
    def junctions(self) -> tuple["IntersectionLayout", ...]:
        return (self,)

    def to_world(self, xy: np.ndarray) -> np.ndarray:
        return transform_points(self.T_local_world, np.asarray(xy, dtype=np.float64))

    # --- lanes (local frame) ---------------------------------------------------
    def inbound(self, arm: str, k: int) -> np.ndarray:
        u = np.array(ARMS[arm])
        r = np.linspace(self.arm_length, self.junction_half, 60)[:, None]
        return r * u + self.lateral(k) * _rot90(u)

    def outbound(self, arm: str, k: int) -> np.ndarray:
        u = np.array(ARMS[arm])
        r = np.linspace(self.junction_half, self.arm_length, 60)[:, None]
        return r * u - self.lateral(k) * _rot90(u)

    @staticmethod
    def exit_arm(arm: str, maneuver: str) -> str:
        heading = -np.array(ARMS[arm])
        target = {"straight": heading, "left": _rot90(heading), "right": -_rot90(heading)}[maneuver]
        return next(a for a, u in ARMS.items() if np.allclose(u, target))

    def connector(self, arm: str, k: int, maneuver: str) -> np.ndarray:
        start, end = self.inbound(arm, k)[-1], self.outbound(self.exit_arm(arm, maneuver), k)[0]
        d0 = -np.array(ARMS[arm])
        d3 = np.array(ARMS[self.exit_arm(arm, maneuver)])
        if maneuver == "straight":
            return np.linspace(start, end, 40)
        return bezier(start, d0, end, d3)

    def maneuvers(self, k: int) -> tuple[str, ...]:
        """Left turns from the inner lane, right turns from the outer, straight from both."""
        out = ["straight"]
        if k == 0:
            out.append("left")
        if k == self.lanes_per_direction - 1:
            out.append("right")
        return tuple(out)

    # --- routes and walks (world frame) ------------------------------------------
    def route(self, arm: str, k: int, maneuver: str) -> Polyline:
        if maneuver not in self.maneuvers(k):
            raise ValueError(f"no {maneuver} from lane {k} of arm {arm}")
        local = np.concatenate([self.inbound(arm, k), self.connector(arm, k, maneuver),
                                self.outbound(self.exit_arm(arm, maneuver), k)])
        return Polyline(self.to_world(local))

    def all_routes(self) -> list[tuple[str, int, str]]:
        return [(a, k, m) for a in ARMS for k in range(self.lanes_per_direction) for m in self.maneuvers(k)]

    def crosswalk_walk(self, arm: str, leftward: bool, offset: float = 0.0, kerb_extra: float = 3.0) -> Polyline:
        """A pedestrian path across an arm's crosswalk, kerb to kerb, ``offset`` metres off its middle."""
        u = np.array(ARMS[arm])
        mid = (0.5 * (self.crosswalk_near + self.crosswalk_far) + offset) * u
        n = _rot90(u) * (self.road_half + kerb_extra)
        a, b = (mid - n, mid + n) if leftward else (mid + n, mid - n)
        return Polyline(self.to_world(np.linspace(a, b, 20)))

    def local_point(self, arm: str, r: float, lateral: float) -> np.ndarray:
        """A world point ``r`` metres out along an arm, ``lateral`` to its left (facing outward)."""
        u = np.array(ARMS[arm])
        return self.to_world(r * u + lateral * _rot90(u))

    # --- the map -------------------------------------------------------------------
    @cached_property
    def hd_map(self) -> HDMap:
        lanes: dict[str, Lane] = {}
        half = self.lane_width / 2.0

        def add(lane_id: str, centre_local: np.ndarray, turn: str, junction: bool, pred=(), succ=()):
            centre = Polyline(self.to_world(centre_local))
            lanes[lane_id] = Lane(lane_id, "CITY_DRIVING", centre.offset(half), centre.offset(-half),
                                  centre.points, turn, junction, tuple(pred), tuple(succ))

        for arm in ARMS:
            for k in range(self.lanes_per_direction):
                conns = [f"{arm}{k}_{m}" for m in self.maneuvers(k)]
                add(f"{arm}_in_{k}", self.inbound(arm, k), "NONE", False, succ=conns)
                feeding = [f"{a}{k}_{m}" for a in ARMS for m in self.maneuvers(k) if self.exit_arm(a, m) == arm]
                add(f"{arm}_out_{k}", self.outbound(arm, k), "NONE", False, pred=feeding)
                for m in self.maneuvers(k):
                    add(f"{arm}{k}_{m}", self.connector(arm, k, m), m.upper() if m != "straight" else "NONE", True,
                        pred=[f"{arm}_in_{k}"], succ=[f"{self.exit_arm(arm, m)}_out_{k}"])
        crosswalks = {}
        for arm, u in ARMS.items():
            u = np.array(u)
            n = _rot90(u) * (self.road_half + 1.0)
            near, far = self.crosswalk_near * u, self.crosswalk_far * u
            crosswalks[f"crosswalk_{arm}"] = Area(f"crosswalk_{arm}",
                                                  self.to_world(np.array([near - n, far - n, far + n, near + n])))
        j, h = self.junction_half, self.road_half
        octagon = np.array([[j, -h], [j, h], [h, j], [-h, j], [-j, h], [-j, -h], [-h, -j], [h, -j]])
        return HDMap(lanes, crosswalks, {"junction_0": Area("junction_0", self.to_world(octagon))})
