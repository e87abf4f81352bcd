"""Perception backends across the wire: both nodes as OS processes, perceiving with ``results``."""
from __future__ import annotations

import pytest

from evaluation.pair import run_pair
from models.perceive import perceive_scene
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.resolve import resolve_scene

SCENE = "occluded-crossing@6s"  # the scene most tests run on (its first seconds): generated once per session


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("perception-runs")
    resolve_scene(SCENE)
    for side in (VEHICLE, INFRASTRUCTURE):
        perceive_scene(SCENE, side, "emulated", 0, out / "tracked" / side)
        perceive_scene(SCENE, side, "emulated", 0, out / "bare" / side, tracks=False)
    both = lambda tag: ["--perception", f"results:{out / tag}/{{side}}"]  # noqa: E731
    emulated = ["--perception", "emulated"]   # what the files were written with, whatever auto would pick
    return {"emulated": run_pair(SCENE, out, infra_args=emulated, vehicle_args=emulated, tag="emulated"),
            "tracked": run_pair(SCENE, out, infra_args=both("tracked"), vehicle_args=both("tracked"), tag="tracked"),
            "bare": run_pair(SCENE, out, infra_args=both("bare"), vehicle_args=both("bare"), tag="bare")}


def test_the_reports_name_the_backend_that_ran(runs):
    for report in (runs["emulated"].vehicle, runs["emulated"].infra):  # every label has a track id here
        seen = report.perception
        assert seen["backend"] == "emulated" and seen["ids_from_labels"] > 0 and seen["ids_from_tracker"] == 0
    for report in (runs["tracked"].vehicle, runs["tracked"].infra):
        seen = report.perception
        assert seen["backend"] == "results" and seen["frames_missing"] == seen["frames_malformed"] == 0
        assert seen["ids_from_file"] == seen["detections"] > 0 and seen["ids_from_tracker"] == 0


def test_emulated_detections_read_back_by_results_give_the_same_metrics(runs):
    emulated, tracked = runs["emulated"].vehicle, runs["tracked"].vehicle
    assert emulated.frames.with_infra > 0
    assert tracked.metrics == emulated.metrics
    assert tracked.wire.bytes_received == emulated.wire.bytes_received


def test_without_track_ids_the_tracker_gives_ids_and_its_tracking_is_scored(runs):
    bare = runs["bare"].vehicle
    seen = bare.perception
    assert seen["ids_from_file"] == 0 and seen["ids_from_tracker"] == seen["detections"] > 0
    emulated = runs["emulated"].vehicle.metrics
    # the same boxes and scores (cars detected as well), the tracker's own ids and velocities
    assert bare.metrics.detection.car_gt == emulated.detection.car_gt
    assert bare.metrics.tracking.amota > 0.9 * emulated.tracking.amota
