"""Run a Zenoh router, several roadside units and several vehicles as OS processes, the nodes as
the router's clients, and collect every report: the building block of the multi-unit tests, the
network-namespace run and the scale benchmark.

Where each process runs and how it reaches the router is a ``Hosts``: ``Loopback`` puts them all
on this host's loopback; ``evaluation.netns.Namespaces`` gives each its own network namespace.
Nodes start in the order asked for (a lockstep run decides the same whatever it is: every unit
waits for every vehicle, every vehicle for every unit's clock)."""
from __future__ import annotations

import re
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from .pair import NodeProcess, free_port
from .reports import InfraReport, VehicleReport

ROUTER = "router"
ROUTER_READY = r"v2x-router: routing as"


class Hosts(Protocol):
    def router_listen(self) -> list[str]:
        """The endpoints the router listens on."""

    def router_endpoint(self, node: str) -> str:
        """The router's endpoint as node ``node`` reaches it."""

    def prefix(self, node: str) -> list[str]:
        """What runs node ``node``'s command on its host (nothing: this one)."""


@dataclass
class Loopback:
    """Every node on this host's loopback, the router on a free port."""

    port: int = field(default_factory=free_port)

    def router_listen(self) -> list[str]:
        return [f"tcp/127.0.0.1:{self.port}"]

    def router_endpoint(self, node: str) -> str:
        return f"tcp/127.0.0.1:{self.port}"

    def prefix(self, node: str) -> list[str]:
        return []


@dataclass(frozen=True)
class FleetRun:
    infra: dict[str, InfraReport]        # by rsu id
    vehicles: dict[str, VehicleReport]   # by vehicle id
    router_cpu_s: float          # the router's own CPU time over the run
    logs: dict[str, str]         # node -> its output


def run_fleet(scene: str, out_dir: Path, units: tuple[str, ...] = ("rsu-0",), vehicles: tuple[str, ...] = ("veh-0",),
              clock: str = "lockstep", infra_args: list[str] = (), vehicle_args: list[str] = (),
              node_args: dict[str, list[str]] | None = None, order: list[str] | None = None,
              hosts: Hosts | None = None, timeout_s: float = 240.0, tag: str = "fleet") -> FleetRun:
    """The router, then the nodes in ``order`` (default: the units, then the vehicles), each
    unit waiting for every vehicle and each vehicle for every unit; ``node_args`` adds flags to
    single nodes. Raises with the logs' tails if a node fails or the run outlasts ``timeout_s``.
    Each process's output goes to ``<tag>.<node>.log`` in ``out_dir`` as it comes."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    hosts = hosts or Loopback()
    node_args = node_args or {}
    order = order or [*units, *vehicles]
    if sorted(order) != sorted([*units, *vehicles]):
        raise ValueError(f"order {order} must name each of {[*units, *vehicles]} once")
    reports = {node: out_dir / f"{tag}.{node}.json" for node in order}
    common = ["--clock", clock, "--mode", "client", "--verbose"]
    commands = {}
    for unit in units:
        commands[unit] = [sys.executable, "-m", "infra_node.cli", "--scene", scene, "--rsu-id", unit,
                          "--connect", hosts.router_endpoint(unit), "--vehicles", str(len(vehicles)),
                          "--report", str(reports[unit]), *common, *infra_args, *node_args.get(unit, [])]
    for vehicle in vehicles:
        commands[vehicle] = [sys.executable, "-m", "vehicle_node.cli", "--scene", scene, "--vehicle-id", vehicle,
                             "--connect", hosts.router_endpoint(vehicle), "--units", str(len(units)),
                             "--wait-infra", f"{timeout_s:g}", "--report", str(reports[vehicle]), *common,
                             *vehicle_args, *node_args.get(vehicle, [])]
    deadline = time.monotonic() + timeout_s
    processes: dict[str, NodeProcess] = {}
    try:
        router = processes[ROUTER] = NodeProcess(
            [*hosts.prefix(ROUTER), sys.executable, "-m", "protocol.router",
             *(f"--listen={e}" for e in hosts.router_listen())], out_dir / f"{tag}.{ROUTER}.log")
        router.wait_for(ROUTER_READY, 60.0)
        for node in order:
            processes[node] = NodeProcess([*hosts.prefix(node), *commands[node]], out_dir / f"{tag}.{node}.log")
        nodes = [processes[n] for n in order]
        # a node that fails ends the run at once rather than leaving the others waiting for it
        while time.monotonic() < deadline and any(n.poll() is None for n in nodes) \
                and all(n.poll() in (None, 0) for n in nodes):
            time.sleep(0.1)
        codes = {node: processes[node].poll() for node in order}
        router.send_signal(signal.SIGTERM)
        router.wait(30.0)
        cpu = re.search(r"cpu ([\d.]+) s", router.output)
    finally:
        for process in processes.values():
            process.stop()
    logs = {node: process.output for node, process in processes.items()}
    if any(code != 0 for code in codes.values()) or cpu is None:
        failed = [node for node, code in codes.items() if code != 0] or [ROUTER]
        raise RuntimeError(f"{tag}: exit codes {codes}\n" + "".join(f"--- {node} ---\n{logs[node][-3000:]}\n"
                                                                    for node in failed))
    return FleetRun({u: InfraReport.from_json(reports[u].read_text()) for u in units},
                    {v: VehicleReport.from_json(reports[v].read_text()) for v in vehicles}, float(cpu.group(1)), logs)
