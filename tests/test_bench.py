"""``v2x-bench``: every suite's quick form, as a user runs it, with the paper's sanity checks."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from evaluation.bench import FIGURES, MEGABIT_BYTES, SUITES


@pytest.fixture(scope="module")
def suites(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    results = {}
    for suite in SUITES:
        done = subprocess.run([sys.executable, "-m", "evaluation.bench", "--suite", suite, "--quick",
                               "--out", str(out / suite)], capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-3000:]
        results[suite] = (out / suite, json.loads((out / suite / "results.json").read_text()))
    return results


@pytest.mark.parametrize("suite", SUITES)
def test_each_suite_writes_its_table_and_plots(suites, suite):
    folder, results = suites[suite]
    assert results["suite"] == suite and results["points"]
    table = (folder / "results.md").read_text()
    assert all(figure in table for figure in FIGURES)
    assert len(table.strip().splitlines()) == 2 + 2 + len(results["points"])  # title, blank, head, rule, rows
    plots = sorted(p.name for p in folder.glob("*.png"))
    assert len(plots) == 4 and all((folder / p).stat().st_size > 5000 for p in plots)


def _point(results, label):
    return next(p for p in results["points"] if p["label"] == label)


def test_at_full_corruption_univ2x_equals_none_on_every_metric(suites):
    _, results = suites["corruption"]
    assert _point(results, "100% dropped")["metrics"] == _point(results, "none")["metrics"]
    assert _point(results, "0% dropped")["metrics"] != _point(results, "none")["metrics"]


def test_dense_early_fusion_costs_far_more_than_the_hybrid(suites):
    _, results = suites["fusion"]
    bps = {p["label"]: p["mean"]["BPS"] for p in results["points"]}
    assert bps["none"] == 0.0
    assert bps["early"] >= 50 * bps["univ2x"] > 50 * bps["late"] > 0


def test_the_vehicle_never_receives_more_than_the_budget(suites):
    _, results = suites["bandwidth"]
    for point in results["points"]:
        budget = float(point["label"].split()[0]) * MEGABIT_BYTES
        assert point["mean"]["BPS"] <= budget * 1.01  # within the rounding of B / hz per message
    assert _point(results, "0 Mb/s")["mean"]["BPS"] == 0.0


def test_without_the_rotation_aware_transform_infrastructure_headings_are_wrong(suites):
    _, results = suites["rotation"]
    aware, plain = _point(results, "rotation-aware")["mean"], _point(results, "no rotation-aware")["mean"]
    assert aware["infra heading err deg"] < 10.0 < 45.0 < plain["infra heading err deg"]
    assert aware["car AP"] > plain["car AP"]


def test_at_500_ms_flow_compensation_keeps_more_of_the_car_ap(suites):
    _, results = suites["latency"]
    assert _point(results, "500 ms")["mean"]["car AP"] > _point(results, "500 ms no flow")["mean"]["car AP"]
