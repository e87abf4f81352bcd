"""``v2x-bench``: every suite's quick form, as a user runs it, with the paper's sanity checks."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from evaluation.bench import (BANDWIDTH_BUDGETS, FIGURES, GAIN_FIGURES, QUICK_AXIS, QUICK_SECONDS, STRESSES, SUITES,
                              gain_kept, never_below_none, parse)


@pytest.fixture(scope="module")
def suites(tmp_path_factory):
    """Every suite at once: the runs they share (plain univ2x, none) are run once, two at a time."""
    out = tmp_path_factory.mktemp("bench")
    done = subprocess.run([sys.executable, "-m", "evaluation.bench", "--suite", *SUITES, "--quick", "--jobs", "2",
                           "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return {suite: (out / suite, json.loads((out / suite / "results.json").read_text())) for suite in SUITES}


@pytest.mark.parametrize("suite", SUITES)
def test_each_suite_writes_its_table_and_plots(suites, suite):
    folder, results = suites[suite]
    assert results["suite"] == suite and results["points"] and results["seconds"] == QUICK_SECONDS
    table = (folder / "results.md").read_text()
    assert all(figure in table for figure in FIGURES)
    figures, _, gains = table.partition("\n\nCooperative gain")
    figures, _, verdicts = figures.partition("\n\nAgainst none")
    assert len(figures.strip().splitlines()) == 2 + 2 + len(results["points"])  # title, blank, head, rule, rows
    assert bool(gains) == (suite == "bandwidth") and bool(verdicts) == (suite == "robustness")
    plots = sorted(p.name for p in folder.glob("*.png"))
    assert len(plots) == 4 and all((folder / p).stat().st_size > 5000 for p in plots)


def test_the_robustness_suite_puts_univ2x_under_every_stress_against_none(suites):
    _, results = suites["robustness"]
    assert [p["label"] for p in results["points"]] == ["none", *(f"univ2x, {stress}" for stress, _ in STRESSES)]
    assert set(results["never_below_none"]) == {f"univ2x, {stress}" for stress, _ in STRESSES}
    # a link slower than every frame's maximum age leaves the vehicle its own perception
    assert _point(results, "univ2x, 2000 ms")["mean"]["car AP"] == _point(results, "none")["mean"]["car AP"]


def test_never_below_none_allows_the_margin_in_car_ap_and_none_in_collisions():
    def row(label, ap, collision):
        return {"label": label, "mean": {"car AP": ap, "collision avg %": collision}}
    rows = [row("none", 0.70, 1.0), row("a", 0.695, 1.0), row("b", 0.685, 1.01), row("c", None, 0.5)]
    assert never_below_none(rows) == {"a": {"car AP": True, "collision": True},
                                      "b": {"car AP": False, "collision": False},
                                      "c": {"car AP": None, "collision": True}}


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


def test_the_vehicle_never_receives_more_than_the_budget_and_holds_every_map_element(suites):
    _, results = suites["bandwidth"]
    budgeted = [p for p in results["points"] if p["label"].endswith(" B/s")]
    assert [p["label"] for p in budgeted] == [f"univ2x {bps} B/s" for bps in QUICK_AXIS["bandwidth"]]
    assert set(QUICK_AXIS["bandwidth"]) <= set(BANDWIDTH_BUDGETS)
    full = _point(results, "univ2x unbudgeted")["mean"]
    for point in budgeted:
        assert point["mean"]["BPS"] <= point["x"] * 1.01  # within the rounding of B / hz
        # the lanes go again only now and then under a budget: the vehicle still uses all of them
        assert point["mean"]["infra lanes"] == full["infra lanes"] > 0
    assert _point(results, "none")["mean"]["BPS"] == 0.0
    assert set(results["gain_kept"]) == {p["label"] for p in budgeted}
    assert all(set(kept) == set(GAIN_FIGURES) for kept in results["gain_kept"].values())


def test_the_gain_kept_is_the_share_of_the_cooperative_gain():
    assert gain_kept(0.85, none=0.8, full=0.9, better=1.0) == pytest.approx(0.5)
    assert gain_kept(0.9, none=0.8, full=0.9, better=1.0) == pytest.approx(1.0)
    assert gain_kept(0.7, none=0.8, full=0.9, better=1.0) == pytest.approx(-1.0)   # worse than no cooperation
    assert gain_kept(1.0, none=2.0, full=0.0, better=-1.0) == pytest.approx(0.5)   # a collision rate: lower is better
    assert gain_kept(0.5, none=0.8, full=0.8, better=1.0) is None                  # nothing to keep
    assert gain_kept(0.5, none=0.8, full=0.7, better=1.0) is None


def test_without_the_rotation_aware_transform_infrastructure_headings_are_wrong(suites):
    _, results = suites["rotation"]
    aware, plain = _point(results, "rotation-aware")["mean"], _point(results, "no rotation-aware")["mean"]
    assert aware["infra heading err deg"] < 10.0 < 45.0 < plain["infra heading err deg"]
    assert aware["car AP"] > plain["car AP"]


def test_at_500_ms_flow_compensation_keeps_more_of_the_car_ap(suites):
    _, results = suites["latency"]
    assert _point(results, "500 ms no age trust")["mean"]["car AP"] > \
        _point(results, "500 ms no flow no age trust")["mean"]["car AP"]


def test_suites_named_in_one_flag_or_in_several_all_run_once_each():
    for argv in (["--suite", "bandwidth", "latency"], ["--suite", "bandwidth", "--suite", "latency"],
                 ["--suite", "bandwidth", "latency", "--suite", "bandwidth"]):
        assert parse([*argv, "--out", "x"]).suite == ["bandwidth", "latency"]
