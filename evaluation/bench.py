"""``v2x-bench``: the robustness and baseline sweeps, each point both nodes as OS processes over
Zenoh on loopback (lockstep), over scenes and seeds; writes results.json, results.md and PNG plots.

    v2x-bench --suite fusion|bandwidth|latency|corruption|pose-noise|rotation|robustness [...] [--quick]
              [--scenes NAME ...] [--seeds N ...] [--jobs N] --out DIR

Suites:
    fusion      none / late / early / univ2x, and feature where the backend has a BEV detector
    bandwidth   none, and every mode that sends at budgets of 2e4, 5e4 and 1e5 B/s and unbudgeted,
                where2comm also at cell thresholds of 0.05, 0.2 and 0.4; with the share of each
                mode's unbudgeted cooperative gain over none each budget keeps (GAIN_FIGURES);
                its car AP plot against the measured BPS on a log axis
    latency     univ2x at 0, 100, 200, 300, 500, 800, 1200, 2000 ms, with and without flow
                compensation, each with and without the trust by age (--no-age-trust), and none
    corruption  univ2x with 0, 10, 30, 50, 70, 100 % of the infrastructure's queries dropped, and none
    pose-noise  univ2x with Gaussian error of 0, 0.2, ..., 1.0 m and degrees on the infrastructure pose,
                with and without the vehicle's correction of it (--no-pose-correction), and none
    rotation    univ2x with and without the rotation-aware query transform
    robustness  every mode that sends under each of STRESSES (a slow link, a misplaced unit, half
                the messages lost), and none; each point checked against none's car AP less
                NEVER_BELOW_MARGIN and its collision rate (cooperation that never hurts)
``--quick`` runs one scene and one seed, its first QUICK_SECONDS only, and of a sweep along an
axis its ends only (QUICK_AXIS; the bandwidth suite at 2e4 and 1e5 B/s, of univ2x alone; the
latency suite's series without the trust by age, which measure the flow compensation alone). A scene
seed also seeds both nodes' noise. Several suites at once write to OUT/<suite> each, and a run
two of them share (the same point, scene and seed: plain univ2x, or none) is run once. Both
nodes of every run take their perception through the perception cache where the backend can be
cached (``models.perception.cache``; ``--no-perception-cache`` not): the points of a scene and
seed perceive the same frames.
"""
from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from models.perception import DEFAULT as DEFAULT_PERCEPTION  # noqa: E402
from models.fusion_modes import MODES  # noqa: E402
from models.perception import add_perception_argument, can_cache, resolve_backend  # noqa: E402
from scenarios.dataset import VEHICLE  # noqa: E402
from scenarios.resolve import resolve_scene  # noqa: E402
from scenarios.synthetic.scenes import BUILTIN_SCENES, DEFAULT_SCENE  # noqa: E402

from .pair import PairRun, run_pairs  # noqa: E402
from .reports import VehicleReport  # noqa: E402
from .table import markdown_table  # noqa: E402

BANDWIDTH_BUDGETS = (20_000, 50_000, 100_000)   # B/s; 2e4 is an ETSI CPM stream of about 50 objects at 10 Hz
QUICK_AXIS = {"latency": (0, 500), "corruption": (0.0, 100.0), "pose-noise": (0.0, 0.6),
              "bandwidth": (20_000, 100_000)}   # the points --quick keeps (x, or the budget): an axis' ends
LATENCIES_MS = (0, 100, 200, 300, 500, 800, 1200, 2000)
# the latency suite's series: univ2x with and without its flow compensation, each with and without
# the trust by age (--no-age-trust: every frame fused whole however old); the last two measure the
# compensation alone
LATENCY_SERIES = (("flow", "", ()), ("no flow", " no flow", ("--no-flow",)),
                  ("no age trust", " no age trust", ("--no-age-trust",)),
                  ("no flow, no age trust", " no flow no age trust", ("--no-flow", "--no-age-trust")))
