"""``make demo``: both nodes on a scene, with and without fusion and at a few byte budgets,
as two OS processes over Zenoh on loopback (lockstep); prints a table and the report paths.

    python -m evaluation.demo [--scene occluded-crossing] [--out out/demo] [--budgets 100000 20000]
"""
from __future__ import annotations

import argparse
from pathlib import Path

from scenarios.resolve import resolve_scene
from scenarios.synthetic.scenes import DEFAULT_SCENE

from .pair import run_pair
from .table import markdown_table


def _fmt(value, spec: str) -> str:
    return "n/a" if value is None else format(value, spec)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.demo", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default=DEFAULT_SCENE)
    parser.add_argument("--out", type=Path, default=Path("out/demo"))
    parser.add_argument("--budgets", type=float, nargs="*", default=[100_000.0, 20_000.0],
                        help="byte budgets (B/s) to run univ2x at, besides no budget")
    args = parser.parse_args(argv)
    resolve_scene(args.scene)  # generate once, before two processes ask for it
    cases = [("univ2x", None), ("none", None)] + [("univ2x", b) for b in args.budgets]
    rows = []
    for fusion, budget in cases:
        tag = fusion if budget is None else f"{fusion}-budget{budget:.0f}"
        # ego-only: the infrastructure sends nothing, so that the BPS column says what fusion costs
        budget_bps = 0.0 if fusion == "none" else budget
        infra_args = [] if budget_bps is None else ["--budget-bps", f"{budget_bps:g}"]
        run = run_pair(args.scene, args.out, infra_args=infra_args, vehicle_args=["--fusion", fusion], tag=tag)
        v = run.vehicle
        rows.append((fusion, "none" if budget is None else f"{budget:.0e}", v.wire.bps, v.wire.bps_by_channel,
                     v.latency_ms.p50, v.metrics.detection, v.compute_ms.vehicle_frame.p95,
                     args.out / f"{tag}.vehicle.json"))
    print(f"\nscene {args.scene}, lockstep, both nodes over Zenoh on loopback\n")
    print(markdown_table(["fusion", "budget B/s", "BPS", "agents / lanes / occupancy B/s", "latency p50 ms", "car AP",
                          "car recall", "vehicle frame p95 ms"],
                         [[fusion, budget, f"{bps:.2e}",
                           " / ".join(f"{by_channel[c]:.2e}" for c in ("agents", "lanes", "occupancy")),
                           _fmt(latency, ".0f"), _fmt(det.car_ap, ".3f"), _fmt(det.car_recall, ".3f"),
                           _fmt(frame_ms, ".1f")]
                          for fusion, budget, bps, by_channel, latency, det, frame_ms, _ in rows]))
    print("\nreports:")
    for row in rows:
        print(f"  {row[-1]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
