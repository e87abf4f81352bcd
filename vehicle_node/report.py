"""The vehicle's report, built from what a run accumulated: what it did, on the wire, in its fusion and
planning, and how well (its type, ``evaluation.reports.VehicleReport``, is where the sweeps can read it)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from evaluation.reports import (Arrival, Frames, LaneCounts, Latency, Link, MessageBytes, Metrics, NotCounted,
                                Percentiles, Plausibility, SenderWire, UnitPlacement, UnitTrust, VehicleCompute,
                                VehicleReport, Wire, skipped_row)
from evaluation.run_metrics import RunMetrics
from protocol.messages import CHANNELS
from scenarios.dataset import Dataset
from scenarios.skips import SkipLedger

from . import CONSOLE
from .config import VehicleConfig
from .intake import Intake
from .pipeline import STAGES
from .plausibility import PLAUSIBILITY_COUNTS


@dataclass(kw_only=True)
class RunTally:
    """What one replay accumulates, so that it can be reported whenever it stops."""

    dataset: Dataset
    frames: list
    metrics: RunMetrics
    t0: int
    skips: SkipLedger    # what of the root the replay left out
    processed: int = 0
    with_infra: int = 0
    interrupted: bool = False
    latencies: list = field(default_factory=list)     # t_v - t_i of every unit's frame a vehicle frame used
    latency_by_sender: dict = field(default_factory=dict)   # the same per unit
    frame_ms: list = field(default_factory=list)
    fusion_ms: list = field(default_factory=list)   # the frame less the vehicle's own perception
    stage_ms: dict = field(default_factory=lambda: {s: [] for s in STAGES})
    outages: list = field(default_factory=list)    # [start, end] scene seconds; end None while it lasts
    cells_seen_free: int = 0                       # infrastructure occupancy the ego saw empty
    infra_lanes: list = field(default_factory=list)  # map elements of the infrastructure's a frame used
    trust_by_sender: dict = field(default_factory=dict)   # how far each fused frame of a unit was trusted
    placement_by_sender: dict = field(default_factory=dict)   # and where its pose was corrected to

    def watch_link(self, t_v: int, gone: bool) -> None:
        """Open an outage when the infrastructure's liveliness goes, close it when it is back."""
        now = (t_v - self.t0) / 1e6
        if gone and (not self.outages or self.outages[-1][1] is not None):
            self.outages.append([now, None])
            CONSOLE.say(f"infrastructure gone at scene time {now:.2f} s; going on alone")
        elif not gone and self.outages and self.outages[-1][1] is None:
            self.outages[-1][1] = now
            CONSOLE.say(f"infrastructure back at scene time {now:.2f} s")


