"""The vehicle process: receive and validate hybrid frames, fuse them with its own
perception under the emulated link, plan, and account for every frame and byte.

Subscribes to: ``v2x/<scene>/infra/*/hybrid`` (hybrid frames), ``v2x/<scene>/infra/*/tick``
(the infrastructure's clock), liveliness ``v2x/<scene>/alive/infra/*``; queries
``v2x/<scene>/infra/*/spec`` for what to replay and the shared timeline.
Publishes: its liveliness token ``v2x/<scene>/alive/vehicle/<id>``.
"""
from __future__ import annotations

import json
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from evaluation.render import BevVideo, FrameView
from evaluation.run_metrics import RunMetrics
from models.fusion import FUSION_MODES, NONE
from models.perception import SensorFrame
from protocol.codec import decode_channels
from protocol.messages import CHANNELS, HybridFrame, Tick, WireError
from protocol.auth import AuthError, Verifier
from protocol.spec import LOCKSTEP_LEAD_US, ReplaySpec
from protocol.transport import (INFRA, VEHICLE, LivelinessWatch, alive_key, hybrid_key, open_session, progress_key,
                                rsu_of, spec_key, tick_key, timeline_key)
from scenarios.calib import PoseChain
from scenarios.dataset import VEHICLE as VEHICLE_SIDE
from scenarios.ego import EgoTrack
from scenarios.resolve import resolve_scene

from .inbox import Inbox
from .lane_cache import LaneCache
from .link import Corruption, LinkModel
from .plausibility import PLAUSIBILITY_COUNTS, FrameChecks
from .recording import Playback, Recorder
from .pipeline import STAGES, VehiclePipeline

MAX_FUTURE_US = 500_000  # beyond clock offsets and jitter: a capture time this far ahead of the vehicle is refused
HELD_MAX = 64           # hybrid frames held (pending or usable); beyond it the oldest go, counted
STALL_S = 10.0          # lockstep: longest wait for the infrastructure's clock before going on alone
FRAME_GRACE_S = 2.0     # lockstep: how long an announced frame may lag its tick before it counts as lost


@dataclass
class VehicleConfig:
    scene: str | None = None
    report: Path | None = None
    fusion: str = "univ2x"
    link: LinkModel = field(default_factory=LinkModel)
    corruption: Corruption = field(default_factory=Corruption)
    flow: bool = True
    dump: Path | None = None
    video: Path | None = None
    record: Path | None = None         # store every received message as it arrived
    replay: Path | None = None         # rerun from such a recording, without zenoh
    verifier: Verifier | None = None   # accept only frames signed by a trusted key
    max_age_ms: float = 1500.0         # older frames are never used
    clock: str | None = None       # None: the infrastructure's
    rate: float | None = None
    seed: int = 0
    vehicle_id: str = "ego"
    wait_infra_s: float = 15.0
    verbose: bool = False
    zenoh: object = None
    rotation_aware: bool = True        # univ2x: the rotation-aware query transform (the ablation turns it off)


@dataclass
class _Held:
    frame: HybridFrame
    channel_bytes: dict
    arrival_us: int                # scene time it is usable from, under the link model
    lanes_taken: bool = False      # its lanes are in the lane cache


@dataclass
class WireLedger:
    arrived: int = 0
    received: int = 0
    rejected: Counter = field(default_factory=Counter)
    bytes_received: int = 0
    bytes_by_channel: dict = field(default_factory=lambda: {c: 0 for c in (*CHANNELS, "header")})
    link_dropped: int = 0
    link_dropped_bytes: int = 0
    seen: dict = field(default_factory=dict)        # sender -> set of hybrid seqs that arrived
    published: dict = field(default_factory=dict)   # sender -> set of seqs its ticks say were published
    watermark_us: int = -1
    final: set = field(default_factory=set)
    held_overflowed: int = 0
    message_bytes: list = field(default_factory=list)   # size of every received frame
    channels_rejected: dict = field(default_factory=dict)  # channel -> reason -> count; the frame's other channels used

    def reject(self, reason: str, key: str) -> None:
        """Count a refused message; the first of each reason is said, so an operator sees it at once."""
        if not self.rejected[reason]:
            _say(f"refusing a message on {key}: {reason} (further ones are only counted)")
        self.rejected[reason] += 1

    def lost(self) -> int:
        """Frames the infrastructure says it published that never arrived: sequence gaps."""
        return sum(len(self.published[s] - self.seen.get(s, set())) for s in self.published)


