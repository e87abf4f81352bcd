"""A bad file in a data-set root never ends a replay: each kind is left out, said once, counted
under its reason (``scenarios.skips``), and both nodes run to the end and write their reports.

Known answers for each reason on a short built-in scene's root with its clouds (copied, then
broken), both nodes as processes on one root broken in every way at once against the clean root,
and a seeded fuzz over the reader's per-frame paths.
"""
from __future__ import annotations

import json
import os
import random
import shutil
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from evaluation.ground_truth import SequenceTruth
from evaluation.pair import run_pair
from models.perception import PerceptionSource, SensorFrame, build_perception
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.errors import CalibrationError, DatasetError
from scenarios.resolve import resolve_scene
from scenarios.skips import COOPERATIVE, REASONS, Skip, SkipLedger
from vehicle_node.pipeline import VehiclePipeline

# the two ways a node reads its sensor (VehiclePipeline.sensor takes the pipeline: these stand for one):
# the lidar backend's cloud, the emulated backend's own labels
LIDAR = SimpleNamespace(perception=SimpleNamespace(read=SensorFrame.with_cloud))


def emulated(dataset: Dataset, side: str) -> SimpleNamespace:
    return SimpleNamespace(perception=build_perception("emulated", PerceptionSource(dataset, side, 0, "bad-files")))

SCENE = "occluded-crossing@3s"


@pytest.fixture(scope="module")
def scene_root() -> Path:
    return resolve_scene(SCENE, pointclouds=True).root


@pytest.fixture
def root(scene_root, tmp_path) -> Path:
    """A copy of the scene's root, to break."""
    return Path(shutil.copytree(scene_root, tmp_path / "root"))


def side_frames(root: Path, side: str) -> list[dict]:
    return json.loads((root / f"{side}-side" / "data_info.json").read_text())


def path_of(root: Path, side: str, k: int, key: str) -> Path:
    """The file the side's k-th record names under ``key`` (``pointcloud_path``, ``calib_..._path``...)."""
    return root / f"{side}-side" / side_frames(root, side)[k][key]


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def edit_json(path: Path, change) -> None:
    records = json.loads(path.read_text())
    change(records)
    path.write_text(json.dumps(records))


def said(messages: list[str]) -> SkipLedger:
    return SkipLedger(messages.append)


# --- the ledger ---------------------------------------------------------------------------------
def test_the_ledger_says_the_first_of_each_side_s_reason_once_and_counts_them_all():
    messages: list[str] = []
    ledger = said(messages)
    for k in range(3):
        ledger.skip(VEHICLE, Skip.SENSOR, DatasetError(f"v/{k}.pcd", None, "point cloud file not found"))
    ledger.skip(INFRASTRUCTURE, Skip.SENSOR, DatasetError("i/0.pcd", None, "not a readable PCD file"))
    assert ledger.counts[VEHICLE] == {"sensor_unreadable": 3, "calibration_unreadable": 0, "record_malformed": 0}
    assert ledger.counts[INFRASTRUCTURE]["sensor_unreadable"] == 1
    assert messages == ["vehicle sensor unreadable: v/0.pcd: point cloud file not found; that frame has no "
                        "detections from that side (further ones are only counted)",
                        "infrastructure sensor unreadable: i/0.pcd: not a readable PCD file; that frame has no "
                        "detections from that side (further ones are only counted)"]
    with pytest.raises(ValueError, match="cooperative files are never left out as sensor_unreadable"):
        ledger.skip(COOPERATIVE, Skip.SENSOR, DatasetError("x", None, "y"))
    assert {side: sorted(r) for side, r in SkipLedger(print).counts.items()} == \
        {side: sorted(r) for side, r in REASONS.items()}


# --- each reason, known answers -----------------------------------------------------------------
@pytest.mark.parametrize("side", [VEHICLE, INFRASTRUCTURE])
def test_a_malformed_side_record_leaves_its_frame_out(root, side):
    frame_id = side_frames(root, side)[4]["frame_id"]
    edit_json(root / f"{side}-side" / "data_info.json", lambda r: r[4].update(pointcloud_timestamp="soon"))
    ds = Dataset(root)
    assert frame_id not in ds.frames[side] and len(ds.frames[side]) == 29
    (record, *pairs) = ds.skipped
    assert (record.side, record.reason) == (side, Skip.RECORD)
    assert str(root / f"{side}-side" / "data_info.json") in str(record.error)
    assert "[4].pointcloud_timestamp" in str(record.error)
    # the pairs naming it are left out with it
    assert pairs and all((p.side, p.reason) == (COOPERATIVE, Skip.PAIR) and frame_id in str(p.error) for p in pairs)
    assert frame_id not in {getattr(p, f"{side}_frame") for p in ds.pairs}


