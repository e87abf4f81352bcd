"""The infrastructure process: replay, perceive, select under the budget, encode, publish.

Subscribes to: liveliness of vehicles (``v2x/<scene>/alive/vehicle/*``).
Publishes: ``v2x/<scene>/infra/<rsu_id>/hybrid`` (hybrid frames) and ``.../tick`` (one per
publish slot, also when the budget sent nothing); a liveliness token
``v2x/<scene>/alive/infra/<rsu_id>``; a queryable ``.../spec`` answering with the replay spec.
"""
from __future__ import annotations

import json
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from tqdm import tqdm

from models.learned.weights import use_node_threads
from models.perception import DEFAULT as DEFAULT_PERCEPTION
from models.fusion_modes import DEFAULT as DEFAULT_FUSION
from models.fusion_modes import CELL_THRESHOLD, mode
from models.perception import PerceptionSource, build_perception, resolve_backend
from protocol.budget import BURST_SLOTS, ByteBudget
from protocol.auth import Signer
from protocol.process import Timeline, write_atomically
from protocol.spec import LOCKSTEP_LEAD_US, Preparing, ReplaySpec
from protocol.transport import (INFRA, VEHICLE, LivelinessWatch, ZenohSettings, alive_key, node_of,
                                open_session, progress_key, spec_answers, spec_key, timeline_key)
from scenarios.dataset import INFRASTRUCTURE, VEHICLE as VEHICLE_SIDE
from scenarios.resolve import resolve_scene
from scenarios.skips import SkipLedger

from . import CONSOLE
from .producer import HybridProducer
from .publisher import Publisher
from .report import InfraReport, build_report, summary_rows

START_LEAD_S = 0.5     # between starting the clock and the first capture, for the vehicle to catch the spec
LINGER_S = 10.0        # after the last frame, how long to wait for vehicles to leave


@dataclass(kw_only=True)
class InfraConfig:
    scene: str
    rsu_id: str = "rsu-0"
    hz: float = 2.0
    rate: float = 1.0
    budget_bps: float | None = None
    clock: str = "realtime"
    seed: int = 0
    fusion: str = DEFAULT_FUSION   # what it sends: the fusion mode (models.fusion_modes) whose sender builds its frames
    feature_channels: int = 64
    cell_threshold: float = CELL_THRESHOLD   # where2comm's: the confidence a BEV cell needs to be sent
    signer: Signer | None = None   # signs every frame and tick
    vehicles: int = 1              # how many vehicles to wait for before the replay starts
    report: Path | None = None
    verbose: bool = False
    zenoh: ZenohSettings = field(default_factory=lambda: ZenohSettings.for_role(INFRA))
    budget_burst: float = BURST_SLOTS   # the budget's token bucket, in publish slots' worth of bytes
    perception: str = DEFAULT_PERCEPTION   # the backend, NAME[:ARG] (models.perception)
    perception_cache: bool = False         # through the perception cache (models.perception.cache)


class VehicleProgress:
    """The lockstep progress each vehicle reports; the slowest one present paces the replay (one
    that is present but has not reported yet holds it at its start)."""

    def __init__(self, session, scene: str):
        self._cond = threading.Condition()
        self._by_vehicle: dict[str, int] = {}
        self._subscriber = session.declare_subscriber(progress_key(scene), self._on_sample)

    def _on_sample(self, sample) -> None:
        try:
            t_us = int(json.loads(sample.payload.to_bytes()))
        except (ValueError, TypeError):
            return  # not a progress report; nothing to pace by
        with self._cond:
            self._by_vehicle[node_of(str(sample.key_expr), VEHICLE)] = t_us
            self._cond.notify_all()

    def slowest(self, present: set[str]) -> int:
        """The scene time the slowest of the ``present`` vehicles (ids) has reached."""
        with self._cond:
            return min((self._by_vehicle.get(v, -1) for v in present), default=-1)

    def wait(self, timeout_s: float) -> None:
        with self._cond:
            self._cond.wait(timeout_s)


