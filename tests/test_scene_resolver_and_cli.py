"""``--scene`` resolution and the ``python -m scenarios`` commands, as a user runs them."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import numpy as np
import pytest

from scenarios import resolve
from scenarios.dataset import Dataset
from scenarios.resolve import SceneError, resolve_scene
from scenarios.synthetic.writer import generate


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("V2X_SCENE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def root():
    return resolve_scene("occluded-crossing").root  # the session's, which other modules' runs share


def _run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "scenarios", *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ, **(env or {})})


def test_builtin_scene_is_generated_once_then_reused(cache):
    first = resolve_scene("right-turn:4@2s")
    assert first.root.parent == cache and first.sequence == "0004"
    stamp = (first.root / "cooperative" / "data_info.json").stat().st_mtime_ns
    again = resolve_scene("right-turn:4@2s")
    assert again.root == first.root
    assert (again.root / "cooperative" / "data_info.json").stat().st_mtime_ns == stamp
    assert not [p for p in cache.iterdir() if p.is_dir() and p.name.startswith(".")]  # no staging folder left
    assert resolve_scene("right-turn@2s").root == resolve_scene("right-turn:0@2s").root != first.root  # seed 0
    assert resolve_scene("right-turn:4@1s").root != first.root  # its length is part of the key


def test_two_resolving_the_same_new_scene_at_once_generate_it_once(cache, monkeypatch):
    calls = []
    monkeypatch.setattr(resolve, "generate", lambda *args: calls.append(args) or generate(*args))
    start, roots = threading.Barrier(2, timeout=60), []

    def resolving():
        start.wait()
        roots.append(resolve_scene("straight:3@1s").root)

    threads = [threading.Thread(target=resolving) for _ in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    assert len(calls) == 1 and len(roots) == 2 and roots[0] == roots[1]
    assert Dataset(roots[0]).frames["vehicle"]


def test_a_scene_s_first_seconds_are_the_whole_scene_s_frames(root, tmp_path):
    """The same agents, traffic and capture times: every frame's files as in the whole scene."""
    short = generate("occluded-crossing", 0, tmp_path / "short", first_s=3.0, pointclouds=False)
    whole, cut = Dataset(root), Dataset(short)
    assert len(cut.frames["vehicle"]) == 30 and 0 < len(cut.frames["infrastructure"]) <= 31
    assert list(cut.frames["vehicle"]) == list(whole.frames["vehicle"])[:30]
    per_frame = [p.relative_to(short) for p in short.rglob("*.json") if p.parent.name != short.name
                 and p.name != "data_info.json"]
    assert len(per_frame) > 30 * 6
    assert all((short / rel).read_bytes() == (root / rel).read_bytes() for rel in per_frame)


def test_dataset_root_and_sequence(root):
    assert resolve_scene(str(root)).sequence == "0000"
    assert resolve_scene(f"{root}:0000").root == root
    with pytest.raises(SceneError, match="no sequence '0042'"):
        resolve_scene(f"{root}:0042")


@pytest.mark.parametrize("value, message", [("nowhere", "neither a built-in scene"),
                                            ("straight:abc", "not an integer"),
                                            ("straight:-1", ">= 0"),
                                            ("/no/such/dir:0000", "neither a built-in scene"),
                                            ("straight@6", "not a number of seconds"),
                                            ("straight:1@6m", "not a number of seconds"),
                                            ("straight@0s", r"must be in \(0, 18\]"),
                                            ("straight@18.5s", r"must be in \(0, 18\]")])
def test_bad_scene_values_say_what_is_wrong(cache, value, message):
    with pytest.raises(SceneError, match=message):
        resolve_scene(value)


def test_info_json_has_the_promised_keys(root):
    out = _run("info", str(root), "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    for key in ("vehicle_frames", "infrastructure_frames", "cooperative_pairs", "sequences",
                "objects_by_class", "infra_only_share"):
        assert key in summary
    ds = Dataset(root)
    assert summary["vehicle_frames"] == len(ds.frames["vehicle"]) == 180
    assert summary["cooperative_pairs"] == len(ds.pairs)
    assert set(summary["objects_by_class"]) == {"vehicle", "infrastructure"}
    assert summary["objects_by_class"]["vehicle"]["car"] > 0
    assert summary["infra_only_share"]["0000"] > 0.0