# the series --quick keeps of a suite
QUICK_SERIES = {"bandwidth": ("none", "univ2x"), "latency": ("none", "no age trust", "no flow, no age trust"),
                "pose-noise": ("none", "univ2x"), "robustness": ("none", "univ2x")}
POSE_NOISES = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)   # m and degrees
# the pose-noise suite's series: univ2x, and without the vehicle's correction of the unit's pose
POSE_SERIES = (("univ2x", "", ()), ("no pose correction", " no pose correction", ("--no-pose-correction",)))
QUICK_SECONDS = 6.0   # of the scene, under --quick
# the robustness suite's stresses: a link slower than every mode's trained ages, one slower than the
# frames' maximum age, pose error on the unit, and half of its messages lost on the link
STRESSES = (("1200 ms", ("--latency-ms", "1200")), ("2000 ms", ("--latency-ms", "2000")),
            ("pose noise 1 m and deg", ("--pose-noise-m", "1", "--pose-noise-deg", "1")),
            ("50 % lost", ("--drop", "0.5")))
# under each, a mode's car AP at least none's less this, and its collision rate at most none's
NEVER_BELOW_MARGIN = 0.01
CELL_THRESHOLDS = (0.05, 0.2, 0.4)   # where2comm's, in the bandwidth suite beside its default
# the figures whose cooperative gain a budget should keep, and which way is better
GAIN_FIGURES = {"car AP": 1.0, "occ IoU far": 1.0, "collision avg %": -1.0}
# the figures a table shows: name -> its value in a vehicle report (None: not measured)
FIGURES: dict[str, Callable[[VehicleReport], float | None]] = {
    "car AP": lambda r: r.metrics.detection.car_ap,
    "car recall": lambda r: r.metrics.detection.car_recall,
    "car AP own labels": lambda r: r.metrics.detection.car_ap_own_labels,
    "infra heading err deg": lambda r: r.metrics.detection.infra_heading_error.mean_deg,
    "AMOTA": lambda r: r.metrics.tracking.amota,
    "IoU lane": lambda r: r.metrics.mapping.iou_lane,
    "IoU crosswalk": lambda r: r.metrics.mapping.iou_crosswalk,
    "occ IoU near": lambda r: r.metrics.occupancy.iou_near,
    "occ IoU far": lambda r: r.metrics.occupancy.iou_far,
    "L2 avg m": lambda r: r.metrics.planning.l2_m["avg"],
    "collision avg %": lambda r: r.metrics.planning.collision_rate["avg"],
    "off-road avg %": lambda r: r.metrics.planning.offroad_rate["avg"],
    "infra lanes": lambda r: r.infra_lanes.p50,   # map elements of the infrastructure's a frame used
    "BPS": lambda r: r.wire.bps,
    "latency p50 ms": lambda r: r.latency_ms.p50,
}


@dataclass(frozen=True)
class Point:
    label: str
    x: float | None          # where it sits on the suite's axis (None: off it, or a categorical suite)
    series: str              # one line per series on the plot
    infra_args: tuple[str, ...] = ()
    vehicle_args: tuple[str, ...] = ()


_NONE = Point("none", None, "none", MODES["none"].infra_args, MODES["none"].vehicle_args)


def _nonzero(flag: str, value: float) -> tuple[str, ...]:
    """``flag value``, or nothing at 0 (each such flag's default): that point is then the plain
    univ2x run of every suite, run once where suites run together."""
    return (flag, f"{value:g}") if value else ()


def scene_value(scene: str, seed: int, seconds: float | None = None) -> str:
    """The ``--scene`` value of a built-in scene at a seed, its first ``seconds`` if given."""
    return f"{scene}:{seed}" + ("" if seconds is None else f"@{seconds:g}s")


def suite_backend(perception: str, scene: str) -> str:
    """The backend every run's nodes are given: ``perception``, ``auto`` resolved on ``scene`` (the
    suite's first; its scenes are built-in ones, each generated with both sides' clouds or none,
    as the scene cache is asked to: lidar, or emulated under ``V2X_SCENE_POINTCLOUDS=0``)."""
    return resolve_backend(perception, resolve_scene(scene).open(), VEHICLE, say=print)


