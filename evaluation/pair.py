"""Run an infra-node and a vehicle-node as two OS processes over Zenoh on loopback and
collect both reports: the building block of the demo, the tests and the sweeps."""
from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class PairRun:
    infra: dict
    vehicle: dict
    infra_log: str
    vehicle_log: str


def run_pair(scene: str, out_dir: Path, infra_args: list[str] = (), vehicle_args: list[str] = (),
             timeout_s: float = 120.0, tag: str = "run", vehicle_first: bool = False,
             vehicle_told_scene: bool = True) -> PairRun:
    """Both nodes, lockstep unless the arguments say otherwise; raises if either fails.
    ``vehicle_first`` starts the vehicle a moment before the infrastructure; without
    ``vehicle_told_scene`` the vehicle asks the infrastructure what to replay."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    infra_report, vehicle_report = out_dir / f"{tag}.infra.json", out_dir / f"{tag}.vehicle.json"
    common = ["--clock", "lockstep"]
    commands = {
        "infra": [sys.executable, "-m", "infra_node.cli", "--scene", scene, "--listen", endpoint,
                  "--report", str(infra_report), "--verbose", *common, *infra_args],
        "vehicle": [sys.executable, "-m", "vehicle_node.cli", *(["--scene", scene] if vehicle_told_scene else []),
                    "--connect", endpoint,
                    "--report", str(vehicle_report), "--verbose", *common, *vehicle_args]}
    order = ("vehicle", "infra") if vehicle_first else ("infra", "vehicle")
    procs = {}
    log_paths = {name: out_dir / f"{tag}.{name}.log" for name in commands}  # files: a full pipe would block a node
    try:
        for name in order:
            with open(log_paths[name], "w") as log:
                procs[name] = subprocess.Popen(commands[name], stdout=log, stderr=subprocess.STDOUT, text=True)
            time.sleep(0.5)
        deadline = time.monotonic() + timeout_s
        # a node that fails ends the pair at once rather than leaving its peer waiting for it
        while time.monotonic() < deadline and all(p.poll() is None for p in procs.values()):
            time.sleep(0.1)
        if any(p.poll() not in (None, 0) for p in procs.values()):
            for p in procs.values():
                if p.poll() is None:
                    p.kill()
        for p in procs.values():
            p.wait(timeout=max(deadline - time.monotonic(), 30.0))
        logs = {name: path.read_text() for name, path in log_paths.items()}
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
    codes = {name: p.returncode for name, p in procs.items()}
    if any(codes.values()):
        raise RuntimeError(f"{tag}: exit codes {codes}\n--- vehicle ---\n{logs['vehicle'][-3000:]}\n"
                           f"--- infra ---\n{logs['infra'][-3000:]}")
    return PairRun(json.loads(infra_report.read_text()), json.loads(vehicle_report.read_text()),
                   logs["infra"], logs["vehicle"])
