"""Trust in a unit's frame by its age (``models.fusion_modes.trust``) as known answers: the
measured share of rows still detecting their object over the share at the trained age, the fused scene moved
towards the vehicle's own by it, and through the pipeline a stale unit's car first scored less,
then left out, unless ``--no-age-trust``."""
from __future__ import annotations

import json

import numpy as np
import pytest

from models.detections import Detections
from models.fusion_modes.late import box_channel
from models.fusion_modes.trust import WHOLE, AgeTrust, Trust, guarded, most
from models.learned.weights import WeightsError, weights_dir
from protocol.messages import HybridFrame
from scenarios.geometry import wrap_angle
from test_baseline_sync import T_INF_WORLD, moving_car, sensor_at, unit_view
from test_early_points import CloudReader, car
from vehicle_node.pipeline import VehiclePipeline


def test_the_trusts_are_the_measured_share_and_the_inverse_variance_weight_against_the_trained_age_s():
    trust = AgeTrust(age_s=(0.1, 0.5, 1.0, 2.0), detected=(1.0, 0.9, 0.45, 0.09), centre_p95_m=(1.0, 2.0, 3.0, 7.0),
                     reference_detected=0.9, reference_error_m=2.0, fresh_error_m=1.0)
    assert trust(0.0) == trust(0.3) == trust(0.5) == WHOLE
    assert (trust(1.0).rows, trust(1.0).pairs) == pytest.approx((0.5, 0.5))    # (1 + 4) / (1 + 9)
    assert trust(1.5).rows == pytest.approx(0.3)                          # between the measured ages, linearly
    assert trust(1.5).pairs == pytest.approx(5 / 26)                      # of the error 5 m there
    assert (trust(2.0).rows, trust(2.0).pairs) == pytest.approx((0.1, 0.1))
    assert trust(2.5).rows == pytest.approx(0.05)       # past the oldest measured: to 0 over FADE_S
    assert trust(3.0) == trust(10.0) == Trust(0.0, 0.0)
    # a share measured higher (an error lower) at an older age, noise, does not trust the older frame more
    noisy = AgeTrust(age_s=(0.1, 0.5, 1.0, 2.0), detected=(1.0, 0.8, 0.4, 0.6), centre_p95_m=(1.0, 2.0, 3.0, 2.5),
                     reference_detected=0.8, reference_error_m=2.0, fresh_error_m=1.0)
    assert noisy(2.0) == noisy(1.5) and (noisy(2.0).rows, noisy(2.0).pairs) == pytest.approx((0.5, 0.5))
    with pytest.raises(ValueError, match="must rise"):
        AgeTrust((1.0, 0.5), (1.0, 0.5), (1.0, 2.0), 1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="must be positive"):
        AgeTrust((0.1, 1.0), (1.0, 0.5), (1.0, 2.0), 0.0, 1.0, 1.0)
    assert most([Trust(0.2, 0.9), Trust(0.5, 0.1)]) == Trust(0.5, 0.9) and most([]) == WHOLE


def test_the_shipped_stacks_trust_a_frame_synchronised_longer_than_one_as_captured_and_a_pair_less_than_a_row():
    for stack in ("emulated", "lidar"):
        weights = weights_dir(stack)
        flow, captured = (AgeTrust.measured(weights, "query flow", flow) for flow in (True, False))
        assert flow(0.5) == AgeTrust.measured(weights, None)(0.5) == WHOLE, stack
        for kind in ("rows", "pairs"):
            at = {age: getattr(flow(age), kind) for age in (0.8, 1.5, 3.0)}
            assert 0.0 <= at[3.0] <= at[1.5] <= at[0.8] < 1.0, (stack, kind)
            assert getattr(captured(0.8), kind) < at[0.8], (stack, kind)   # against the flow's reference
        assert flow(1.5).pairs < flow(1.5).rows, stack


def test_weights_without_the_measurement_are_refused_naming_it(tmp_path):
    (tmp_path / "training.json").write_text('{"groups": {}}')
    with pytest.raises(WeightsError, match="no flow measured by age"):
        AgeTrust.measured(tmp_path, "velocity")
    by_age = {"age_s": [0.6, 1.0], "detected": {"interim_velocity": [0.5, 0.4]},
              "centre_p95_m": {"interim_velocity": [2.0, 3.0]}}
    (tmp_path / "training.json").write_text(json.dumps({"groups": {"queries": {"evaluation": {"flow": {
        "by_age": by_age}}}}}))
    with pytest.raises(WeightsError, match="do not span 0.5 s"):
        AgeTrust.measured(tmp_path, "velocity")


