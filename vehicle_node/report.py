"""The vehicle's report: what a run did, on the wire, in its fusion and planning, and how well."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from evaluation.run_metrics import RunMetrics
from protocol.messages import CHANNELS
from scenarios.dataset import Dataset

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
            CONSOLE.say(f"infrastructure gone at scene time {now:.2f} s; going on alone")
        elif not gone and self.outages and self.outages[-1][1] is None:
            self.outages[-1][1] = now
            CONSOLE.say(f"infrastructure back at scene time {now:.2f} s")


def build_report(config: VehicleConfig, scene: str, sequence: str | None, run: RunTally, intake: Intake) -> dict:
    w = intake.wire
    done = run.frames[:run.processed]
    seconds = (done[-1].pointcloud_timestamp - done[0].pointcloud_timestamp) / 1e6 if len(done) > 1 else 0.0
    pct = lambda xs, q: float(np.percentile(xs, q)) if len(xs) else None  # noqa: E731
    return {
        "scene": scene, "sequence": sequence, "fusion": config.fusion, "clock": intake.timeline.clock,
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
            "inbox_overflowed": intake.inbox.overflowed, "held_overflowed": w.held_overflowed,
        },
        "plausibility": {**{k: intake.checks.counts[k] for k in PLAUSIBILITY_COUNTS},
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
