"""Run an infra-node and a vehicle-node as two OS processes over Zenoh on loopback and
collect both reports: the building block of the demo, the tests and the sweeps.

``NodeProcess`` is one such process whose output is read line by line as it comes, so that a
caller orders what it does by what the node says (a log line, with a bounded time-out), never
by a guessed sleep."""
from __future__ import annotations

import contextlib
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from .reports import InfraReport, VehicleReport


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class NodeTimeout(RuntimeError):
    """A node did not say what was awaited in time (``ended`` False), or ended before it did."""

    def __init__(self, message: str, ended: bool):
        super().__init__(message)
        self.ended = ended


@dataclass(frozen=True)
class LogLine:
    at: float    # time.monotonic() when the line was read
    text: str


def _default_sigint() -> None:
    # Ctrl-C as a terminal sends it: a shell that ran us in the background hands its children
    # SIGINT ignored, and Python then leaves it so
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class NodeProcess:
    """A program as an OS process, stdout and stderr together read line by line by a thread as
    they come (so a full pipe never blocks it), each line stamped with when it was read and
    copied to ``log`` if given."""

    def __init__(self, command: list[str], log: Path | None = None, env: dict | None = None):
        self.command = command
        self.started = time.monotonic()
        self._lines: list[LogLine] = []
        self._ended = False
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     env=env, preexec_fn=_default_sigint)
        self._reader = threading.Thread(target=self._read, args=(log,), daemon=True)
        self._reader.start()

    def _read(self, log: Path | None) -> None:
        with open(log, "w") if log is not None else contextlib.nullcontext() as sink:
            for text in self.proc.stdout:
                line = LogLine(time.monotonic(), text.rstrip("\n"))
                if sink is not None:
                    sink.write(text)
                    sink.flush()
                with self._cond:
                    self._lines.append(line)
                    self._cond.notify_all()
        with self._cond:
            self._ended = True
            self._cond.notify_all()

    @property
    def lines(self) -> list[LogLine]:
        with self._cond:
            return list(self._lines)

    @property
    def output(self) -> str:
        return "".join(line.text + "\n" for line in self.lines)

    def wait_for(self, pattern: str, timeout_s: float, start: int = 0) -> tuple[int, LogLine, re.Match]:
        """The first line from index ``start`` on that matches ``pattern`` (a regular expression):
        its index, the line and the match. ``NodeTimeout`` with the output's tail if none comes
        within ``timeout_s`` or the process ends first."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        k = start
        with self._cond:
            while True:
                for k in range(k, len(self._lines)):
                    match = regex.search(self._lines[k].text)
                    if match:
                        return k, self._lines[k], match
                k = len(self._lines)
                left = deadline - time.monotonic()
                if self._ended or left <= 0:
                    why = "ended" if self._ended else f"said nothing like it within {timeout_s:g} s"
                    tail = "".join(line.text + "\n" for line in self._lines[-30:])
                    raise NodeTimeout(f"{' '.join(self.command[:3])}: waiting for {pattern!r}, it {why}; "
                                      f"its last lines:\n{tail}", self._ended)
                self._cond.wait(left)

    def poll(self) -> int | None:
        return self.proc.poll()

    def send_signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    def wait(self, timeout_s: float) -> int:
        """The exit code, once the process has ended and all its output is read."""
        code = self.proc.wait(timeout=timeout_s)
        self._reader.join(timeout=timeout_s)
        return code

    def stop(self) -> None:
        """Kill it if it still runs, and reap it."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.wait(30.0)


@dataclass(frozen=True)
class PairRun:
    infra: InfraReport
    vehicle: VehicleReport
    infra_log: str
    vehicle_log: str
    frames: list[dict] | None = None   # the vehicle's per-frame records (its --dump), where asked for


# what a vehicle-node says once its session is open and it looks for an infrastructure
VEHICLE_LOOKING = r"asking the infrastructure|waiting up to .* for an infrastructure"


