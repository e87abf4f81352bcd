"""Every variant of the released files the reader must accept, and the errors it must raise.

Each test builds a minimal root with the ``make_root`` fixture (tests/conftest.py) and rewrites one file.
"""
from __future__ import annotations

import numpy as np
import pytest

from scenarios.calib import DAIR_V2X_C, SPD
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.errors import DatasetError
from scenarios.geometry import VEHICLE_GRID
from scenarios.maps import HDMap, Lane

BOX = (27.07514, 4.712578, -0.922006, 4.251301, 1.8234, 1.570357, -0.034323)
BOX_2 = (-12.5, 8.25, -0.7, 0.8, 0.7, 1.75, 2.6)
BOX_3 = (33.1, -15.4, -0.2, 11.9, 2.9, 3.4, 1.2)
DELETE = "delete the file"


# --- helpers -------------------------------------------------------------------
def setter(*keys, value):
    """A change for ``Root.edit``: ``obj[k0][k1]... = value``."""
    def change(obj):
        *parents, last = keys
        for k in parents:
            obj = obj[k]
        obj[last] = value
    return change


def deleter(*keys):
    def change(obj):
        *parents, last = keys
        for k in parents:
            obj = obj[k]
        del obj[last]
    return change


def both(*changes):
    def change(obj):
        for c in changes:
            c(obj)
    return change


def frame(ds, root, side=VEHICLE):
    return ds.frame(side, root.ids[side])


def calibration(root, side=VEHICLE):
    ds = root.dataset()
    return ds.calibration(frame(ds, root, side))


def vehicle_labels(root, objects=None):
    if objects is not None:
        root.write(root.label_rel(VEHICLE), objects)
    ds = root.dataset()
    return ds.labels(frame(ds, root))


