"""Write a built scene as a V2X-Seq-SPD root: the files a real sequence ships, and no others.

Each side samples the scene at its own 10 Hz clock with jitter; the
infrastructure clock is offset from the vehicle's; the ego's stored world
pose carries a slowly drifting localisation error that the per-pair
``system_error_offset`` corrects, as on the real data set.
"""
from __future__ import annotations

import json
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..classes import class_of
from ..geometry import (box_corners_3d, invert, make_transform, transform_boxes, transform_points, wrap_angle,
                        yaw_transform)
from ..labels import box_fields
from ..maps import write_map
from ..pcd import write_pcd
from .scenes import (BUILTIN_SCENES, INFRA_SENSOR, LIDAR_TO_NOVATEL, NOVATEL_HEIGHT, VEHICLE_SENSOR, Scene, build_scene,
                     scene_rng)
from .corridor import CORRIDOR_SCENES, build_corridor
from .lidar import AGENT_MARGIN, PANDAR40, ROADSIDE300, LidarModel, Scan, cast
from .sensors import SensorSpec, Visibility, visibility
from .world import AGENT_REFLECTIVITY, GroundPaint, Structures, structures

FRAME_HZ = 10.0
IMAGE_SIZE = (1920, 1080)
CAMERA_K = np.array([[1050.0, 0.0, 960.0], [0.0, 1050.0, 540.0], [0.0, 0.0, 1.0]])
CAMERA_D = [-0.28, 0.07, 0.0005, -0.0003, 0.0]
# LiDAR (x forward, y left, z up) to camera (x right, y down, z forward)
_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
INFRA_FIRST_FRAME = 5000  # the two sides number their frames independently
BASE_TIME_US = 1_626_155_122_000_000
_TOKEN_NS = uuid.UUID("6f1c1a52-9d7e-4c61-9a07-3e1f0d2b8c11")


def _camera(pitch_down: float) -> np.ndarray:
    c, s = np.cos(pitch_down), np.sin(pitch_down)
    pitch = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about camera x: looks down
    return make_transform(pitch @ _AXES, [0.0, 0.3, -0.2])


T_VEH_LIDAR_CAMERA = _camera(0.0)
T_INF_LIDAR_CAMERA = _camera(np.deg2rad(12.0))


def _transform_json(T: np.ndarray) -> dict:
    return {"rotation": T[:3, :3].tolist(), "translation": [[v] for v in T[:3, 3]]}


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@dataclass(frozen=True)
class _Capture:
    frame_id: str
    true_time: float      # scene seconds
    timestamp: int        # as the side's clock stores it, µs
    image_timestamp: int


def _captures(rng: np.random.Generator, duration: float, first: int, phase: float, jitter: float,
              clock_offset: float) -> list[_Capture]:
    out = []
    for k in range(int(duration * FRAME_HZ)):
        t = phase + k / FRAME_HZ + float(rng.normal(0.0, jitter))
        if t > duration:
            break
        stamp = BASE_TIME_US + int(round((max(t, 0.0) + clock_offset) * 1e6))
        image = stamp + int(round(float(rng.uniform(30e3, 60e3))))
        out.append(_Capture(f"{first + k:06d}", max(t, 0.0), stamp, image))
    return out