def fusion_points(perception: str) -> list[Point]:
    """The fusion suite's points, one per fusion mode that runs with the backend ``perception``
    (``FusionMode.available``), named as its ``--fusion`` value, in the modes' order."""
    return [Point(name, None, "fusion", mode.infra_args, mode.vehicle_args)
            for name, mode in MODES.items() if mode.available(perception)]


def _suite(name: str, perception: str) -> tuple[str, list[Point]]:
    """The x-axis label and the points of a suite whose nodes perceive with ``perception`` (a backend,
    not ``auto``: whether it has a BEV detector decides the fusion suite's points)."""
    if name == "fusion":
        return "fusion", fusion_points(perception)
    if name == "bandwidth":
        return "BPS", _bandwidth_points(perception)
    if name == "latency":
        return "latency ms", [*(Point(f"{ms} ms{suffix}", ms, series, (), (*_nonzero("--latency-ms", ms), *flags))
                                for series, suffix, flags in LATENCY_SERIES for ms in LATENCIES_MS), _NONE]
    if name == "corruption":
        return "queries dropped %", [*(Point(f"{p:.0%} dropped", 100 * p, "univ2x", (), _nonzero("--query-drop", p))
                                       for p in (0.0, 0.1, 0.3, 0.5, 0.7, 1.0)),
                                     replace(_NONE, x=100.0)]
    if name == "rotation":
        return "rotation-aware", [Point("rotation-aware", None, "univ2x"),
                                  Point("no rotation-aware", None, "univ2x", (), ("--no-rotation-aware",))]
    if name == "pose-noise":
        return "pose noise (m and deg)", [*(Point(f"{s:g} m / {s:g} deg{suffix}", s, series, (),
                                                  (*_nonzero("--pose-noise-m", s), *_nonzero("--pose-noise-deg", s),
                                                   *flags))
                                            for series, suffix, flags in POSE_SERIES for s in POSE_NOISES), _NONE]
    if name == "robustness":
        return "stress", [_NONE, *(Point(f"{p.label}, {stress}", None, p.label, p.infra_args, (*p.vehicle_args, *flags))
                                   for p in fusion_points(perception) if p.label != _NONE.label
                                   for stress, flags in STRESSES)]
    raise ValueError(f"unknown suite {name!r}")


def never_below_none(rows: list[dict]) -> dict[str, dict[str, bool | None]]:
    """Per point but none's, whether its car AP is at least none's less NEVER_BELOW_MARGIN and its
    collision rate at most none's, on the means over the runs (None: not measured)."""
    none = next(r["mean"] for r in rows if r["label"] == _NONE.label)

    def holds(value, bound, at_least: bool) -> bool | None:
        return None if value is None or bound is None else (value >= bound if at_least else value <= bound)
    ap_floor = None if none["car AP"] is None else none["car AP"] - NEVER_BELOW_MARGIN
    return {r["label"]: {"car AP": holds(r["mean"]["car AP"], ap_floor, True),
                         "collision": holds(r["mean"]["collision avg %"], none["collision avg %"], False)}
            for r in rows if r["label"] != _NONE.label}


def _bandwidth_points(perception: str) -> list[Point]:
    """none, each fusion suite's mode that sends at every budget and unbudgeted (a series each),
    and where2comm at its other cell thresholds (a series of its own)."""
    out = [_NONE]
    for p in fusion_points(perception):
        if p.label == _NONE.label:
            continue
        out += [Point(f"{p.label} {bps} B/s", bps, p.label, (*p.infra_args, "--budget-bps", str(bps)), p.vehicle_args)
                for bps in BANDWIDTH_BUDGETS]
        out.append(Point(f"{p.label} unbudgeted", None, p.label, p.infra_args, p.vehicle_args))
        if p.label == "where2comm":
            out += [Point(f"where2comm threshold {t:g}", t, "where2comm thresholds",
                          (*p.infra_args, "--cell-threshold", f"{t:g}"), p.vehicle_args) for t in CELL_THRESHOLDS]
    return out


