"""How univ2x and late fusion rank what only a unit saw, through the vehicle's pipeline: a car
only the unit sees joins at ``INFRA_ONLY_SCORE_FACTOR`` of the score the unit gave it, below the
vehicle's own detection of the same score; the one both see keeps the vehicle's score."""
from __future__ import annotations

import numpy as np
import pytest

from models.fusion import INFRA_ONLY_SCORE_FACTOR
from models.fusion_modes.late import box_channel
from models.learned.queries import QueryModules
from models.learned.weights import weights_dir
from protocol.messages import AgentChannel, HybridFrame
from test_baseline_sync import T_INF_WORLD, sensor_at, unit_view
from test_early_points import CloudReader
from test_placement import cars
from vehicle_node.pipeline import VehiclePipeline


def agents_channel(detections) -> dict:
    """The unit's detections as univ2x's agent queries, standing still (no flow)."""
    queries, refs = QueryModules.load(weights_dir(CloudReader.weights_stack)).encode_agents(detections)
    return {"agents": AgentChannel(queries, refs, detections.track_ids.astype(np.int32),
                                   detections.scores.astype(np.float32), detections.classes.astype(np.uint8),
                                   flow=np.zeros_like(queries))}


@pytest.mark.parametrize("fusion", ["late", "univ2x"])
def test_a_car_only_the_unit_sees_ranks_below_the_vehicle_s_own_of_the_same_score(fusion):
    sensor = sensor_at(1_000_000, 10.0)   # the vehicle at world x 10; the unit at the world's origin
    own = cars([[15.0, -3.0]])                               # world (25, -3), both see it
    seen = cars([[25.0, -3.0], [40.0, 5.0]], first_id=50)    # world (40, 5): the unit's alone
    channels = box_channel(seen) if fusion == "late" else agents_channel(seen)
    sent = HybridFrame("rsu-0", 0, sensor.t_us, T_INF_WORLD, **channels, fusion=fusion)
    scene = VehiclePipeline(fusion, None, 0, CloudReader(found=own)).fuse(sensor, [unit_view(sent, sensor)])
    assert scene.from_infra.tolist() == [False, True]
    np.testing.assert_allclose(scene.detections.boxes[:, :2], [[15.0, -3.0], [30.0, 5.0]], atol=0.3)
    both, unit_only = scene.detections.scores
    assert both == pytest.approx(0.9, abs=0.02)   # the larger of the two, each 0.9
    assert unit_only == pytest.approx(INFRA_ONLY_SCORE_FACTOR * 0.9, abs=0.02)
