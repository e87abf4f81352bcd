"""Where2comm: the unit's confident BEV cells on the wire (round trip, what is refused, the
budget keeping the most confident), what its sender picks as a known answer, and the vehicle
fusing them as feature fusion fuses the whole map, its fusion told which cells were sent: exactly
feature fusion at threshold 0. Both nodes on the
lidar backend over Zenoh are in test_lidar_perception.py, with every mode that sends."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from models.fusion import coverage_in_vehicle
from models.fusion_modes import UnitSide
from models.fusion_modes.where2comm import CellSender
from protocol.budget import select
from protocol.codec import decode, encode
from protocol.messages import BevCellChannel, HybridFrame, Reason, WireError
from protocol.process import Timeline
from protocol.transport import hybrid_key
from scenarios.geometry import yaw_transform
from test_feature_fusion import OWN_GRID, SHAPE, UNIT_GRID, StagedBackend, _sensor, feature_frame, relu_features
from vehicle_node.config import VehicleConfig
from vehicle_node.inbox import Arrival
from vehicle_node.intake import Intake
from vehicle_node.pipeline import UnitView, VehiclePipeline

T_INF_VEH = yaw_transform(-16.0, -32.0, 1.5, np.pi / 2)


@dataclass
class ConfidentBackend(StagedBackend):
    """The staged backend with a confidence map of its own."""

    confident: np.ndarray = None

    def confidence(self, features) -> np.ndarray:
        return self.confident


def cell_frame(features: np.ndarray, confidence: np.ndarray, threshold: float, seq: int = 0) -> HybridFrame:
    """What a unit with ``features`` and ``confidence`` sends at ``threshold``."""
    perception = ConfidentBackend(own=features, confident=confidence)
    side = UnitSide(dataset=None, sequence=None, seed=0, perception=perception, feature_channels=0,
                    cell_threshold=threshold)
    sender = CellSender(side)
    kept = sender.keep(_sensor(), None)
    return HybridFrame("rsu-0", seq, 1_000_000, np.eye(4), **sender.channels(None, kept, np.eye(4)),
                       fusion="where2comm")


def test_the_sender_sends_the_cells_at_or_over_the_threshold_most_confident_first():
    features = relu_features(2)
    confidence = np.zeros(SHAPE[1:], np.float32)
    confidence[3, 4], confidence[40, 5], confidence[63, 63], confidence[10, 10] = 0.5, 0.9, 0.3, 0.29
    sent = cell_frame(features, confidence, 0.3).bev_cells
    assert sent.cells.tolist() == [40 * 64 + 5, 3 * 64 + 4, 63 * 64 + 63]
    np.testing.assert_array_equal(sent.scores, np.float32([0.9, 0.5, 0.3]))
    np.testing.assert_array_equal(sent.features, features[:, [40, 3, 63], [5, 4, 63]].T.astype(np.float16))
    assert not cell_frame(features, confidence, 0.95).channels()   # nothing confident enough: nothing sent


def test_the_cells_round_trip_and_a_budget_keeps_the_most_confident():
    rng = np.random.default_rng(0)
    confidence = rng.uniform(0, 1, SHAPE[1:]).astype(np.float32)
    frame = cell_frame(relu_features(3), confidence, 0.8)
    received, _ = decode(encode(frame).payload)
    np.testing.assert_array_equal(received.bev_cells.cells, frame.bev_cells.cells)
    np.testing.assert_array_equal(received.bev_cells.features, frame.bev_cells.features)
    half = select(frame, budget_bytes=encode(frame).total // 2)
    kept = half.frame.bev_cells
    assert 0 < kept.rows < frame.bev_cells.rows and half.cut["bev_cells"] == frame.bev_cells.rows - kept.rows
    np.testing.assert_array_equal(kept.cells, frame.bev_cells.cells[:kept.rows])   # the most confident


@pytest.mark.parametrize("cells, scores, reason", [
    ([5, 5], [0.5, 0.4], Reason.LIMIT),          # a cell twice
    ([-1, 5], [0.5, 0.4], Reason.LIMIT),         # no cell
    ([4, 5], [1.5, 0.4], Reason.PROBABILITY),    # a confidence over 1
])
def test_a_malformed_cell_channel_is_refused_by_reason(cells, scores, reason):
    with pytest.raises(WireError) as error:
        BevCellChannel.of_cells(np.array(cells), np.array(scores), np.ones((2, 4)))
    assert error.value.reason is reason


def test_at_threshold_zero_the_vehicle_fuses_exactly_what_feature_fusion_fuses():
    features = relu_features(2)
    fused = {}
    for mode, frame in (("feature", feature_frame(features)),
                        ("where2comm", cell_frame(features, np.zeros(SHAPE[1:], np.float32), 0.0))):
        union = StagedBackend()
        scene = VehiclePipeline(mode, None, 0, StagedBackend(), union_perception=union).fuse(
            _sensor(), [UnitView(frame, T_INF_VEH)])
        fused[mode] = (union.seen[0].features, scene.detections)
    np.testing.assert_array_equal(fused["where2comm"][0], fused["feature"][0])
    np.testing.assert_array_equal(fused["where2comm"][1].boxes, fused["feature"][1].boxes)


def test_over_a_threshold_the_fusion_is_told_only_the_sent_cells_hold_the_units_map():
    """The unsent cells are 0 in the warped map, as a feature map masked to the sent cells; the
    fusion's coverage is the sent cells' (feature fusion's the unit's whole grid)."""
    features = relu_features(2)
    confidence = np.zeros(SHAPE[1:], np.float32)
    confidence[40:44, 5:9] = 0.7
    masked = np.where(confidence >= 0.5, features, 0.0).astype(np.float32)
    fused = {}
    for mode, frame in (("feature", feature_frame(masked)), ("where2comm", cell_frame(features, confidence, 0.5))):
        own = StagedBackend()
        VehiclePipeline(mode, None, 0, own, union_perception=StagedBackend()).fuse(_sensor(),
                                                                                  [UnitView(frame, T_INF_VEH)])
        [fused[mode]] = own.fused
    np.testing.assert_array_equal(fused["where2comm"][0], fused["feature"][0])
    sent = (confidence >= 0.5).astype(np.float32)
    np.testing.assert_array_equal(fused["where2comm"][1], coverage_in_vehicle(sent, T_INF_VEH, UNIT_GRID, OWN_GRID))
    np.testing.assert_array_equal(fused["feature"][1], coverage_in_vehicle(np.ones_like(sent), T_INF_VEH, UNIT_GRID,
                                                                           OWN_GRID))
    assert 0 < fused["where2comm"][1].sum() < 0.01 * fused["feature"][1].sum()


def test_cells_of_another_grid_or_channels_are_refused_counted(capsys):
    fuser = VehiclePipeline("where2comm", None, 0, StagedBackend(), union_perception=StagedBackend()).fuser
    intake = Intake(VehicleConfig(scene="s", fusion="where2comm"), Timeline("lockstep", t0_us=0, epoch_wall_us=0),
                    fuser=fuser)
    beyond = BevCellChannel.of_cells(np.array([64 * 64]), np.array([0.9]), np.ones((1, SHAPE[0])))
    fewer = BevCellChannel.of_cells(np.array([7]), np.array([0.9]), np.ones((1, 16)))
    good = BevCellChannel.of_cells(np.array([7]), np.array([0.9]), np.ones((1, SHAPE[0])))
    for seq, cells in enumerate((beyond, fewer, good)):
        frame = HybridFrame("rsu-0", seq, 1_000_000, np.eye(4), bev_cells=cells, fusion="where2comm")
        intake.take_in(Arrival(hybrid_key("s", "rsu-0"), encode(frame).payload, None, 0), 1_000_000)
    assert intake.wire.rejected == {"bev_cells_shape": 2} and len(intake.held) == 1
    assert capsys.readouterr().err.count("sends BEV cells of") == 1   # once, the rest counted