def run_pair(scene: str, out_dir: Path, infra_args: list[str] = (), vehicle_args: list[str] = (),
             timeout_s: float = 120.0, tag: str = "run", vehicle_first: bool = False,
             vehicle_told_scene: bool = True, frames: bool = False) -> PairRun:
    """Both nodes, lockstep unless the arguments say otherwise; raises if either fails.
    ``vehicle_first`` starts the infrastructure only once the vehicle looks for one; without
    ``vehicle_told_scene`` the vehicle asks the infrastructure what to replay. The vehicle waits
    for the infrastructure as long as the run may take, so that a node slow to start on a busy
    machine never leaves it driving alone. Each node's output goes to ``<tag>.<node>.log`` in
    ``out_dir`` as it comes; with ``frames`` the vehicle's per-frame records (``--dump``) to
    ``<tag>.vehicle.frames.jsonl``, and the run holds them."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    infra_report, vehicle_report = out_dir / f"{tag}.infra.json", out_dir / f"{tag}.vehicle.json"
    dump = out_dir / f"{tag}.vehicle.frames.jsonl"
    common = ["--clock", "lockstep"]
    commands = {
        "infra": [sys.executable, "-m", "infra_node.cli", "--scene", scene, "--listen", endpoint,
                  "--report", str(infra_report), "--verbose", *common, *infra_args],
        "vehicle": [sys.executable, "-m", "vehicle_node.cli", *(["--scene", scene] if vehicle_told_scene else []),
                    "--connect", endpoint, "--wait-infra", f"{timeout_s:g}",
                    "--report", str(vehicle_report), "--verbose", *common, *(["--dump", str(dump)] if frames else []),
                    *vehicle_args]}
    nodes: dict[str, NodeProcess] = {}
    deadline = time.monotonic() + timeout_s
    try:
        for name in ("vehicle", "infra") if vehicle_first else ("infra", "vehicle"):
            nodes[name] = NodeProcess(commands[name], out_dir / f"{tag}.{name}.log")
            if vehicle_first and name == "vehicle":
                nodes[name].wait_for(VEHICLE_LOOKING, timeout_s)
        # a node that fails ends the pair at once rather than leaving its peer waiting for it
        while time.monotonic() < deadline and all(n.poll() is None for n in nodes.values()):
            time.sleep(0.1)
        if any(n.poll() not in (None, 0) for n in nodes.values()):
            for n in nodes.values():
                n.stop()
        codes = {name: n.wait(max(deadline - time.monotonic(), 30.0)) for name, n in nodes.items()}
    finally:
        for n in nodes.values():
            n.stop()
    logs = {name: n.output for name, n in nodes.items()}
    if any(codes.values()):
        raise RuntimeError(f"{tag}: exit codes {codes}\n--- vehicle ---\n{logs['vehicle'][-3000:]}\n"
                           f"--- infra ---\n{logs['infra'][-3000:]}")
    return PairRun(InfraReport.from_json(infra_report.read_text()), VehicleReport.from_json(vehicle_report.read_text()),
                   logs["infra"], logs["vehicle"],
                   [json.loads(line) for line in dump.read_text().splitlines()] if frames else None)


def run_pairs(runs: dict, jobs: int = 2, progress: str | None = None) -> dict:
    """``run_pair(**arguments)`` for each of ``runs`` (key -> arguments), ``jobs`` at a time, with a
    progress bar named ``progress`` if given. A lockstep run decides nothing by the machine's
    speed, so runs side by side give the results each gives alone, sooner (not so the compute
    times they report)."""
    with ThreadPoolExecutor(jobs) as pool:
        started = {pool.submit(run_pair, **arguments): key for key, arguments in runs.items()}
        finished = as_completed(started)
        if progress is not None:
            finished = tqdm(finished, total=len(started), desc=progress, unit="run")
        done = {started[run]: run.result() for run in finished}
    return {key: done[key] for key in runs}
