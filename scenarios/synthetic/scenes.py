"""The built-in scenes: an ego route through the intersection, scripted actors, random traffic.

A scene is a pure function of (name, seed): every random draw comes from one
``numpy`` generator seeded with both.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np

from ..geometry import yaw_transform
from .layout import ARMS, IntersectionLayout
from .polyline import Polyline
from .sensors import SensorSpec
from .traffic import PEDESTRIAN, STATIC, VEHICLE, AgentSpec, Trajectories, simulate
from .world import parked_cars

EGO_SIZE = (4.084, 1.85, 1.6)  # the planning footprint of the brief
VEHICLE_SENSOR = SensorSpec(height=1.95, fov=2 * np.pi, default_range=80.0,
                            ranges={"car": 80.0, "bicycle": 60.0, "pedestrian": 50.0, "traffic_cone": 40.0})
INFRA_SENSOR = SensorSpec(height=6.5, fov=np.deg2rad(100.0), default_range=120.0,
                          ranges={"car": 120.0, "bicycle": 100.0, "pedestrian": 80.0, "traffic_cone": 60.0})
INFRA_POLE_LOCAL = (-20.0, 20.0)   # north-west corner, looking south-east into the junction
INFRA_YAW_LOCAL = -np.pi / 4

# type -> (l, w, h) mean, relative spread
VEHICLE_TYPES = {"Car": ((4.5, 1.85, 1.55), 0.06), "Van": ((5.0, 2.0, 2.1), 0.05),
                 "Truck": ((8.5, 2.5, 3.3), 0.10), "Bus": ((11.5, 2.6, 3.2), 0.05)}
VEHICLE_MIX = {"Car": 0.70, "Van": 0.12, "Truck": 0.08, "Bus": 0.10}
BICYCLE_TYPES = {"Cyclist": ((1.8, 0.6, 1.65), 0.05), "Motorcyclist": ((2.0, 0.8, 1.6), 0.05),
                 "Tricyclist": ((2.8, 1.2, 1.7), 0.05)}
PEDESTRIAN_SIZE = ((0.6, 0.6, 1.7), 0.08)
CONE_SIZE = ((0.4, 0.4, 0.7), 0.02)


@dataclass(frozen=True)
class SceneSpec:
    ego_route: tuple[str, int, str]     # arm, lane, manoeuvre
    ego_start: float                    # metres from the junction centre
    ego_speed: float = 8.5
    duration: float = 18.0
    vehicles: tuple[int, int] = (14, 26)
    large_vehicles: tuple[int, int] = (1, 3)   # trucks and buses on top: the occluders
    pedestrians: tuple[int, int] = (3, 8)
    cyclists: tuple[int, int] = (2, 6)
    cones: tuple[int, int] = (0, 4)
    occluded_crossing: bool = False
    # cars parked along each arm's kerb (labelled, static), (lowest, highest) per arm: a few per arm,
    # so that the learned modules train on static cars too (QueryFlowNet, trained on scenes without
    # them, moved them: 0.65 -> 0.80 m at 0.5 s)
    parked_per_arm: tuple[int, int] = (1, 3)
    pose_error: float = 0.5             # amplitude of the ego localisation error, metres


BUILTIN_SCENES = {
    "straight": SceneSpec(("S", 0, "straight"), ego_start=75.0),
    "left-turn": SceneSpec(("S", 0, "left"), ego_start=55.0),
    "right-turn": SceneSpec(("S", 1, "right"), ego_start=55.0),
    "occluded-crossing": SceneSpec(("S", 0, "straight"), ego_start=75.0, vehicles=(12, 22),
                                   occluded_crossing=True),
}
DEFAULT_SCENE = "occluded-crossing"
# the agent index of occluded-crossing's hidden pedestrian: after the ego and the bus (_occluded_crossing)
HIDDEN_PEDESTRIAN = 2


# the ego's sensor rig: novatel (IMU) above the box centre, LiDAR on the roof
NOVATEL_HEIGHT = 0.9
LIDAR_TO_NOVATEL = yaw_transform(0.3, 0.0, 1.05, np.deg2rad(0.5))


@dataclass
class Scene:
    name: str
    seed: int
    spec: SceneSpec
    layout: IntersectionLayout
    agents: list[AgentSpec]             # agents[0] is the ego
    trajectories: Trajectories
    T_inf_world: np.ndarray
    rsu_poses: tuple[np.ndarray, ...] = ()   # several roadside units: each one's pose (the first T_inf_world)
    connected_agents: tuple[int, ...] = ()   # several connected vehicles: their agent indices (the first 0)

    @property
    def ego(self) -> AgentSpec:
        return self.agents[0]

    @property
    def units(self) -> tuple[np.ndarray, ...]:
        """Every roadside unit's T_inf_world, in unit order."""
        return self.rsu_poses or (self.T_inf_world,)

    @property
    def connected(self) -> tuple[int, ...]:
        """The agents that are connected vehicles, each a vehicle sequence, in vehicle order."""
        return self.connected_agents or (0,)