class GroundTruth:
    """The scene's ground-truth boxes at any time, in the world frame, and what each side's LiDAR
    makes of them."""

    def __init__(self, scene: Scene):
        self.scene = scene
        self.size = np.array([a.size for a in scene.agents])
        self.ground_z = scene.layout.origin[2]
        self.categories = [class_of(a.raw_type) for a in scene.agents]
        junctions = scene.layout.junctions
        poles = np.array([T[:2, 3] for T in scene.units])
        # each junction's buildings keep clear of the unit nearest it
        self.structures = Structures.joined([
            structures(j, poles[np.argmin(np.linalg.norm(poles - np.asarray(j.origin[:2]), axis=1))])
            for j in junctions])
        self.paint = GroundPaint(junctions)
        # each agent's surface: its class's reflectivity, scaled per agent (paint colours differ)
        spread = 0.7 + 0.6 * ((np.arange(len(scene.agents)) * 0.6180339887) % 1.0)
        self.reflectivity = np.array([AGENT_REFLECTIVITY.get(c, 0.3) for c in self.categories]) * spread

    def at(self, t: float):
        xy, yaw, speed, active = self.scene.trajectories.poses_at(self.scene.agents, t)
        boxes = np.column_stack([xy, self.ground_z + self.size[:, 2] / 2, self.size, yaw])
        return boxes, speed, active

    def ego_lidar_pose(self, t: float, ego: int = 0) -> np.ndarray:
        """The LiDAR pose of connected vehicle agent ``ego`` (the scene's ego by default)."""
        boxes, _, _ = self.at(t)
        x, y, _, _, _, _, yaw = boxes[ego]
        return yaw_transform(x, y, self.ground_z + NOVATEL_HEIGHT, yaw) @ LIDAR_TO_NOVATEL

    def seen_by(self, T_sensor_world: np.ndarray, spec: SensorSpec, model: LidarModel, t: float, carrier: int | None,
                rng: np.random.Generator, with_points: bool = True) -> tuple[np.ndarray, np.ndarray, Visibility, Scan]:
        """The active agents, their world boxes, what the side's labels make of them, and the scan
        (in the sensor frame; its points only ``with_points``). The carrier's box holds the sensor:
        the rays leave it unmet."""
        boxes, _, active = self.at(t)
        idx = np.flatnonzero(active)
        if carrier is not None:
            idx = idx[idx != carrier]
        T_world_sensor = invert(T_sensor_world)
        local = transform_boxes(T_world_sensor, np.concatenate([boxes[idx], self.structures.boxes]))
        refl = np.concatenate([self.reflectivity[idx], self.structures.reflectivity])
        margins = np.concatenate([np.full(len(idx), AGENT_MARGIN), np.zeros(len(self.structures.boxes))])

        def ground(xy: np.ndarray) -> np.ndarray:
            return self.paint.reflectivity(transform_points(T_sensor_world, xy))

        # without the points, objects beyond every class's annotated range are not traced: never labelled
        reach = max(spec.default_range, *spec.ranges.values())
        scan = cast(model, T_sensor_world[2, 3] - self.ground_z, local, refl, margins, ground, rng, with_points,
                    targets=len(idx), reach=reach)
        vis = visibility(scan, spec, local[:len(idx)], [self.categories[i] for i in idx])
        return idx, boxes[idx], vis, scan


def _image_boxes(T_sensor_camera: np.ndarray, boxes: np.ndarray) -> list[dict | None]:
    """The 2-D box of each 3-D box in the image, or None where the camera does not see it."""
    if len(boxes) == 0:
        return []
    corners = transform_points(T_sensor_camera, box_corners_3d(boxes).reshape(-1, 3)).reshape(-1, 8, 3)
    in_front = (corners[..., 2] > 0.5).all(axis=1)
    uv = corners[..., :2] / np.maximum(corners[..., 2:3], 1e-6) * CAMERA_K[[0, 1], [0, 1]] + CAMERA_K[:2, 2]
    lo, hi = uv.min(axis=1), uv.max(axis=1)
    seen = in_front & (hi > 0).all(axis=1) & (lo[:, 0] < IMAGE_SIZE[0]) & (lo[:, 1] < IMAGE_SIZE[1])
    lo, hi = np.maximum(lo, 0.0), np.minimum(hi, IMAGE_SIZE)
    return [{"xmin": float(a[0]), "ymin": float(a[1]), "xmax": float(b[0]), "ymax": float(b[1])} if ok else None
            for a, b, ok in zip(lo, hi, seen)]