SUITES = ("fusion", "bandwidth", "latency", "corruption", "pose-noise", "rotation", "robustness")


def _mean_spread(values: list) -> tuple[float | None, float | None]:
    values = [v for v in values if v is not None]
    if not values:
        return None, None
    return statistics.fmean(values), (statistics.pstdev(values) if len(values) > 1 else 0.0)


def run_points(points: list[Point], scenes: list[str], seeds: list[int], desc: str, seconds: float | None = None,
               done: dict | None = None, jobs: int = 1, perception: str = DEFAULT_PERCEPTION,
               frames_of: frozenset[tuple[str, str]] = frozenset(),
               perception_cache: bool = True) -> dict[str, list[PairRun]]:
    """Both nodes for every point on every scene (its first ``seconds`` if given) and seed, ``jobs``
    runs at a time, each side perceiving with the ``perception`` backend: the runs of each point, by
    label. The runs of each (point label, scene) in ``frames_of`` hold the vehicle's per-frame
    records (``PairRun.frames``). ``done`` holds the runs already made, by scene, seed, the point's
    arguments and whether they hold their frames, and takes the new ones. ``perception_cache``: both
    nodes' perception through the perception cache, where the backend can be cached (every point of
    a scene and seed perceives the same frames)."""
    done = {} if done is None else done
    values = {(scene, seed): scene_value(scene, seed, seconds) for scene in scenes for seed in seeds}
    keyed = [(p, (values[sc, se], p.infra_args, p.vehicle_args, (p.label, sc) in frames_of), se)
             for p in points for sc in scenes for se in seeds]
    cache = ("--perception-cache",) if perception_cache and can_cache(perception) else ()
    with tempfile.TemporaryDirectory() as scratch:
        for value in values.values():
            resolve_scene(value)  # generate each scene once, before both nodes ask for it
        todo = {}
        for point, key, seed in keyed:
            if key not in done and key not in todo:
                seeded = ("--seed", str(seed), "--perception", perception, *cache)
                todo[key] = {"scene": key[0], "out_dir": Path(scratch), "infra_args": [*point.infra_args, *seeded],
                             "vehicle_args": [*point.vehicle_args, *seeded], "tag": f"run{len(todo)}",
                             "frames": key[3]}
        done.update(run_pairs(todo, jobs, desc))
    runs: dict[str, list[PairRun]] = {p.label: [] for p in points}
    for point, key, _ in keyed:
        runs[point.label].append(done[key])
    return runs


def _quick(name: str, points: list[Point]) -> list[Point]:
    """The points --quick keeps: of the series QUICK_SERIES keeps, those off the axis, and of those
    on it the ones QUICK_AXIS names."""
    return [p for p in points if (name not in QUICK_AXIS or p.x is None or p.x in QUICK_AXIS[name])
            and p.series in QUICK_SERIES.get(name, (p.series,))]


def run_suite(name: str, scenes: list[str], seeds: list[int], out: Path, quick: bool = False,
              done: dict | None = None, jobs: int = 1, perception: str = DEFAULT_PERCEPTION,
              perception_cache: bool = True) -> dict:
    """One suite's runs (those in ``done`` taken from it, see ``run_points``), table and plots."""
    seconds = QUICK_SECONDS if quick else None
    perception = suite_backend(perception, scene_value(scenes[0], seeds[0], seconds))
    axis, points = _suite(name, perception)
    points = _quick(name, points) if quick else points
    out.mkdir(parents=True, exist_ok=True)
    reports = {label: [run.vehicle for run in runs]
               for label, runs in run_points(points, scenes, seeds, name, seconds, done, jobs, perception,
                                             perception_cache=perception_cache).items()}
    rows = []
    for p in points:
        figures = {f: _mean_spread([figure(r) for r in reports[p.label]]) for f, figure in FIGURES.items()}
        rows.append({"label": p.label, "x": p.x, "series": p.series, "runs": len(reports[p.label]),
                     "mean": {f: m for f, (m, _) in figures.items()}, "spread": {f: s for f, (_, s) in figures.items()},
                     "metrics": [r.metrics.to_dict() for r in reports[p.label]]})
    results = {"suite": name, "axis": axis, "perception": perception, "scenes": scenes, "seeds": seeds,
               "seconds": seconds, "points": rows}
    if name == "bandwidth":
        results["gain_kept"] = gains_kept(rows)
    if name == "robustness":
        results["never_below_none"] = never_below_none(rows)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(_markdown(results))
    _plot(results, out)
    return results


