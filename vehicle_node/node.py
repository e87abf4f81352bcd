"""The vehicle process: receive and validate hybrid frames, fuse them with its own
perception under the emulated link, plan, and account for every frame and byte.

Subscribes to: ``v2x/<scene>/infra/*/hybrid`` (hybrid frames), ``v2x/<scene>/infra/*/tick``
(the infrastructure's clock), liveliness ``v2x/<scene>/alive/infra/*``; queries
``v2x/<scene>/infra/*/spec`` for what to replay and the shared timeline.
Publishes: its liveliness token ``v2x/<scene>/alive/vehicle/<id>``.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field

from tqdm import tqdm

from evaluation.reports import VehicleReport
from evaluation.run_metrics import RunMetrics
from models.fusion_modes import mode
from models.perception import PerceptionSource, SensorFrame, build_perception, resolve_backend
from protocol.process import Timeline, write_atomically
from protocol.spec import Preparing, ReplaySpec
from protocol.transport import (INFRA, VEHICLE, LivelinessWatch, alive_key, hybrid_key, open_session, progress_key,
                                spec_answers, spec_key, tick_key, timeline_key)
from scenarios.calib import PoseChain
from scenarios.dataset import VEHICLE as VEHICLE_SIDE
from scenarios.ego import EgoTrack
from scenarios.resolve import resolve_scene
from scenarios.skips import SkipLedger

from . import CONSOLE
from .config import VehicleConfig
from .inbox import Inbox
from .intake import Intake
from .observers import Dump, FrameDone, FrameObserver, Video
from .pipeline import STAGES, UnitView, VehiclePipeline
from .recording import Playback, Recorder
from .report import RunTally, build_report, summary_rows

STALL_S = 10.0          # lockstep: longest wait for the infrastructure's clock before going on alone
FRAME_GRACE_S = 2.0     # lockstep: how long an announced frame may lag its tick before it counts as lost


def _fetch_spec(session, scene: str | None, wait_s: float, ready_s: float,
                need_epoch: bool) -> ReplaySpec | Preparing | None:
    """The replay spec a unit of ``scene`` (any scene: None) answers with, with its timeline's
    epoch where ``need_epoch``; without it, a unit getting ready answers too (it names its scene).
    None where no unit answers within ``wait_s``; a unit that says it is getting ready (or waits
    for its vehicles) is waited for, saying so once, as long as it answers and at most ``ready_s``."""
    started = time.monotonic()
    deadline = started + wait_s
    told: set[str] = set()
    while time.monotonic() < deadline:
        for answer in spec_answers(session, spec_key(scene), CONSOLE.say):
            if not need_epoch or (isinstance(answer, ReplaySpec) and answer.epoch_wall_us is not None):
                return answer
            if isinstance(answer, Preparing) and answer.rsu_id not in told:
                told.add(answer.rsu_id)
                CONSOLE.say(f"{answer.rsu_id} is {answer.doing}; waiting for it (up to {ready_s:g} s)")
            deadline = max(deadline, min(time.monotonic() + wait_s, started + ready_s))
        time.sleep(0.1)
    return None


class VehicleNode:
    def __init__(self, config: VehicleConfig):
        self.mode = mode(config.fusion)  # a ValueError naming the value where it is none of the modes
        self.mode.require_backend(config.perception)  # before anything is opened or loaded (auto: once it is open)
        self.config = config
        self.inbox = Inbox()
        self.intake: Intake | None = None   # once the replay's timeline is known
        self.ticks_at_stall: int | None = None   # lockstep: the infrastructure's clock stalled; wait again on a tick
        self.units = 1           # lockstep: how many units' clocks each frame waits for, once the scene is known
        self.recorder = None
        self.playback = Playback(config.replay) if config.replay else None

    def run(self) -> VehicleReport:
        config = self.config
        if self.playback is not None:
            CONSOLE.say(f"replaying {config.replay} offline")
            return self._replay(self.playback.scene, self.playback.spec, None)
        if config.verifier is None:
            CONSOLE.say("WARNING: no --trust: the link is UNAUTHENTICATED; any frame that decodes is used")
        with open_session(config.zenoh) as session:
            spec = None
            if config.scene is None:
                CONSOLE.say("no --scene: asking the infrastructure what to replay")
                spec = _fetch_spec(session, None, config.wait_infra_s, config.wait_ready_s, need_epoch=False)
                if spec is None:
                    raise SystemExit("vehicle-node: no infrastructure answered; give --scene to drive alone")
            scene = config.scene or spec.scene
            subs = [session.declare_subscriber(hybrid_key(scene), self.inbox.on_sample),  # noqa: F841
                    session.declare_subscriber(tick_key(scene), self.inbox.on_sample)]
            infra = LivelinessWatch(session, alive_key(scene, INFRA), on_change=self.inbox.notify)
            token = session.liveliness().declare_token(alive_key(scene, VEHICLE, config.vehicle_id))  # noqa: F841
            self.progress = session.declare_publisher(progress_key(scene, config.vehicle_id))
            CONSOLE.say(f"scene {scene}: waiting up to {config.wait_infra_s:g} s for an infrastructure")
            spec = _fetch_spec(session, scene, config.wait_infra_s, config.wait_ready_s, need_epoch=True)
            if spec is None:
                CONSOLE.say(f"no infrastructure for scene {scene} within {config.wait_infra_s:g} s: driving alone")
            elif spec.scene != scene:
                raise SystemExit(f"vehicle-node: the infrastructure replays {spec.scene!r}, not {scene!r}")
            # a restarted infrastructure asks what timeline the vehicle is on, and joins it
            timeline = session.declare_queryable(  # noqa: F841 - kept alive while the session runs
                timeline_key(scene, config.vehicle_id),
                lambda query: query.reply(query.key_expr, spec.to_json()) if spec is not None else None)
            if config.record is not None:
                self.recorder = Recorder(config.record, scene, spec)
            return self._replay(scene, spec, infra)

    def _replay(self, scene: str, spec: ReplaySpec | None, infra: LivelinessWatch) -> dict:
        config = self.config
        resolved = resolve_scene(scene).for_vehicle(config.vehicle_id)
        dataset = resolved.open()
        dataset.keep_posed_frames(VEHICLE_SIDE, resolved.sequence)   # the track and the truth read every pose
        skips = SkipLedger(CONSOLE.say)
        skips.took(dataset.skipped)
        units = dataset.units(resolved.sequence)
        if spec is not None and spec.sequence not in units:
            raise SystemExit(f"vehicle-node: the infrastructure replays sequence {spec.sequence}, which is not "
                             f"one this vehicle's sequence {resolved.sequence} is paired with ({units})")
        self.units = len(units) if config.units is None else config.units
        frames = dataset.sequence_frames(VEHICLE_SIDE, resolved.sequence)
        hd_map = dataset.hd_map(resolved.sequence) if dataset.map_path_or_none(resolved.sequence) else None
        if hd_map is None:
            CONSOLE.say("the data set has no map: no lanes, and the planner runs without a drivable area "
                        "(its refinement's off-road term off; off-road is not scored)")
        timeline = Timeline(config.clock or (spec.clock if spec else "realtime"),
                            spec.t0_us if spec else frames[0].pointcloud_timestamp,
                            spec.epoch_wall_us if spec else time.time_ns() // 1000,
                            config.rate or (spec.rate if spec else 1.0))
        backend = resolve_backend(config.perception, dataset, VEHICLE_SIDE, CONSOLE.say)
        self.mode.require_backend(backend)
        source = PerceptionSource(dataset, VEHICLE_SIDE, config.seed, scene, say=CONSOLE.say)
        perception = build_perception(backend, source,
                                      cached=self.mode.uses_perception_cache(config.perception_cache, CONSOLE.say))
        # the mode's detector on the fused input (early's on the merged clouds, feature's on the fused
        # features): an instance of its own, whose tracker sees each fused frame once
        union = build_perception(backend, source) if self.mode.union_perception(perception) else None
        pipeline = VehiclePipeline(config.fusion, hd_map, config.seed, perception, union_perception=union,
                                   flow=config.flow, rotation_aware=config.rotation_aware,
                                   fusion_mlp=config.fusion_mlp, age_trust=config.age_trust,
                                   pose_correction=config.pose_correction, perception_name=backend)
        queries = pipeline.fuser.query_modules
        if spec is not None and spec.query_modules and queries and spec.query_modules != queries.fingerprint:
            raise SystemExit(f"vehicle-node: the infrastructure encodes its queries with the modules "
                             f"{spec.query_modules}, this vehicle decodes with {queries.fingerprint} "
                             f"({queries.path}): run both on one perception stack's weights "
                             "(--perception, $V2X_WEIGHTS)")
        intake = self.intake = Intake(config, timeline, self.inbox, self.recorder, fuser=pipeline.fuser)
        observers = ([Dump(config.dump)] if config.dump else []) + ([Video(config.video)] if config.video else [])
        run = _Run(dataset=dataset, frames=frames, track=EgoTrack.of(dataset, resolved.sequence),
                   pipeline=pipeline, metrics=RunMetrics(dataset, resolved.sequence, skips), t0=timeline.t0_us,
                   skips=skips, observers=observers)
        bar = None if config.verbose else tqdm(total=len(frames), unit="frame", desc="vehicle", file=sys.stderr)
        try:
            for k, frame in enumerate(frames):
                t_v = frame.pointcloud_timestamp
                if self.playback is not None:
                    recorded = self.playback.next_frame(t_v)
                    if recorded is None:  # the recorded run stopped here
                        run.interrupted = True
                        break
                    items, gone = recorded
                    intake.absorb(t_v, items)
                else:
                    if timeline.lockstep:
                        self.progress.put(json.dumps(t_v))
                        self._wait_for_clock(t_v, spec is not None, infra)
                    else:
                        timeline.sleep_until(t_v)
                    intake.absorb(t_v)
                    gone = spec is not None and infra.vanished() and not intake.wire.final
                if gone:  # what a vanished infrastructure sent is not used: ego-only from this frame
                    intake.forget()
                if spec is not None:
                    run.watch_link(t_v, gone)
                if self.recorder is not None:
                    self.recorder.frame_done(t_v, gone)
                self._frame(run, k, frame)
                if bar:
                    bar.update()
        except KeyboardInterrupt:  # SIGINT or SIGTERM: the report still says what was done
            run.interrupted = True
            CONSOLE.say(f"stopped after {run.processed} of {len(frames)} frames; writing the report")
        finally:
            if bar:
                bar.close()
            for observer in run.observers:
                observer.close()
        # what came in after the last frame still counts on the wire
        last = frames[-1].pointcloud_timestamp if frames else timeline.t0_us
        if self.playback is not None:
            after = self.playback.next_frame(None)
            intake.absorb(last, after[0] if after else [])
            self.playback.close()
        else:
            intake.absorb(last)
        if self.recorder is not None:
            self.recorder.frame_done(None, False)
            self.recorder.close()
        report = build_report(config, scene, resolved.sequence, run, intake)
        if config.report is not None:
            write_atomically(config.report, report.to_json())
        CONSOLE.summary(summary_rows(report, config.report))
        return report

    def _frame(self, run: "_Run", k: int, frame) -> None:
        """Perceive, fuse, plan and score one vehicle frame."""
        config, intake, t_v = self.config, self.intake, frame.pointcloud_timestamp
        started = time.perf_counter()
        held = intake.newest_usable(t_v) if self.mode.sends else []
        # the offset corrects the vehicle's own localisation: the same in each unit's pairing record
        pair = run.dataset.pair_or_none(frame.frame_id)
        links = run.dataset.calibration(frame).links
        units = [UnitView(intake.lanes.with_held_lanes(h.frame),
                          PoseChain(run.dataset.variant, links["lidar_to_novatel"], links["novatel_to_world"],
                                    h.frame.T_inf_world, pair.system_error_offset if pair else (0.0, 0.0)).T_inf_veh)
                 for h in held]
        sensor = run.pipeline.sensor(SensorFrame.of(run.dataset, frame), run.skips)
        result = run.pipeline.step(sensor, run.track.command(k), units)
        run.frame_ms.append((time.perf_counter() - started) * 1e3)
        run.fusion_ms.append(run.frame_ms[-1] - result.stage_ms["perception"])
        for stage in STAGES:
            run.stage_ms[stage].append(result.stage_ms.get(stage, 0.0))
        if held:
            run.with_infra += 1
        for unit in units:
            run.latencies.append((t_v - unit.frame.t_i) / 1e3)
            run.latency_by_sender.setdefault(unit.sender, []).append(run.latencies[-1])
            run.infra_lanes.append(0 if unit.frame.lanes is None else unit.frame.lanes.rows)
            if unit.sender in result.unit_trust:   # a frame the budget or the link left no channel is not fused
                run.trust_by_sender.setdefault(unit.sender, []).append(result.unit_trust[unit.sender])
                run.placement_by_sender.setdefault(unit.sender, []).append(result.unit_placement[unit.sender])
        run.processed += 1
        run.cells_seen_free += result.infra_cells_seen_free
        record = run.metrics.add(k, t_v, result)
        if run.observers:
            since_first = t_v - run.frames[0].pointcloud_timestamp
            done = FrameDone(k, t_v, (t_v - run.t0) / 1e6, since_first, config.fusion, result, [h.frame for h in held],
                             record, run.metrics.truth.at(k),
                             intake.wire.bytes_received / (since_first / 1e6) if since_first > 0 else 0.0)
            for observer in run.observers:
                observer.frame_done(done)
        if config.verbose:
            used = "; ".join(f"seq {h.frame.seq}, {(t_v - h.frame.t_i) / 1e3:.0f} ms old from {h.frame.sender}"
                             for h in held)
            CONSOLE.say(f"t_v {t_v}: {len(result.detections)} objects, infra {used or 'none'}")

    def _wait_for_clock(self, t_v: int, expect_infra: bool, infra: LivelinessWatch) -> None:
        """Lockstep: until the infrastructure has published everything captured up to ``t_v``."""
        wire = self.intake.wire
        if not expect_infra or wire.ticks == self.ticks_at_stall:  # no tick since it stalled: stop waiting
            self.intake.absorb(t_v)
            return
        stalled = time.monotonic() + STALL_S
        while time.monotonic() < stalled:
            self.intake.absorb(t_v)
            # a tick can overtake the (much larger) frame it announces: wait for that frame too
            complete = wire.lost() == 0 or time.monotonic() > stalled - STALL_S + FRAME_GRACE_S
            if (wire.clock_reached(t_v, self.units) and complete) or infra.vanished() \
                    or len(wire.final) >= max(self.units, 1):
                return
            self.inbox.wait(0.05)
        self.ticks_at_stall = wire.ticks
        CONSOLE.say(f"no infrastructure clock past t_v {t_v} for {STALL_S:g} s; going on without waiting for it")


@dataclass(kw_only=True)
class _Run(RunTally):
    """A replay's tally and the tools its frames run through."""

    track: EgoTrack
    pipeline: VehiclePipeline
    observers: list[FrameObserver] = field(default_factory=list)   # given every scored frame, closed at the end
