"""The evidence command's checks, and the hidden object's frames and detections, on answers that are known."""
from __future__ import annotations

import copy
import json
from types import SimpleNamespace

import numpy as np
import pytest

from evaluation.bench import FIGURES
from evaluation.evidence import (END, EXTRA_FIGURES, FEATURE_AP_MARGIN, FLOW_ALONE, RESULTS_END, RESULTS_START, START,
                                 hidden_check, main, markdown, points, replace_section, results_table, summarise)
from evaluation.hidden import GATE_M, HiddenFrame, detected, hidden_frames
from evaluation.pair import PairRun
from evaluation.reports import InfraReport, VehicleReport
from evaluation.table import markdown_table
from report_documents import INFRA, VEHICLE, with_change

POINTS = points("lidar")   # with a BEV detector: the feature point too


def report(values: dict) -> VehicleReport:
    """A vehicle report holding these FIGURES (and EXTRA_FIGURES) values, 0 for the rest."""
    def value(figure: str) -> float:
        return values.get(figure, 0.0)

    document = copy.deepcopy(VEHICLE)
    metrics = document["metrics"]
    metrics["detection"].update(car_ap=value("car AP"), car_recall=value("car recall"),
                                car_ap_own_labels=value("car AP own labels"))
    metrics["detection"]["infra_heading_error"]["mean_deg"] = value("infra heading err deg")
    metrics["tracking"]["amota"] = value("AMOTA")
    metrics["mapping"] = {"iou_lane": value("IoU lane"), "iou_crosswalk": value("IoU crosswalk")}
    metrics["occupancy"] = {"iou_near": value("occ IoU near"), "iou_far": value("occ IoU far")}
    metrics["planning"] = {"l2_m": {"avg": value("L2 avg m")}, "collision_rate": {"avg": value("collision avg %")},
                           "offroad_rate": {"avg": value("off-road avg %")}}
    document["infra_lanes"]["p50"] = value("infra lanes")
    document["wire"]["bps"] = value("BPS")
    document["wire"]["bps_by_channel"]["agents"] = value("agents BPS")
    document["latency_ms"]["p50"] = value("latency p50 ms")
    document["compute_ms"]["vehicle_frame"] = {"p50": 10.0, "p95": 12.0}
    document["compute_ms"]["fusion_and_planning"] = {"p50": 5.0, "p95": 7.0}
    return VehicleReport.from_dict(document)


def runs(**by_label) -> dict:
    infra = InfraReport.from_dict(with_change(INFRA, ("compute_ms", "infra_frame"), {"p50": 2.0, "p95": 3.0}))
    return {p.label: [PairRun(infra, report(by_label.get(p.label, {})), "", "")] for p in POINTS}


def test_each_figure_is_read_from_its_own_place_in_the_report():
    figures = {**FIGURES, **EXTRA_FIGURES}
    values = {figure: float(k) for k, figure in enumerate(figures, 1)}
    assert {name: figure(report(values)) for name, figure in figures.items()} == values


def holds(summary: dict) -> dict:
    return {c["claim"]: c["holds"] for c in summary["checks"]}


def test_the_checks_hold_only_where_the_figures_say_so():
    good = runs(**{"none": {"car AP": 0.7, "AMOTA": 0.7, "collision avg %": 2.0},
                   "univ2x": {"car AP": 0.8, "AMOTA": 0.75, "collision avg %": 1.0, "infra heading err deg": 2.0},
                   "univ2x, no rotation-aware": {"car AP": 0.3, "infra heading err deg": 120.0},
                   "univ2x, 500 ms, no age trust": {"car AP": 0.78},
                   "univ2x, 500 ms, no flow, no age trust": {"car AP": 0.70}})
    checks = holds(summarise(good))
    assert checks["car AP: univ2x above none"] and checks["collision avg %: univ2x below none"]
    assert not checks["occ IoU far: univ2x above none"]  # equal is not higher
    assert all(v for k, v in checks.items() if k.startswith(("rotation", "500 ms")))
    summary = summarise(good)
    assert summary["compute"] == {"vehicle_frame_p95_ms": 12.0, "fusion_and_planning_p95_ms": 7.0,
                                  "infra_frame_p95_ms": 3.0}
    # flow costs 0.02 of AP, no flow 0.1: within a third; at 0.04 it is not
    worse = runs(**{"univ2x": {"car AP": 0.8}, "univ2x, 500 ms, no age trust": {"car AP": 0.76},
                    "univ2x, 500 ms, no flow, no age trust": {"car AP": 0.7}})
    assert not next(c for c in summarise(worse)["checks"] if c["claim"].startswith("500 ms"))["holds"]
    assert "| univ2x |" in markdown(summary, ["straight"], [100], "emulated")