def test_a_malformed_pairing_record_leaves_its_pair_out(root):
    edit_json(root / "cooperative" / "data_info.json",
              lambda r: r[7]["system_error_offset"].update(delta_x="abc"))
    ds = Dataset(root)
    (skipped,) = ds.skipped
    assert (skipped.side, skipped.reason) == (COOPERATIVE, Skip.PAIR)
    assert "[7].system_error_offset.delta_x" in str(skipped.error)
    assert len(ds.pairs) == 29 and ds.pair_or_none("000007") is None


def test_a_frame_whose_calibration_cannot_be_read_is_left_out_by_its_side(root):
    path_of(root, VEHICLE, 8, "calib_novatel_to_world_path").write_text("{not json")
    ds = Dataset(root)
    sequence = ds.sequences[0]
    ds.keep_posed_frames(VEHICLE, sequence)
    (skipped,) = ds.skipped
    assert (skipped.side, skipped.reason) == (VEHICLE, Skip.CALIBRATION) and "not valid JSON" in str(skipped.error)
    assert [f.frame_id for f in ds.sequence_frames(VEHICLE, sequence)] == [f"{k:06d}" for k in range(30) if k != 8]


@pytest.mark.parametrize("side, link", [(VEHICLE, "lidar_to_novatel"), (INFRASTRUCTURE, "virtuallidar_to_world")])
def test_static_calibration_unreadable_at_the_start_is_fatal_and_later_only_skipped(root, side, link):
    later = path_of(root, side, 3, f"calib_{link}_path")
    later.unlink()
    ds = Dataset(root)
    sequence = ds.sequences[0] if side == VEHICLE else ds.units(ds.sequences[0])[0]
    ds.keep_posed_frames(side, sequence)
    assert [s.reason for s in ds.skipped] == [Skip.CALIBRATION] and "file not found" in str(ds.skipped[0].error)
    path_of(root, side, 0, f"calib_{link}_path").write_text("[]")
    with pytest.raises(CalibrationError, match=f"{link}.*expected an object holding 'rotation'") as info:
        Dataset(root).keep_posed_frames(side, sequence)
    assert info.value.link == link


def test_unreadable_cooperative_labels_leave_the_frame_out_of_the_metrics(root):
    (root / "cooperative" / "label" / "000012.json").write_text('[{"type": "Car", ')
    ds = Dataset(root)
    messages: list[str] = []
    ledger = said(messages)
    truth = SequenceTruth(ds, ds.sequences[0], ledger)
    assert truth.at(12) is None and truth.at(11) is not None and truth.at(13) is not None
    assert ledger.counts[COOPERATIVE] == {"pair_malformed": 0, "labels_unreadable": 1}
    assert "000012.json: not valid JSON" in messages[0] and "left out of the metrics" in messages[0]
    with pytest.raises(DatasetError, match="000012.json"):   # without a ledger: the error itself
        SequenceTruth(ds, ds.sequences[0]).at(12)


@pytest.mark.parametrize("breaking", ["truncated", "not-a-pcd", "deleted"])
def test_an_unreadable_cloud_is_a_sensor_that_saw_nothing(root, breaking):
    pcd = path_of(root, VEHICLE, 5, "pointcloud_path")
    breaks = {"truncated": truncate, "not-a-pcd": lambda p: p.write_text("VERSION 0.7\nhello"), "deleted": Path.unlink}
    breaks[breaking](pcd)
    ds = Dataset(root)
    sensor = SensorFrame.of(ds, ds.frame(VEHICLE, "000005"))
    with pytest.raises(DatasetError, match=str(pcd)):
        sensor.cloud()
    ledger = said([])
    seen = VehiclePipeline.sensor(LIDAR, sensor, ledger)
    assert seen.points.shape == (0, 4) and seen.blind and ledger.counts[VEHICLE]["sensor_unreadable"] == 1
    fine = VehiclePipeline.sensor(LIDAR, SensorFrame.of(ds, ds.frame(VEHICLE, "000006")), ledger)
    assert len(fine.points) > 1000 and ledger.counts[VEHICLE]["sensor_unreadable"] == 1
    assert VehiclePipeline.sensor(emulated(ds, VEHICLE), sensor, ledger) is sensor   # it reads no cloud