def build_report(config: VehicleConfig, scene: str, sequence: str | None, run: RunTally,
                 intake: Intake) -> VehicleReport:
    w = intake.wire
    done = run.frames[:run.processed]
    seconds = (done[-1].pointcloud_timestamp - done[0].pointcloud_timestamp) / 1e6 if len(done) > 1 else 0.0
    return VehicleReport(
        scene=scene, sequence=sequence, fusion=config.fusion, clock=intake.timeline.clock,
        flow=config.flow, rotation_aware=config.rotation_aware, fusion_mlp=config.fusion_mlp,
        age_trust=config.age_trust, pose_correction=config.pose_correction,
        perception=run.pipeline.perception.summary(),
        interrupted=run.interrupted,
        frames=Frames(vehicle=run.processed, in_sequence=len(run.frames), with_infra=run.with_infra,
                      without_infra=run.processed - run.with_infra),
        wire=Wire(
            messages_arrived=w.arrived, messages_received=w.received, messages_lost=w.lost(),
            messages_rejected=dict(w.rejected), bytes_received=w.bytes_received,
            scene_seconds=seconds,
            bps=w.bytes_received / seconds if seconds else 0.0,
            bps_by_channel={c: w.bytes_by_channel[c] / seconds if seconds else 0.0 for c in CHANNELS},
            bytes_by_channel=dict(w.bytes_by_channel),
            bytes_per_message=MessageBytes.of(w.message_bytes),
            channels_rejected={c: dict(r) for c, r in w.channels_rejected.items()},
            inbox_overflowed=intake.inbox.overflowed, held_overflowed=w.held_overflowed,
            by_sender={sender: SenderWire(
                messages_received=ledger.received, bytes_received=ledger.bytes_received,
                bps=ledger.bytes_received / seconds if seconds else 0.0,
                messages_lost=len(w.published.get(sender, set()) - w.seen.get(sender, set())),
                messages_rejected=dict(ledger.rejected),
                frames_used=len(run.latency_by_sender.get(sender, [])),
                latency_ms=Percentiles.of(run.latency_by_sender.get(sender, [])))
                for sender, ledger in sorted(w.by_sender.items())},
        ),
        # wall clock, µs, per unit: when each frame arrived (zenoh's callback) and was decoded; apart from
        # the wire's figures, which a lockstep run decides whatever the machine's speed
        arrivals={sender: [Arrival(seq=q, arrived_wall_us=a, decoded_wall_us=d) for q, a, d in ledger.arrivals]
                  for sender, ledger in sorted(w.by_sender.items())},
        plausibility=Plausibility(counts={k: intake.checks.counts[k] for k in PLAUSIBILITY_COUNTS},
                                  occupancy_cells_seen_free=run.cells_seen_free),
        link=Link(authenticated=config.verifier is not None, latency_ms=config.link.latency_ms,
                  jitter_ms=config.link.jitter_ms, drop=config.link.drop, burst=config.link.burst,
                  duplicate=config.link.duplicate, seed=config.link.seed,
                  messages_dropped=w.link_dropped, bytes_dropped=w.link_dropped_bytes,
                  outages=run.outages),
        infra_lanes=LaneCounts.of(run.infra_lanes),
        trust_by_unit={sender: UnitTrust.of(values) for sender, values in sorted(run.trust_by_sender.items())},
        placement_by_unit={sender: UnitPlacement.of(values)
                           for sender, values in sorted(run.placement_by_sender.items())},
        latency_ms=Latency.of(run.latencies),
        compute_ms=VehicleCompute(vehicle_frame=Percentiles.of(run.frame_ms),
                                  fusion_and_planning=Percentiles.of(run.fusion_ms),
                                  stages={s: Percentiles.of(v) for s, v in run.stage_ms.items()}),
        metrics=Metrics.from_dict(run.metrics.summary()),
        not_counted=NotCounted(frames_without_infra=run.processed - run.with_infra,
                               frames_not_processed=len(run.frames) - run.processed,
                               messages_rejected=sum(w.rejected.values()),
                               frames_without_ground_truth=sum(run.dataset.pair_or_none(f.frame_id) is None
                                                               for f in done)),
        skipped=run.skips.counts,
    )


def summary_rows(report: VehicleReport, path: Path | None) -> dict[str, str]:
    """The figures an operator looks for first, from the report."""
    frames, wire, latency = report.frames, report.wire, report.latency_ms
    car_ap, collisions = report.metrics.detection.car_ap, report.metrics.planning.collision_rate["avg"]
    return {
        "frames": f"{frames.vehicle} of {frames.in_sequence}{' (interrupted)' if report.interrupted else ''}: "
                  f"{frames.with_infra} with infrastructure, {frames.without_infra} without",
        "received": f"{wire.bps:.0f} B/s ({wire.bytes_received} B in {wire.scene_seconds:.1f} s of scene)",
        "latency": "no infrastructure frame used" if latency.p50 is None else
                   f"p50 {latency.p50:.0f} ms, p95 {latency.p95:.0f} ms",
        "car AP": "no ground truth" if car_ap is None else f"{car_ap:.3f}",
        "skipped": skipped_row(report.skipped),
        "collision rate": "no ground truth" if collisions is None else
                          f"{collisions:.2f} % (mean over 2.5, 3.5 and 4.5 s)",
        "report": str(path) if path is not None else "not written (no --report)",
    }
