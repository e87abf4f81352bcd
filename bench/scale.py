"""Benchmark: many vehicles and units over one Zenoh router.

    python bench/scale.py [--quick] [--scene corridor@6s] [--json PATH]

One ``v2x-router``, M roadside units and N vehicles of the corridor scene as OS processes on
this host, every node the router's client (``evaluation.fleet``): one unit with 1, 2, 4 and 8
vehicles and two units with 4, in lockstep and in realtime at 1x. The corridor has four
connected vehicles; vehicles 4 to 7 (``copy-4`` ...) replay the first one's sequence, as more
subscribers of the same frames. Per configuration:

    vehicle kB/s     the encoded bytes each vehicle received per scene second (mean over vehicles)
    arrived ms       wall time from the unit's ``put`` to the vehicle's zenoh callback (router, TCP)
    decoded ms       wall time from the ``put`` to the vehicle's loop taking the frame in and decoding
                     it; in lockstep the units run up to 2 s of scene ahead, so there it measures the
                     pacing, not the link
    publish ms       the unit's cost per publish slot: signing, the tick, its puts (one publication,
                     whatever the number of vehicles: the router fans out), wall time and the CPU
                     time of its thread (wall time grows with whatever else the CPUs run)
    router CPU %     the router's CPU time over the run's wall time, % of one core

Targets: the unit's publish cost flat in the number of vehicles; decoded p95 at 8 vehicles at
most twice that at 1 (realtime). Wall times of two processes on one host share one clock.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
from common import add_output_arguments, machine, machine_line, percentiles_with_count, write_results

from evaluation.fleet import run_fleet
from evaluation.table import markdown_table

CONFIGS = ((1, 1), (1, 2), (1, 4), (1, 8), (2, 4))   # (units, vehicles)
QUICK_CONFIGS = ((1, 1), (1, 2))
CLOCKS = ("lockstep", "realtime")
CONNECTED = 4   # the corridor's connected vehicles; more replay the first one's sequence


def vehicle_ids(n: int) -> tuple[str, ...]:
    return tuple(f"veh-{k}" if k < CONNECTED else f"copy-{k}" for k in range(n))


def measure(scene: str, units: int, vehicles: int, clock: str, out: Path) -> dict:
    started = time.monotonic()
    fleet = run_fleet(scene, out, tuple(f"rsu-{k}" for k in range(units)), vehicle_ids(vehicles), clock=clock,
                      tag=f"{clock}-{units}x{vehicles}")
    wall_s = time.monotonic() - started
    published = {unit: {m.seq: m.wall_us for m in report.sent} for unit, report in fleet.infra.items()}
    arrived, decoded = [], []
    for report in fleet.vehicles.values():
        for unit, frames in report.arrivals.items():
            for a in frames:
                put = published[unit].get(a.seq)
                if put is not None:
                    arrived.append((a.arrived_wall_us - put) / 1e3)
                    decoded.append((a.decoded_wall_us - put) / 1e3)
    publish = [report.compute_ms.publish for report in fleet.infra.values()]
    publish_cpu = [report.compute_ms.publish_cpu for report in fleet.infra.values()]
    reports = list(fleet.vehicles.values())
    return {"units": units, "vehicles": vehicles, "clock": clock, "wall_s": wall_s,
            "vehicle_bps": float(np.mean([r.wire.bps for r in reports])),
            "messages_lost": sum(r.wire.messages_lost for r in reports),
            "frames_with_infra": sum(r.frames.with_infra for r in reports),
            "frames": sum(r.frames.vehicle for r in reports),
            "arrived_ms": percentiles_with_count(arrived), "decoded_ms": percentiles_with_count(decoded),
            "publish_ms": {"p50": float(np.mean([p.p50 for p in publish])),
                           "p95": float(np.mean([p.p95 for p in publish]))},
            "publish_cpu_ms": {"p50": float(np.mean([p.p50 for p in publish_cpu])),
                               "p95": float(np.mean([p.p95 for p in publish_cpu]))},
            "rejected": {reason: sum(r.wire.messages_rejected.get(reason, 0) for r in reports)
                         for reason in {k for r in reports for k in r.wire.messages_rejected}},
            "vehicle_frame_ms": float(np.mean([r.compute_ms.vehicle_frame.p50 for r in reports])),
            "router_cpu_s": fleet.router_cpu_s, "router_cpu_percent": 100 * fleet.router_cpu_s / wall_s}


def _cell(figure: dict) -> str:
    return "-" if figure["p50"] is None else f"{figure['p50']:.1f} / {figure['p95']:.1f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="corridor@6s", help="the scene (default: %(default)s)")
    add_output_arguments(parser, "scale")
    args = parser.parse_args()
    description = machine()
    rows = []
    with tempfile.TemporaryDirectory(prefix="v2x-scale-") as out:
        for clock in CLOCKS:
            for units, vehicles in QUICK_CONFIGS if args.quick else CONFIGS:
                rows.append(measure(args.scene, units, vehicles, clock, Path(out)))
                print(f"{clock} {units} unit(s) x {vehicles} vehicle(s): {rows[-1]['wall_s']:.0f} s", flush=True)
    print(f"\n{args.scene}, one router, every node its client, loopback ({machine_line(description)})\n")
    print(markdown_table(["clock", "units x vehicles", "vehicle kB/s", "arrived ms", "decoded ms", "publish ms",
                          "publish CPU ms", "router CPU %", "vehicle frame ms", "frames with a unit", "lost"],
                         [[r["clock"], f"{r['units']} x {r['vehicles']}", f"{r['vehicle_bps'] / 1e3:.0f}",
                           _cell(r["arrived_ms"]), _cell(r["decoded_ms"]), _cell(r["publish_ms"]),
                           _cell(r["publish_cpu_ms"]), f"{r['router_cpu_percent']:.1f}", f"{r['vehicle_frame_ms']:.0f}",
                           f"{r['frames_with_infra']} of {r['frames']}", str(r["messages_lost"])] for r in rows]))
    print("\nms as p50 / p95 (publish: the units' mean of each; vehicle frame: p50, the vehicles' mean)")
    write_results(args.json, {"bench": "scale", "scene": args.scene, "quick": args.quick, "machine": description,
                              "configurations": rows})


if __name__ == "__main__":
    main()