class SpecAnswers:
    """The unit's spec queryable: from the session's start, what the unit is doing while it gets
    ready (``Preparing``: a vehicle then waits for it rather than driving alone), then its replay
    spec (``answer``), with the timeline's epoch once the replay starts."""

    def __init__(self, session, scene: str, rsu_id: str):
        self.scene, self.rsu_id = scene, rsu_id
        self.answer: ReplaySpec | Preparing = Preparing(scene, rsu_id, "starting")
        self._queryable = session.declare_queryable(
            spec_key(scene, rsu_id), lambda query: query.reply(query.key_expr, self.answer.to_json()))

    def doing(self, what: str) -> None:
        self.answer = Preparing(self.scene, self.rsu_id, what)
        CONSOLE.say(what)


def _running_timeline(session, config: InfraConfig) -> ReplaySpec | None:
    """The realtime timeline a vehicle is already replaying on, if one is, else the one another
    roadside unit of the scene has set: every unit and vehicle of a scene shares one."""
    for key, of_units in ((timeline_key(config.scene), False), (spec_key(config.scene), True)):
        for spec in spec_answers(session, key):
            if isinstance(spec, ReplaySpec) and spec.epoch_wall_us is not None and spec.clock == "realtime" \
                    and not (of_units and spec.rsu_id == config.rsu_id):
                return spec
    return None


