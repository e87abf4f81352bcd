"""Separate network hosts on one machine: the router, each roadside unit and each vehicle in its
own network namespace, each node's joined to the router's by a veth pair, so that every byte
crosses a real interface and the router. Only addresses inside those namespaces are used
(``10.77.<k>.1`` the router's end of link k, ``10.77.<k>.2`` the node's); the namespaces are
named after the process and torn down on the way out, also when the run fails. Needs root and
``ip netns`` (iproute2); the link model stays at the receiver (no ``tc netem`` here).

    python -m evaluation.netns --scene corridor@6s --units rsu-0 rsu-1 --vehicles veh-0 veh-1 veh-2 veh-3
"""
from __future__ import annotations

import argparse
import itertools
import os
import shutil
import subprocess
import sys
from pathlib import Path

from .fleet import ROUTER, run_fleet

ROUTER_PORT = 7447
_RUNS = itertools.count()


class NamespaceError(RuntimeError):
    """Network namespaces cannot be made here (not root, or no iproute2)."""


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise NamespaceError(f"ip {' '.join(args)}: {done.stderr.strip() or done.returncode}")


def available() -> str | None:
    """Why namespaces cannot be made here, or None where they can."""
    if shutil.which("ip") is None:
        return "no ip command (iproute2)"
    if os.geteuid() != 0:
        return "not root"
    return None


class Namespaces:
    """The hosts of one run (a ``fleet.Hosts``): a context manager that makes a namespace per
    node and one for the router, links each to the router's, and deletes them all on exit."""

    def __init__(self, nodes: list[str]):
        why = available()
        if why is not None:
            raise NamespaceError(f"cannot make network namespaces: {why}")
        tag = f"v2x{os.getpid()}x{next(_RUNS)}"   # unique per run, so that runs side by side never meet
        self.link = {node: k + 1 for k, node in enumerate(nodes)}
        self.names = {ROUTER: f"{tag}-router", **{node: f"{tag}-{k}" for node, k in self.link.items()}}
        self._made: list[str] = []

    def __enter__(self) -> "Namespaces":
        try:
            for name in self.names.values():
                _ip("netns", "add", name)
                self._made.append(name)
                _ip("-n", name, "link", "set", "lo", "up")
            router = self.names[ROUTER]
            for node, k in self.link.items():
                name = self.names[node]
                _ip("link", "add", f"r{k}", "netns", router, "type", "veth", "peer", "name", "eth0", "netns", name)
                _ip("-n", router, "addr", "add", f"10.77.{k}.1/24", "dev", f"r{k}")
                _ip("-n", name, "addr", "add", f"10.77.{k}.2/24", "dev", "eth0")
                _ip("-n", router, "link", "set", f"r{k}", "up")
                _ip("-n", name, "link", "set", "eth0", "up")
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        """Delete every namespace made (their veth ends go with them)."""
        for name in reversed(self._made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        self._made.clear()

    # --- fleet.Hosts ---------------------------------------------------------------
    def router_listen(self) -> list[str]:
        return [f"tcp/10.77.{k}.1:{ROUTER_PORT}" for k in self.link.values()]

    def router_endpoint(self, node: str) -> str:
        return f"tcp/10.77.{self.link[node]}.1:{ROUTER_PORT}"

    def prefix(self, node: str) -> list[str]:
        return ["ip", "netns", "exec", self.names[node]]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.netns", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene", default="corridor@6s")
    parser.add_argument("--units", nargs="+", default=["rsu-0", "rsu-1"])
    parser.add_argument("--vehicles", nargs="+", default=["veh-0", "veh-1", "veh-2", "veh-3"])
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    parser.add_argument("--out", type=Path, default=Path("out/netns"), help="reports and logs")
    args = parser.parse_args(argv)
    try:
        with Namespaces([*args.units, *args.vehicles]) as hosts:
            run = run_fleet(args.scene, args.out, tuple(args.units), tuple(args.vehicles), clock=args.clock,
                            hosts=hosts, tag="netns")
    except NamespaceError as e:
        print(f"evaluation.netns: {e}", file=sys.stderr)
        return 2
    for vehicle, report in run.vehicles.items():
        print(f"{vehicle}: car AP {report.metrics.detection.car_ap:.3f}, "
              f"{report.frames.with_infra} of {report.frames.vehicle} frames with a unit; "
              + ", ".join(f"{u} {s.messages_received} msgs {s.bps / 1e3:.0f} kB/s"
                          for u, s in report.wire.by_sender.items()))
    print(f"router: {run.router_cpu_s:.2f} s CPU; reports and logs in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
