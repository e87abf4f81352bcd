"""A builder of minimal V2X-Seq-SPD and DAIR-V2X-C roots in ``tmp_path``, laid out like the real data set.

    <root>/vehicle-side/{calib,label}/ + data_info.json
    <root>/infrastructure-side/{calib,label}/ + data_info.json
    <root>/cooperative/label[_world]/<vehicle_frame>.json + data_info.json
    <root>/maps/<intersection_loc>.json                      (SPD only)

Geometry here is written out with numpy alone, never taken from the reader under test.
"""
from __future__ import annotations

import json
import os
from pathlib import Path, PurePosixPath
from typing import Any, Callable

import numpy as np
import pytest

from models.learned.weights import use_node_threads
from models.perception.cache import CACHE_ENV
from scenarios.calib import DAIR_V2X_C, SPD
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.resolve import POINTCLOUDS_ENV


@pytest.fixture(scope="session", autouse=True)
def node_threads():
    """The networks run in the test process as in the nodes, on one BLAS thread; two BLAS threads
    spinning between torch's training steps slow the training tests several times."""
    use_node_threads()


@pytest.fixture(scope="session", autouse=True)
def scene_cache(tmp_path_factory):
    """Built-in scenes are generated into a cache of the test run's own, never the user's, and
    without their point clouds (the labels are the same; no node here reads points, and writing
    them would add seconds and tens of megabytes a scene); the node processes the tests start
    inherit both. A test that reads points generates its scene with them. Under pytest-xdist
    the workers share one cache, so that each scene is generated once in the run."""
    run_temp = tmp_path_factory.getbasetemp()
    shared = run_temp.parent if os.environ.get("PYTEST_XDIST_WORKER") else run_temp
    os.environ["V2X_SCENE_CACHE"] = str(shared / "scene-cache")
    os.environ[CACHE_ENV] = str(shared / "perception-cache")   # what sweeps' nodes cache, never in the user's
    os.environ[POINTCLOUDS_ENV] = "0"
    yield
    os.environ.pop("V2X_SCENE_CACHE", None)
    os.environ.pop(CACHE_ENV, None)
    os.environ.pop(POINTCLOUDS_ENV, None)