def cooperative_labels(root, objects):
    root.write(root.coop_label_rel, objects)
    ds = root.dataset()
    return ds.cooperative_labels(ds.pair(root.veh_id))


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def cell(x: float, y: float) -> tuple[int, int]:
    """(row, col) of the VEHICLE_GRID cell holding the point, written out: 0.5 m cells from -50 m."""
    return int((y + 50.0) // 0.5), int((x + 50.0) // 0.5)


# --- per-side data_info.json -------------------------------------------------------
@pytest.mark.parametrize("key", ["label_lidar_std_path", "label_lidar_path", None])
def test_label_path_comes_from_either_key(make_root, key):
    root = make_root()
    rel = f"label/{key}/{root.veh_id}.json" if key else f"label/lidar/{root.veh_id}.json"

    def retarget(records):
        records[0].pop("label_lidar_std_path")
        if key:
            records[0][key] = rel

    root.edit("vehicle-side/data_info.json", retarget)
    root.write(f"vehicle-side/{rel}", [root.label_object("Truck", BOX_3)])
    labels = vehicle_labels(root)
    assert labels.path == str(root.path / "vehicle-side" / rel)
    np.testing.assert_allclose(labels.boxes(), [BOX_3])


@pytest.mark.parametrize("num_frames", [210, "210"])
def test_timestamps_are_strings_of_microseconds_and_num_frames_int_or_string(make_root, num_frames):
    root = make_root()
    stamps = {"000872": "1626155123081496", "000870": "1626155122881533", "000871": 1626155122981522}
    records = [dict(root.side_record(VEHICLE, fid, int(ts)), pointcloud_timestamp=ts, num_frames=num_frames)
               for fid, ts in stamps.items()]
    root.write("vehicle-side/data_info.json", records)
    frames = list(root.dataset().frames[VEHICLE].values())
    assert [f.frame_id for f in frames] == ["000870", "000871", "000872"]  # in time order
    assert [f.pointcloud_timestamp for f in frames] == [1626155122881533, 1626155122981522, 1626155123081496]
    assert [f.image_timestamp for f in frames] == [1626155122961011, 1626155123061000, 1626155123160974]
    assert all(type(f.pointcloud_timestamp) is int for f in frames)
    assert {f.sequence for f in frames} == {"0003"}


# --- calibration -------------------------------------------------------------------
CALIB_FORMS = {"nested-3x1": {}, "flat": {"nested": False}, "all-wrapped": {"wrap": True},
               "none-wrapped": {"wrap": False}, "strings": {"strings": True},
               "flat-wrapped-strings": {"nested": False, "wrap": True, "strings": True}}


@pytest.mark.parametrize("form", CALIB_FORMS)
def test_calibration_file_forms(make_root, form):
    root = make_root()
    for name in root.calib:
        root.write_calib(name, **CALIB_FORMS[form])
    veh, inf = calibration(root, VEHICLE), calibration(root, INFRASTRUCTURE)
    links = {**veh.links, **inf.links}
    assert set(links) == set(root.calib)
    for name, T in root.calib.items():
        np.testing.assert_allclose(links[name], T, rtol=0, atol=1e-12, err_msg=name)
    np.testing.assert_allclose(veh.T_sensor_world, root.calib["novatel_to_world"] @ root.calib["lidar_to_novatel"],
                               rtol=0, atol=1e-9)
    np.testing.assert_allclose(inf.T_sensor_world, root.calib["virtuallidar_to_world"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(veh.T_sensor_camera, root.calib["lidar_to_camera"], rtol=0, atol=1e-12)


def test_real_lidar_to_novatel_is_wrapped_in_transform(make_root):
    root = make_root()
    assert set(root.read(root.rel("calib/lidar_to_novatel"))) == {"transform"}
    assert root.read(root.rel("calib/novatel_to_world"))["translation"] == [[2636.19], [1745.02], [21.44]]
    np.testing.assert_allclose(calibration(root).links["lidar_to_novatel"], root.calib["lidar_to_novatel"], atol=1e-12)


@pytest.mark.parametrize("side", [VEHICLE, INFRASTRUCTURE])
@pytest.mark.parametrize("form", ["cam_K", "P", "strings"])
def test_intrinsics_from_cam_K_or_P(make_root, side, form):
    root = make_root()
    root.write_intrinsic(side, form)
    np.testing.assert_allclose(calibration(root, side).camera_K, root.K, rtol=0, atol=1e-12)


# --- cooperative data_info.json ---------------------------------------------------
@pytest.mark.parametrize("offset, expected", [({"delta_x": "-1.02", "delta_y": " 0.62 "}, (-1.02, 0.62)),
                                              ({"delta_x": "", "delta_y": ""}, (0.0, 0.0)), ("", (0.0, 0.0)),
                                              (0, (0.0, 0.0))])
def test_offsets_stored_as_strings_or_empty(make_root, offset, expected):
    root = make_root()
    root.edit("cooperative/data_info.json", setter(0, "system_error_offset", value=offset))
    assert root.dataset().pair(root.veh_id).system_error_offset == expected


# --- labels --------------------------------------------------------------------------
def test_label_numbers_stored_as_strings(make_root):
    root = make_root()
    obj = root.stringify(root.label_object("Car", BOX, track_id="002762", truncated_state=1, occluded_state=2))
    assert obj["3d_location"]["x"] == "27.07514" and obj["truncated_state"] == "1.0"
    (got,) = vehicle_labels(root, [obj]).objects
    assert got.box == BOX
    assert (got.track_id, got.truncated_state, got.occluded_state) == ("002762", 1, 2)


def test_zero_size_boxes_are_skipped_and_counted(make_root):
    root = make_root()
    zero = [root.label_object("Car", BOX[:i] + (size,) + BOX[i + 1:]) for i, size in ((3, 0), (4, "0"), (5, "0.0"))]
    labels = vehicle_labels(root, [zero[0], root.label_object("Van", BOX_3), *zero[1:]])
    assert [o.raw_type for o in labels.objects] == ["Van"]
    assert labels.zero_size_skipped == 3
    assert labels.problems == ()


def test_types_map_to_classes_and_unknown_types_to_none(make_root):
    root = make_root()
    types = {"Car": "car", "Van": "car", "Truck": "car", "Bus": "car", "Cyclist": "bicycle",
             "Tricyclist": "bicycle", "Motorcyclist": "bicycle", "Pedestrian": "pedestrian",
             "Trafficcone": "traffic_cone", "Barrowlist": None, "Unknown_Unmovable": None}
    labels = vehicle_labels(root, [root.label_object(t, BOX) for t in types])
    assert {o.raw_type: o.category for o in labels.objects} == types
    assert labels.ignored_types == 2
    assert len(labels.boxes("car")) == 4 and len(labels.boxes()) == len(types)


def test_one_bad_object_is_reported_and_the_others_kept(make_root):
    root = make_root()
    bad_number = root.label_object("Car", BOX)
    bad_number["3d_location"]["y"] = "abc"
    no_dims = root.label_object("Van", BOX_3)
    del no_dims["3d_dimensions"]
    labels = vehicle_labels(root, [root.label_object("Car", BOX), bad_number,
                                   root.label_object("Pedestrian", BOX_2), no_dims])
    assert [o.raw_type for o in labels.objects] == ["Car", "Pedestrian"]
    np.testing.assert_allclose(labels.boxes(), [BOX, BOX_2])
    path = str(root.path / root.label_rel(VEHICLE))
    assert len(labels.problems) == 2
    for problem, field in zip(labels.problems, ["[1].3d_location.y", "[3].3d_dimensions"]):
        assert path in problem and field in problem


# --- cooperative labels ------------------------------------------------------------
def test_spd_cooperative_labels_keep_sides_and_track_ids(make_root):
    root = make_root()
    objects = [root.label_object("Car", BOX, from_side="coop", veh_track_id="002762", inf_track_id="013356"),
               root.label_object("Cyclist", BOX_2, from_side="veh", veh_track_id="002763", inf_track_id="-1"),
               root.label_object("Bus", BOX_3, from_side="inf", veh_track_id="-1", inf_track_id="013357"),
               root.label_object("Car", BOX, from_side="both")]
    labels = cooperative_labels(root, objects)
    assert [(o.from_side, o.veh_track_id, o.inf_track_id) for o in labels.objects] == \
        [("coop", "002762", "013356"), ("veh", "002763", "-1"), ("inf", "-1", "013357")]
    np.testing.assert_allclose(labels.boxes(), [BOX, BOX_2, BOX_3])  # stored in the vehicle frame: unchanged
    (problem,) = labels.problems
    assert str(root.path / root.coop_label_rel) in problem and "[3].from_side" in problem


@pytest.mark.parametrize("hint, flipped", [(0.0, False), (0.6, False), (np.pi - 0.6, True), (None, None)],
                         ids=["hint-exact", "hint-near", "hint-opposite", "no-hint"])
def test_dair_world_labels_come_back_in_the_vehicle_frame(make_root, hint, flipped):
    root = make_root(DAIR_V2X_C)
    box = (18.4, -6.2, -0.7, 4.6, 1.9, 1.6, 2.9)
    obj = root.world_label("Car", box, hint=hint, order=(5, 2, 7, 0, 3, 6, 1, 4))
    assert np.min(np.abs(obj["world_8_points"])) > 20.0  # truly in the world frame
    (got,) = cooperative_labels(root, [obj]).boxes()
    np.testing.assert_allclose(got[:6], box[:6], rtol=0, atol=1e-6)
    dyaw = wrap(got[6] - box[6])
    if flipped is None:  # without a hint the heading is known up to pi
        assert min(abs(dyaw), abs(wrap(dyaw - np.pi))) < 1e-6
    else:
        assert abs(wrap(dyaw - (np.pi if flipped else 0.0))) < 1e-6


# --- maps ---------------------------------------------------------------------------
def rasterize(root, world_offset=(0.0, 0.0)):
    ds = root.dataset()
    T_world_vehicle = np.linalg.inv(ds.calibration(frame(ds, root)).T_sensor_world)
    hdmap = ds.hd_map(root.sequence, world_offset)
    return hdmap, hdmap.rasterize(T_world_vehicle, VEHICLE_GRID)


def block(rows: range, cols: range) -> np.ndarray:
    out = np.zeros(VEHICLE_GRID.shape, dtype=bool)
    out[rows.start:rows.stop, cols.start:cols.stop] = True
    return out


def test_hd_map_lanes_crosswalks_junctions_rasterize(make_root):
    root = make_root()
    hdmap, layers = rasterize(root)
    assert list(hdmap.lanes) == ["lane_1"] and hdmap.lanes["lane_1"].lane_type == "CITY_DRIVING"
    assert (list(hdmap.crosswalks), list(hdmap.junctions)) == (["cw_1"], ["jn_1"])
    assert hdmap.lanes["lane_1"].left_boundary.shape == (3, 2)
    assert all(layer.shape == (200, 200) for layer in layers.values())
    assert layers["drivable"][cell(10.25, 0.25)] and layers["lane"][cell(10.25, 0.25)]
    assert layers["drivable"][cell(22.0, 6.0)] and not layers["lane"][cell(22.0, 6.0)]
    assert not layers["drivable"][cell(45.25, -45.25)] and not layers["drivable"][cell(0.25, 20.25)]
    # lane x in [-39.8, 39.8], y in [-1.8, 1.8]; crosswalk x in [20.2, 23.8], y in [-7.8, 7.8];
    # junction x in [-29.8, -20.2], y in [5.2, 14.8]: each covers exactly these cells
    lane, crosswalk, junction = block(range(96, 104), range(20, 180)), block(range(84, 116), range(140, 148)), \
        block(range(110, 130), range(40, 60))
    np.testing.assert_array_equal(layers["lane"], lane)
    np.testing.assert_array_equal(layers["crosswalk"], crosswalk)
    np.testing.assert_array_equal(layers["drivable"], lane | crosswalk | junction)
    assert layers["drivable"].sum() == 1280 + 256 - 64 + 400


def test_map_world_offset_shifts_the_map(make_root):
    root = make_root()
    _, reference = rasterize(root)
    offset = (412.5, -287.25)
    root.write_map(world_offset=offset)  # the file now stores world - offset, like the released maps
    _, unshifted = rasterize(root)
    assert not unshifted["drivable"].any()
    hdmap, shifted = rasterize(root, offset)
    for name, layer in reference.items():
        np.testing.assert_array_equal(shifted[name], layer, err_msg=name)
    T = root.T_veh_world
    back = (hdmap.lanes["lane_1"].left_boundary - T[:2, 3]) @ T[:2, :2]  # world -> vehicle frame
    np.testing.assert_allclose(back, [(-39.8, 1.8), (0.0, 1.8), (39.8, 1.8)], atol=1e-5)


# --- errors -----------------------------------------------------------------------
def open_root(root):
    """A malformed record is left out on opening and listed first in ``skipped`` (then the pair
    naming a frame left out): its error, raised here (a whole file that cannot be read raises on opening)."""
    raise root.dataset().skipped[0].error


CALLS = {
    "open": open_root,
    "vehicle calibration": lambda root: calibration(root, VEHICLE),
    "infrastructure calibration": lambda root: calibration(root, INFRASTRUCTURE),
    "vehicle labels": vehicle_labels,
    "map": lambda root: root.dataset().hd_map(root.sequence),
}
ERRORS = {  # id: (variant, file, change, call, what the message must name besides the file)
    "missing-calib-file": (SPD, "calib/novatel_to_world", DELETE, "vehicle calibration", "file not found"),
    "missing-intrinsic-file": (SPD, "intrinsic/infrastructure", DELETE, "infrastructure calibration", "file not found"),
    "missing-label-file": (SPD, "label/vehicle", DELETE, "vehicle labels", "file not found"),
    "missing-side-data-info": (SPD, "infrastructure-side/data_info.json", DELETE, "open", "file not found"),
    "missing-translation": (SPD, "calib/novatel_to_world", deleter("translation"), "vehicle calibration",
                            "translation"),
    "missing-wrapped-rotation": (SPD, "calib/lidar_to_novatel", deleter("transform", "rotation"),
                                 "vehicle calibration", "transform.rotation"),
    "missing-cam_K-and-P": (SPD, "intrinsic/vehicle", deleter("cam_K"), "vehicle calibration", "cam_K"),
    "missing-timestamp": (SPD, "vehicle-side/data_info.json", deleter(0, "pointcloud_timestamp"), "open",
                          "[0].pointcloud_timestamp"),
    "missing-pointcloud-path": (SPD, "infrastructure-side/data_info.json", deleter(0, "pointcloud_path"), "open",
                                "[0].pointcloud_path"),
    "missing-infrastructure-frame": (SPD, "cooperative/data_info.json", deleter(0, "infrastructure_frame"), "open",
                                     "[0].infrastructure_frame"),
    "missing-delta_y": (SPD, "cooperative/data_info.json", deleter(0, "system_error_offset", "delta_y"), "open",
                        "[0].system_error_offset.delta_y"),
    "dair-missing-vehicle-path": (DAIR_V2X_C, "cooperative/data_info.json",
                                  both(setter(0, "vehicle_pointcloud_path", value=""),
                                       deleter(0, "vehicle_image_path")),
                                  "open", "[0].vehicle_pointcloud_path"),
    "dair-path-not-a-string": (DAIR_V2X_C, "cooperative/data_info.json",
                               setter(0, "infrastructure_pointcloud_path", value=16), "open",
                               "[0].infrastructure_pointcloud_path"),
    "pair-not-an-object": (SPD, "cooperative/data_info.json", setter(0, value="000871"), "open", "[0]"),
    "rotation-2x3": (SPD, "calib/virtuallidar_to_world", setter("rotation", value=[[1, 0, 0], [0, 1, 0]]),
                     "infrastructure calibration", "rotation"),
    "rotation-not-a-list": (SPD, "calib/virtuallidar_to_world", setter("rotation", value={"yaw": 1.0}),
                            "infrastructure calibration", "rotation"),
    "translation-2x1": (SPD, "calib/novatel_to_world", setter("translation", value=[[1.0], [2.0]]),
                        "vehicle calibration", "translation"),
    "cam_K-8-numbers": (SPD, "intrinsic/infrastructure", setter("cam_K", value=[1.0] * 8),
                        "infrastructure calibration", "cam_K"),
    "rotation-abc": (SPD, "calib/lidar_to_camera", setter("rotation", 1, 2, value="abc"), "vehicle calibration",
                     "rotation"),
    "wrapped-translation-abc": (SPD, "calib/lidar_to_novatel", setter("transform", "translation", 0, 0, value="abc"),
                                "vehicle calibration", "transform.translation"),
    "offset-abc": (SPD, "cooperative/data_info.json", setter(0, "system_error_offset", "delta_x", value="abc"), "open",
                   "[0].system_error_offset.delta_x"),
    "timestamp-abc": (SPD, "vehicle-side/data_info.json", setter(0, "pointcloud_timestamp", value="abc"), "open",
                      "[0].pointcloud_timestamp"),
    "num_frames-abc": (SPD, "vehicle-side/data_info.json", setter(0, "num_frames", value="abc"), "open",
                       "[0].num_frames"),
    "num_frames-fraction": (SPD, "infrastructure-side/data_info.json", setter(0, "num_frames", value="2.5"), "open",
                            "[0].num_frames"),
    "map-point-abc": (SPD, "maps/yizhuang06.json", setter("LANE", "lane_1", "left_boundary", 0, value="(abc, 1.0)"),
                      "map", "LANE.lane_1.left_boundary[0]"),
    "rotation-scaled": (SPD, "calib/virtuallidar_to_world", setter("rotation", value=(2 * np.eye(3)).tolist()),
                        "infrastructure calibration", "rotation"),
    "rotation-sheared": (SPD, "calib/novatel_to_world", setter("rotation", value=[[1, 0.3, 0], [0, 1, 0], [0, 0, 1]]),
                         "vehicle calibration", "rotation"),
    "rotation-reflection": (SPD, "calib/lidar_to_novatel",
                            setter("transform", "rotation", value=np.diag([1, 1, -1]).tolist()),
                            "vehicle calibration", "transform.rotation"),
}


@pytest.mark.parametrize("variant, target, change, call, named", ERRORS.values(), ids=ERRORS.keys())
def test_malformed_files_raise_dataset_error_naming_file_and_field(make_root, variant, target, change, call, named):
    root = make_root(variant)
    rel = root.rel(target)
    if change == DELETE:
        (root.path / rel).unlink()
    else:
        root.edit(rel, change)
    with pytest.raises(DatasetError) as info:
        CALLS[call](root)
    message = str(info.value)
    assert str(root.path / rel) in message
    assert named in message


def test_overlapping_lanes_rasterize_as_their_union():
    def lane(name, x0, x1, y0, y1):
        return Lane(name, "CITY_DRIVING", np.array([(x0, y1), (x1, y1)]), np.array([(x0, y0), (x1, y0)]))

    # two lanes crossing, as turning lanes do in a junction: the square they share is lane surface too
    hdmap = HDMap(lanes={"a": lane("a", -9.8, 9.8, -0.8, 0.8), "b": lane("b", -0.8, 0.8, -9.8, 9.8)})
    layers = hdmap.rasterize(np.eye(4), VEHICLE_GRID)
    assert layers["lane"][cell(0.25, 0.25)] and layers["drivable"][cell(0.25, 0.25)]
    assert layers["lane"].sum() == 2 * 40 * 4 - 4 * 4