def gain_kept(value: float, none: float, full: float, better: float) -> float | None:
    """The share of the cooperative gain (``full`` over ``none``, ``better`` +1 where higher is
    better, -1 where lower is) that ``value`` keeps: 1 keeps all of it, 0 none, below 0 is worse
    than no cooperation. None where there is no gain to keep."""
    gain = better * (full - none)
    return better * (value - none) / gain if gain > 0 else None


def gains_kept(rows: list[dict]) -> dict[str, dict[str, float | None]]:
    """Per budgeted point of the bandwidth suite, ``gain_kept`` of each of GAIN_FIGURES against its
    mode's unbudgeted point, on the means over every scene and seed (a ratio of per-run gains
    would blow up where one is tiny)."""
    by_label = {r["label"]: r["mean"] for r in rows}
    none = by_label["none"]
    out = {}
    for r in rows:
        if r["label"].endswith(" B/s"):
            full = by_label[f"{r['series']} unbudgeted"]
            out[r["label"]] = {f: None if None in (r["mean"][f], none[f], full[f]) else
                               gain_kept(r["mean"][f], none[f], full[f], better) for f, better in GAIN_FIGURES.items()}
    return out


def _cell(mean, spread) -> str:
    if mean is None:
        return "n/a"
    text = f"{mean:.3g}" if abs(mean) < 1e4 else f"{mean:.2e}"
    return text if not spread else f"{text} ± {spread:.2g}"


def _markdown(results: dict) -> str:
    part = "" if results["seconds"] is None else f" (their first {results['seconds']:g} s)"
    head = (f"{results['suite']}: scenes {', '.join(results['scenes'])}{part}; "
            f"seeds {results['seeds']}; mean ± spread\n\n")
    table = head + markdown_table(["point", *FIGURES], [[row["label"], *(_cell(row["mean"][f], row["spread"][f])
                                                                        for f in FIGURES)]
                                                       for row in results["points"]]) + "\n"
    if "gain_kept" in results:
        table += ("\nCooperative gain over none of each mode unbudgeted kept (means over the runs)\n\n"
                  + markdown_table(["budget", *GAIN_FIGURES],
                                   [[label, *("n/a" if v is None else f"{v:.0%}" for v in shares.values())]
                                    for label, shares in results["gain_kept"].items()]) + "\n")
    if "never_below_none" in results:
        def verdict(ok: bool | None) -> str:
            return "n/a" if ok is None else ("holds" if ok else "below none")
        table += (f"\nAgainst none: car AP at least its less {NEVER_BELOW_MARGIN:g}, collision rate at most its\n\n"
                  + markdown_table(["point", "car AP", "collision"],
                                   [[label, verdict(v["car AP"]), verdict(v["collision"])]
                                    for label, v in results["never_below_none"].items()]) + "\n")
    return table