BEST_DENSE = f"univ2x car AP >= the best of early's and feature's - {FEATURE_AP_MARGIN:g}"


@pytest.mark.parametrize("late_ap, early_ap, feature_ap, univ2x_bps, feature_bps, expected", [
    (0.75, 0.78, 0.82, 1e5, 5e6, (True, True, True, True)),    # within the margin, at exactly a fiftieth of the bytes
    (0.81, 0.80, 0.80, 1e5, 6e6, (False, True, False, True)),  # below late's, and early below late
    (0.70, 0.71, 0.84, 1e5, 4e6, (True, False, True, False)),  # 0.04 below feature's, at a fortieth of its bytes
    (0.70, 0.84, 0.60, 1e5, 5e6, (True, False, True, True)),   # 0.04 below early's
])
def test_univ2x_against_late_early_and_feature_fusion(late_ap, early_ap, feature_ap, univ2x_bps, feature_bps,
                                                      expected):
    summary = summarise(runs(**{"univ2x": {"car AP": 0.8, "BPS": univ2x_bps, "agents BPS": 4e4},
                                "late": {"car AP": late_ap}, "early": {"car AP": early_ap},
                                "feature": {"car AP": feature_ap, "BPS": feature_bps}}))
    checks = holds(summary)
    assert (checks["univ2x car AP >= late's"], checks[BEST_DENSE], checks["early car AP >= late's"],
            checks["univ2x BPS <= feature BPS / 50"]) == expected
    text = markdown(summary, ["straight"], [100], "lidar")
    assert "univ2x's agents channel alone: 4.00e+04 BPS" in text
    assert f"over univ2x's: {feature_bps / univ2x_bps:.3g}" in text
    assert "| feature | " in text and "Early Fusion (BEV feature)" in text


def test_the_latency_check_holds_on_each_scene():
    def two_scenes(second_flow_ap: float) -> dict:
        out = runs()
        for label, aps in (("univ2x", (0.8, 0.8)), ("univ2x, 500 ms, no age trust", (0.78, second_flow_ap)),
                           ("univ2x, 500 ms, no flow, no age trust", (0.7, 0.7))):
            out[label] = [PairRun(out[label][0].infra, report({"car AP": ap}), "", "") for ap in aps]
        return out
    claim = f"500 ms: on every scene, car AP drops with flow by at most a third of its drop without{FLOW_ALONE}"
    assert holds(summarise(two_scenes(0.79), scenes=["a", "b"]))[claim] is True
    # the mean drop (0.03 against 0.1) holds, the second scene's (0.04) does not
    held = holds(summarise(two_scenes(0.76), scenes=["a", "b"]))
    assert held[claim] is False and held[f"500 ms: car AP drops with flow by at most a third of its drop without"
                                         f"{FLOW_ALONE}"]
    assert claim not in holds(summarise(two_scenes(0.79)))   # without the scenes: the mean's alone


STALE = "1200 ms: car AP at least none's - 0.01 and a collision rate at most none's (the trust by age)"


@pytest.mark.parametrize("car_ap, collisions, expected", [
    (0.695, 2.0, True),     # 0.005 below none's car AP, the same collision rate
    (0.685, 1.5, False),    # 0.015 below
    (0.75, 2.1, False),     # more collisions than none
])
def test_a_link_slower_than_the_trained_ages_must_not_make_the_car_perceive_or_drive_worse(car_ap, collisions,
                                                                                          expected):
    summary = summarise(runs(**{"none": {"car AP": 0.7, "collision avg %": 2.0},
                                "univ2x, 1200 ms": {"car AP": car_ap, "collision avg %": collisions},
                                "univ2x, 1200 ms, no age trust": {"car AP": 0.5, "collision avg %": 3.0}}))
    assert holds(summary)[STALE] is expected
    check = next(c for c in summary["checks"] if c["claim"] == STALE)
    assert check["univ2x, no age trust"] == [0.5, 3.0]


