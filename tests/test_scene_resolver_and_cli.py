"""``--scene`` resolution and the ``python -m scenarios`` commands, as a user runs them."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from scenarios.dataset import Dataset
from scenarios.resolve import SceneError, resolve_scene
from scenarios.synthetic.writer import generate


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("V2X_SCENE_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return generate("occluded-crossing", 0, tmp_path_factory.mktemp("scene"))


def _run(*args, env=None):
    return subprocess.run([sys.executable, "-m", "scenarios", *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ, **(env or {})})


def test_builtin_scene_is_generated_once_then_reused(cache):
    first = resolve_scene("right-turn:4")
    assert first.root.parent == cache and first.sequence == "0004"
    stamp = (first.root / "cooperative" / "data_info.json").stat().st_mtime_ns
    again = resolve_scene("right-turn:4")
    assert again.root == first.root
    assert (again.root / "cooperative" / "data_info.json").stat().st_mtime_ns == stamp
    assert not [p for p in cache.iterdir() if p.name.startswith(".")]  # no staging folder left behind
    assert resolve_scene("right-turn").root != first.root  # seed 0 by default


def test_dataset_root_and_sequence(root):
    assert resolve_scene(str(root)).sequence == "0000"
    assert resolve_scene(f"{root}:0000").root == root
    with pytest.raises(SceneError, match="no sequence '0042'"):
        resolve_scene(f"{root}:0042")


@pytest.mark.parametrize("value, message", [("nowhere", "neither a built-in scene"),
                                            ("straight:abc", "not an integer"),
                                            ("straight:-1", ">= 0"),
                                            ("/no/such/dir:0000", "neither a built-in scene")])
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
    out = _run("make", "--scene", "straight", "--seed", "5", "--out", str(tmp_path / "s"))
    assert out.returncode == 0, out.stderr
    ds = Dataset(tmp_path / "s")
    assert ds.variant == "v2x-seq-spd" and ds.sequences == ["0005"] and len(ds.pairs) == 180
