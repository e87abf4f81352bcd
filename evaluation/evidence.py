"""The evidence for the learned UniV2X modules, generated rather than typed: both nodes as OS
processes over Zenoh (lockstep) on test seeds of every built-in scene, and the paper's claims
checked on them.

    python -m evaluation.evidence [--seeds 100 101 102] [--scenes ...] [--points LABEL ...] [--jobs N]
                                  [--perception NAME] [--out DIR] [--readme docs/results.md]

Points: the fusion suite's (``none``, ``late``, ``early``, ``feature`` and ``where2comm`` where the
backend has a BEV detector, ``univ2x``: ``v2x-bench --suite fusion``), each mode that sends with
the unit publishing at the vehicle's 10 Hz (``<mode>, 10 Hz``: frames at most a frame old, the
control of what staleness costs each mode), ``univ2x --no-rotation-aware``, ``univ2x
--fusion-mlp`` (the paper's learned fusion of matched pairs, off by default), ``univ2x`` at 500 ms
latency with and without ``--no-flow``, each with and without ``--no-age-trust``, and at 1200 ms
with and without ``--no-age-trust`` (the guard a slow link needs), and with pose noise of 0.4
m and degrees with and without ``--no-pose-correction`` and of 1.0 with it; ``--points`` runs
some of them only (a check
whose points were not run says n/a). On ``occluded-crossing`` the vehicle's per-frame records of
``none`` and ``univ2x`` are kept for the per-object check of the hidden pedestrian
(``evaluation.hidden``). Writes ``DIR/evidence.json`` and ``DIR/evidence.md`` and, with
``--readme PATH``, replaces the text between the evidence markers in PATH (``docs/results.md`` holds
them) with the markdown.

    python -m evaluation.evidence --from docs/evidence.json docs/evidence-emulated.json [--readme README.md]

runs nothing: the README's results table from the evidence files (each one's fusion points, then the
paper's rows), between the results markers in PATH with ``--readme``.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
from pathlib import Path

from models.fusion_modes import MODES
from models.perception import add_perception_argument
from scenarios.resolve import resolve_scene
from scenarios.synthetic.scenes import BUILTIN_SCENES, HIDDEN_PEDESTRIAN, VEHICLE_SENSOR
from scenarios.synthetic.writer import track_id

from .bench import FIGURES, NEVER_BELOW_MARGIN, Point, fusion_points, run_points, scene_value, suite_backend
from .hidden import GATE_M, detected, hidden_frames
from .table import markdown_table

TEST_SEEDS = (100, 101, 102)
START, END = "<!-- evidence:start -->", "<!-- evidence:end -->"
def pose_label(noise: float, correct: bool = True) -> str:
    return f"univ2x, pose noise {noise:g} m and deg{'' if correct else ', no pose correction'}"


LATENCY_MS = 500
POSE_KEPT_AT, POSE_KEPT_SHARE = 0.4, 0.8   # pose noise at which the correction keeps this share of the gain
POSE_WORST = 1.0                           # and at which univ2x still stands at none's car AP less STALE_AP_MARGIN
STALE_MS = 1200   # a link slower than every mode's trained ages: the unit's frames 1.2 to 1.8 s old
NO_AGE_TRUST = ", no age trust"   # the label of a point fused whole however old (--no-age-trust)
FLOW_ALONE = " (both without the trust by age: the flow alone)"
ABLATIONS = [Point("univ2x, no rotation-aware", None, "", (), ("--no-rotation-aware",)),
             Point("univ2x, fusion MLP", None, "", (), ("--fusion-mlp",)),
             *(Point(f"univ2x, {LATENCY_MS} ms{flow}{trust}", None, "", (),
                     ("--latency-ms", str(LATENCY_MS), *flow_flags, *trust_flags))
               for trust, trust_flags in (("", ()), (NO_AGE_TRUST, ("--no-age-trust",)))
               for flow, flow_flags in (("", ()), (", no flow", ("--no-flow",)))),
             *(Point(f"univ2x, {STALE_MS} ms{trust}", None, "", (), ("--latency-ms", str(STALE_MS), *flags))
               for trust, flags in (("", ()), (NO_AGE_TRUST, ("--no-age-trust",)))),
             *(Point(pose_label(noise, correct), None, "", (),
                     ("--pose-noise-m", f"{noise:g}", "--pose-noise-deg", f"{noise:g}",
                      *(() if correct else ("--no-pose-correction",))))
               for noise, correct in ((POSE_KEPT_AT, True), (POSE_KEPT_AT, False), (POSE_WORST, True)))]
# with a link that slow, what the trust by age must keep: car AP at least none's less this, and a
# collision rate at most none's
STALE_AP_MARGIN = NEVER_BELOW_MARGIN
# figures beside FIGURES: the agent queries' bytes alone (the paper's 6.96e4 BPS is of them)
EXTRA_FIGURES = {"agents BPS": lambda r: r.wire.bps_by_channel["agents"]}
# the paper's direction for univ2x against none: +1 higher is better, -1 lower is better
DIRECTIONS = {"car AP": 1, "AMOTA": 1, "occ IoU near": 1, "occ IoU far": 1, "IoU lane": 1,
              "collision avg %": -1, "L2 avg m": -1}
# univ2x against the best of early and feature fusion: within this much of its car AP; against
# feature fusion: at no more than this share of its bytes
FEATURE_AP_MARGIN = 0.03
FEATURE_BPS_SHARE = 1 / 50
# the hidden pedestrian of occluded-crossing: the scene the check runs on, and what it asks. With
# fusion, half of the frames its own cloud has no point on it: the unit sees it in most of them, and
# its queries reach the vehicle up to a frame late and are matched by a learned model, so not every
# frame; without, at most a tenth: the vehicle's cloud held it for a moment before the bus hid it,
# and its tracker may carry that track into the first hidden frames, but nothing it perceives there
# can find it
HIDDEN_SCENE = "occluded-crossing"
HIDDEN_FUSED_AT_LEAST = 0.5
HIDDEN_ALONE_AT_MOST = 0.1
FRAMES_OF = ("none", "univ2x")   # the points whose per-frame records the per-object check reads
# the paper's table rows (its Tables 1 and 2, DAIR-V2X, camera-only models): our point -> (its
# method, its figures under our figures' names, the ones it gives). Its "car AP" is mAP over its
# four classes; its lane and occupancy IoU, in percent there, are fractions here; UniV2X's BPS is
# its planning table's, "agents BPS" its agent queries' alone. Its "Early Fusion" fuses the unit's
# BEV feature, our ``feature``; its planning table has no early fusion row but a BEV Feature Fusion
# (0.83 %) and a Vanilla one (2.12 %), both at 8.19e7 BPS. Our ``early`` sends the raw cloud (the
# map rendered from detections where the backend reads no points), with no row of the paper's.
PAPER = {"none": ("No Fusion", {"BPS": 0.0, "car AP": 0.165, "AMOTA": 0.163, "IoU lane": 0.064,
                                "occ IoU near": 0.163, "occ IoU far": 0.131, "collision avg %": 0.89}),
         "late": ("Late Fusion", {"BPS": 6.60e2, "car AP": 0.196, "AMOTA": 0.263}),
         "feature": ("Early Fusion (BEV feature)", {"BPS": 8.19e7, "car AP": 0.243, "AMOTA": 0.209, "IoU lane": 0.167,
                                                    "collision avg %": 0.83}),
         "univ2x": ("UniV2X", {"BPS": 8.09e5, "agents BPS": 6.96e4, "car AP": 0.295, "AMOTA": 0.239,
                               "IoU lane": 0.178, "occ IoU near": 0.220, "occ IoU far": 0.265,
                               "collision avg %": 0.34})}
# the README's results table (``results_table``, between RESULTS_START and RESULTS_END): its
# columns and how each is written
RESULTS_START, RESULTS_END = "<!-- results:start -->", "<!-- results:end -->"
RESULTS_FIGURES = {"car AP": ".3f", "AMOTA": ".3f", "IoU lane": ".3f", "occ IoU near": ".3f", "occ IoU far": ".3f",
                   "L2 avg m": ".2f", "collision avg %": ".2f", "BPS": "e", "agents BPS": "e"}


FRESH_HZ = 10   # the unit publishing at the vehicle's rate: every mode's data at most a frame old


def points(perception: str) -> list[Point]:
    """Every point of the evidence, with a backend perceiving as ``perception`` (not ``auto``)."""
    modes = fusion_points(perception)
    fresh = [Point(f"{p.label}, {FRESH_HZ} Hz", None, "", (*p.infra_args, "--hz", str(FRESH_HZ)), p.vehicle_args)
             for p in modes if p.label != "none"]
    return [*modes, *fresh, *ABLATIONS]


def _mean(values) -> float | None:
    values = [v for v in values if v is not None]
    return statistics.fmean(values) if values else None


def _at_least(a, b) -> bool | None:
    return None if a is None or b is None else a >= b


def summarise(runs: dict, hidden: dict | None = None, scenes: list[str] | None = None) -> dict:
    """Mean figures per point (over scenes and seeds), compute percentiles, and the checks; a
    check whose points were not run (or figures not measured) holds None. ``hidden`` is
    ``hidden_pedestrian``'s count, None where its scene was not run. With ``scenes`` (the
    runs of each point in their order, each scene's seeds together, as ``run_points`` gives
    them), the latency check holds on each scene too."""
    figures = {**FIGURES, **EXTRA_FIGURES}
    means = {label: {f: _mean(figure(r.vehicle) for r in point_runs) for f, figure in figures.items()}
             for label, point_runs in runs.items()}
    nothing = dict.fromkeys(figures)
    none, univ2x, late, feature = (means.get(label, nothing) for label in ("none", "univ2x", "late", "feature"))
    checks = [{"claim": f"{figure}: univ2x {'above' if sign > 0 else 'below'} none", "none": none[figure],
               "univ2x": univ2x[figure],
               "holds": None if none[figure] is None or univ2x[figure] is None
               else (univ2x[figure] - none[figure]) * sign > 0} for figure, sign in DIRECTIONS.items()]
    early = means.get("early", nothing)
    cooperative = {label: figures["car AP"] for label, figures in means.items() if label in MODES and label != "none"}
    dense = [ap for ap in (early["car AP"], feature["car AP"]) if ap is not None]
    checks += [{"claim": "every cooperative mode's car AP above none's", "none": none["car AP"], **cooperative,
                "holds": None if none["car AP"] is None or not cooperative or None in cooperative.values()
                else all(ap > none["car AP"] for ap in cooperative.values())},
               {"claim": "early car AP >= late's", "early": early["car AP"], "late": late["car AP"],
                "holds": _at_least(early["car AP"], late["car AP"])},
               {"claim": "univ2x car AP >= late's", "univ2x": univ2x["car AP"], "late": late["car AP"],
                "holds": _at_least(univ2x["car AP"], late["car AP"])},
               {"claim": f"univ2x car AP >= the best of early's and feature's - {FEATURE_AP_MARGIN:g}",
                "univ2x": univ2x["car AP"], "early": early["car AP"], "feature": feature["car AP"],
                "holds": _at_least(univ2x["car AP"], max(dense) - FEATURE_AP_MARGIN if dense else None)},
               {"claim": f"univ2x BPS <= feature BPS / {1 / FEATURE_BPS_SHARE:g}", "univ2x": univ2x["BPS"],
                "feature": feature["BPS"],
                "holds": _at_least(None if feature["BPS"] is None else feature["BPS"] * FEATURE_BPS_SHARE,
                                   univ2x["BPS"])}]
    plain = means.get("univ2x, no rotation-aware", nothing)
    checks.append({"claim": "rotation-aware: lower heading error of infrastructure-only cars, higher car AP",
                   "with": [univ2x["infra heading err deg"], univ2x["car AP"]],
                   "without": [plain["infra heading err deg"], plain["car AP"]],
                   "holds": None if None in (univ2x["infra heading err deg"], plain["infra heading err deg"],
                                             univ2x["car AP"], plain["car AP"])
                   else univ2x["infra heading err deg"] < plain["infra heading err deg"]
                   and univ2x["car AP"] > plain["car AP"]})
    # the flow compensation's own worth: both points fused whole however old, since the trust by
    # age recovers much of what a frame left as captured loses (the guarded points are in the table)
    late_flow = means.get(f"univ2x, {LATENCY_MS} ms{NO_AGE_TRUST}", nothing)["car AP"]
    late_plain = means.get(f"univ2x, {LATENCY_MS} ms, no flow{NO_AGE_TRUST}", nothing)["car AP"]
    drop_flow = None if None in (univ2x["car AP"], late_flow) else univ2x["car AP"] - late_flow
    drop_plain = None if None in (univ2x["car AP"], late_plain) else univ2x["car AP"] - late_plain
    checks.append({"claim": f"{LATENCY_MS} ms: car AP drops with flow by at most a third of its drop without"
                            f"{FLOW_ALONE}",
                   "drop_with_flow": drop_flow, "drop_without_flow": drop_plain,
                   "holds": None if None in (drop_flow, drop_plain) else drop_flow <= drop_plain / 3})
    if scenes:
        checks.append(latency_by_scene(runs, scenes))
    stale, whole = (means.get(f"univ2x, {STALE_MS} ms{trust}", nothing) for trust in ("", NO_AGE_TRUST))
    checks.append({"claim": f"{STALE_MS} ms: car AP at least none's - {STALE_AP_MARGIN:g} and a collision rate at most "
                            "none's (the trust by age)",
                   "none": [none["car AP"], none["collision avg %"]],
                   "univ2x": [stale["car AP"], stale["collision avg %"]],
                   "univ2x, no age trust": [whole["car AP"], whole["collision avg %"]],
                   "holds": None if None in (none["car AP"], none["collision avg %"], stale["car AP"],
                                             stale["collision avg %"])
                   else stale["car AP"] >= none["car AP"] - STALE_AP_MARGIN
                   and stale["collision avg %"] <= none["collision avg %"]})
    kept, uncorrected, worst = (means.get(label, nothing)["car AP"] for label in
                                (pose_label(POSE_KEPT_AT), pose_label(POSE_KEPT_AT, False), pose_label(POSE_WORST)))
    gain = None if None in (univ2x["car AP"], none["car AP"]) else univ2x["car AP"] - none["car AP"]
    checks.append({"claim": f"pose noise {POSE_KEPT_AT:g} m and deg: at least {POSE_KEPT_SHARE:.0%} of univ2x's car AP "
                            "gain over none kept (the pose correction)",
                   "kept": None if gain is None or kept is None or gain <= 0 else (kept - none["car AP"]) / gain,
                   "kept without the correction": None if gain is None or uncorrected is None or gain <= 0
                   else (uncorrected - none["car AP"]) / gain,
                   "holds": None if gain is None or kept is None or gain <= 0
                   else kept - none["car AP"] >= POSE_KEPT_SHARE * gain})
    checks.append({"claim": f"pose noise {POSE_WORST:g} m and deg: car AP at least none's - {STALE_AP_MARGIN:g}",
                   "none": none["car AP"], "univ2x": worst,
                   "holds": None if None in (none["car AP"], worst) else worst >= none["car AP"] - STALE_AP_MARGIN})
    checks.append(hidden_check(hidden))
    compute = {"vehicle_frame_p95_ms": _mean(r.vehicle.compute_ms.vehicle_frame.p95 for r in runs.get("univ2x", ())),
               "fusion_and_planning_p95_ms": _mean(r.vehicle.compute_ms.fusion_and_planning.p95
                                                   for r in runs.get("univ2x", ())),
               "infra_frame_p95_ms": _mean(r.infra.compute_ms.infra_frame.p95 for r in runs.get("univ2x", ()))}
    return {"means": means, "checks": checks, "compute": compute, "hidden_pedestrian": hidden}


def latency_by_scene(runs: dict, scenes: list[str]) -> dict:
    """The latency check on each scene's mean car AP: the drop with flow at most a third of the
    drop without on every scene (the flow alone, as the mean's check)."""
    labels = ("univ2x", f"univ2x, {LATENCY_MS} ms{NO_AGE_TRUST}", f"univ2x, {LATENCY_MS} ms, no flow{NO_AGE_TRUST}")
    claim = (f"{LATENCY_MS} ms: on every scene, car AP drops with flow by at most a third of its drop without"
             f"{FLOW_ALONE}")
    if any(len(runs.get(label, ())) == 0 or len(runs[label]) % len(scenes) for label in labels):
        return {"claim": claim, "holds": None}
    drops = {}
    for k, scene in enumerate(scenes):
        aps = [_mean(FIGURES["car AP"](r.vehicle) for r in chunk)
               for chunk in (runs[label][k * len(runs[label]) // len(scenes):(k + 1) * len(runs[label]) // len(scenes)]
                             for label in labels)]
        drops[scene] = None if None in aps else [aps[0] - aps[1], aps[0] - aps[2]]
    return {"claim": claim, **{f"{scene} drops": d for scene, d in drops.items()},
            "holds": None if None in drops.values() else all(w <= wo / 3 for w, wo in drops.values())}


def hidden_pedestrian(runs: dict, seeds: list[int]) -> dict | None:
    """On HIDDEN_SCENE at each seed, the frames in which the vehicle's cloud has no point on the
    hidden pedestrian (``evaluation.hidden``, within the vehicle's annotated pedestrian range) and
    in how many of them each of FRAMES_OF's runs holds a pedestrian within GATE_M of it; None
    unless both points ran on the scene with their per-frame records."""
    of_scene = {label: [r for r in runs.get(label, ()) if r.frames is not None] for label in FRAMES_OF}
    if any(len(found) != len(seeds) for found in of_scene.values()):
        return None
    tid, within = track_id("coop", HIDDEN_PEDESTRIAN), VEHICLE_SENSOR.range_of("pedestrian")
    out = {"track_id": tid, "within_m": within, "gate_m": GATE_M, "hidden_frames": 0,
           **{label: 0 for label in FRAMES_OF}, "by_seed": {}}
    for k, seed in enumerate(seeds):
        scene = resolve_scene(f"{HIDDEN_SCENE}:{seed}", pointclouds=True)   # what hides it is the vehicle's cloud
        hidden = hidden_frames(scene.open(), scene.sequence, tid, within)
        found = {label: sum(detected(hidden, of_scene[label][k].frames, "pedestrian")) for label in FRAMES_OF}
        out["by_seed"][seed] = {"hidden_frames": len(hidden), **found}
        out["hidden_frames"] += len(hidden)
        for label in FRAMES_OF:
            out[label] += found[label]
    return out


def hidden_check(hidden: dict | None) -> dict:
    """The per-object claim on ``hidden_pedestrian``'s count."""
    claim = (f"hidden pedestrian ({HIDDEN_SCENE}): detected in >= {HIDDEN_FUSED_AT_LEAST:.0%} of its hidden frames "
             f"with univ2x, <= {HIDDEN_ALONE_AT_MOST:.0%} with none")
    if hidden is None or not hidden["hidden_frames"]:
        return {"claim": claim, "hidden_frames": None if hidden is None else 0, "holds": None}
    share = {label: hidden[label] / hidden["hidden_frames"] for label in FRAMES_OF}
    return {"claim": claim, "hidden_frames": hidden["hidden_frames"], "detected_univ2x": hidden["univ2x"],
            "detected_none": hidden["none"],
            "holds": share["univ2x"] >= HIDDEN_FUSED_AT_LEAST and share["none"] <= HIDDEN_ALONE_AT_MOST}


def _number(value) -> str:
    if value is None:
        return "n/a"
    return f"{value:.3g}" if abs(value) < 1e4 else f"{value:.2e}"


def _ratio(a, b) -> float | None:
    return None if a is None or not b else a / b


def _holds(value: bool | None) -> str:
    return "n/a" if value is None else "yes" if value else "NO"


def markdown(summary: dict, scenes: list[str], seeds: list[int], perception: str) -> str:
    shown = ["car AP", "car AP own labels", "AMOTA", "infra heading err deg", "occ IoU near", "occ IoU far", "IoU lane",
             "L2 avg m", "collision avg %", "BPS", "agents BPS"]
    means = summary["means"]
    lines = [f"Generated by `python -m evaluation.evidence` on {platform.machine()}, {platform.system()}: "
             f"scenes {', '.join(scenes)}, seeds {', '.join(map(str, seeds))} (never trained on), both nodes "
             f"as processes over Zenoh in lockstep, perceiving with the `{perception}` backend; means over scenes "
             "and seeds.", "",
             markdown_table(["point", *shown],
                            [[label, *(_number(figures[f]) for f in shown)] for label, figures in means.items()])]
    none, univ2x, feature = (means.get(label, {}) for label in ("none", "univ2x", "feature"))
    lines += ["", f"Ego-only (`none`) car AP: {_number(none.get('car AP'))} against the cooperative labels every "
              f"mode is scored against, {_number(none.get('car AP own labels'))} against its own (what its sensor "
              "has returns on; no floor is asked of it). "
              f"Feature fusion's BPS over univ2x's: {_number(_ratio(feature.get('BPS'), univ2x.get('BPS')))}; "
              f"univ2x's agents channel alone: {_number(univ2x.get('agents BPS'))} BPS."]
    claims = []
    for check in summary["checks"]:
        figures = ", ".join(f"{k} {_number(v) if not isinstance(v, list) else ' / '.join(map(_number, v))}"
                            for k, v in check.items() if k not in ("claim", "holds"))
        claims.append([check["claim"], figures, _holds(check["holds"])])
    lines += ["", markdown_table(["claim", "figures", "holds"], claims)]
    hidden = summary.get("hidden_pedestrian")
    if hidden is not None:
        by_seed = "; ".join(f"seed {seed}: {c['hidden_frames']} hidden, " + ", ".join(f"{label} {c[label]}"
                                                                                     for label in FRAMES_OF)
                            for seed, c in hidden["by_seed"].items())
        lines += ["", f"The hidden pedestrian is `occluded-crossing`'s cooperative track {hidden['track_id']}; its "
                  f"hidden frames are those within {hidden['within_m']:g} m of the vehicle in which no point of the "
                  f"vehicle's cloud lies inside its box, and a frame counts as detected where the vehicle's output "
                  f"has a pedestrian within {hidden['gate_m']:g} m of it (BEV centres). {by_seed}."]
    beside, paper_rows = ("BPS", "car AP", "AMOTA", "collision avg %"), []
    for label, figures in means.items():
        if label in PAPER or label == "early":
            method, paper = PAPER.get(label, ("(none: the paper has no raw-cloud row)", {}))
            paper_rows.append([label, *(_number(figures[f]) for f in beside), method,
                               *(_number(paper.get(f)) for f in beside)])
    lines += ["", "Beside the paper's (its Tables 1 and 2: DAIR-V2X, camera-only models, mAP over four classes; "
              "ours: car AP on the synthetic scenes):", "",
              markdown_table(["point", *beside, "paper's method", "BPS", "mAP", "AMOTA", "collision avg %"],
                             paper_rows)]
    c = summary["compute"]
    lines += ["", f"Compute on this machine, from the reports' `compute_ms` (the scenes' own agent counts): "
              f"vehicle fusion and planning p95 {_number(c['fusion_and_planning_p95_ms'])} ms (target 25; the whole "
              f"frame with the vehicle's own perception p95 {_number(c['vehicle_frame_p95_ms'])} ms, target 45 with "
              f"the lidar backend), infrastructure frame p95 {_number(c['infra_frame_p95_ms'])} ms (target 25 with "
              "the lidar backend, 15 with the emulated one); the runs take each side's perception of frames an "
              "earlier point perceived from the perception cache, which these times then leave out; "
              f"`bench/stages.py` times 100 + 100 agents."]
    return "\n".join(lines) + "\n"


def _results_cell(value, spec: str) -> str:
    if value is None:
        return "n/a"
    if spec != "e":
        return format(value, spec)
    if not value:
        return "0"
    mantissa, exponent = f"{value:.2e}".split("e")
    return f"{mantissa}e{int(exponent)}"   # 2.74e3, not 2.74e+03: the README's short form


def results_table(evidences: list[dict]) -> str:
    """The README's results table: each evidence's (``evidence.json``'s contents) fusion suite points,
    labelled with its backend, then the paper's rows; the figures it does not give are left empty."""
    rows = []
    for evidence in evidences:
        perception, means = evidence["perception"], evidence["means"]
        sent = {name: f" ({what})" for name, mode in MODES.items() if (what := mode.sent_with(perception))}
        rows += [[f"{p.label}{sent.get(p.label, '')}, {perception}",
                  *(_results_cell(means[p.label][f], spec) for f, spec in RESULTS_FIGURES.items())]
                 for p in fusion_points(perception) if p.label in means]
    rows += [[f"{method}, paper", *("" if f not in paper else _results_cell(paper[f], spec)
                                    for f, spec in RESULTS_FIGURES.items())] for method, paper in PAPER.values()]
    return markdown_table(["", *RESULTS_FIGURES], rows) + "\n"


def replace_section(readme: Path, text: str, markers: tuple[str, str] = (START, END)) -> None:
    """Replaces what lies between ``markers`` in ``readme`` with ``text``; the rest is left as it was."""
    start, end = markers
    content = readme.read_text()
    if start not in content or end not in content:
        raise SystemExit(f"{readme}: no {start} ... {end} markers to put the text between")
    head, rest = content.split(start, 1)
    readme.write_text(f"{head}{start}\n{text}{end}{rest.split(end, 1)[1]}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", nargs="+", choices=sorted(BUILTIN_SCENES), default=sorted(BUILTIN_SCENES))
    parser.add_argument("--seeds", nargs="+", type=int, default=list(TEST_SEEDS))
    parser.add_argument("--points", nargs="+", metavar="LABEL", help="run these points only (their labels, as "
                        "the table names them; default all): the checks of the others say n/a")
    parser.add_argument("--out", type=Path, default=Path("docs"))
    parser.add_argument("--readme", type=Path, default=None, help="after a run, replace the text between PATH's "
                        "evidence markers (docs/results.md) with the markdown; with --from, between its results "
                        "markers (README.md) with the results table")
    parser.add_argument("--from", dest="evidences", type=Path, nargs="+", metavar="JSON", help="run nothing: "
                        "the results table of these evidence.json files (README.md's: docs/evidence.json "
                        "docs/evidence-emulated.json), printed, and with --readme written there")
    parser.add_argument("--jobs", type=int, default=1, metavar="N", help="pairs of nodes run at once (lockstep: "
                        "the same results as one at a time)")
    add_perception_argument(parser)
    args = parser.parse_args(argv)
    if args.evidences:
        table = results_table([json.loads(path.read_text()) for path in args.evidences])
        if args.readme is not None:
            replace_section(args.readme, table, (RESULTS_START, RESULTS_END))
        print(table)
        return 0
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    perception = suite_backend(args.perception, scene_value(args.scenes[0], args.seeds[0]))
    every = points(perception)
    unknown = sorted(set(args.points or ()) - {p.label for p in every})
    if unknown:
        parser.error(f"--points: no point {', '.join(map(repr, unknown))} with --perception {perception}; "
                     f"the points: {', '.join(repr(p.label) for p in every)}")
    chosen = [p for p in every if args.points is None or p.label in args.points]
    frames_of = frozenset((label, HIDDEN_SCENE) for label in FRAMES_OF) if HIDDEN_SCENE in args.scenes else frozenset()
    runs = run_points(chosen, args.scenes, args.seeds, "evidence", jobs=args.jobs, perception=perception,
                      frames_of=frames_of)
    summary = summarise(runs, hidden_pedestrian(runs, args.seeds), args.scenes)
    text = markdown(summary, args.scenes, args.seeds, perception)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "evidence.json").write_text(json.dumps({"scenes": args.scenes, "seeds": args.seeds,
                                                        "perception": perception, **summary}, indent=1))
    (args.out / "evidence.md").write_text(text)
    if args.readme is not None:
        replace_section(args.readme, text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
