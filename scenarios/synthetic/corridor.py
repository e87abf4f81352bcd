"""Scenes with several roadside units and connected vehicles: a corridor of two intersections.

``corridor``: two four-arm intersections 120 m apart along one road (A, then B to its east),
each with a roadside unit on a pole that looks along the road towards the other, so that their
coverage overlaps between them; four connected vehicles drive their own routes through both,
among each intersection's own traffic. Every connected vehicle is an agent the others and the
units see; each is written as its own vehicle sequence, each unit as its own infrastructure
sequence (``writer.write_scene``).
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from ..geometry import yaw_transform
from ..maps import HDMap, Lane
from .layout import IntersectionLayout
from .polyline import Polyline
from .scenes import EGO_SIZE, INFRA_SENSOR, Scene, SceneSpec, _Placer, random_traffic, scene_rng
from .traffic import VEHICLE, AgentSpec, simulate

SPACING_M = 120.0   # between the two junction centres; each arm is half of it, so the two meet


@dataclass(frozen=True)
class CorridorRoute:
    """A connected vehicle's route: a route through A, then one through B (or the reverse)."""

    first: tuple[str, str, int, str]    # intersection ("A" or "B"), arm, lane, manoeuvre
    then: tuple[str, str, int, str] | None
    s0: float                           # start, metres along the route
    speed: float


@dataclass(frozen=True)
class CorridorSpec(SceneSpec):
    routes: tuple[CorridorRoute, ...] = ()
    # each unit: intersection, pole (x, y) in its local frame, yaw there
    units: tuple[tuple[str, tuple[float, float], float], ...] = ()


@dataclass(frozen=True)
class CorridorLayout:
    """Two intersections on one east-west road (in A's frame), arms of half the spacing."""

    a: IntersectionLayout = field(default_factory=lambda: IntersectionLayout(arm_length=SPACING_M / 2))

    @cached_property
    def b(self) -> IntersectionLayout:
        x, y, z = self.a.origin
        c, s = np.cos(self.a.rotation), np.sin(self.a.rotation)
        return IntersectionLayout(arm_length=SPACING_M / 2, origin=(x + SPACING_M * c, y + SPACING_M * s, z),
                                  rotation=self.a.rotation)

    @property
    def origin(self) -> tuple[float, float, float]:
        return self.a.origin

    @property
    def junctions(self) -> tuple[IntersectionLayout, ...]:
        return (self.a, self.b)

    def at(self, name: str) -> IntersectionLayout:
        return {"A": self.a, "B": self.b}[name]

    @cached_property
    def hd_map(self) -> HDMap:
        """Both intersections' maps in one, element ids prefixed by the intersection's name."""
        def lane(name: str, lane: Lane) -> Lane:
            return replace(lane, id=f"{name}_{lane.id}", predecessors=tuple(f"{name}_{p}" for p in lane.predecessors),
                           successors=tuple(f"{name}_{p}" for p in lane.successors))

        maps = {name: self.at(name).hd_map for name in ("A", "B")}

        def areas(layer: str) -> dict:
            return {f"{n}_{k}": replace(e, id=f"{n}_{e.id}")
                    for n, m in maps.items() for k, e in getattr(m, layer).items()}
        return HDMap({f"{n}_{k}": lane(n, e) for n, m in maps.items() for k, e in m.lanes.items()},
                     areas("crosswalks"), areas("junctions"))


CORRIDOR_SCENES = {
    "corridor": CorridorSpec(
        ("W", 0, "straight"), ego_start=40.0, vehicles=(6, 10), large_vehicles=(1, 2), pedestrians=(2, 4),
        cyclists=(1, 3), cones=(0, 2),
        routes=(CorridorRoute(("A", "W", 0, "straight"), ("B", "W", 0, "straight"), 20.0, 8.5),   # veh-0 eastbound
                CorridorRoute(("B", "E", 1, "straight"), ("A", "E", 1, "straight"), 20.0, 8.5),   # veh-1 westbound
                CorridorRoute(("A", "S", 1, "right"), ("B", "W", 1, "straight"), 15.0, 8.0),      # veh-2 turns onto it
                CorridorRoute(("A", "W", 0, "straight"), ("B", "W", 0, "left"), 50.0, 9.0)),      # veh-3 turns off at B
        # rsu-0 on A's north-west corner looking east along the road, rsu-1 on B's south-east corner looking west
        units=(("A", (-20.0, 20.0), -0.35), ("B", (20.0, -20.0), np.pi - 0.35))),
}


def _route(layout: CorridorLayout, route: CorridorRoute) -> Polyline:
    first = layout.at(route.first[0]).route(*route.first[1:])
    return first if route.then is None else first.then(layout.at(route.then[0]).route(*route.then[1:]))


def build_corridor(name: str, seed: int, first_s: float | None = None) -> Scene:
    """Corridor scene ``name`` with ``seed``: its connected vehicles are agents 0 to 3, in order."""
    spec = CORRIDOR_SCENES[name]
    rng = scene_rng(name, seed, "traffic")
    layout = CorridorLayout()
    agents = [AgentSpec("Car", VEHICLE, EGO_SIZE, _route(layout, r), r.s0, r.speed, is_ego=k == 0)
              for k, r in enumerate(spec.routes)]
    placer = _Placer(layout.a, spec)
    for agent in agents:
        placer.add(agent)
    for junction in (layout.a, layout.b):  # each intersection's own traffic
        agents += random_traffic(rng, junction, spec, placer)
    trajectories = simulate(agents, (spec.duration if first_s is None else first_s) + 0.5)
    units = tuple(layout.at(where).T_local_world @ yaw_transform(*pole, INFRA_SENSOR.height, yaw)
                  for where, pole, yaw in spec.units)
    return Scene(name, seed, spec, layout, agents, trajectories, units[0], rsu_poses=units,
                 connected_agents=tuple(range(len(spec.routes))))