def test_unreadable_side_labels_are_the_emulated_backend_s_sensor_that_saw_nothing(root):
    (root / "vehicle-side" / "label" / "lidar" / "000005.json").write_text('[{"type": "Car"')
    ds = Dataset(root)
    ledger, backend = said([]), emulated(ds, VEHICLE)
    seen = VehiclePipeline.sensor(backend, SensorFrame.of(ds, ds.frame(VEHICLE, "000005")), ledger)
    assert seen.blind and ledger.counts[VEHICLE]["sensor_unreadable"] == 1
    assert len(backend.perception.perceive(seen)) == 0 and len(backend.perception.obstacles(seen)) == 0
    fine = VehiclePipeline.sensor(backend, SensorFrame.of(ds, ds.frame(VEHICLE, "000006")), ledger)
    assert len(backend.perception.perceive(fine)) > 0 and ledger.counts[VEHICLE]["sensor_unreadable"] == 1


# --- both nodes, every kind of bad file at once -----------------------------------------------------
def break_every_kind(root: Path) -> dict:
    """One bad file of each kind; the counts each node's report must give."""
    truncate(path_of(root, VEHICLE, 5, "pointcloud_path"))
    path_of(root, VEHICLE, 20, "pointcloud_path").unlink()
    path_of(root, INFRASTRUCTURE, 10, "pointcloud_path").write_bytes(b"\x00garbage" * 100)
    path_of(root, VEHICLE, 8, "calib_novatel_to_world_path").write_text("{broken")
    path_of(root, INFRASTRUCTURE, 17, "calib_virtuallidar_to_world_path").write_text('{"rotation": 1}')
    (root / "cooperative" / "label" / "000012.json").write_text("[{")
    edit_json(root / "cooperative" / "data_info.json", lambda r: r[24].update(system_error_offset="east"))
    edit_json(root / "infrastructure-side" / "data_info.json", lambda r: r[25].pop("pointcloud_timestamp"))
    # both nodes open the whole root: the record and the pairs (the one broken, the one naming the
    # unit's frame left out) are left out by each; only the vehicle reads the labels
    record, pairs = {"record_malformed": 1}, {"pair_malformed": 2}
    return {
        "vehicle": {"vehicle": {"sensor_unreadable": 2, "calibration_unreadable": 1, "record_malformed": 0},
                    "infrastructure": {"sensor_unreadable": 0, "calibration_unreadable": 0, **record},
                    "cooperative": {**pairs, "labels_unreadable": 1}},
        "infra": {"vehicle": {"sensor_unreadable": 0, "calibration_unreadable": 0, "record_malformed": 0},
                  "infrastructure": {"sensor_unreadable": 1, "calibration_unreadable": 1, **record},
                  "cooperative": {**pairs, "labels_unreadable": 0}},
    }


def test_a_root_with_every_kind_of_bad_file_replays_to_the_end_through_both_nodes(root, scene_root, tmp_path):
    expected = break_every_kind(root)
    clean = run_pair(str(scene_root), tmp_path / "clean", tag="clean", timeout_s=240)
    broken = run_pair(str(root), tmp_path / "broken", tag="broken", timeout_s=240)
    for name, report in (("vehicle", broken.vehicle), ("infra", broken.infra)):
        assert report.skipped == expected[name], name
    assert not any(n for counts in clean.vehicle.skipped.values() for n in counts.values())
    assert not any(n for counts in clean.infra.skipped.values() for n in counts.values())
    # the vehicle left out the frame it has no pose for, and scored all but those without truth
    assert broken.vehicle.frames.in_sequence == 29 and broken.vehicle.frames.vehicle == 29
    assert not broken.vehicle.interrupted
    assert broken.infra.captures == clean.infra.captures - 3   # one unreadable, one unposed, one record
    # what the broken run misses beside the clean one is at most the cars of the two frames its
    # sensor could not read (the unit's queries find some of them); a missed car costs the 11-point
    # AP up to a tenth where the clean run finds every car, so recall is what is bounded
    broken_cars, clean_cars = broken.vehicle.metrics.detection, clean.vehicle.metrics.detection
    missed = round((1 - broken_cars.car_recall) * broken_cars.car_gt) - \
        round((1 - clean_cars.car_recall) * clean_cars.car_gt)
    ds = Dataset(scene_root)
    truth = SequenceTruth(ds, ds.sequences[0])
    blind = [i for i, f in enumerate(truth.frames) if f.frame_id in {side_frames(scene_root, VEHICLE)[k]["frame_id"]
                                                                     for k in (5, 20)}]
    blind_cars = sum(int(((t.classes == CLASS_INDEX["car"]) & (np.abs(t.boxes[:, :2]) <= 50).all(axis=1)).sum())
                     for t in (truth.at(k) for k in blind))
    assert len(blind) == 2 and 0 <= missed <= blind_cars, (missed, blind_cars)
    assert broken_cars.car_ap >= clean_cars.car_ap - 0.2   # here two cars missed of 52 cost it 0.105
    # the first of each is said, naming the file, and never a traceback
    assert "vehicle sensor unreadable" in broken.vehicle_log and "velodyne/000005.pcd" in broken.vehicle_log
    assert broken.vehicle_log.count("vehicle sensor unreadable") == 1
    assert "infrastructure sensor unreadable" in broken.infra_log
    assert "Traceback" not in broken.vehicle_log + broken.infra_log