def _dets(rows) -> Detections:
    rows = np.asarray(rows, np.float64)   # x, y, yaw, vx, score per row
    boxes = np.column_stack([rows[:, 0], rows[:, 1], np.zeros(len(rows)), np.full(len(rows), 4.5),
                             np.full(len(rows), 1.8), np.full(len(rows), 1.6), rows[:, 2]])
    return Detections(boxes, np.column_stack([rows[:, 3], np.zeros(len(rows))]), rows[:, 4],
                      np.zeros(len(rows), np.int64), np.arange(len(rows)))


def test_guarding_moves_the_fused_scene_towards_the_vehicle_s_own_by_the_trust():
    own = _dets([[10.0, 0.0, 3.1, 2.0, 0.6]])
    fused = _dets([[11.0, 0.0, -3.1, 4.0, 0.8], [30.0, 5.0, 0.0, 0.0, 0.5]])   # a pair, a unit's car
    from_infra = np.array([False, True])
    own_map, fused_map = np.zeros((2, 2), np.float32), np.full((2, 2), 0.8, np.float32)
    same, same_map = guarded(fused, from_infra, fused_map, own, own_map, WHOLE)
    assert same is fused and same_map is fused_map
    half, half_map = guarded(fused, from_infra, fused_map, own, own_map, Trust(0.5, 0.5))
    assert half.boxes[0, 0] == pytest.approx(10.5)
    assert abs(wrap_angle(half.boxes[0, 6] - np.pi)) < 1e-9   # half way across ±pi, not through 0
    np.testing.assert_allclose(half.velocities[0], [3.0, 0.0])
    np.testing.assert_allclose(half.scores, [0.7, 0.25])
    np.testing.assert_allclose(half_map, 0.4)
    quarter, quarter_map = guarded(fused, from_infra, fused_map, own, own_map, Trust(0.5, 0.25))
    assert quarter.boxes[0, 0] == pytest.approx(10.25)                  # the pair by trust.pairs
    np.testing.assert_allclose(quarter.scores, [0.7, 0.25])             # the scores by trust.rows
    np.testing.assert_allclose(quarter_map, 0.4)
    alone, alone_map = guarded(fused, from_infra, fused_map, own, own_map, Trust(0.0, 0.0))
    np.testing.assert_allclose(alone.boxes[0], own.boxes[0])
    np.testing.assert_allclose(alone.scores, [0.6, 0.0])
    np.testing.assert_allclose(alone_map, own_map)


@pytest.mark.parametrize("trust", [True, False])
def test_a_stale_units_car_is_scored_less_then_left_out(trust):
    """Late fusion of a parked car only the unit sees (score 0.9, 0.8 of it as a unit's): whole
    at 0.4 s, scored by the trust at 1.2 s, left out at 5 s; under --no-age-trust whole at every age."""
    measured = AgeTrust.measured(weights_dir(CloudReader.weights_stack), "velocity")
    assert measured(0.4) == WHOLE
    own = car(24.0, -5.0, 7)
    scores = {}
    for age_us in (400_000, 1_200_000, 5_000_000):
        sent = HybridFrame("rsu-0", 0, 10_000_000 - age_us, T_INF_WORLD,
                           **box_channel(moving_car(40.0, 5.0, 0.0, 3)), fusion="late")
        pipeline = VehiclePipeline("late", None, 0, CloudReader(found=own), age_trust=trust)
        sensor = sensor_at(10_000_000, 10.0)
        scene = pipeline.fuse(sensor, [unit_view(sent, sensor)])
        assert scene.detections.track_ids[0] == 7 and scene.detections.scores[0] == own.scores[0]
        assert scene.unit_trust == {"rsu-0": measured(age_us / 1e6) if trust else WHOLE}
        scores[age_us] = scene.detections.scores[1:].tolist()
    assert scores[400_000] == pytest.approx([0.72])
    if trust:
        assert 0.1 < measured(1.2).rows < 1.0
        assert scores[1_200_000] == pytest.approx([0.72 * measured(1.2).rows])
        assert measured(5.0) == Trust(0.0, 0.0) and scores[5_000_000] == []
    else:
        assert scores[1_200_000] == scores[5_000_000] == pytest.approx([0.72])
