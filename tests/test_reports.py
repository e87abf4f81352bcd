"""The nodes' reports as types: a report as the nodes write it reads back to the same values and
writes back to the same JSON, and a report of another schema version, with a field missing, unknown
or of the wrong type, or with a negative count, is refused with an error naming what is wrong."""
from __future__ import annotations

import json

import pytest

from evaluation.reports import (SCHEMA_VERSION, InfraReport, LaneCounts, Latency, MessageBytes, Percentiles,
                                ReportError, VehicleReport)
from report_documents import INFRA, P, VEHICLE, with_change


def test_a_vehicle_report_reads_back_to_its_values_and_writes_back_to_the_same_json():
    report = VehicleReport.from_json(json.dumps(VEHICLE))
    assert report.fusion == "univ2x" and report.frames.with_infra == 18
    assert report.wire.bps_by_channel["agents"] == 2000
    assert report.wire.by_sender["rsu-0"].latency_ms == Percentiles(p50=100.0, p95=140.0)
    assert report.wire.bytes_per_message == MessageBytes(p50=3900.0, max=4400)
    assert report.arrivals["rsu-0"][1].decoded_wall_us == 501150
    assert report.plausibility.counts["agents_outside_coverage"] == 3
    assert report.plausibility.occupancy_cells_seen_free == 12
    assert report.compute_ms.stages == {"perception": Percentiles(**P), "fuse": Percentiles(1.5, 2.0),
                                        "plan": Percentiles(None, None)}
    assert report.link.outages[1] == [8.0, None] and report.latency_ms.max == 150.0
    assert report.metrics.detection.car_ap == 0.8
    assert report.skipped["vehicle"]["sensor_unreadable"] == 1
    assert report.skipped["cooperative"]["labels_unreadable"] == 2
    assert report.to_dict() == VEHICLE
    assert VehicleReport.from_json(report.to_json()) == report
    assert list(json.loads(report.to_json())) == list(VEHICLE)   # the keys in the order the nodes write them


def test_a_unit_report_reads_back_to_its_values_and_writes_back_to_the_same_json():
    report = InfraReport.from_json(json.dumps(INFRA))
    assert report.fusion == "late" and report.budget_bps is None and report.sent[1].wall_us == 500017
    assert report.compute_ms.publish == Percentiles(0.2, 0.3) and report.compute_ms.publish_cpu.p95 is None
    assert report.skipped["infrastructure"] == {"sensor_unreadable": 1, "calibration_unreadable": 0,
                                                "record_malformed": 0}
    assert report.to_dict() == INFRA and InfraReport.from_json(report.to_json()) == report


@pytest.mark.parametrize("version, said", [(SCHEMA_VERSION + 1, f"schema version {SCHEMA_VERSION + 1}; this code "
                                            f"reads version {SCHEMA_VERSION} only"),
                                           ("1", "schema version '1'")])
def test_a_report_of_another_schema_version_is_refused(version, said):
    with pytest.raises(ReportError, match=said):
        VehicleReport.from_json(json.dumps({**VEHICLE, "schema_version": version}))


def test_a_report_without_a_schema_version_is_refused():
    with pytest.raises(ReportError, match="InfraReport: no schema_version"):
        InfraReport.from_dict({k: v for k, v in INFRA.items() if k != "schema_version"})


@pytest.mark.parametrize("path, said", [
    (("wire", "by_sender", "rsu-0", "frames_used"), r"VehicleReport\.wire\.by_sender\.rsu-0: no frames_used"),
    (("metrics",), "VehicleReport: no metrics"),
    (("compute_ms", "fusion_and_planning"), r"VehicleReport\.compute_ms: no fusion_and_planning"),
    (("infra_lanes", "min"), r"VehicleReport\.infra_lanes: no min"),
])
def test_a_report_with_a_field_missing_is_refused_naming_it(path, said):
    with pytest.raises(ReportError, match=said):
        VehicleReport.from_dict(with_change(VEHICLE, path, delete=True))


@pytest.mark.parametrize("path, value, said", [
    (("wire", "bps"), "fast", r"VehicleReport\.wire\.bps is 'fast', not int or float"),
    (("frames", "vehicle"), 20.5, r"VehicleReport\.frames\.vehicle is 20\.5, not int"),
    (("frames", "vehicle"), True, r"VehicleReport\.frames\.vehicle is True, not int"),
    (("interrupted",), "no", r"VehicleReport\.interrupted is 'no', not bool"),
    (("fusion",), "telepathy", r"VehicleReport: VehicleReport: fusion 'telepathy' is not one of \('none', "),
    (("arrivals", "rsu-0", 1, "seq"), None, r"VehicleReport\.arrivals\.rsu-0\[1\]\.seq is None, not int"),
    (("wire", "messages_lost"), -1, r"VehicleReport\.wire: Wire: messages_lost below 0"),
    (("wire", "channels_rejected", "lanes", "stale"), -2, r"Wire: channels_rejected below 0"),
    (("frames", "without_infra"), 3, r"VehicleReport\.frames: Frames: 18 with and 3 without infrastructure"),
    (("clock",), "sundial", r"VehicleReport: VehicleReport: clock 'sundial' is not one of"),
    (("latency_ms", "p99"), 1.0, r"VehicleReport\.latency_ms: unknown p99"),
    (("metrics", "detection", "car_ap"), "high",
     r"VehicleReport\.metrics\.detection\.car_ap is 'high', not int or float"),
    (("metrics", "tracking", "ids"), -1, r"VehicleReport\.metrics\.tracking: Tracking: ids below 0"),
    (("metrics", "mapping", "iou_road"), 0.5, r"VehicleReport\.metrics\.mapping: unknown iou_road"),
    (("skipped", "vehicle", "sensor_unreadable"), -1, r"VehicleReport: VehicleReport: skipped below 0"),
    (("skipped", "cooperative", "sensor_unreadable"), 1, r"VehicleReport: VehicleReport: skipped has .*, not every "
                                                         r"reason of each side"),
    (("skipped", "vehicle"), None, r"VehicleReport\.skipped\.vehicle is None, not dict"),
])
def test_a_report_with_a_malformed_field_is_refused_naming_it(path, value, said):
    with pytest.raises(ReportError, match=said):
        VehicleReport.from_dict(with_change(VEHICLE, path, value))


def test_a_file_that_is_no_report_is_refused():
    with pytest.raises(ReportError, match="InfraReport: not JSON"):
        InfraReport.from_json("{")
    with pytest.raises(ReportError, match=r"InfraReport is \[\], not dict"):
        InfraReport.from_json("[]")
    with pytest.raises(ReportError, match="InfraReport: no rsu_id, signed"):   # a vehicle's report
        InfraReport.from_json(json.dumps(VEHICLE))
    assert issubclass(ReportError, ValueError)


def test_the_summaries_of_a_run_s_values():
    assert Percentiles.of([10.0 * k for k in range(11)]) == Percentiles(p50=50.0, p95=95.0)
    assert Latency.of([]) == Latency(None, None, None) and Latency.of([5.0, 1.0]).max == 5.0
    assert LaneCounts.of([0, 4, 6]) == LaneCounts(p50=4.0, min=0, max=6)
    assert MessageBytes.of([100, 300]) == MessageBytes(p50=200.0, max=300)