def _say(message: str) -> None:
    print(f"vehicle-node: {message}", file=sys.stderr, flush=True)


def _fetch_spec(session, scene: str | None, wait_s: float, need_epoch: bool) -> ReplaySpec | None:
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        for reply in session.get(spec_key(scene), timeout=1.0):
            if reply.ok is None:
                continue
            try:
                spec = ReplaySpec.from_json(reply.ok.payload.to_bytes())
            except WireError as e:
                _say(f"ignoring a malformed spec: {e}")
                continue
            if spec.epoch_wall_us is not None or not need_epoch:
                return spec
        time.sleep(0.1)
    return None


class VehicleNode:
    def __init__(self, config: VehicleConfig):
        if config.fusion not in FUSION_MODES:
            raise ValueError(f"--fusion must be one of {FUSION_MODES}")
        self.config = config
        self.inbox = Inbox()
        self.wire = WireLedger()
        self.held: list[_Held] = []
        self.clock_lost = False    # lockstep: the infrastructure's clock stalled; stop waiting until a tick comes
        self.recorder = None
        self.playback = Playback(config.replay) if config.replay else None
        self.checks = FrameChecks()
        self.lanes = LaneCache()

    # --- the wire ------------------------------------------------------------------
    def _absorb(self, now_us: int, to_scene_us, items: list | None = None) -> None:
        """Take in what arrived: the inbox's, or ``items`` replayed from a recording."""
        if items is None:
            items = self.inbox.drain()
            if self.recorder is not None:
                self.recorder.took_in(items)
        for item in items:
            self._take_in(item, now_us, to_scene_us)

    def _take_in(self, item, now_us: int, to_scene_us) -> None:
        """Check and decode one message, apply the link model, hold it if it may be used.

        ``now_us`` is the scene time the vehicle is at: in lockstep the infrastructure may be up to
        ``LOCKSTEP_LEAD_US`` ahead of it, in realtime only clock offsets apart."""
        sender_in_key = rsu_of(item.key)
        try:
            if self.config.verifier is not None:  # before parsing anything a stranger sent
                self.config.verifier.verify(item.payload, item.attachment)
            decoded = decode_channels(item.payload)
        except WireError as e:
            self.wire.reject(e.reason.value, item.key)
            return
        except AuthError as e:
            self.wire.reject(e.reason, item.key)
            return
        message, sizes = decoded.message, decoded.channel_bytes
        for name, error in decoded.refused_channels.items():
            by_reason = self.wire.channels_rejected.setdefault(name, Counter())
            if not by_reason:
                _say(f"refusing the {name} channel of a frame on {item.key}: {error} (the other channels are used)")
            by_reason[error.reason.value] += 1
        horizon = now_us + MAX_FUTURE_US + (LOCKSTEP_LEAD_US if self._lockstep else 0)
        if message.t_i > horizon:
            self.wire.reject("from_future", item.key)
            return
        if message.sender != sender_in_key:
            self.wire.reject("sender_mismatch", item.key)
            return
        if isinstance(message, Tick):
            self.clock_lost = False
            self.wire.watermark_us = max(self.wire.watermark_us, message.t_i)
            if message.published:
                self.wire.published.setdefault(message.sender, set()).add(message.seq)
            if message.final:
                self.wire.final.add(message.sender)
            return
        self.wire.arrived += 1
        seen = self.wire.seen.setdefault(message.sender, set())
        if message.seq in seen:
            self.wire.reject("duplicate_seq", item.key)
            return
        seen.add(message.seq)
        if message.t_i < now_us - self.config.max_age_ms * 1000:
            self.wire.reject("stale", item.key)
            return
        if self.config.fusion != NONE and message.fusion != self.config.fusion:
            if not self.wire.rejected["fusion_mismatch"]:
                _say(f"{message.sender} sends {message.fusion} frames but this vehicle fuses "
                     f"{self.config.fusion}: not using them")
            self.wire.reject("fusion_mismatch", item.key)
            return
        delay = self.config.link.delay_us(message.sender, message.seq)
        if delay is None:
            self.wire.link_dropped += 1
            self.wire.link_dropped_bytes += len(item.payload)
            return
        message = self.checks.check(message)
        if message is None:
            self.wire.reject("pose_jump", item.key)
            return
        if self.config.link.duplicated(message.sender, message.seq):  # the link delivers a copy: refused
            self.wire.arrived += 1
            self.wire.reject("duplicate_seq", item.key)
        self.wire.received += 1
        self.wire.bytes_received += len(item.payload)
        self.wire.message_bytes.append(len(item.payload))
        for name, size in sizes.items():
            self.wire.bytes_by_channel[name] += size
        base = message.t_i if self._lockstep else to_scene_us(item.wall_us)
        if self.config.corruption:
            message = self.config.corruption.apply(message)
        self.held.append(_Held(message, sizes, base + delay))
        if len(self.held) > HELD_MAX:
            self.held.pop(0)
            self.wire.held_overflowed += 1

    def _newest_usable(self, t_v: int) -> _Held | None:
        """The newest frame that has arrived by ``t_v`` and is not too old; older ones are let go."""
        oldest = t_v - self.config.max_age_ms * 1000
        usable = sorted((h for h in self.held if h.arrival_us <= t_v and oldest <= h.frame.t_i <= t_v),
                        key=lambda h: h.frame.t_i)
        for h in usable:  # also the lanes of frames a newer one supersedes
            if not h.lanes_taken:
                self.lanes.take_in(h.frame)
                h.lanes_taken = True
        newest = usable[-1] if usable else None
        if newest is not None:
            self.held = [h for h in self.held if h is newest or h.arrival_us > t_v]
        return newest

    # --- the run ---------------------------------------------------------------------
    def run(self) -> dict:
        config = self.config
        if self.playback is not None:
            _say(f"replaying {config.replay} offline")
            return self._replay(self.playback.scene, self.playback.spec, None)
        if config.verifier is None:
            _say("WARNING: no --trust: the link is UNAUTHENTICATED; any frame that decodes is used")
        with open_session(config.zenoh) as session:
            spec = None
            if config.scene is None:
                _say("no --scene: asking the infrastructure what to replay")
                spec = _fetch_spec(session, None, config.wait_infra_s, need_epoch=False)
                if spec is None:
                    raise SystemExit("vehicle-node: no infrastructure answered; give --scene to drive alone")
            scene = config.scene or spec.scene
            subs = [session.declare_subscriber(hybrid_key(scene), self.inbox.on_sample),  # noqa: F841
                    session.declare_subscriber(tick_key(scene), self.inbox.on_sample)]
            infra = LivelinessWatch(session, alive_key(scene, INFRA), on_change=self.inbox.notify)
            token = session.liveliness().declare_token(alive_key(scene, VEHICLE, config.vehicle_id))  # noqa: F841
            self.progress = session.declare_publisher(progress_key(scene, config.vehicle_id))
            _say(f"scene {scene}: waiting up to {config.wait_infra_s:g} s for an infrastructure")
            spec = _fetch_spec(session, scene, config.wait_infra_s, need_epoch=True)
            if spec is None:
                _say(f"no infrastructure for scene {scene} within {config.wait_infra_s:g} s: driving alone")
            elif spec.scene != scene:
                raise SystemExit(f"vehicle-node: the infrastructure replays {spec.scene!r}, not {scene!r}")
            # a restarted infrastructure asks what timeline the vehicle is on, and joins it
            timeline = session.declare_queryable(  # noqa: F841 - kept alive while the session runs
                timeline_key(scene, config.vehicle_id),
                lambda query: query.reply(query.key_expr, spec.to_json()) if spec is not None else None)
            if config.record is not None:
                self.recorder = Recorder(config.record, scene, spec)
            return self._replay(scene, spec, infra)

    @property
    def _lockstep(self) -> bool:
        return self.clock == "lockstep"

    def _replay(self, scene: str, spec: ReplaySpec | None, infra: LivelinessWatch) -> dict:
        config = self.config
        resolved = resolve_scene(scene)
        if spec is not None and spec.sequence != resolved.sequence:
            raise SystemExit(f"vehicle-node: the infrastructure replays sequence {spec.sequence}, not {resolved.sequence}")
        dataset = resolved.open()
        frames = dataset.sequence_frames(VEHICLE_SIDE, resolved.sequence)
        hd_map = dataset.hd_map(resolved.sequence) if dataset.map_path_or_none(resolved.sequence) else None
        self.clock = config.clock or (spec.clock if spec else "realtime")
        rate = config.rate or (spec.rate if spec else 1.0)
        t0 = spec.t0_us if spec else frames[0].pointcloud_timestamp
        epoch = spec.epoch_wall_us if spec else time.time_ns() // 1000
        to_scene_us = lambda wall_us: t0 + int((wall_us - epoch) * rate)  # noqa: E731
        run = _Run(dataset, frames, EgoTrack.of(dataset, resolved.sequence),
                   VehiclePipeline(config.fusion, hd_map, config.seed, flow=config.flow,
                                   rotation_aware=config.rotation_aware),
                   RunMetrics(dataset, resolved.sequence), t0,
                   open(config.dump, "w") if config.dump else None, BevVideo(config.video) if config.video else None)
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
                    self._absorb(t_v, to_scene_us, items)
                else:
                    if self._lockstep:
                        self.progress.put(json.dumps(t_v))
                        self._wait_for_clock(t_v, spec is not None, infra)
                    else:
                        due = epoch + (t_v - t0) / rate
                        time.sleep(max(0.0, (due - time.time_ns() / 1000) / 1e6))
                    self._absorb(t_v, to_scene_us)
                    gone = spec is not None and infra.vanished() and not self.wire.final
                if gone:  # what a vanished infrastructure sent is not used: ego-only from this frame
                    self.held.clear()
                    self.lanes.forget()
                if spec is not None:
                    run.watch_link(t_v, gone)
                if self.recorder is not None:
                    self.recorder.frame_done(t_v, gone)
                self._frame(run, k, frame)
                if bar:
                    bar.update()
        except KeyboardInterrupt:  # SIGINT or SIGTERM: the report still says what was done
            run.interrupted = True
            _say(f"stopped after {run.processed} of {len(frames)} frames; writing the report")
        finally:
            if bar:
                bar.close()
            for sink in (run.dump, run.video):
                if sink is not None:
                    sink.close()
        # what came in after the last frame still counts on the wire
        last = frames[-1].pointcloud_timestamp if frames else t0
        if self.playback is not None:
            after = self.playback.next_frame(None)
            self._absorb(last, to_scene_us, after[0] if after else [])
            self.playback.close()
        else:
            self._absorb(last, to_scene_us)
        if self.recorder is not None:
            self.recorder.frame_done(None, False)
            self.recorder.close()
        return self._report(scene, resolved, run)

    def _frame(self, run: "_Run", k: int, frame) -> None:
        """Perceive, fuse, plan and score one vehicle frame."""
        config, t_v = self.config, frame.pointcloud_timestamp
        started = time.perf_counter()
        held = self._newest_usable(t_v) if config.fusion != NONE else None
        pair = run.dataset.pair_or_none(frame.frame_id)
        calib = run.dataset.calibration(frame)
        T_inf_veh = None
        if held is not None:
            T_inf_veh = PoseChain(run.dataset.variant, calib.links["lidar_to_novatel"], calib.links["novatel_to_world"],
                                  held.frame.T_inf_world, pair.system_error_offset if pair else (0.0, 0.0)).T_inf_veh
        sensor = SensorFrame(run.dataset.labels(frame), calib.T_sensor_world, t_v)
        infra = self.lanes.with_held_lanes(held.frame) if held else None
        result = run.pipeline.step(sensor, run.track.command(k), infra, T_inf_veh)
        run.frame_ms.append((time.perf_counter() - started) * 1e3)
        run.fusion_ms.append(run.frame_ms[-1] - result.stage_ms["perception"])
        for stage in STAGES:
            run.stage_ms[stage].append(result.stage_ms.get(stage, 0.0))
        latency = None if held is None else (t_v - held.frame.t_i) / 1e3
        if latency is not None:
            run.with_infra += 1
            run.latencies.append(latency)
            run.infra_lanes.append(0 if infra.lanes is None else infra.lanes.rows)
        run.processed += 1
        run.cells_seen_free += result.infra_cells_seen_free
        record = run.metrics.add(k, t_v, result)
        if run.dump is not None and record is not None:
            run.dump.write(json.dumps({**record, "scene_s": (t_v - run.t0) / 1e6,  # the clock of link.outages
                                       "infra_seq": held.frame.seq if held else None}) + "\n")
        if run.video is not None:
            truth = run.metrics.truth.at(k)
            elapsed = (t_v - run.frames[0].pointcloud_timestamp) / 1e6
            run.video.add(FrameView(t_v - run.frames[0].pointcloud_timestamp, config.fusion, result.own,
                                    result.detections, result.from_infra,
                                    truth.boxes if truth else np.zeros((0, 7)), result.occupancy, result.lanes,
                                    result.plan, truth.expert if truth else None,
                                    self.wire.bytes_received / elapsed if elapsed > 0 else 0.0, latency))
        if config.verbose:
            _say(f"t_v {t_v}: {len(result.detections)} objects, infra "
                 f"{'seq %d, %.0f ms old' % (held.frame.seq, latency) if held else 'none'}")

    def _wait_for_clock(self, t_v: int, expect_infra: bool, infra: LivelinessWatch) -> None:
        """Lockstep: until the infrastructure has published everything captured up to ``t_v``."""
        if not expect_infra or self.clock_lost:
            self._absorb(t_v, lambda wall_us: t_v)
            return
        stalled = time.monotonic() + STALL_S
        while time.monotonic() < stalled:
            self._absorb(t_v, lambda wall_us: t_v)
            # a tick can overtake the (much larger) frame it announces: wait for that frame too
            complete = self.wire.lost() == 0 or time.monotonic() > stalled - STALL_S + FRAME_GRACE_S
            if (self.wire.watermark_us >= t_v and complete) or self.wire.final or infra.vanished():
                return
            self.inbox.wait(0.05)
        self.clock_lost = True
        _say(f"no infrastructure clock past t_v {t_v} for {STALL_S:g} s; going on without waiting for it")

    def _report(self, scene, resolved, run: "_Run") -> dict:
        config, w = self.config, self.wire
        done = run.frames[:run.processed]
        seconds = (done[-1].pointcloud_timestamp - done[0].pointcloud_timestamp) / 1e6 if len(done) > 1 else 0.0
        pct = lambda xs, q: float(np.percentile(xs, q)) if len(xs) else None  # noqa: E731
        report = {
            "scene": scene, "sequence": resolved.sequence, "fusion": config.fusion, "clock": self.clock,
            "flow": config.flow, "rotation_aware": config.rotation_aware,
            "interrupted": run.interrupted,
            "frames": {"vehicle": run.processed, "in_sequence": len(run.frames), "with_infra": run.with_infra,
                       "without_infra": run.processed - run.with_infra},
            "wire": {
                "messages_arrived": w.arrived, "messages_received": w.received, "messages_lost": w.lost(),
                "messages_rejected": dict(w.rejected), "bytes_received": w.bytes_received,
                "scene_seconds": seconds,
                "bps": w.bytes_received / seconds if seconds else 0.0,
                "bps_by_channel": {c: w.bytes_by_channel[c] / seconds if seconds else 0.0 for c in CHANNELS},
                "bytes_by_channel": dict(w.bytes_by_channel),
                "bytes_per_message": {"p50": pct(w.message_bytes, 50), "max": max(w.message_bytes, default=None)},
                "channels_rejected": {c: dict(r) for c, r in w.channels_rejected.items()},
                "inbox_overflowed": self.inbox.overflowed, "held_overflowed": w.held_overflowed,
            },
            "plausibility": {**{k: self.checks.counts[k] for k in PLAUSIBILITY_COUNTS},
                             "occupancy_cells_seen_free": run.cells_seen_free},
            "link": {"authenticated": config.verifier is not None, "latency_ms": config.link.latency_ms,
                     "jitter_ms": config.link.jitter_ms, "drop": config.link.drop, "burst": config.link.burst,
                     "duplicate": config.link.duplicate, "seed": config.link.seed,
                     "messages_dropped": w.link_dropped, "bytes_dropped": w.link_dropped_bytes,
                     "outages": run.outages},
            "infra_lanes": {"p50": pct(run.infra_lanes, 50), "min": min(run.infra_lanes, default=None),
                            "max": max(run.infra_lanes, default=None)},
            "latency_ms": {"p50": pct(run.latencies, 50), "p95": pct(run.latencies, 95),
                           "max": max(run.latencies, default=None)},
            "compute_ms": {"vehicle_frame": {"p50": pct(run.frame_ms, 50), "p95": pct(run.frame_ms, 95)},
                           "fusion_and_planning": {"p50": pct(run.fusion_ms, 50), "p95": pct(run.fusion_ms, 95)},
                           **{s: {"p50": pct(v, 50), "p95": pct(v, 95)} for s, v in run.stage_ms.items()}},
            "metrics": run.metrics.summary(),
            "not_counted": {"frames_without_infra": run.processed - run.with_infra,
                            "frames_not_processed": len(run.frames) - run.processed,
                            "messages_rejected": sum(w.rejected.values()),
                            "frames_without_ground_truth": sum(run.dataset.pair_or_none(f.frame_id) is None
                                                               for f in done)},
        }
        if config.report is not None:  # atomically: a reader never sees half a report
            config.report.parent.mkdir(parents=True, exist_ok=True)
            tmp = config.report.with_suffix(config.report.suffix + ".tmp")
            tmp.write_text(json.dumps(report, indent=2))
            os.replace(tmp, config.report)
        return report