# --- fuzz --------------------------------------------------------------------------------------------
FUZZ_CASES = 12      # what bounds the fuzz: about 6 s here
FUZZ_SECONDS = 60.0  # a safety stop only: on a busy machine a case takes twice as long or more


def corrupt(path: Path, rng: random.Random) -> str:
    data = path.read_bytes()
    path.unlink()   # a hard link to the scene's file: never written through
    how = rng.choice(["bytes", "truncate", "delete", "empty"])
    if how == "delete":
        pass
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "truncate":
        path.write_bytes(data[: rng.randrange(max(len(data), 1))])
    else:
        spoiled = bytearray(data)
        for _ in range(rng.randint(1, 16)):
            if spoiled:
                spoiled[rng.randrange(len(spoiled))] = rng.randrange(256)
        path.write_bytes(bytes(spoiled))
    return how


def replay_in_process(root: Path) -> SkipLedger:
    """What a replay reads of a root, per frame, as the nodes read it, on a ledger: opening, the
    poses, each side's clouds and the cooperative labels. Only a ``DatasetError`` of the static
    calibration at the start (or of a whole ``data_info.json``) may end it."""
    ledger = SkipLedger(lambda message: None)
    ds = Dataset(root)
    ledger.took(ds.skipped)
    sequence = ds.sequences[0]
    ds.keep_posed_frames(VEHICLE, sequence)
    ds.keep_posed_frames(INFRASTRUCTURE, ds.units(sequence)[0])
    ledger.took(ds.skipped)
    for side in (VEHICLE, INFRASTRUCTURE):
        labels = emulated(ds, side)
        for frame in ds.sequence_frames(side, sequence if side == VEHICLE else ds.units(sequence)[0]):
            sensor = VehiclePipeline.sensor(LIDAR, SensorFrame.of(ds, frame), ledger)
            assert sensor.points.ndim == 2 and sensor.points.shape[1] == 4
            labels.perception.perceive(VehiclePipeline.sensor(labels, SensorFrame.of(ds, frame), ledger))
    truth = SequenceTruth(ds, sequence, ledger)
    for k in range(len(truth.frames)):
        truth.at(k)
    return ledger


def test_fuzzed_roots_never_end_in_a_traceback(scene_root, tmp_path):
    rng = random.Random(32)
    files = sorted(p.relative_to(scene_root) for p in scene_root.rglob("*") if p.is_file())
    started, cases, fatal = time.monotonic(), 0, 0
    while cases < FUZZ_CASES and time.monotonic() - started < FUZZ_SECONDS:
        root = Path(shutil.copytree(scene_root, tmp_path / f"fuzz{cases}", copy_function=os.link))
        broken = [(rel, corrupt(root / rel, rng)) for rel in rng.sample(files, rng.randint(1, 6))]
        try:
            ledger = replay_in_process(root)
            assert all(n >= 0 for counts in ledger.counts.values() for n in counts.values())
        except CalibrationError as e:   # the one fatal case: a static link of a first frame
            assert e.link in ("lidar_to_novatel", "virtuallidar_to_world"), (broken, e)
            fatal += 1
        except DatasetError as e:   # a whole data_info.json, or the map
            assert e.path.endswith("data_info.json") or "maps" in e.path, (broken, e)
            fatal += 1
        shutil.rmtree(root)
        cases += 1
    assert cases >= 5 and fatal < cases