def run(config: InfraConfig) -> InfraReport:
    fusion = mode(config.fusion)
    fusion.require_backend(config.perception)  # before anything is opened or loaded (auto: once the data set is open)
    # the session first: a vehicle connects (after a restart, reconnects) while the models and
    # the perception weights load
    with open_session(config.zenoh) as session:
        ready = threading.Event()   # set on any news of vehicles or subscribers, to look again
        vehicles = LivelinessWatch(session, alive_key(config.scene, VEHICLE), on_change=ready.set)
        budget = None if config.budget_bps is None else \
            ByteBudget(int(config.budget_bps / config.hz), config.budget_burst)
        publisher = Publisher(session, config.scene, config.rsu_id, config.signer, budget, fusion.channels,
                              on_match=ready.set, verbose=config.verbose)
        progress = VehicleProgress(session, config.scene)
        answers = SpecAnswers(session, config.scene, config.rsu_id)
        answers.doing(f"getting ready: resolving scene {config.scene} (a built-in one is generated if not cached)")
        resolved = resolve_scene(config.scene)
        dataset = resolved.open()
        sequence = resolved.unit_sequence(config.rsu_id)   # this unit's infrastructure sequence
        dataset.keep_posed_frames(INFRASTRUCTURE, sequence)
        skips = SkipLedger(CONSOLE.say)
        skips.took(dataset.skipped)
        frames = dataset.sequence_frames(INFRASTRUCTURE, sequence)
        if not frames:
            raise SystemExit(f"infra-node: sequence {sequence!r} has no infrastructure frames")
        backend = resolve_backend(config.perception, dataset, INFRASTRUCTURE, CONSOLE.say)
        fusion.require_backend(backend)
        answers.doing(f"getting ready: loading the perception weights for scene {config.scene}")
        use_node_threads()
        perception = build_perception(backend,
                                      PerceptionSource(dataset, INFRASTRUCTURE, config.seed, config.scene,
                                                       say=CONSOLE.say),
                                      cached=fusion.uses_perception_cache(config.perception_cache, CONSOLE.say))
        # under a budget the query flow travels in the shipped basis: 32 coefficients, not 256 numbers
        producer = HybridProducer(dataset, resolved.sequence, config.rsu_id, config.seed, perception,
                                  fusion=config.fusion, feature_channels=config.feature_channels,
                                  cell_threshold=config.cell_threshold, compact_flow=config.budget_bps is not None)
        # scene time zero, the same for every unit of the scene: the first capture of any of them or the vehicle
        sides = [dataset.sequence_frames(INFRASTRUCTURE, u) for u in dataset.units(resolved.sequence)]
        sides += [frames, dataset.sequence_frames(VEHICLE_SIDE, resolved.sequence)]
        t0 = min(side[0].pointcloud_timestamp for side in sides if side)
        spec = ReplaySpec(config.scene, sequence, config.rsu_id, config.clock, config.rate, config.hz, t0,
                          None, dataset.calibration(frames[0]).T_sensor_world.tolist(),
                          producer.sender.query_modules.fingerprint if producer.sender.query_modules else None)
        ledger = publisher.ledger
        answers.answer = spec
        token = session.liveliness().declare_token(alive_key(config.scene, INFRA, config.rsu_id))  # noqa: F841
        waiting = "a vehicle" if config.vehicles == 1 else f"{config.vehicles} vehicles"
        CONSOLE.say(f"scene {config.scene} sequence {sequence}: {len(frames)} frames, "
                    f"publishing at {config.hz:g} Hz ({config.clock}); waiting for {waiting}")
        while not (len(vehicles.ids()) >= config.vehicles and publisher.matching):
            ready.wait(1.0)  # the timeout only bounds a missed notification
            ready.clear()
        first_us = frames[0].pointcloud_timestamp  # slot 0 of the publish schedule, whatever part is replayed
        running = _running_timeline(session, config) if config.clock == "realtime" else None
        if running is not None:  # a vehicle is mid-replay (this node restarted): join its timeline
            timeline = Timeline(config.clock, running.t0_us, running.epoch_wall_us, config.rate)
            now_scene = timeline.scene_us(time.time_ns() // 1000)
            frames = [f for f in frames if f.pointcloud_timestamp >= now_scene]
            CONSOLE.say(f"joining the running timeline at scene time {(now_scene - t0) / 1e6:.2f} s")
        else:
            timeline = Timeline(config.clock, t0, time.time_ns() // 1000 + int(START_LEAD_S * 1e6), config.rate)
            CONSOLE.say("vehicle present, replay starts")
        answers.answer = ReplaySpec(**{**spec.__dict__, "epoch_wall_us": timeline.epoch_wall_us})

        period_us = 1e6 / config.hz
        last_slot = -1
        bar = None if config.verbose else tqdm(total=len(frames), unit="frame", desc="infra", file=sys.stderr)
        for frame in frames:
            if not timeline.lockstep:  # the capture happens at its own time on the shared timeline
                timeline.sleep_until(frame.pointcloud_timestamp)
            else:  # never run far ahead of the vehicles: what they hold stays bounded
                while vehicles.any() and \
                        progress.slowest(vehicles.ids()) < frame.pointcloud_timestamp - LOCKSTEP_LEAD_US:
                    progress.wait(0.05)
            started = time.perf_counter()
            capture = producer.perceive(frame, skips)
            if bar:
                bar.update()
            if capture is not None:
                ledger.perceive_ms.append((time.perf_counter() - started) * 1e3)
                ledger.captures += 1
            # a frame's sequence number is its publish slot on the scene's timeline, so a restarted
            # node never reuses one (the vehicle refuses used ones as replays)
            slot = int((frame.pointcloud_timestamp - first_us) // period_us)
            if slot == last_slot:
                continue
            last_slot = seq = slot
            if capture is None:
                publisher.nothing(seq, frame.pointcloud_timestamp)
            else:
                publisher.publish(seq, producer.frame(seq, frame, capture), started)
        if bar:
            bar.close()
        publisher.finish(last_slot + 1, frames[-1].pointcloud_timestamp if frames else t0)
        deadline = time.monotonic() + LINGER_S
        while vehicles.any() and time.monotonic() < deadline:
            time.sleep(0.05)
    report = build_report(config, sequence, ledger, dataset.sequence_frames(INFRASTRUCTURE, sequence),
                          perception.summary(), skips)
    if config.report is not None:
        write_atomically(config.report, report.to_json())
    CONSOLE.summary(summary_rows(report, config.report))
    return report