def test_info_text_names_the_infra_only_share(root):
    out = _run("info", str(root))
    assert out.returncode == 0, out.stderr
    assert "infra-only" in out.stdout and "%" in out.stdout


def test_pose_json_matches_the_reader(root):
    ds = Dataset(root)
    pair = ds.pairs[40]
    out = _run("pose", str(root), pair.vehicle_frame, "--json")
    assert out.returncode == 0, out.stderr
    T = np.array(json.loads(out.stdout)["T_inf_veh"])
    assert T.shape == (4, 4)
    np.testing.assert_allclose(T, ds.pose_chain(pair).T_inf_veh, atol=1e-8)
    text = _run("pose", str(root), pair.vehicle_frame)
    assert "lidar_to_novatel" in text.stdout and "system_error_offset" in text.stdout


def test_errors_are_one_line_not_tracebacks(tmp_path, root):
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    for args, message in ((["make", "--out", str(tmp_path / "full")], "not empty"),
                          (["pose", str(root), "999999"], "no cooperative pair"),
                          (["info", str(tmp_path / "missing")], "neither a built-in scene")):
        out = _run(*args)
        assert out.returncode == 2
        assert message in out.stderr and "Traceback" not in out.stderr


def test_make_writes_a_root_the_reader_loads(tmp_path):
    out = _run("make", "--scene", "straight", "--seed", "5", "--seconds", "4", "--out", str(tmp_path / "s"),
               "--no-pointclouds")
    assert out.returncode == 0, out.stderr
    ds = Dataset(tmp_path / "s")
    assert ds.variant == "v2x-seq-spd" and ds.sequences == ["0005"] and len(ds.pairs) == 40
    assert not list((tmp_path / "s").rglob("*.pcd"))
    out = _run("make", "--seconds", "40", "--out", str(tmp_path / "long"))
    assert out.returncode == 2 and "lasts 18 s" in out.stderr and "Traceback" not in out.stderr


@pytest.fixture(scope="module")
def with_clouds(tmp_path_factory):
    """A short root written by ``make`` with both sides' point clouds."""
    out = tmp_path_factory.mktemp("clouds") / "root"
    done = _run("make", "--scene", "occluded-crossing", "--seconds", "1.5", "--out", str(out))
    assert done.returncode == 0 and "with point clouds" in done.stdout, done.stderr
    return Dataset(out)


@pytest.mark.parametrize("side", ["vehicle", "infrastructure"])
def test_points_json_counts_and_ranges_a_frame(with_clouds, side):
    frame = next(iter(with_clouds.frames[side].values()))
    out = _run("points", str(with_clouds.root), "--side", side, frame.frame_id, "--json")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    points = with_clouds.points(frame)
    assert summary["count"] == len(points) > 20_000 and summary["fields"] == ["x", "y", "z", "intensity"]
    assert summary["encoding"] == "binary_compressed"
    for k, field in enumerate(summary["fields"]):
        assert summary["min"][field] == pytest.approx(float(points[:, k].min()))
        assert summary["max"][field] == pytest.approx(float(points[:, k].max()))
    assert 0.0 <= summary["min"]["intensity"] and summary["max"]["intensity"] <= 255.0


def test_view_draws_both_clouds_and_every_side_s_labels(with_clouds, tmp_path):
    import cv2

    pair = with_clouds.pairs[-1]
    out = _run("view", str(with_clouds.root), pair.vehicle_frame, "--out", str(tmp_path / "pair.png"))
    assert out.returncode == 0, out.stderr
    for what in ("vehicle points", "infrastructure points", "vehicle labels", "infrastructure labels",
                 "cooperative labels"):
        assert what in out.stdout
    image = cv2.imread(str(tmp_path / "pair.png"))
    assert image is not None and image.shape[0] > 500 and image.std() > 5


def test_a_missing_cloud_is_one_line_naming_the_file(with_clouds, tmp_path):
    frame = next(iter(with_clouds.frames["vehicle"].values()))
    out = _run("points", str(tmp_path / "no-root"), frame.frame_id)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    made = _run("make", "--scene", "straight", "--seconds", "0.3", "--out", str(tmp_path / "bare"), "--no-pointclouds")
    assert made.returncode == 0, made.stderr
    out = _run("points", str(tmp_path / "bare"), "000000")
    assert out.returncode == 2 and "velodyne/000000.pcd" in out.stderr and "not found" in out.stderr
    assert "Traceback" not in out.stderr