@pytest.mark.parametrize("at_04, at_10, expected", [
    (0.78, 0.695, (True, True)),    # 0.08 of the 0.1 gain kept; 0.005 below none's
    (0.77, 0.68, (False, False)),   # 0.07 of it; 0.02 below
])
def test_under_pose_noise_the_correction_keeps_the_gain_and_never_falls_below_none(at_04, at_10, expected):
    summary = summarise(runs(**{"none": {"car AP": 0.7}, "univ2x": {"car AP": 0.8},
                                "univ2x, pose noise 0.4 m and deg": {"car AP": at_04},
                                "univ2x, pose noise 0.4 m and deg, no pose correction": {"car AP": 0.72},
                                "univ2x, pose noise 1 m and deg": {"car AP": at_10}}))
    checks = holds(summary)
    assert (checks["pose noise 0.4 m and deg: at least 80% of univ2x's car AP gain over none kept (the pose "
                   "correction)"], checks["pose noise 1 m and deg: car AP at least none's - 0.01"]) == expected
    kept = next(c for c in summary["checks"] if c["claim"].startswith("pose noise 0.4"))
    assert kept["kept without the correction"] == pytest.approx(0.2)


def test_every_cooperative_mode_must_be_above_none():
    above = {"none": {"car AP": 0.7}, **{mode: {"car AP": 0.71 + k / 100} for k, mode in
                                         enumerate(("late", "early", "feature", "where2comm", "univ2x"))}}
    claim = "every cooperative mode's car AP above none's"
    assert holds(summarise(runs(**above)))[claim] is True
    assert holds(summarise(runs(**{**above, "feature": {"car AP": 0.7}})))[claim] is False   # equal is not above
    # the 10 Hz controls are not modes of their own
    assert holds(summarise(runs(**{**above, "feature, 10 Hz": {"car AP": 0.1}})))[claim] is True


def test_checks_of_points_not_run_say_n_a():
    only = {label: r for label, r in runs(**{"none": {"car AP": 0.7}, "univ2x": {"car AP": 0.8}}).items()
            if label in ("none", "univ2x")}
    summary = summarise(only)
    checks = holds(summary)
    assert checks["car AP: univ2x above none"] is True
    assert checks["univ2x car AP >= late's"] is None and checks["univ2x BPS <= feature BPS / 50"] is None
    assert all(v is None for k, v in checks.items() if k.startswith(("rotation", "500 ms", "hidden")))
    assert "| n/a |" in markdown(summary, ["straight"], [100], "lidar")


def test_the_hidden_pedestrian_claim():
    def count(hidden_frames, univ2x, none):
        return {"hidden_frames": hidden_frames, "univ2x": univ2x, "none": none}
    assert hidden_check(count(20, 10, 2))["holds"]          # half with fusion, a tenth without
    assert not hidden_check(count(20, 9, 0))["holds"]      # under half with fusion
    assert not hidden_check(count(20, 20, 3))["holds"]     # over a tenth without
    assert hidden_check(count(0, 0, 0))["holds"] is None and hidden_check(None)["holds"] is None


PED = np.array([10.0, 2.0, -0.8, 0.6, 0.6, 1.7, 0.0])


def _dataset(clouds: dict[str, np.ndarray], boxes: dict[str, np.ndarray]):
    """A data set stand-in: vehicle frames 'a', 'b', ... at times 0, 100, ...; the track 000002's
    cooperative label ``boxes[frame]`` where given, and each frame's cloud."""
    frames = [SimpleNamespace(frame_id=f, pointcloud_timestamp=100 * k) for k, f in enumerate(clouds)]
    labels = {f: SimpleNamespace(objects=[SimpleNamespace(track_id="000002", box=list(b))]) for f, b in boxes.items()}
    return SimpleNamespace(sequence_frames=lambda side, sequence: frames, pair_or_none=lambda f: f,
                           cooperative_labels=lambda pair: labels.get(pair, SimpleNamespace(objects=[])),
                           has_points=lambda frame: True, points=lambda frame: clouds[frame.frame_id])


def test_hidden_frames_are_those_whose_cloud_has_no_point_in_the_box():
    empty, on_it = np.zeros((1, 4)), np.array([[10.1, 2.1, -0.5, 9.0], [30.0, 0.0, 0.0, 1.0]])
    far = PED.copy()
    far[0] = 60.0
    ds = _dataset({"a": empty, "b": on_it, "c": empty, "d": empty, "e": empty},
                  {"a": PED, "b": PED, "c": PED, "e": far})   # d: not labelled; e: beyond 50 m
    hidden = hidden_frames(ds, None, "000002", within_m=50.0)
    assert [h.t_v for h in hidden] == [0, 200]
    np.testing.assert_array_equal(hidden[0].box, PED)