@dataclass
class _Run:
    """What one replay accumulates, so that it can be reported whenever it stops."""

    dataset: object
    frames: list
    track: EgoTrack
    pipeline: VehiclePipeline
    metrics: RunMetrics
    t0: int
    dump: object = None
    video: BevVideo | None = None
    processed: int = 0
    with_infra: int = 0
    interrupted: bool = False
    latencies: list = field(default_factory=list)
    frame_ms: list = field(default_factory=list)
    fusion_ms: list = field(default_factory=list)   # the frame less the vehicle's own perception
    stage_ms: dict = field(default_factory=lambda: {s: [] for s in STAGES})
    outages: list = field(default_factory=list)    # [start, end] scene seconds; end None while it lasts
    cells_seen_free: int = 0                       # infrastructure occupancy the ego saw empty
    infra_lanes: list = field(default_factory=list)  # map elements of the infrastructure's a frame used

    def watch_link(self, t_v: int, gone: bool) -> None:
        """Open an outage when the infrastructure's liveliness goes, close it when it is back."""
        now = (t_v - self.t0) / 1e6
        if gone and (not self.outages or self.outages[-1][1] is not None):
            self.outages.append([now, None])
            _say(f"infrastructure gone at scene time {now:.2f} s; going on alone")
        elif not gone and self.outages and self.outages[-1][1] is None:
            self.outages[-1][1] = now
            _say(f"infrastructure back at scene time {now:.2f} s")