def _plot(results: dict, out: Path) -> None:
    """One PNG per headline figure: against the suite's axis (BPS for bandwidth), one line per series."""
    for figure in ("car AP", "occ IoU far", "collision avg %", "BPS"):
        fig, ax = plt.subplots(figsize=(5, 3.5), dpi=110)
        if all(r["x"] is None for r in results["points"]) and results["suite"] != "bandwidth":  # categorical
            rows = results["points"]
            ax.bar([r["label"] for r in rows], [r["mean"][figure] or 0.0 for r in rows],
                   yerr=[r["spread"][figure] or 0.0 for r in rows], color="tab:blue")
            if figure == "BPS":
                ax.set_yscale("log")
        else:
            _lines(ax, results, figure)
        ax.set_ylabel(figure)
        ax.set_title(f"{results['suite']}: {figure}")
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / f"{figure.replace(' ', '_').replace('%', 'pct')}.png")
        plt.close(fig)


def _lines(ax, results: dict, figure: str) -> None:
    """One line per series against the suite's axis; the bandwidth suite's against the measured
    BPS on a log axis, as the field draws it, none (sending nothing) as a level."""
    bandwidth = results["suite"] == "bandwidth"
    for series in dict.fromkeys(r["series"] for r in results["points"]):
        rows = [r for r in results["points"] if r["series"] == series and r["mean"][figure] is not None]
        if series == _NONE.series and rows:   # no cooperation: what every point is measured against
            ax.axhline(rows[0]["mean"][figure], color="grey", linestyle="--", label=series)
            continue
        if bandwidth:
            rows = sorted(rows, key=lambda r: r["mean"]["BPS"] or 0.0)
        xs = [r["mean"]["BPS"] if bandwidth else r["x"] for r in rows]
        ax.errorbar(xs, [r["mean"][figure] for r in rows], yerr=[r["spread"][figure] or 0.0 for r in rows],
                    marker="o", capsize=3, label=series)
    ax.set_xlabel("BPS (measured)" if bandwidth else results["axis"])
    if bandwidth:   # a series per mode: the legend beside the axes, off the points
        ax.set_xscale("log")
        ax.figure.set_size_inches(7.5, 3.5)
        ax.legend(fontsize="small", loc="center left", bbox_to_anchor=(1.02, 0.5))
    else:
        ax.legend(fontsize="small")


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="v2x-bench", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    # extend: --suite a b and --suite a --suite b both run a and b (store would keep b alone, silently)
    parser.add_argument("--suite", choices=SUITES, nargs="+", action="extend", required=True,
                        help="one or more; with several, each writes to OUT/<suite>, and a run they share is run once")
    parser.add_argument("--quick", action="store_true",
                        help=f"one scene ({DEFAULT_SCENE}), its first {QUICK_SECONDS:g} s, one seed, and the ends "
                             f"of an axis")
    parser.add_argument("--scenes", nargs="+", choices=sorted(BUILTIN_SCENES))
    parser.add_argument("--seeds", nargs="+", type=int)
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="pair runs at a time (lockstep: the same results, sooner, on a machine with the cores)")
    parser.add_argument("--out", type=Path, required=True)
    add_perception_argument(parser)
    parser.add_argument("--no-perception-cache", action="store_true",
                        help="every run perceives every frame (by default the points of a scene and seed share the "
                             "nodes' perception through the perception cache, where the backend can be cached)")
    args = parser.parse_args(argv)
    if args.jobs < 1:
        parser.error("--jobs must be >= 1")
    args.suite = list(dict.fromkeys(args.suite))
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse(argv)
    scenes = args.scenes or ([DEFAULT_SCENE] if args.quick else sorted(BUILTIN_SCENES))
    seeds = args.seeds or ([100] if args.quick else [100, 101, 102])
    # said once; each suite's runs are then given the backend it resolved to
    perception = suite_backend(args.perception, scene_value(scenes[0], seeds[0], QUICK_SECONDS if args.quick else None))
    done: dict = {}
    for suite in args.suite:
        out = args.out / suite if len(args.suite) > 1 else args.out
        results = run_suite(suite, scenes, seeds, out, args.quick, done, args.jobs, perception,
                            not args.no_perception_cache)
        print((out / "results.md").read_text())
        print(f"results, table and plots in {out} ({len(results['points'])} points)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