def _label(raw_type: str, box: np.ndarray, track_id: str, token: str, vis: Visibility, j: int,
           T_sensor_camera: np.ndarray, image_box: dict | None) -> dict:
    centre_cam = transform_points(T_sensor_camera, box[None, :3])[0]
    ray = np.arctan2(centre_cam[0], centre_cam[2])
    return {
        "token": token, "type": raw_type, "track_id": track_id,
        "truncated_state": int(vis.truncated[j]),
        "occluded_state": int(vis.occluded_state[j]),
        # KITTI's observation angle: camera-frame rotation_y minus the ray's angle
        "alpha": float(wrap_angle(-box[6] - np.pi / 2 - ray)),
        "2d_box": image_box or {"xmin": 0.0, "ymin": 0.0, "xmax": 0.0, "ymax": 0.0},
        **box_fields(box),
    }


def track_id(side: str, agent: int, unit: int = 0) -> str:
    """Each side numbers its tracks in its own range, each roadside unit in its own; the
    cooperative labels in a third."""
    return f"{({'veh': 10000, 'inf': 20000, 'coop': 0})[side] + UNIT_TRACK_STRIDE * unit + agent:06d}"


UNIT_TRACK_STRIDE = 10000     # a second roadside unit's track ids start at 030000
SEQUENCE_FRAME_STRIDE = 1000  # a side's next sequence numbers its frames from here on (a scene has < 1000)


@dataclass(frozen=True)
class _Unit:
    """A roadside unit as written: its sequence, captures, and which agents each frame sees."""

    index: int
    sequence: str
    captures: list[_Capture]
    seen: dict[str, set[int]]   # frame id -> agents its labels hold

    def paired(self, timestamp: int) -> _Capture:
        """The unit's capture nearest a vehicle capture time."""
        stamps = np.array([c.timestamp for c in self.captures])
        return self.captures[int(np.argmin(np.abs(stamps - timestamp)))]


def write_scene(scene: Scene, root: Path, first_s: float | None = None,
                pointclouds: bool = True) -> dict[str, dict[str, float]]:
    """Write the root, or with ``first_s`` the same scene's first seconds only (its agents, traffic
    and capture times, the later frames left out); returns each side's frame ids with their true
    capture times (scene seconds). Each frame's scan is cast either way (the labels are what it
    hit); ``pointclouds=False`` leaves its ``velodyne/<frame>.pcd`` unwritten.

    Each roadside unit is an infrastructure sequence and each connected vehicle a vehicle
    sequence, numbered on from the seed's; every vehicle frame has one pairing record per unit
    and one cooperative label file (what the vehicle or any unit sees)."""
    root = Path(root)
    world = GroundTruth(scene)
    location = f"synthetic-{scene.name}"
    veh_caps, inf_caps, errors = _timing(scene, first_s)
    (root / "maps").mkdir(parents=True, exist_ok=True)
    write_map(root / "maps" / f"{location}.json", scene.layout.hd_map)
    inf_info, veh_info, pairs, units = [], [], [], []
    for u, caps in enumerate(inf_caps):
        unit = _Unit(u, _sequence_id(scene, u), caps, {})
        inf_info += _write_unit(scene, root, world, unit, location, pointclouds)
        units.append(unit)
    for v, caps in enumerate(veh_caps):
        info, paired = _write_vehicle(scene, root, world, v, caps, units, errors[v], location, pointclouds)
        veh_info += info
        pairs += paired
    _write(root / "infrastructure-side" / "data_info.json", inf_info)
    _write(root / "vehicle-side" / "data_info.json", veh_info)
    _write(root / "cooperative" / "data_info.json", pairs)
    return _capture_times(veh_caps, inf_caps)


def _timing(scene: Scene, first_s: float | None):
    """Each vehicle's and each unit's captures (the first ``first_s`` seconds' if given) and each
    vehicle's localisation error. Every capture is drawn, so that what the stream draws next is
    the whole scene's: the vehicles' clocks, the units' clocks, then the localisation errors."""
    rng, duration = scene_rng(scene.name, scene.seed, "timing"), scene.spec.duration
    veh_caps = [_captures(rng, duration, SEQUENCE_FRAME_STRIDE * v, 0.0, 0.002, 0.0)
                for v in range(len(scene.connected))]
    inf_caps = [_captures(rng, duration, INFRA_FIRST_FRAME + SEQUENCE_FRAME_STRIDE * u, float(rng.uniform(0.0, 0.1)),
                          0.003, clock_offset=float(rng.uniform(-0.015, 0.015))) for u in range(len(scene.units))]
    if first_s is not None:
        veh_caps, inf_caps = ([[c for c in caps if c.true_time <= first_s] for caps in side]
                              for side in (veh_caps, inf_caps))
    return veh_caps, inf_caps, [_pose_error(rng, scene.spec.pose_error) for _ in scene.connected]