def rotation(yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    """``Rz(yaw) @ Ry(pitch) @ Rx(roll)``."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rz @ Ry @ Rx


def rigid(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def box_corners(box) -> np.ndarray:
    """The eight corners ``(8, 3)`` of an upright box ``(x, y, z, l, w, h, yaw)``."""
    x, y, z, l, w, h, yaw = box
    local = np.array([[sx * l / 2, sy * w / 2, sz * h / 2] for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)])
    return local @ rotation(yaw).T + [x, y, z]


def label_object(raw_type: str, box, **extra) -> dict:
    """One label-file object as the data set writes it (``3d_dimensions`` keyed h, w, l)."""
    x, y, z, l, w, h, yaw = box
    return {"type": raw_type, "truncated_state": 0, "occluded_state": 1, "alpha": -1.364216,
            "2d_box": {"xmin": 865.51, "ymin": 567.81, "xmax": 928.40, "ymax": 615.92},
            "3d_dimensions": {"h": h, "w": w, "l": l}, "3d_location": {"x": x, "y": y, "z": z},
            "rotation": yaw, **extra}


def stringify(obj: Any) -> Any:
    """Every number of a JSON object as a string, the way some released files store them."""
    if isinstance(obj, dict):
        return {k: stringify(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [stringify(v) for v in obj]
    return repr(float(obj)) if isinstance(obj, (int, float)) and not isinstance(obj, bool) else obj


_CAMERA_AXES = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])  # x fwd, y left, z up -> camera
# Yaw about z in every link, a pitched and rolled infrastructure LiDAR, world translations of
# thousands of metres. The vehicle chain is yaw-only so that world labels round-trip exactly.
DEFAULT_CALIB = {
    "lidar_to_novatel": rigid(rotation(0.31), [0.92, -0.08, 1.71]),
    "novatel_to_world": rigid(rotation(1.13), [2636.19, 1745.02, 21.44]),
    "lidar_to_camera": rigid(_CAMERA_AXES @ rotation(0.02), [0.05, -0.35, -0.6]),
    "virtuallidar_to_world": rigid(rotation(-2.37, pitch=0.06, roll=-0.04), [2661.73, 1718.41, 27.9]),
    "virtuallidar_to_camera": rigid(_CAMERA_AXES @ rotation(-0.1, pitch=0.2), [-0.4, 6.1, 1.2]),
}
CALIB_NAMES = {VEHICLE: ("lidar_to_novatel", "novatel_to_world", "lidar_to_camera", "camera_intrinsic"),
               INFRASTRUCTURE: ("virtuallidar_to_world", "virtuallidar_to_camera", "camera_intrinsic")}
LINK_SIDE = {name: side for side, names in CALIB_NAMES.items() for name in names if name in DEFAULT_CALIB}
CAMERA_K = np.array([[2183.4, 0.0, 940.6], [0.0, 2180.1, 569.3], [0.0, 0.0, 1.0]])
SIDE_DIRS = {VEHICLE: "vehicle-side", INFRASTRUCTURE: "infrastructure-side"}
LABEL_DIRS = {VEHICLE: "label/lidar", INFRASTRUCTURE: "label/virtuallidar"}

DEFAULT_PAIRS = {
    SPD: {"vehicle_frame": "000871", "infrastructure_frame": "000903", "vehicle_sequence": "0003",
          "infrastructure_sequence": "0003", "system_error_offset": {"delta_x": -1.02, "delta_y": -0.62}},
    DAIR_V2X_C: {"infrastructure_image_path": "infrastructure-side/image/000016.jpg",
                 "infrastructure_pointcloud_path": "infrastructure-side/velodyne/000016.pcd",
                 "vehicle_image_path": "vehicle-side/image/015372.jpg",
                 "vehicle_pointcloud_path": "vehicle-side/velodyne/015372.pcd",
                 "cooperative_label_path": "cooperative/label_world/015372.json",
                 "system_error_offset": {"delta_x": 0.66, "delta_y": 0.66}},
}
TIMESTAMPS_US = {VEHICLE: 1626155122981522, INFRASTRUCTURE: 1626155122940118}
INTERSECTION = "yizhuang06"

VEHICLE_BOX = (27.07514, 4.712578, -0.922006, 4.251301, 1.8234, 1.570357, -0.034323)
INFRA_BOX = (41.3, -7.25, -1.1, 0.62, 0.58, 1.71, 2.2)
# An SPD map, in the vehicle LiDAR frame of the default calibration (written to the file in world
# coordinates): a lane along x, a crosswalk across it, a junction beside it. Every edge cuts its
# outermost 0.5 m cell of VEHICLE_GRID 0.2 m from that cell's outer side, leaving the cell's centre
# inside: the cells a polygon touches and the cells whose centre it holds are then the same.
MAP_LANES = {"lane_1": ("CITY_DRIVING", [(-39.8, 1.8), (0.0, 1.8), (39.8, 1.8)],  # type, left, right boundary
                         [(-39.8, -1.8), (0.0, -1.8), (39.8, -1.8)])}
MAP_AREAS = {"CROSSWALK": {"cw_1": [(20.2, -7.8), (23.8, -7.8), (23.8, 7.8), (20.2, 7.8)]},
             "JUNCTION": {"jn_1": [(-29.8, 5.2), (-20.2, 5.2), (-20.2, 14.8), (-29.8, 14.8)]}}


class Root:
    """A minimal data-set root for one cooperative pair, and ways to rewrite its files."""

    label_object = staticmethod(label_object)
    stringify = staticmethod(stringify)

    def __init__(self, path: Path, variant: str, pair: dict | None = None):
        self.path, self.variant = path, variant
        self.pair = json.loads(json.dumps(pair or DEFAULT_PAIRS[variant]))
        if variant == SPD:
            self.veh_id, self.inf_id = self.pair["vehicle_frame"], self.pair["infrastructure_frame"]
            self.coop_label_rel = f"cooperative/label/{self.veh_id}.json"
        else:
            self.veh_id = PurePosixPath(self.pair["vehicle_pointcloud_path"]).stem
            self.inf_id = PurePosixPath(self.pair["infrastructure_pointcloud_path"]).stem
            self.coop_label_rel = self.pair["cooperative_label_path"]
        self.ids = {VEHICLE: self.veh_id, INFRASTRUCTURE: self.inf_id}
        self.sequence = "0003" if variant == SPD else "0"
        self.calib = {name: T.copy() for name, T in DEFAULT_CALIB.items()}
        self.K = CAMERA_K.copy()

    # --- files -----------------------------------------------------------------
    def write(self, rel: str, obj: Any) -> Path:
        path = self.path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(obj))
        return path

    def read(self, rel: str) -> Any:
        return json.loads((self.path / rel).read_text())

    def edit(self, rel: str, change: Callable[[Any], Any]) -> Path:
        """Rewrite a file with ``change(obj)``; it may change ``obj`` in place and return None."""
        obj = self.read(rel)
        new = change(obj)
        return self.write(rel, obj if new is None else new)

    def calib_rel(self, name: str, side: str | None = None) -> str:
        """A calibration file; ``side`` is needed only for ``camera_intrinsic``."""
        side = side or LINK_SIDE[name]
        return f"{SIDE_DIRS[side]}/calib/{name}/{self.ids[side]}.json"

    def label_rel(self, side: str) -> str:
        return f"{SIDE_DIRS[side]}/{LABEL_DIRS[side]}/{self.ids[side]}.json"

    def rel(self, what: str) -> str:
        """``calib/<link>``, ``intrinsic/<side>``, ``label/<side>``, ``coop-label`` or a path under the root."""
        kind, _, name = what.partition("/")
        if kind == "calib" and name in LINK_SIDE:
            return self.calib_rel(name)
        if kind == "intrinsic" and name in SIDE_DIRS:
            return self.calib_rel("camera_intrinsic", name)
        if kind == "label" and name in SIDE_DIRS:
            return self.label_rel(name)
        return self.coop_label_rel if what == "coop-label" else what

    # --- contents ----------------------------------------------------------------
    def write_calib(self, name: str, *, nested: bool = True, wrap: bool | None = None, strings: bool = False) -> Path:
        T = self.calib[name]
        translation = [[v] for v in T[:3, 3]] if nested else list(T[:3, 3])
        obj = {"rotation": T[:3, :3].tolist(), "translation": translation}
        if name == "virtuallidar_to_world":
            obj["relative_error"] = {"delta_x": "", "delta_y": ""}
        obj = stringify(obj) if strings else obj
        if wrap if wrap is not None else name == "lidar_to_novatel":
            obj = {"transform": obj}
        return self.write(self.calib_rel(name), obj)

    def write_intrinsic(self, side: str, form: str = "cam_K") -> Path:
        if form == "P":
            obj = {"P": np.hstack([self.K, [[12.5], [-3.0], [0.02]]]).tolist()}
        else:
            obj = {"cam_K": self.K.flatten().tolist(), "cam_D": [-0.32, 0.12, 0.0004, -0.0002, 0.0]}
        return self.write(self.calib_rel("camera_intrinsic", side), stringify(obj) if form == "strings" else obj)

    def side_record(self, side: str, frame_id: str, timestamp_us: int) -> dict:
        calib = {f"calib_{name}_path": f"calib/{name}/{frame_id}.json" for name in CALIB_NAMES[side]}
        record = {"image_path": f"image/{frame_id}.jpg", "pointcloud_path": f"velodyne/{frame_id}.pcd", **calib,
                  "label_camera_std_path": f"label/camera/{frame_id}.json",
                  "label_lidar_std_path": f"{LABEL_DIRS[side]}/{frame_id}.json",
                  "intersection_loc": INTERSECTION, "image_timestamp": str(timestamp_us + 79478),
                  "pointcloud_timestamp": str(timestamp_us)}
        if side == INFRASTRUCTURE:
            record.update(camera_ip="172.16.1.13", camera_id="0", lidar_id="0")
        if self.variant == SPD:
            record.update(frame_id=frame_id, start_frame_id="000000", end_frame_id="000209", num_frames=210,
                          sequence_id=self.sequence)
            if side == INFRASTRUCTURE:
                record["valid_frames_splits"] = [{"start_frame_id": "000000", "end_frame_id": "000209"}]
        else:  # DAIR-V2X-C names no frame id: the reader takes it from the paths
            record.update(batch_id=self.sequence, batch_start_id="000009", batch_end_id="015434")
            if side == INFRASTRUCTURE:
                record["valid_batch_splits"] = [{"batch_start_id": "000009", "batch_end_id": "000092"}]
        return record

    @property
    def T_veh_world(self) -> np.ndarray:
        return self.calib["novatel_to_world"] @ self.calib["lidar_to_novatel"]

    def world_label(self, raw_type: str, box_in_vehicle, hint: float | None = 0.0, order=None) -> dict:
        """A DAIR-V2X-C world-frame cooperative label of a box given in the vehicle LiDAR frame.

        ``hint`` is added to the box's world heading to make the file's ``rotation``; None omits it.
        """
        T = self.T_veh_world
        corners = box_corners(box_in_vehicle) @ T[:3, :3].T + T[:3, 3]
        centre = T[:3, :3] @ np.asarray(box_in_vehicle[:3]) + T[:3, 3]
        yaw = box_in_vehicle[6] + np.arctan2(T[1, 0], T[0, 0])
        obj = label_object(raw_type, (*centre, *box_in_vehicle[3:6], yaw),
                           world_8_points=corners[list(order or range(8))].tolist())
        if hint is None:
            del obj["rotation"]
        else:
            obj["rotation"] = yaw + hint
        return obj

    def write_map(self, world_offset=(0.0, 0.0), name: str = INTERSECTION) -> Path:
        """The SPD map, its points stored as ``world - world_offset``."""
        T = self.T_veh_world

        def strings(points):
            world = np.asarray(points) @ T[:2, :2].T + T[:2, 3] - np.asarray(world_offset)
            return [f"({x:.6f}, {y:.6f})" for x, y in world]

        lanes = {lane_id: {"lane_type": lane_type, "turn_direction": "NONE", "is_intersection": False,
                           "has_traffic_control": False, "predecessors": [], "successors": [],
                           "left_boundary": strings(left), "right_boundary": strings(right)}
                 for lane_id, (lane_type, left, right) in MAP_LANES.items()}
        areas = {kind: {k: {"polygon": strings(p)} for k, p in polys.items()} for kind, polys in MAP_AREAS.items()}
        return self.write(f"maps/{name}.json", {"LANE": lanes, **areas})

    def build(self) -> "Root":
        for side, frame_id in self.ids.items():
            self.write(f"{SIDE_DIRS[side]}/data_info.json", [self.side_record(side, frame_id, TIMESTAMPS_US[side])])
            for name in CALIB_NAMES[side]:
                if name != "camera_intrinsic":
                    self.write_calib(name)
            self.write_intrinsic(side)
        self.write(self.label_rel(VEHICLE), [label_object("Car", VEHICLE_BOX, token="46870de4", track_id="002762")])
        self.write(self.label_rel(INFRASTRUCTURE),
                   [label_object("Pedestrian", INFRA_BOX, token="9a1c", track_id="013355")])
        if self.variant == SPD:
            coop = [label_object("Car", VEHICLE_BOX, from_side="coop", veh_track_id="002762", inf_track_id="013356",
                                 veh_frame_id=self.veh_id, inf_frame_id=self.inf_id,
                                 veh_pointcloud_timestamp=str(TIMESTAMPS_US[VEHICLE]),
                                 inf_pointcloud_timestamp=str(TIMESTAMPS_US[INFRASTRUCTURE]))]
            self.write_map()
        else:
            coop = [self.world_label("Car", VEHICLE_BOX)]
        self.write(self.coop_label_rel, coop)
        self.write("cooperative/data_info.json", [self.pair])
        return self

    def dataset(self) -> Dataset:
        return Dataset(self.path)


@pytest.fixture
def make_root(tmp_path: Path) -> Callable[..., Root]:
    """``make_root(variant=SPD, pair=None, name="root")``: a built minimal root under ``tmp_path``."""
    def make(variant: str = SPD, pair: dict | None = None, name: str = "root") -> Root:
        return Root(tmp_path / name, variant, pair).build()
    return make
