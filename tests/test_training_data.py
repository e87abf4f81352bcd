"""Training on data-set roots (``python -m training --data ROOT[:SEQUENCE] ...``): a generated root
cut into two sequences trains the occupancy heads on the first and holds the second out, as the
record and the weights say; input training cannot use is one line and exit code 2."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from models.learned import weights
from models.learned.occupancy import GROUP, LearnedOccupancy
from scenarios.resolve import resolve_scene
from training.__main__ import main

SCENE = "straight:1000@8s"   # the training scene the other training tests use: in the run's scene cache
CUT_AT = 40                  # vehicle frames of the first sequence (4 s)


def _write(path: Path, records: list[dict]) -> None:
    path.write_text(json.dumps(records))


def cut_in_two(root: Path) -> None:
    """Make the root's one sequence two: its first ``CUT_AT`` vehicle frames stay ``0000``, the
    rest and every infrastructure frame paired with them become ``0001``."""
    vehicle = json.loads((root / "vehicle-side" / "data_info.json").read_text())
    pairs = json.loads((root / "cooperative" / "data_info.json").read_text())
    infra = json.loads((root / "infrastructure-side" / "data_info.json").read_text())
    later = {r["frame_id"] for r in sorted(vehicle, key=lambda r: int(r["pointcloud_timestamp"]))[CUT_AT:]}
    later_infra = {p["infrastructure_frame"] for p in pairs if p["vehicle_frame"] in later}
    for records, moved in ((vehicle, later), (infra, later_infra)):
        for r in records:
            r["sequence_id"] = "0001" if r["frame_id"] in moved else "0000"
    for p in pairs:
        p["vehicle_sequence"] = p["infrastructure_sequence"] = "0001" if p["vehicle_frame"] in later else "0000"
    _write(root / "vehicle-side" / "data_info.json", vehicle)
    _write(root / "infrastructure-side" / "data_info.json", infra)
    _write(root / "cooperative" / "data_info.json", pairs)


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> dict[str, Path]:
    """``two``: the scene as a root of two sequences; ``mapless``: the same without its maps."""
    base = tmp_path_factory.mktemp("roots")
    two = base / "two-sequences"
    shutil.copytree(resolve_scene(SCENE).root, two, ignore=shutil.ignore_patterns("*.pcd"))
    cut_in_two(two)
    mapless = base / "mapless"
    shutil.copytree(two, mapless)
    shutil.rmtree(mapless / "maps")
    return {"two": two, "mapless": mapless}


@pytest.fixture(scope="module")
def trained(roots, tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("weights")
    run = subprocess.run([sys.executable, "-m", "training", "--group", GROUP, "--data", str(roots["two"]),
                          "--perception", "emulated", "--budget-s", "3", "--out", str(out)],
                         capture_output=True, text=True, timeout=180,
                         env={**os.environ, "V2X_SCENE_POINTCLOUDS": "0"})
    return run, out


def test_a_root_trains_on_its_first_sequence_and_holds_its_last_out(roots, trained):
    run, out = trained
    assert run.returncode == 0, run.stderr
    record = json.loads((out / "training.json").read_text())
    root = str(roots["two"].resolve())
    assert record["data"] == [str(roots["two"])] and record["training_scenes"] == []   # the root alone
    assert record["traces"] == {"trained": [{"root": root, "sequence": "0000", "seed": 1000}],
                                "held_out": [{"root": root, "sequence": "0001", "seed": 1001}]}
    assert record["groups"][GROUP]["heldout"]["traces"] == [[root, 1001]]
    assert set(LearnedOccupancy.load(out).heads) == {"vehicle", "infra"}
    _, meta = weights.read(GROUP, [], out)
    assert meta["traces"] == record["traces"]


def _refused(capsys, *args: str) -> str:
    with pytest.raises(SystemExit) as exit_:
        main(list(args))
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_what_training_cannot_use_is_one_line_and_exit_code_2(roots, tmp_path, capsys):
    assert "is not a data-set root" in _refused(capsys, "--group", GROUP, "--data", str(tmp_path))
    assert "no sequence '0042'" in _refused(capsys, "--group", GROUP, "--data", f"{roots['two']}:0042")
    assert "--group planner: no training sequence has a map" in _refused(
        capsys, "--group", "planner", "--data", str(roots["mapless"]))
    assert "--group queries: no training sequence has a map" in _refused(
        capsys, "--all", "--data", f"{roots['mapless']}:0000")
    other_unit = tmp_path / "other-unit"   # the second sequence paired with the first one's roadside unit
    shutil.copytree(roots["two"], other_unit)
    pairs = json.loads((other_unit / "cooperative" / "data_info.json").read_text())
    _write(other_unit / "cooperative" / "data_info.json", [{**p, "infrastructure_sequence": "0000"} for p in pairs])
    assert "sequence '0001': paired with the infrastructure sequence(s) 0000" in _refused(
        capsys, "--group", GROUP, "--data", str(other_unit))
    broken = tmp_path / "broken"
    shutil.copytree(roots["two"] / "cooperative", broken / "cooperative")   # no side folders
    assert "vehicle-side" in _refused(capsys, "--group", GROUP, "--data", str(broken))
    assert "nothing to train on" in _refused(capsys, "--group", GROUP, "--per-scene", "0")
    assert "belongs to the lidar stack" in _refused(capsys, "--group", "detector", "--perception", "emulated")


def test_a_group_missing_the_weights_it_runs_says_so(roots, tmp_path, capsys, monkeypatch):
    """The flow basis runs the query modules of the weights folder: a new folder has none."""
    monkeypatch.setenv("V2X_WEIGHTS", str(tmp_path))   # the run points it at --out; restored after
    threads = torch.get_num_threads()
    try:
        err = _refused(capsys, "--group", "flow_basis", "--data", f"{roots['two']}:0000", "--perception", "emulated",
                       "--out", str(tmp_path))
    finally:
        torch.set_num_threads(threads)
    assert "--group flow_basis runs the earlier groups' weights" in err and "queries.npz" in err
