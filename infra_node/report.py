"""A roadside unit's report, built from what its replay sent: what it captured, sent and cut (its
type, ``evaluation.reports.InfraReport``, is where the sweeps can read it)."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from evaluation.reports import InfraCompute, InfraReport, Percentiles, SentFrame, skipped_row
from scenarios.skips import SkipLedger

if TYPE_CHECKING:   # the node imports this module: the names are for the annotations alone
    from .node import InfraConfig
    from .publisher import SentLedger


def build_report(config: InfraConfig, sequence: str | None, ledger: SentLedger, frames,
                 perception: dict, skips: SkipLedger) -> InfraReport:
    seconds = (frames[-1].pointcloud_timestamp - frames[0].pointcloud_timestamp) / 1e6
    return InfraReport(
        scene=config.scene, sequence=sequence, rsu_id=config.rsu_id, clock=config.clock,
        fusion=config.fusion, perception=perception, signed=config.signer is not None,
        hz=config.hz, budget_bps=config.budget_bps, budget_burst=config.budget_burst,
        captures=ledger.captures, messages_sent=ledger.messages, ticks_sent=ledger.ticks,
        bytes_sent=ledger.bytes_total, bytes_by_channel=ledger.bytes_by_channel,
        bps=ledger.bytes_total / seconds if seconds > 0 else 0.0,
        budget_cut=dict(ledger.budget_cut), lanes_refreshed=ledger.lanes_refreshed,
        occupancy_precision=ledger.occupancy_precision,
        query_precision=ledger.query_precision,
        compute_ms=InfraCompute(perceive=Percentiles.of(ledger.perceive_ms),
                                infra_frame=Percentiles.of(ledger.frame_ms),
                                # signing, encoding the tick and the puts, once per slot whatever the number of
                                # vehicles
                                publish=Percentiles.of(ledger.publish_ms),
                                publish_cpu=Percentiles.of(ledger.publish_cpu_ms)),
        sent=[SentFrame(seq=s, t_i=t, bytes=b, wall_us=w) for s, t, b, w in ledger.sent],
        skipped=skips.counts,
    )


def summary_rows(report: InfraReport, path: Path | None) -> dict[str, str]:
    """The figures an operator looks for first, from the report."""
    return {
        "frames": f"{report.captures} captured, {report.messages_sent} sent",
        "sent": f"{report.bps:.0f} B/s ({report.bytes_sent} B: "
                f"{', '.join(f'{k} {v}' for k, v in report.bytes_by_channel.items())})",
        "budget cut": ", ".join(f"{k} {v}" for k, v in report.budget_cut.items()),
        "skipped": skipped_row(report.skipped),
        "report": str(path) if path is not None else "not written (no --report)",
    }
