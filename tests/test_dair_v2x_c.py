"""DAIR-V2X-C roots: the synthetic writer's DAIR-V2X-C layout, and what a root of it lacks
(track ids, maps) through perception, the metrics and both nodes."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from evaluation.pair import free_port, run_pair
from evaluation.planning import PlanningAccumulator
from evaluation.reports import VehicleReport
from evaluation.run_metrics import NO_MAP, NO_TRACK_IDS
from models.perception import PerceptionSource, SensorFrame, build_perception
from models.perception.emulated import EmulatedPerception, NoiseModel
from scenarios.calib import DAIR_V2X_C, SPD
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.geometry import VEHICLE_GRID
from scenarios.labels import LabelSet, ObjectLabel
from scenarios.resolve import resolve_scene
from scenarios.synthetic.dair_layout import rewrite_as_dair_v2x_c

# the built-in scene (its V2X-Seq-SPD root; the same root rewritten is the DAIR-V2X-C one), its first 12 s: in
# them the tracker continues a track wherever the label ids do (later a parked car hidden for longer than the
# tracker keeps a track comes back under a new id, and the two layouts' noise draws part)
SCENE = "occluded-crossing@12s"
COOPERATIVE_KEYS = {"infrastructure_image_path", "infrastructure_pointcloud_path", "vehicle_image_path",
                    "vehicle_pointcloud_path", "cooperative_label_path", "system_error_offset"}


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    spd = resolve_scene(SCENE).root
    dair = tmp_path_factory.mktemp("dair") / "root"
    shutil.copytree(spd, dair)
    rewrite_as_dair_v2x_c(dair)
    return {SPD: spd, DAIR_V2X_C: dair}


def _json(path):
    return json.loads(path.read_text())


# --- the layout --------------------------------------------------------------------
def test_the_rewritten_root_is_laid_out_as_the_dair_v2x_c_release(roots):
    root = roots[DAIR_V2X_C]
    assert not (root / "maps").exists() and not (root / "cooperative" / "label").exists()
    pairs = _json(root / "cooperative" / "data_info.json")
    assert all(set(p) == COOPERATIVE_KEYS for p in pairs)
    assert pairs[0]["cooperative_label_path"].startswith("cooperative/label_world/")
    vehicle, infra = (_json(root / side / "data_info.json") for side in ("vehicle-side", "infrastructure-side"))
    for record in vehicle + infra:
        assert {"batch_id", "batch_start_id", "batch_end_id"} <= set(record)
        assert not {"frame_id", "sequence_id", "num_frames"} & set(record)
    assert all("label_lidar_std_path" in r for r in vehicle)   # the key the release's code reads
    assert all("label_lidar_path" in r and "label_lidar_std_path" not in r and "valid_batch_splits" in r
               for r in infra)                                   # the key its README documents
    label = _json(root / "vehicle-side" / vehicle[50]["label_lidar_std_path"])[0]
    assert "track_id" not in label and "token" not in label
    assert isinstance(label["3d_location"]["x"], str) and isinstance(label["rotation"], str)
    assert "relative_error" in _json(root / "infrastructure-side" / infra[0]["calib_virtuallidar_to_world_path"])
    world = _json(root / pairs[50]["cooperative_label_path"])[0]
    assert np.array(world["world_8_points"]).shape == (8, 3) and "track_id" not in world


def test_both_layouts_hold_the_same_frames_pose_chain_and_labels(roots):
    spd, dair = Dataset(roots[SPD]), Dataset(roots[DAIR_V2X_C])
    assert (spd.variant, dair.variant) == (SPD, DAIR_V2X_C)
    assert spd.sequences == dair.sequences
    for side in (VEHICLE, INFRASTRUCTURE):
        assert [f.pointcloud_timestamp for f in spd.frames[side].values()] == \
            [f.pointcloud_timestamp for f in dair.frames[side].values()]
    assert len(spd.pairs) == len(dair.pairs) > 100
    for a, b in zip(spd.pairs, dair.pairs):
        assert (a.vehicle_frame, a.infrastructure_frame) == (b.vehicle_frame, b.infrastructure_frame)
        np.testing.assert_allclose(dair.pose_chain(b).T_inf_veh, spd.pose_chain(a).T_inf_veh, rtol=0, atol=1e-9)
        ours, theirs = spd.cooperative_labels(a).objects, dair.cooperative_labels(b).objects
        assert [o.category for o in ours] == [o.category for o in theirs]
        assert all(o.track_id is None for o in theirs)
        cars = [i for i, o in enumerate(ours) if o.category == "car"]  # l > w: the 8 corners give the same box
        np.testing.assert_allclose([theirs[i].box for i in cars], [ours[i].box for i in cars], rtol=0, atol=1e-6)
    for side in (VEHICLE, INFRASTRUCTURE):  # the side labels' numbers, stored as strings, read back exactly
        frame = next(iter(spd.frames[side].values()))
        theirs = dair.labels(dair.frame(side, frame.frame_id)).objects
        assert [o.box for o in spd.labels(frame).objects] == [o.box for o in theirs]
        assert all(o.track_id is None for o in theirs)


# --- metrics without a map ----------------------------------------------------------
def test_planning_without_a_drivable_area_scores_l2_and_collisions_and_not_off_road():
    expert = np.stack([2.5 * np.arange(1, 11), np.zeros(10)], axis=1)
    plan = expert + [0.0, 1.0]   # a metre to the left: into the box the expert passes at step 4
    future = [np.array([[12.5, 2.5, 0.8, 4.0, 2.0, 1.6, 0.0]]) if k == 4 else np.zeros((0, 7)) for k in range(10)]
    with_map, without = PlanningAccumulator(), PlanningAccumulator()
    with_map.add_frame(plan, expert, future, np.ones(VEHICLE_GRID.shape, bool))
    without.add_frame(plan, expert, future, None)
    scored, unscored = with_map.summary(), without.summary()
    assert unscored["l2_m"] == scored["l2_m"] and unscored["l2_m"]["avg"] == pytest.approx(1.0)
    assert unscored["collision_rate"] == scored["collision_rate"] and unscored["collision_rate"]["2.5s"] == 20.0
    assert scored["offroad_rate"]["avg"] == 0.0
    assert unscored["offroad_rate"] == {"2.5s": None, "3.5s": None, "4.5s": None, "avg": None}


# --- perception without label ids -------------------------------------------------------
def test_without_label_ids_the_emulated_backend_follows_the_objects_not_their_places_in_the_list():
    """Two cars 8 m apart at 10 m/s, listed in a new order every frame: each keeps its id and
    gets its velocity (list positions would hand the ids back and forth)."""
    labels, frames = {}, []
    for k in range(40):
        cars = [ObjectLabel("Car", "car", (20.0 + k, y, -1.0, 4.5, 1.8, 1.5, 0.0)) for y in (-4.0, 4.0)]
        labels[f"{k:06d}"] = LabelSet("", tuple(cars[::-1] if k % 2 else cars))
        frames.append(SensorFrame(VEHICLE, f"{k:06d}", np.eye(4), 100_000 * k))
    perception = EmulatedPerception(NoiseModel(nominal_range=80.0, false_positives=0.0, id_switch=0.0), 3,
                                    lambda frame: labels[frame.frame_id])
    object_of_id, detected = {}, 0
    for frame in frames:
        dets = perception.perceive(frame)
        detected += len(dets)
        for track, y in zip(dets.track_ids.tolist(), dets.boxes[:, 1]):
            assert object_of_id.setdefault(track, int(y > 0)) == int(y > 0)
    assert len(object_of_id) == 2
    np.testing.assert_allclose(dets.velocities, [[10.0, 0.0]] * len(dets), atol=1.0)
    assert perception.summary() == {"backend": "emulated", "ids_from_labels": 0, "ids_from_tracker": detected}


def test_where_the_tracker_agrees_with_the_label_ids_the_noise_is_the_same_draw_for_draw(roots):
    """On this scene the tracker continues a track wherever the label ids do, so the vehicle's
    perception of the two layouts draws the same noise: the same boxes and scores in every frame."""
    perceived = {}
    for variant, root in roots.items():
        dataset = Dataset(root)
        perception = build_perception("emulated", PerceptionSource(dataset, VEHICLE, 0, SCENE))
        perceived[variant] = [perception.perceive(SensorFrame.of(dataset, f))
                              for f in dataset.sequence_frames(VEHICLE, dataset.sequences[0])]
        counts = perception.summary()   # hundreds of objects' ids over the 120 frames, each way
        assert counts["ids_from_tracker" if variant == DAIR_V2X_C else "ids_from_labels"] > 500
        assert counts["ids_from_labels" if variant == DAIR_V2X_C else "ids_from_tracker"] == 0
    for ours, theirs in zip(perceived[SPD], perceived[DAIR_V2X_C]):
        np.testing.assert_array_equal(theirs.boxes, ours.boxes)
        np.testing.assert_array_equal(theirs.scores, ours.scores)


# --- both nodes on a DAIR-V2X-C root -------------------------------------------------------
def _drive_alone(scene: str, out: Path, tag: str) -> subprocess.Popen:
    """vehicle-node by itself, on a zenoh session of its own: with ``--fusion none`` it uses nothing
    from the wire, so its metrics are those it has beside an infrastructure, at a node's less cost."""
    command = [sys.executable, "-m", "vehicle_node.cli", "--scene", scene, "--fusion", "none", "--clock", "lockstep",
               "--wait-infra", "0", "--listen", f"tcp/127.0.0.1:{free_port()}", "--report", str(out / f"{tag}.json")]
    with open(out / f"{tag}.log", "w") as log:
        return subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT)


