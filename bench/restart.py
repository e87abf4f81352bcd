"""Benchmark: how soon a restarted infra-node's frames are fused by the vehicle again.

    python bench/restart.py [--quick] [--restarts N] [--json PATH]

A vehicle-node and an infra-node replay the default scene in realtime over Zenoh on loopback,
both with ``--verbose``. Once the vehicle fuses the infrastructure's frames, the infra-node is
killed (SIGKILL, as a crash); once the vehicle says it has gone, a new infra-node is started on
the same endpoint. Measured: the wall time from starting the new process to the first vehicle
frame fused with its data, split by the lines the nodes print on the way, each stamped when it
is read (the phase of a line a node does not print is counted in the next):

    imports       start to the infra-node's "loading the perception weights": the interpreter,
                  the node's imports, the zenoh session opened, the scene read
    weights       to "waiting for a vehicle": the models imported, the perception weights loaded
    rejoin        to "joining the running timeline": the vehicle found, its timeline asked
    first frame   to the infra-node's first "seq N" line: its first capture perceived, published
    fused         to the vehicle's first "t_v ...: ... infra seq" line after the restart: that
                  frame received, and fused with the vehicle's next frame

Each pair of nodes serves up to RESTARTS_PER_PAIR restarts, then a new pair starts. The host's
speed drifts (other work shares it), so every restart is followed by a fixed reference
workload, ``import numpy, zenoh`` in a fresh interpreter (``REFERENCE``): the floor under any
node's start. The table gives medians, and the
median of each restart's ratio to the reference beside it.
"""
from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys

from common import BENCH_SCENE, add_output_arguments, machine, machine_line, write_results

from evaluation.pair import NodeProcess, NodeTimeout, free_port
from evaluation.table import markdown_table
from scenarios.resolve import resolve_scene

RATE = 1.0                 # realtime, as on the road
RESTARTS_PER_PAIR = 2      # what fits in the scene's 18 s with room to spare
QUICK_RESTARTS, FULL_RESTARTS = 1, 6
NODE_TIMEOUT_S = 60.0      # for any one line a node should print
TARGET_S = 1.5
REFERENCE = [sys.executable, "-c", "import os, time; t = time.perf_counter(); import numpy, zenoh; "
                                   "print(time.perf_counter() - t, flush=True); os._exit(0)"]  # no teardown
# the infra-node's lines, in the order it prints them; each ends the phase named
INFRA_MARKS = (("imports", r"loading the perception weights"), ("weights", r"waiting for a vehicle"),
               ("rejoin", r"joining the running timeline"), ("first_frame", r"^infra-node: seq \d+ "))
PHASES = (*(name for name, _ in INFRA_MARKS), "fused")
FUSED = r"^vehicle-node: t_v \d+: .*infra seq \d+"
GONE = r"infrastructure gone at scene time"


def _infra(endpoint: str) -> NodeProcess:
    return NodeProcess([sys.executable, "-m", "infra_node.cli", "--scene", BENCH_SCENE, "--rate", str(RATE),
                        "--listen", endpoint, "--verbose"])


def _restart(vehicle: NodeProcess, nodes: list[NodeProcess], endpoint: str, since: int) -> tuple[int, dict]:
    """Kill the last of ``nodes``, an infra-node, once the vehicle fuses its frames (a line from
    ``since`` on), and start another, added to ``nodes``; the index of the vehicle's line fusing
    the new one's first frame, and the times."""
    seen, _, _ = vehicle.wait_for(FUSED, NODE_TIMEOUT_S, start=since)
    nodes[-1].proc.kill()
    nodes[-1].wait(30.0)
    gone, _, _ = vehicle.wait_for(GONE, NODE_TIMEOUT_S, start=seen)
    new = _infra(endpoint)
    nodes.append(new)
    back, fused, _ = vehicle.wait_for(FUSED, NODE_TIMEOUT_S, start=gone)
    marks, at = {}, new.started
    for name, pattern in INFRA_MARKS:
        line = next((line for line in new.lines if re.search(pattern, line.text)), None)
        if line is not None and line.at <= fused.at:  # else its phase goes to the next
            marks[name], at = line.at - at, line.at
    marks["fused"] = fused.at - at
    total = fused.at - new.started
    reference = float(subprocess.run(REFERENCE, check=True, capture_output=True, text=True, timeout=120).stdout)
    return back, {"total_s": total, **{f"{p}_s": marks.get(p, 0.0) for p in PHASES}, "reference_s": reference}


def measure(restarts: int) -> list[dict]:
    """``restarts`` restarts, over as many pairs of nodes as it takes; a pair whose vehicle reaches
    the end of the scene before a restart is done is left and another started (a few times at most)."""
    results: list[dict] = []
    for _ in range(restarts + 3):
        if len(results) >= restarts:
            break
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        vehicle = NodeProcess([sys.executable, "-m", "vehicle_node.cli", "--scene", BENCH_SCENE,
                               "--connect", endpoint, "--verbose"])
        nodes = [vehicle, _infra(endpoint)]
        try:
            since = 0
            for _ in range(min(RESTARTS_PER_PAIR, restarts - len(results))):
                since, figures = _restart(vehicle, nodes, endpoint, since)
                results.append(figures)
                print(f"restart {len(results)}: {figures['total_s']:.2f} s", file=sys.stderr, flush=True)
        except NodeTimeout as e:
            if not e.ended:  # every line awaited is the vehicle's
                raise
            print(f"the scene ended before a restart was done; another pair ({str(e).splitlines()[0]})",
                  file=sys.stderr)
        finally:
            for node in nodes:
                node.stop()
    if len(results) < restarts:
        raise SystemExit(f"only {len(results)} of {restarts} restarts were measured")
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--restarts", type=int, default=None,
                        help=f"restarts (default {FULL_RESTARTS}, --quick {QUICK_RESTARTS})")
    add_output_arguments(parser, "restart")
    args = parser.parse_args()
    restarts = args.restarts or (QUICK_RESTARTS if args.quick else FULL_RESTARTS)
    description = machine()
    resolve_scene(BENCH_SCENE)  # generated (or found in the cache) before anything is timed
    results = measure(restarts)
    keys = ("total_s", *(f"{p}_s" for p in PHASES), "reference_s")
    median = {key: statistics.median(r[key] for r in results) for key in keys}
    median["ratio_to_reference"] = statistics.median(r["total_s"] / r["reference_s"] for r in results)
    print(f"Restarted infra-node to the vehicle's first fused frame from it, {BENCH_SCENE} in realtime "
          f"(x {RATE:g}), median of {restarts} restart(s) ({machine_line(description)})\n")
    print(markdown_table(["total s", "imports s", "weights s", "rejoin s", "first frame s", "fused s",
                          "import numpy, zenoh s (reference)", "total / reference"],
                         [[f"{median[k]:.2f}" for k in keys] + [f"{median['ratio_to_reference']:.2f}"]]))
    print(f"\ntarget: <= {TARGET_S:g} s; reference: import numpy, zenoh in a fresh interpreter")
    write_results(args.json, {"bench": "restart", "scene": BENCH_SCENE, "rate": RATE, "quick": args.quick,
                              "target_s": TARGET_S, "machine": description, "median": median, "restarts": results})


if __name__ == "__main__":
    main()
