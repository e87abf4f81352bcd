"""A vehicle's and a unit's report as the nodes write them (their JSON, parsed), known answers for
the tests that read reports."""
from __future__ import annotations

import copy

from evaluation.reports import SCHEMA_VERSION

NOTHING_SKIPPED = {"vehicle": {"sensor_unreadable": 0, "calibration_unreadable": 0, "record_malformed": 0},
                   "infrastructure": {"sensor_unreadable": 0, "calibration_unreadable": 0, "record_malformed": 0},
                   "cooperative": {"pair_malformed": 0, "labels_unreadable": 0}}

P = {"p50": 10.0, "p95": 20.0}
NONE = {"p50": None, "p95": None}

VEHICLE = {
    "schema_version": SCHEMA_VERSION,
    "scene": "occluded-crossing:100", "sequence": "0001", "fusion": "univ2x", "clock": "lockstep", "flow": True,
    "rotation_aware": True, "fusion_mlp": True, "age_trust": True, "pose_correction": True,
    "perception": {"backend": "emulated", "ids_from_labels": 40, "ids_from_tracker": 0},
    "interrupted": False,
    "frames": {"vehicle": 20, "in_sequence": 20, "with_infra": 18, "without_infra": 2},
    "wire": {"messages_arrived": 11, "messages_received": 10, "messages_lost": 1,
             "messages_rejected": {"replayed": 1}, "bytes_received": 40000, "scene_seconds": 9.5,
             "bps": 4210.526315789474, "bps_by_channel": {"agents": 2000.0, "lanes": 0.0},
             "bytes_by_channel": {"agents": 19000, "lanes": 0}, "bytes_per_message": {"p50": 3900.0, "max": 4400},
             "channels_rejected": {"lanes": {"stale": 2}}, "inbox_overflowed": 0, "held_overflowed": 0,
             "by_sender": {"rsu-0": {"messages_received": 10, "bytes_received": 40000, "bps": 4210.526315789474,
                                     "messages_lost": 1, "messages_rejected": {}, "frames_used": 18,
                                     "latency_ms": {"p50": 100.0, "p95": 140.0}}}},
    "arrivals": {"rsu-0": [{"seq": 0, "arrived_wall_us": 1000, "decoded_wall_us": 1200},
                           {"seq": 1, "arrived_wall_us": 501000, "decoded_wall_us": 501150}]},
    "plausibility": {"pose_jump": 0, "pose_settled": 0, "agents_outside_coverage": 3,
                     "agents_impossible_speed": 0, "occupancy_cells_seen_free": 12},
    "link": {"authenticated": False, "latency_ms": 0.0, "jitter_ms": 0.0, "drop": 0.0, "burst": 1, "duplicate": 0.0,
             "seed": 0, "messages_dropped": 0, "bytes_dropped": 0, "outages": [[2.5, 3.0], [8.0, None]]},
    "infra_lanes": {"p50": 4.0, "min": 0, "max": 6},
    "trust_by_unit": {"rsu-0": {"rows_p50": 1.0, "rows_min": 0.62, "pairs_p50": 1.0, "pairs_min": 0.21, "frames": 18,
                                "trusted_less": 3}},
    "placement_by_unit": {"rsu-0": {"shift_m_p50": 0.31, "turn_deg_p50": -0.2, "pairs_p50": 5.0, "frames": 18,
                                    "confirmed": 15, "corrected": 6}},
    "latency_ms": {"p50": 100.0, "p95": 140.0, "max": 150.0},
    "compute_ms": {"vehicle_frame": P, "fusion_and_planning": {"p50": 4.0, "p95": 6.0}, "perception": P,
                   "fuse": {"p50": 1.5, "p95": 2.0}, "plan": NONE},
    "metrics": {"detection": {"car_ap": 0.8, "car_ap_3d": 0.7, "car_recall": 0.9, "car_gt": 42,
                              "ap_by_class": {"car": 0.8, "pedestrian": None},
                              "car_ap_by_range": {"0-30": 1.0, "30-50": 0.75, "50-100": None},
                              "car_ap_own_labels": 0.85,
                              "infra_heading_error": {"matched": 3, "mean_deg": 2.0, "median_deg": 1.5}},
                "tracking": {"amota": 0.7, "amotp": 0.3, "mota": 0.8, "motp": 0.2, "ids": 1, "convention": "nuScenes"},
                "mapping": {"iou_lane": 0.5, "iou_crosswalk": 0.4},
                "occupancy": {"iou_near": 0.6, "iou_far": 0.5},
                "planning": {"l2_m": {"2.5s": 0.5, "avg": 0.7}, "collision_rate": {"avg": 1.0},
                             "offroad_rate": {"avg": None}, "unavailable": "offroad_rate: no map"}},
    "not_counted": {"frames_without_infra": 2, "frames_not_processed": 0, "messages_rejected": 1,
                    "frames_without_ground_truth": 0},
    "skipped": {**NOTHING_SKIPPED, "vehicle": {"sensor_unreadable": 1, "calibration_unreadable": 0,
                                               "record_malformed": 0},
                "cooperative": {"pair_malformed": 0, "labels_unreadable": 2}},
}

INFRA = {
    "schema_version": SCHEMA_VERSION,
    "scene": "occluded-crossing:100", "sequence": "0001", "rsu_id": "rsu-0", "clock": "lockstep", "fusion": "late",
    "perception": {"backend": "emulated"}, "signed": True, "hz": 2.0, "budget_bps": None, "budget_burst": 2.0,
    "captures": 20, "messages_sent": 2, "ticks_sent": 2, "bytes_sent": 900,
    "bytes_by_channel": {"agents": 800, "header": 100}, "bps": 94.7, "budget_cut": {"agents": 0, "frames": 0},
    "lanes_refreshed": 0, "occupancy_precision": {"cut": 2}, "query_precision": {"cut": 2},
    "compute_ms": {"perceive": P, "infra_frame": P, "publish": {"p50": 0.2, "p95": 0.3}, "publish_cpu": NONE},
    "sent": [{"seq": 0, "t_i": 1000000, "bytes": 450, "wall_us": 17}, {"seq": 1, "t_i": 1500000, "bytes": 450,
                                                                     "wall_us": 500017}],
    "skipped": {**NOTHING_SKIPPED, "infrastructure": {"sensor_unreadable": 1, "calibration_unreadable": 0,
                                                      "record_malformed": 0}},
}


def with_change(document: dict, path: tuple, value=None, delete: bool = False) -> dict:
    """A copy of ``document`` with the field at ``path`` set to ``value``, or deleted."""
    out = copy.deepcopy(document)
    node = out
    for key in path[:-1]:
        node = node[key]
    if delete:
        del node[path[-1]]
    else:
        node[path[-1]] = value
    return out