@pytest.fixture(scope="module")
def runs(roots, tmp_path_factory):
    out = tmp_path_factory.mktemp("dair-runs")
    alone = {variant: _drive_alone(str(root), out, f"none-{variant}") for variant, root in roots.items()}
    try:
        fused = run_pair(str(roots[DAIR_V2X_C]), out, tag="univ2x", timeout_s=300.0)
        for variant, process in alone.items():
            assert process.wait(timeout=300) == 0, (out / f"none-{variant}.log").read_text()[-3000:]
    finally:
        for process in alone.values():
            if process.poll() is None:
                process.kill()
                process.wait()
    return {"univ2x": fused, **{f"none-{v}": VehicleReport.from_json((out / f"none-{v}.json").read_text())
                                for v in alone}}


def test_both_nodes_replay_a_dair_v2x_c_root_in_lockstep(runs, roots):
    vehicle, infra = runs["univ2x"].vehicle, runs["univ2x"].infra
    frames = len(Dataset(roots[DAIR_V2X_C]).frames[VEHICLE])
    assert vehicle.clock == infra.clock == "lockstep" and vehicle.fusion == "univ2x"
    assert vehicle.frames.vehicle == vehicle.frames.in_sequence == frames
    assert vehicle.frames.with_infra >= frames - 2
    wire = vehicle.wire
    assert wire.messages_lost == 0 and wire.messages_rejected == {} and wire.channels_rejected == {}
    assert wire.bytes_received == infra.bytes_sent > 0
    # no map, no lane channel; everything else crosses
    sent = infra.bytes_by_channel
    assert sent["lanes"] == 0 and sent["agents"] > 0 and sent["occupancy"] > 0
    assert runs["univ2x"].infra_log.count("the data set has no map: no lane channel is sent") == 1
    assert runs["univ2x"].vehicle_log.count("the data set has no map") == 1
    for report in (vehicle, infra):
        assert report.perception["ids_from_labels"] == 0 and report.perception["ids_from_tracker"] > 500