def scene_rng(name: str, seed: int, stream: str) -> np.random.Generator:
    """Independent random streams per purpose, so timing draws never shift the traffic."""
    return np.random.default_rng([zlib.crc32(name.encode()), zlib.crc32(stream.encode()), seed])


def _sized(rng: np.random.Generator, spec: tuple[tuple[float, float, float], float]) -> tuple[float, float, float]:
    mean, spread = spec
    return tuple(float(m * np.clip(1 + spread * rng.standard_normal(), 0.7, 1.3)) for m in mean)


def _pick(rng: np.random.Generator, weights: dict[str, float]) -> str:
    names = list(weights)
    return str(rng.choice(names, p=np.array([weights[k] for k in names]) / sum(weights.values())))


class _Placer:
    """Keeps agents present at the start apart from each other and off the ego's approach."""

    def __init__(self, layout: IntersectionLayout, spec: SceneSpec):
        self.layout, self.spec = layout, spec
        self.placed: list[tuple[np.ndarray, float]] = []

    def ok(self, agent: AgentSpec) -> bool:
        xy, _ = agent.path.pose(agent.s0)
        for other, half in self.placed:
            if np.linalg.norm(other - xy) < half + agent.size[0] / 2 + 4.0:
                return False
        return not self._on_ego_approach(xy)

    def _on_ego_approach(self, xy: np.ndarray) -> bool:
        arm, _, _ = self.spec.ego_route
        u = np.array(ARMS[arm])
        c, s = np.cos(-self.layout.rotation), np.sin(-self.layout.rotation)
        d = xy - np.array(self.layout.origin[:2])
        local = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1]])
        r, lateral = local @ u, local @ np.array([-u[1], u[0]])
        return self.layout.junction_half < r < self.spec.ego_start + 5.0 and 0.0 < lateral < self.layout.road_half

    def add(self, agent: AgentSpec) -> None:
        self.placed.append((agent.path.pose(agent.s0)[0], agent.size[0] / 2))


def _random_vehicle(rng, layout: IntersectionLayout, duration: float, bicycle: bool, large: bool = False) -> AgentSpec:
    if bicycle:
        raw_type = str(rng.choice(list(BICYCLE_TYPES)))
        size, speed = _sized(rng, BICYCLE_TYPES[raw_type]), float(rng.uniform(3.5, 6.0))
        outer = layout.lanes_per_direction - 1
        routes = [r for r in layout.all_routes() if r[1] == outer and r[2] != "left"]
    else:
        raw_type = str(rng.choice(["Truck", "Bus"])) if large else _pick(rng, VEHICLE_MIX)
        size = _sized(rng, VEHICLE_TYPES[raw_type])
        speed = float(rng.uniform(6.0, 9.0) if raw_type in ("Truck", "Bus") else rng.uniform(7.0, 11.0))
        routes = layout.all_routes()
    path = layout.route(*routes[rng.integers(len(routes))])
    if rng.random() < 0.5:  # on the road from the start, outside the junction
        inbound = layout.arm_length - layout.crosswalk_far - 3.0
        s0 = (float(rng.uniform(0.0, inbound)) if rng.random() < 0.6
              else float(rng.uniform(path.length - 90.0, path.length - 10.0)))
        return AgentSpec(raw_type, VEHICLE, size, path, s0, speed)
    return AgentSpec(raw_type, VEHICLE, size, path, 0.0, speed, appear=float(rng.uniform(0.0, duration - 4.0)))


def _pedestrian(rng, layout: IntersectionLayout, duration: float) -> AgentSpec:
    half_width = (layout.crosswalk_far - layout.crosswalk_near) / 2 - 0.4
    path = layout.crosswalk_walk(str(rng.choice(list(ARMS))), leftward=bool(rng.random() < 0.5),
                                 offset=float(rng.uniform(-half_width, half_width)))
    depart = float(rng.uniform(0.0, max(duration - 8.0, 0.5)))
    return AgentSpec("Pedestrian", PEDESTRIAN, _sized(rng, PEDESTRIAN_SIZE), path, 0.0,
                     float(rng.uniform(1.1, 1.6)), depart=depart)


