"""Evidence: what each corridor vehicle gains from both roadside units, from one, and from none.

    python bench/corridor.py [--seeds 100 101 102] [--scene corridor] [--perception NAME]
                             [--vehicles veh-0 ...] [--conditions "both units" ...] [--clock lockstep|realtime]
                             [--vehicle-arg=FLAG ...] [--json PATH]

Per seed (the evaluation seeds by default), one run over one router per condition with the
connected vehicles of the corridor scene (all four by default): both units, ``rsu-0`` only,
``rsu-1`` only, and none (the vehicles with ``--fusion none``, both units still publishing, so
that a realtime run shares the cores as the others do). Per vehicle and condition: car AP and
recall, occupancy IoU far, collision rate (mean over 2.5, 3.5, 4.5 s) and received kB/s, averaged
over the seeds. ``--vehicle-arg`` adds a flag to every vehicle (``--vehicle-arg=--fusion-mlp``).
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
from common import machine, machine_line, write_results

from evaluation.fleet import run_fleet
from evaluation.table import markdown_table
from evaluation.reports import VehicleReport

VEHICLES = ("veh-0", "veh-1", "veh-2", "veh-3")
CONDITIONS = {"both units": ("rsu-0", "rsu-1"), "rsu-0 only": ("rsu-0",), "rsu-1 only": ("rsu-1",), "none": None}
FIGURES = ("car_ap", "car_recall", "occupancy_iou_far", "collision_rate", "kB_s")


def figures(report: VehicleReport) -> dict[str, float | None]:
    m = report.metrics
    return {"car_ap": m.detection.car_ap, "car_recall": m.detection.car_recall,
            "occupancy_iou_far": m.occupancy.iou_far, "collision_rate": m.planning.collision_rate["avg"],
            "kB_s": report.wire.bps / 1e3}


def run(scene: str, seed: int, condition: str, out: Path, vehicles: tuple[str, ...], clock: str,
        node_args: list[str], vehicle_args: list[str]) -> dict[str, dict]:
    units = CONDITIONS[condition]
    extra = [*vehicle_args, "--fusion", "none"] if units is None else vehicle_args
    fleet = run_fleet(f"{scene}:{seed}", out, units or ("rsu-0", "rsu-1"), vehicles, clock=clock,
                      infra_args=node_args, vehicle_args=[*node_args, *extra], timeout_s=900.0,
                      tag=f"{seed}-{condition.replace(' ', '-')}")
    return {vehicle: figures(report) for vehicle, report in fleet.vehicles.items()}


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="corridor", help="the scene, NAME or NAME@Ss (default: %(default)s)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102])
    parser.add_argument("--perception", help="both nodes' --perception (default: the nodes' own)")
    parser.add_argument("--vehicles", nargs="+", choices=VEHICLES, default=list(VEHICLES))
    parser.add_argument("--conditions", nargs="+", choices=list(CONDITIONS), default=list(CONDITIONS))
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--vehicle-arg", action="append", default=[], help="a flag for every vehicle (repeat)")
    parser.add_argument("--json", type=Path, default=Path("bench/results/corridor.json"))
    args = parser.parse_args()
    description = machine()
    node_args = ["--perception", args.perception] if args.perception else []
    runs = {}
    with tempfile.TemporaryDirectory(prefix="v2x-corridor-") as out:
        for seed in args.seeds:
            for condition in args.conditions:
                runs[f"{seed}/{condition}"] = run(args.scene, seed, condition, Path(out), tuple(args.vehicles),
                                                  args.clock, node_args, args.vehicle_arg)
                print(f"seed {seed}, {condition}: done", flush=True)
    table = {(vehicle, condition): {f: _mean([runs[f"{s}/{condition}"][vehicle][f] for s in args.seeds])
                                    for f in FIGURES}
             for vehicle in args.vehicles for condition in args.conditions}

    def cell(value, digits=3):
        return "-" if value is None else f"{value:.{digits}f}"
    seeds = ", ".join(map(str, args.seeds))
    flags = " ".join([*node_args, *args.vehicle_arg]) or "no flags"
    print(f"\n{args.scene}, seeds {seeds}, {args.clock}, one router, {flags} ({machine_line(description)})\n")
    print(markdown_table(["vehicle", "units", "car AP", "car recall", "occupancy IoU far", "collision rate %", "kB/s"],
                         [[vehicle, condition, cell(t["car_ap"]), cell(t["car_recall"]), cell(t["occupancy_iou_far"]),
                           cell(t["collision_rate"], 2), cell(t["kB_s"], 0)]
                          for (vehicle, condition), t in table.items()]))
    write_results(args.json, {"bench": "corridor", "scene": args.scene, "seeds": args.seeds, "clock": args.clock,
                              "flags": [*node_args, *args.vehicle_arg], "machine": description,
                              "runs": runs, "mean": {f"{v}/{c}": t for (v, c), t in table.items()}})


if __name__ == "__main__":
    main()