def _capture_times(veh_caps, inf_caps) -> dict[str, dict[str, float]]:
    return {"vehicle": {c.frame_id: c.true_time for caps in veh_caps for c in caps},
            "infrastructure": {c.frame_id: c.true_time for caps in inf_caps for c in caps}}


def capture_times(scene: Scene, first_s: float | None = None) -> dict[str, dict[str, float]]:
    """What ``write_scene`` returns, without writing: each side's frame ids with their true
    capture times (scene seconds)."""
    veh_caps, inf_caps, _ = _timing(scene, first_s)
    return _capture_times(veh_caps, inf_caps)


def _sequence_id(scene: Scene, k: int) -> str:
    """The k-th sequence of a side: the seed's, then the ones after it."""
    return f"{(scene.seed + k) % 10000:04d}"


def _pose_error(rng: np.random.Generator, amplitude: float):
    """A slowly drifting ego localisation error in the world frame, metres, as a function of time."""
    periods, phases = rng.uniform(6.0, 14.0, 2), rng.uniform(0.0, 2 * np.pi, 2)
    bias = rng.normal(0.0, 0.3, 2)

    def pose_error(t: float) -> np.ndarray:
        wave = np.sin(2 * np.pi * t / periods + phases)
        return amplitude * (bias + wave) / 1.3
    return pose_error


def _write_unit(scene: Scene, root: Path, world: GroundTruth, unit: _Unit, location: str,
                pointclouds: bool) -> list[dict]:
    """One roadside unit's frames: labels, calibration, its ``data_info.json`` records."""
    inf_dir, inf_info, inf_caps, sequence = root / "infrastructure-side", [], unit.captures, unit.sequence
    T_inf_world = scene.units[unit.index]
    for cap in inf_caps:
        rng = scene_rng(scene.name, scene.seed, f"lidar/inf/{cap.frame_id}")  # per frame: the same in a shorter root
        idx, boxes, vis, scan = world.seen_by(T_inf_world, INFRA_SENSOR, ROADSIDE300, cap.true_time, None, rng,
                                              pointclouds)
        if pointclouds:
            write_pcd(inf_dir / "velodyne" / f"{cap.frame_id}.pcd", scan.points)
        local = transform_boxes(invert(T_inf_world), boxes)
        image_boxes = _image_boxes(T_INF_LIDAR_CAMERA, local)
        labels, camera = [], []
        for j, a in enumerate(idx):
            if not vis.visible[j]:
                continue
            lab = _label(scene.agents[a].raw_type, local[j], track_id("inf", a, unit.index),
                         str(uuid.uuid5(_TOKEN_NS, f"inf{unit.index or ''}/{cap.frame_id}/{a}")), vis, j,
                         T_INF_LIDAR_CAMERA, image_boxes[j])
            labels.append(lab)
            if image_boxes[j] is not None:
                camera.append(lab)
        unit.seen[cap.frame_id] = {int(a) for j, a in enumerate(idx) if vis.visible[j]}
        fid = cap.frame_id
        _write(inf_dir / "label" / "virtuallidar" / f"{fid}.json", labels)
        _write(inf_dir / "label" / "camera" / f"{fid}.json", camera)
        _write(inf_dir / "calib" / "virtuallidar_to_world" / f"{fid}.json",
               {**_transform_json(T_inf_world), "relative_error": {"delta_x": "", "delta_y": ""}})
        _write(inf_dir / "calib" / "virtuallidar_to_camera" / f"{fid}.json", _transform_json(T_INF_LIDAR_CAMERA))
        _write(inf_dir / "calib" / "camera_intrinsic" / f"{fid}.json",
               {"cam_D": CAMERA_D, "cam_K": CAMERA_K.ravel().tolist()})
        inf_info.append({
            "image_path": f"image/{fid}.jpg", "pointcloud_path": f"velodyne/{fid}.pcd",
            "calib_virtuallidar_to_world_path": f"calib/virtuallidar_to_world/{fid}.json",
            "calib_virtuallidar_to_camera_path": f"calib/virtuallidar_to_camera/{fid}.json",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
            "label_camera_std_path": f"label/camera/{fid}.json",
            "label_lidar_std_path": f"label/virtuallidar/{fid}.json",
            "intersection_loc": location, "camera_ip": f"10.0.0.{1 + unit.index}", "camera_id": "0", "lidar_id": "0",
            "image_timestamp": str(cap.image_timestamp), "pointcloud_timestamp": str(cap.timestamp),
            "frame_id": fid, "valid_frames_splits": [{"start_frame_id": inf_caps[0].frame_id,
                                                      "end_frame_id": inf_caps[-1].frame_id}],
            "num_frames": str(len(inf_caps)), "sequence_id": sequence})
    return inf_info