def _cone(rng, layout: IntersectionLayout) -> AgentSpec:
    arm = str(rng.choice(list(ARMS)))
    r = float(rng.uniform(30.0, 90.0))
    a = layout.local_point(arm, r, -(layout.road_half + 0.4))
    b = layout.local_point(arm, r + 0.5, -(layout.road_half + 0.4))
    return AgentSpec("TrafficCone", STATIC, _sized(rng, CONE_SIZE), Polyline(np.stack([a, b])), 0.0, 0.0)


def _occluded_crossing(rng, layout: IntersectionLayout, spec: SceneSpec) -> list[AgentSpec]:
    """A bus dwelling in the lane beside the ego's, and a pedestrian stepping out from its shadow."""
    arm, lane, _ = spec.ego_route
    beside = lane + 1
    bus_size = _sized(rng, VEHICLE_TYPES["Bus"])
    bus_path = layout.route(arm, beside, "straight")
    bus_front = layout.crosswalk_far + 1.5
    bus = AgentSpec("Bus", VEHICLE, bus_size, bus_path, layout.arm_length - bus_front - bus_size[0] / 2,
                    7.0, depart=float(rng.uniform(9.0, 11.0)))
    # walking from the kerb on the bus's side across the ego's lane
    walk = layout.crosswalk_walk(arm, leftward=False)
    pedestrian = AgentSpec("Pedestrian", PEDESTRIAN, _sized(rng, PEDESTRIAN_SIZE), walk, 1.0,
                           float(rng.uniform(1.3, 1.5)), depart=float(1.4 + rng.uniform(-0.4, 0.4)))
    return [bus, pedestrian]


def random_traffic(rng: np.random.Generator, layout: IntersectionLayout, spec: SceneSpec,
                   placer: _Placer) -> list[AgentSpec]:
    """An intersection's random traffic in the numbers ``spec`` draws, placed clear of what ``placer`` holds."""
    count = lambda lo_hi: int(rng.integers(lo_hi[0], lo_hi[1] + 1))  # noqa: E731
    candidates = ([lambda: _random_vehicle(rng, layout, spec.duration, False, large=True)] * count(spec.large_vehicles)
                  + [lambda: _random_vehicle(rng, layout, spec.duration, False)] * count(spec.vehicles)
                  + [lambda: _random_vehicle(rng, layout, spec.duration, True)] * count(spec.cyclists)
                  + [lambda: _pedestrian(rng, layout, spec.duration)] * count(spec.pedestrians)
                  + [lambda: _cone(rng, layout)] * count(spec.cones))
    agents = []
    for make in candidates:
        for _ in range(20):  # a few tries for a free spot, then go without
            agent = make()
            if agent.appear > 0.0 or agent.kind == PEDESTRIAN or placer.ok(agent):
                break
        else:
            continue
        agents.append(agent)
        if agent.appear == 0.0:
            placer.add(agent)
    return agents


def build_scene(name: str, seed: int, spec: SceneSpec | None = None, first_s: float | None = None) -> Scene:
    """Scene ``name`` with ``seed``; ``spec`` replaces the built-in one (a longer duration, say).
    ``first_s`` simulates the traffic for the first seconds only: the simulation runs forward in
    time, so they are the whole run's first seconds."""
    if name not in BUILTIN_SCENES:
        raise ValueError(f"unknown scene {name!r}; built-in scenes: {', '.join(sorted(BUILTIN_SCENES))}")
    spec = spec or BUILTIN_SCENES[name]
    rng = scene_rng(name, seed, "traffic")
    layout = IntersectionLayout()
    ego_path = layout.route(*spec.ego_route)
    ego = AgentSpec("Car", VEHICLE, EGO_SIZE, ego_path, layout.arm_length - spec.ego_start, spec.ego_speed, is_ego=True)
    agents = [ego]
    placer = _Placer(layout, spec)
    placer.add(ego)
    if spec.occluded_crossing:
        for scripted in _occluded_crossing(rng, layout, spec):
            agents.append(scripted)
            placer.add(scripted)
    agents += random_traffic(rng, layout, spec, placer)
    agents.extend(parked_cars(scene_rng(name, seed, "parked"), layout, spec.parked_per_arm))  # a stream of their own
    trajectories = simulate(agents, (spec.duration if first_s is None else first_s) + 0.5)
    T_inf_world = layout.T_local_world @ yaw_transform(*INFRA_POLE_LOCAL, INFRA_SENSOR.height, INFRA_YAW_LOCAL)
    return Scene(name, seed, spec, layout, agents, trajectories, T_inf_world)