def test_a_hidden_frame_counts_as_detected_with_a_pedestrian_within_the_gate():
    hidden = [HiddenFrame(0, PED), HiddenFrame(100, PED), HiddenFrame(200, PED), HiddenFrame(300, PED)]
    near = [PED[0] + GATE_M * 0.6, PED[1] + GATE_M * 0.6]   # 0.85 of the gate away
    records = [{"t_v": 0, "detections": [{"class": "pedestrian", "box": [*near, 0, 0.6, 0.6, 1.7, 0]}]},
               {"t_v": 100, "detections": [{"class": "car", "box": [*PED[:2], 0, 4, 2, 1.5, 0]}]},   # not a pedestrian
               {"t_v": 200, "detections": [{"class": "pedestrian",
                                             "box": [PED[0] + 1.1 * GATE_M, PED[1], 0, 1, 1, 1, 0]}]}]
    assert detected(hidden, records, "pedestrian") == [True, False, False, False]   # 300: no record


def test_the_readme_section_is_replaced_between_its_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{START}\nold\n{END}\nafter\n")
    replace_section(readme, "new\n")
    assert readme.read_text() == f"# x\n{START}\nnew\n{END}\nafter\n"
    (tmp_path / "plain.md").write_text("no markers")
    with pytest.raises(SystemExit):
        replace_section(tmp_path / "plain.md", "new\n")


def test_a_markdown_table():
    assert markdown_table(["a", "b"], [["1", "2"], ["", "x"]]) == "| a | b |\n|---|---|\n| 1 | 2 |\n|  | x |"


def _evidence(perception: str, labels: tuple[str, ...]) -> dict:
    """An evidence file's contents with these points, every figure of each 0.5 but the BPS."""
    figures = {"car AP": 0.5, "AMOTA": 0.5, "IoU lane": 0.5, "occ IoU near": 0.5, "occ IoU far": 0.5,
               "L2 avg m": 0.5, "collision avg %": 0.5}
    return {"perception": perception,
            "means": {label: {**figures, "BPS": 1234.5 * k, "agents BPS": 0.0} for k, label in enumerate(labels)}}


PAPER_ROWS = """| No Fusion, paper | 0.165 | 0.163 | 0.064 | 0.163 | 0.131 |  | 0.89 | 0 |  |
| Late Fusion, paper | 0.196 | 0.263 |  |  |  |  |  | 6.60e2 |  |
| Early Fusion (BEV feature), paper | 0.243 | 0.209 | 0.167 |  |  |  | 0.83 | 8.19e7 |  |
| UniV2X, paper | 0.295 | 0.239 | 0.178 | 0.220 | 0.265 |  | 0.34 | 8.09e5 | 6.96e4 |
"""


def test_the_readme_results_table_from_evidence_files():
    # an ablation is left out, and early says what it sent by the backend
    lidar = _evidence("lidar", ("none", "early", "univ2x, no rotation-aware"))
    emulated = _evidence("emulated", ("none", "early"))
    row = "0.500 | 0.500 | 0.500 | 0.500 | 0.500 | 0.50 | 0.50"
    assert results_table([lidar, emulated]) == (
        "|  | car AP | AMOTA | IoU lane | occ IoU near | occ IoU far | L2 avg m | collision avg % | BPS "
        "| agents BPS |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
        f"| none, lidar | {row} | 0 | 0 |\n"
        f"| early (raw cloud), lidar | {row} | 1.23e3 | 0 |\n"
        f"| none, emulated | {row} | 0 | 0 |\n"
        f"| early (rendered map), emulated | {row} | 1.23e3 | 0 |\n" + PAPER_ROWS)


def test_the_results_table_goes_between_its_markers_only(tmp_path, capsys):
    evidence = tmp_path / "evidence.json"
    evidence.write_text(json.dumps(_evidence("emulated", ("none",))))
    readme = tmp_path / "README.md"
    rest = f"# x\n{START}\nthe evidence\n{END}\nbetween\n"
    readme.write_text(f"{rest}{RESULTS_START}\nold\n{RESULTS_END}\nafter\n")
    assert main(["--from", str(evidence), "--readme", str(readme)]) == 0
    table = results_table([_evidence("emulated", ("none",))])
    assert readme.read_text() == f"{rest}{RESULTS_START}\n{table}{RESULTS_END}\nafter\n"
    assert table in capsys.readouterr().out