def _write_vehicle(scene: Scene, root: Path, world: GroundTruth, v: int, veh_caps: list[_Capture],
                   units: list[_Unit], pose_error, location: str, pointclouds: bool) -> tuple[list[dict], list[dict]]:
    """One connected vehicle's frames and cooperative labels: its ``data_info.json`` records and
    its pairing records, one per vehicle frame and unit."""
    veh_dir, veh_info, pairs = root / "vehicle-side", [], []
    ego, sequence = scene.connected[v], _sequence_id(scene, v)
    for cap in veh_caps:
        fid = cap.frame_id
        T_veh_world = world.ego_lidar_pose(cap.true_time, ego)
        rng = scene_rng(scene.name, scene.seed, f"lidar/veh/{fid}")
        idx, boxes, vis, scan = world.seen_by(T_veh_world, VEHICLE_SENSOR, PANDAR40, cap.true_time, ego, rng,
                                              pointclouds)
        if pointclouds:
            write_pcd(veh_dir / "velodyne" / f"{fid}.pcd", scan.points)
        local = transform_boxes(invert(T_veh_world), boxes)
        image_boxes = _image_boxes(T_VEH_LIDAR_CAMERA, local)
        paired = [unit.paired(cap.timestamp) for unit in units]
        labels, camera, coop = [], [], []
        for j, a in enumerate(idx):  # the ego carries the sensor: it is not its own label, nor a cooperative one
            veh_seen = bool(vis.visible[j])
            # the units that see it; the cooperative record names the first (a root with one unit has no other)
            seeing = [u for u, unit in enumerate(units) if int(a) in unit.seen[paired[u].frame_id]]
            inf_seen_now = bool(seeing)
            first = seeing[0] if seeing else 0
            if veh_seen:
                lab = _label(scene.agents[a].raw_type, local[j], track_id("veh", a),
                             str(uuid.uuid5(_TOKEN_NS, f"veh{v or ''}/{fid}/{a}")), vis, j, T_VEH_LIDAR_CAMERA,
                             image_boxes[j])
                labels.append(lab)
                if image_boxes[j] is not None:
                    camera.append(lab)
            if veh_seen or inf_seen_now:
                lab = _label(scene.agents[a].raw_type, local[j], track_id("coop", a),
                             str(uuid.uuid5(_TOKEN_NS, f"coop{v or ''}/{fid}/{a}")), vis, j, T_VEH_LIDAR_CAMERA,
                             image_boxes[j])
                lab.update({"from_side": "coop" if veh_seen and inf_seen_now else ("veh" if veh_seen else "inf"),
                            "veh_frame_id": fid, "inf_frame_id": paired[first].frame_id,
                            "veh_track_id": track_id("veh", a) if veh_seen else "-1",
                            "inf_track_id": track_id("inf", a, first) if inf_seen_now else "-1",
                            "veh_pointcloud_timestamp": str(cap.timestamp),
                            "inf_pointcloud_timestamp": str(paired[first].timestamp)})
                coop.append(lab)
        # the stored pose is off by the localisation error; the pair's offset corrects T_inf_veh
        error = np.array([*pose_error(cap.true_time), 0.0])
        novatel_to_world = T_veh_world @ invert(LIDAR_TO_NOVATEL)
        novatel_to_world[:3, 3] += error
        offset = (T_veh_world[:3, :3].T @ error)[:2]
        _write(veh_dir / "label" / "lidar" / f"{fid}.json", labels)
        _write(veh_dir / "label" / "camera" / f"{fid}.json", camera)
        _write(root / "cooperative" / "label" / f"{fid}.json", coop)
        _write(veh_dir / "calib" / "lidar_to_novatel" / f"{fid}.json", {"transform": _transform_json(LIDAR_TO_NOVATEL)})
        _write(veh_dir / "calib" / "novatel_to_world" / f"{fid}.json", _transform_json(novatel_to_world))
        _write(veh_dir / "calib" / "lidar_to_camera" / f"{fid}.json", _transform_json(T_VEH_LIDAR_CAMERA))
        _write(veh_dir / "calib" / "camera_intrinsic" / f"{fid}.json",
               {"cam_D": CAMERA_D, "cam_K": CAMERA_K.ravel().tolist()})
        veh_info.append({
            "image_path": f"image/{fid}.jpg", "pointcloud_path": f"velodyne/{fid}.pcd",
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
            "calib_lidar_to_camera_path": f"calib/lidar_to_camera/{fid}.json",
            "calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{fid}.json",
            "calib_novatel_to_world_path": f"calib/novatel_to_world/{fid}.json",
            "label_camera_std_path": f"label/camera/{fid}.json",
            "label_lidar_std_path": f"label/lidar/{fid}.json",
            "intersection_loc": location, "image_timestamp": str(cap.image_timestamp),
            "pointcloud_timestamp": str(cap.timestamp), "frame_id": fid,
            "start_frame_id": veh_caps[0].frame_id, "end_frame_id": veh_caps[-1].frame_id,
            "num_frames": len(veh_caps), "sequence_id": sequence})
        pairs += [{"vehicle_frame": fid, "infrastructure_frame": p.frame_id,
                   "vehicle_sequence": sequence, "infrastructure_sequence": unit.sequence,
                   "system_error_offset": {"delta_x": float(offset[0]), "delta_y": float(offset[1])}}
                  for unit, p in zip(units, paired)]
    return veh_info, pairs