def test_on_a_dair_v2x_c_root_univ2x_is_above_none_on_car_ap_and_recall(runs):
    fused, alone = runs["univ2x"].vehicle.metrics.detection, runs[f"none-{DAIR_V2X_C}"].metrics.detection
    assert fused.car_ap > alone.car_ap and fused.car_recall > alone.car_recall


def test_without_track_ids_or_a_map_tracking_mapping_and_off_road_say_why_and_planning_is_scored(runs):
    for report in (runs["univ2x"].vehicle, runs[f"none-{DAIR_V2X_C}"]):
        tracking, planning, mapping = report.metrics.tracking, report.metrics.planning, report.metrics.mapping
        assert tracking.unavailable == NO_TRACK_IDS
        assert all(getattr(tracking, k) is None for k in ("amota", "amotp", "mota", "motp", "ids"))
        assert mapping.unavailable.startswith(NO_MAP) and mapping.iou_lane is mapping.iou_crosswalk is None
        assert planning.unavailable.startswith("offroad_rate: ")
        assert set(planning.offroad_rate.values()) == {None}
        assert 0.0 < planning.l2_m["avg"] < 10.0 and planning.collision_rate["avg"] is not None
    spd = runs[f"none-{SPD}"].metrics  # the same scene with track ids and a map scores them all
    assert spd.tracking.unavailable is None and spd.tracking.amota > 0.5
    assert spd.planning.unavailable is None and spd.planning.offroad_rate["avg"] is not None
    assert "unavailable" not in spd.to_dict()["tracking"]   # (written only where there is a why)


def test_with_fusion_none_both_layouts_give_the_same_car_ap(runs):
    """The pose chain, labels and (the tracker agreeing with the label ids) the noise are the same;
    only the layout differs."""
    spd, dair = (runs[f"none-{v}"].metrics.detection for v in (SPD, DAIR_V2X_C))
    assert dair.car_gt == spd.car_gt > 250   # of the 120 frames
    assert (dair.car_ap, dair.car_recall) == (spd.car_ap, spd.car_recall)