# 2: labels from LiDAR ray casts, point clouds, structures and parked cars; 3: parked cars in the built-in scenes
GENERATOR_VERSION = 3
SCENE_NAMES = (*BUILTIN_SCENES, *CORRIDOR_SCENES)  # every scene ``generate`` builds
METADATA_FILE = "synthetic.json"  # beside the data set's own folders; the reader ignores it


def generate(name: str, seed: int, root: Path, first_s: float | None = None, pointclouds: bool = True) -> Path:
    """Build scene ``name`` with ``seed`` and write it, or its first ``first_s`` seconds, as a
    V2X-Seq-SPD root at ``root``, with both sides' point clouds unless ``pointclouds`` is False
    (the labels are the same either way)."""
    spec = BUILTIN_SCENES.get(name) or CORRIDOR_SCENES.get(name)
    duration = spec.duration if spec else None
    if first_s is not None and duration is not None and not 0 < first_s <= duration:
        raise ValueError(f"scene {name} lasts {duration:g} s: its first seconds must be in (0, {duration:g}], "
                         f"got {first_s:g}")
    scene = build_corridor(name, seed, first_s) if name in CORRIDOR_SCENES else build_scene(name, seed, first_s=first_s)
    root = Path(root)
    write_scene(scene, root, first_s, pointclouds)
    _write(root / METADATA_FILE, {"generator": "v2x-runtime synthetic scenes", "version": GENERATOR_VERSION,
                                  "scene": name, "seed": seed, "duration_s": first_s or scene.spec.duration,
                                  "agents": len(scene.agents) - 1, "pointclouds": pointclouds})
    return root
