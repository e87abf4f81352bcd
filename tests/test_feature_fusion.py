"""Feature fusion: the backbone's BEV features on the wire (round trip, refusals, the budget), the
warp of a unit's map into the vehicle's grid and where it has cells as known answers, the fused
map (of the backend's fusion, told where the unit's map has cells and how old it is) the same
heads read, and both nodes refusing the mode without a BEV detector (at once where the backend is
named, once the data set is open where auto resolves to one without). Both nodes on the lidar backend
over Zenoh are in test_lidar_perception.py (they share its scene with clouds)."""
from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import dataclass, field, replace
from typing import ClassVar

import msgpack
import numpy as np
import pytest
import zstandard

from evaluation.pair import free_port
from infra_node.node import InfraConfig, run
from models.detections import Detections
from models.fusion import coverage_in_vehicle, warp_features_to_vehicle
from models.perception import BevFeatures, BevStages, PerceptionError, SensorFrame, has_bev_features
from protocol.budget import select
from protocol.codec import decode, decode_channels, encode
from protocol.messages import MAX_FEATURE_CHANNELS, BevFeatureChannel, HybridFrame, Reason, WireError
from protocol.process import Timeline
from protocol.transport import hybrid_key
from scenarios.dataset import BEV_GRIDS, INFRASTRUCTURE, VEHICLE
from scenarios.resolve import resolve_scene
from scenarios.geometry import BevGrid, yaw_transform
from vehicle_node.config import VehicleConfig
from vehicle_node.inbox import Arrival
from vehicle_node.intake import Intake
from vehicle_node.node import VehicleNode
from vehicle_node.pipeline import UnitView, VehiclePipeline

# the lidar backend's output grids (models.lidar.raster.RASTERS[side].output), written out here
UNIT_GRID = BevGrid(0.0, 102.4, -51.2, 51.2, 1.6)
OWN_GRID = BevGrid(-51.2, 51.2, -51.2, 51.2, 1.6)
SHAPE = (32, 64, 64)


def relu_features(seed: int = 0, shape=SHAPE) -> np.ndarray:
    """Backbone-like features: after a ReLU, about half exactly 0."""
    return np.maximum(np.random.default_rng(seed).standard_normal(shape), 0).astype(np.float32)


def feature_frame(features: np.ndarray, seq: int = 0) -> HybridFrame:
    return HybridFrame("rsu-0", seq, 1_000_000, np.eye(4), bev_features=BevFeatureChannel.of_features(features),
                       fusion="feature")


# --- the channel ------------------------------------------------------------------------------
def test_the_feature_map_round_trips_as_float16_in_a_zstd_frame():
    features = relu_features()
    encoded = encode(feature_frame(features))
    received, channel_bytes = decode(encoded.payload)
    assert received.fusion == "feature" and channel_bytes == encoded.channel_bytes
    np.testing.assert_array_equal(received.bev_features.features, features.astype(np.float16))
    np.testing.assert_allclose(received.bev_features.values("features"), features, rtol=1e-3)
    assert received.bev_features.values("features").dtype == np.float32
    # the zeros pack: well under the 2 bytes a value of raw float16
    assert channel_bytes["bev_features"] < 0.75 * features.size * 2


def test_a_map_beyond_float16_is_clipped_and_one_not_finite_refused():
    features = relu_features()
    features[0, 0, 0] = 1e6
    assert BevFeatureChannel.of_features(features).features[0, 0, 0] == np.finfo(np.float16).max
    features[0, 0, 0] = np.nan
    with pytest.raises(WireError) as error:
        BevFeatureChannel.of_features(features)
    assert error.value.reason is Reason.NON_FINITE


def _wire_array(array: np.ndarray, data: bytes | None = None) -> dict:
    return {"dtype": array.dtype.str, "shape": list(array.shape),
            "data": zstandard.ZstdCompressor().compress(array.tobytes()) if data is None else data}


SMALL = relu_features(shape=(4, 8, 8)).astype(np.float16)
MALFORMED = [
    pytest.param(Reason.DTYPE, _wire_array(SMALL.astype(np.float32)), id="float32"),
    pytest.param(Reason.SHAPE, _wire_array(SMALL[0]), id="two-dimensions"),
    pytest.param(Reason.LIMIT, _wire_array(np.zeros((MAX_FEATURE_CHANNELS + 1, 2, 2), np.float16)), id="channels"),
    pytest.param(Reason.MALFORMED, _wire_array(SMALL, SMALL.tobytes()), id="not-zstd"),
    pytest.param(Reason.SHAPE, _wire_array(SMALL, zstandard.ZstdCompressor().compress(bytes(2**24))), id="zstd-bomb"),
    pytest.param(Reason.NON_FINITE, _wire_array(np.full((4, 8, 8), np.inf, np.float16)), id="infinite"),
]


def _with_features(array: dict) -> bytes:
    """A feature frame's payload whose map is ``array`` (a wire array, whatever it holds)."""
    document = msgpack.unpackb(encode(feature_frame(relu_features(shape=(4, 8, 8)))).payload)
    document["bev_features"] = msgpack.packb({"features": array})
    return msgpack.packb(document)


@pytest.mark.parametrize("reason, array", MALFORMED)
def test_a_malformed_map_is_refused_by_reason_and_costs_only_its_channel(reason, array, capsys):
    payload = _with_features(array)
    with pytest.raises(WireError) as error:
        decode(payload)
    assert error.value.reason is reason and "bev_features.features" in error.value.detail
    decoded = decode_channels(payload)
    assert decoded.refused_channels["bev_features"].reason is reason
    assert decoded.message.bev_features is None and decoded.message.fusion == "feature"
    # the vehicle: counted, the frame held without its map, nothing fused from it
    intake = _intake()
    intake.take_in(Arrival(hybrid_key("s", "rsu-0"), payload, None, 0), 1_000_000)
    assert intake.wire.channels_rejected == {"bev_features": {reason.value: 1}}
    assert len(intake.held) == 1 and intake.held[0].frame.bev_features is None
    own = StagedBackend()
    pipeline = VehiclePipeline("feature", None, 0, own, union_perception=StagedBackend())
    scene = pipeline.fuse(_sensor(), [UnitView(intake.held[0].frame, np.eye(4))])
    assert len(scene.detections) == 1 and not scene.from_infra.any()   # the vehicle's own only
    assert "refusing the bev_features channel" in capsys.readouterr().err


def _intake() -> Intake:
    fuser = VehiclePipeline("feature", None, 0, StagedBackend(), union_perception=StagedBackend()).fuser
    return Intake(VehicleConfig(scene="s", fusion="feature"), Timeline("lockstep", t0_us=0, epoch_wall_us=0),
                  fuser=fuser)


def test_a_map_of_another_shape_than_the_vehicle_s_detector_reads_is_refused_counted(capsys):
    intake = _intake()
    for seq, shape in enumerate([(16, 64, 64), (32, 32, 32), (16, 64, 64), SHAPE]):
        payload = encode(feature_frame(relu_features(seq, shape), seq)).payload
        intake.take_in(Arrival(hybrid_key("s", "rsu-0"), payload, None, 0), 1_000_000)
    assert intake.wire.rejected == {"bev_features_shape": 3}
    assert [h.frame.bev_features.features.shape for h in intake.held] == [SHAPE]
    assert capsys.readouterr().err.count("sends BEV features of shape") == 1   # once, the rest counted
    assert intake.wire.bytes_by_channel["bev_features"] == intake.held[0].channel_bytes["bev_features"] > 0


def test_the_budget_sends_the_map_whole_or_not_at_all():
    frame = feature_frame(relu_features())
    size = encode(frame).total
    whole = select(frame, budget_bytes=size)
    assert whole.frame.bev_features is frame.bev_features and whole.cut["bev_features"] == 0
    cut = select(frame, budget_bytes=size - 1)
    assert cut.frame.bev_features is None and cut.cut["bev_features"] == 1
    assert cut.encoded.channel_bytes["bev_features"] == 0 and cut.encoded.total < 1000   # the header alone


# --- the warp and the fusion ------------------------------------------------------------------
def test_a_units_feature_lands_at_its_cell_in_the_vehicle_grid():
    """Unit cell (row 40, col 5) is at x 8.8, y 13.6 m in the unit's frame. Turned a quarter left
    and moved by (-16, -32) m: x -13.6 - 16 = -29.6, y 8.8 - 32 = -23.2, the centre of vehicle
    cell (row 17, col 13), and every channel goes with it."""
    features = np.zeros(SHAPE, np.float32)
    features[:, 40, 5] = np.arange(1, 33)
    T_inf_veh = yaw_transform(-16.0, -32.0, 1.5, np.pi / 2)
    warped = warp_features_to_vehicle(features, T_inf_veh, UNIT_GRID, OWN_GRID)
    assert warped.shape == SHAPE and warped.dtype == np.float32
    np.testing.assert_allclose(warped[:, 17, 13], np.arange(1, 33), atol=1e-4)
    warped[:, 17, 13] = 0.0
    np.testing.assert_allclose(warped, 0.0, atol=1e-4)   # bilinear at a cell centre: nothing spills


def test_a_warp_at_any_yaw_moves_a_blob_through_the_pose_chain():
    features = np.zeros((1, 64, 64), np.float32)
    features[0, 30:33, 20:23] = 1.0   # centred on unit cell (31, 21): x 34.4, y -0.8
    yaw = np.deg2rad(37.0)
    T_inf_veh = yaw_transform(-20.0, 5.0, 0.0, yaw)
    warped = warp_features_to_vehicle(features, T_inf_veh, UNIT_GRID, OWN_GRID)[0]
    expected = T_inf_veh[:2, :2] @ [34.4, -0.8] + T_inf_veh[:2, 3]
    centres = OWN_GRID.cell_centres()   # (rows, cols, 2) metres
    centroid = (centres * warped[..., None]).sum(axis=(0, 1)) / warped.sum()
    np.testing.assert_allclose(centroid, expected, atol=0.2)
    assert warped.sum() == pytest.approx(9.0, rel=0.05)   # an area-preserving move


def test_the_units_cells_on_the_ego_and_outside_its_grid_are_zero():
    features = np.ones((2, 64, 64), np.float32)
    warped = warp_features_to_vehicle(features, yaw_transform(0.0, 0.0, 0.0, 0.0), UNIT_GRID, OWN_GRID)
    assert (warped[:, :, :32] == 0).all()          # x < 0: behind the pole, outside its grid
    assert (warped[:, 31:33, 32:34] == 0).all()    # the ego's cells: x 0.8 and 2.4, y -0.8 and 0.8
    warped[:, 31:33, 32:34] = 1.0
    np.testing.assert_allclose(warped[:, :, 32:], 1.0, atol=1e-5)


def test_a_units_coverage_is_its_sent_cells_warped_off_the_ego():
    sent = np.zeros(SHAPE[1:], np.float32)
    sent[40, 5] = 1.0   # x 8.8, y 13.6 m in the unit's frame: vehicle cell (row 17, col 13) as above
    T_inf_veh = yaw_transform(-16.0, -32.0, 1.5, np.pi / 2)
    coverage = coverage_in_vehicle(sent, T_inf_veh, UNIT_GRID, OWN_GRID)
    assert coverage[17, 13] == pytest.approx(1.0) and coverage.sum() == pytest.approx(1.0, abs=1e-4)
    whole = coverage_in_vehicle(np.ones_like(sent), yaw_transform(0.0, 0.0, 0.0, 0.0), UNIT_GRID, OWN_GRID)
    assert (whole[:, :32] == 0).all() and (whole[31:33, 32:34] == 0).all()   # behind the pole; the ego
    assert whole[:, 32:].sum() == pytest.approx(64 * 32 - 4, abs=1e-3)


@dataclass
class StagedBackend:
    """A backend with BEV stages: features of its own, one car wherever its heat is, and a fusion
    that keeps what it was given (``fused``) and takes the larger of the two maps."""

    reads_points: ClassVar[bool] = True
    weights_stack: ClassVar[str] = "emulated"
    feature_channels: ClassVar[int] = SHAPE[0]
    own: np.ndarray = field(default_factory=lambda: relu_features(1))
    seen: list = field(default_factory=list)
    fused: list = field(default_factory=list)   # (warped, coverage, T_inf_veh, age_s) per fuse_features

    def read(self, frame: SensorFrame) -> SensorFrame:
        return frame

    def perceive(self, frame: SensorFrame) -> Detections:
        return self.detect(frame, self.features(frame))

    def features(self, frame: SensorFrame) -> BevFeatures:
        return BevFeatures(self.own, -1.9)

    def detect(self, frame: SensorFrame, features: BevFeatures) -> Detections:
        self.seen.append(features)
        x = 20.0 if features.features is self.own else -30.0
        return Detections(np.array([[x, 0.0, -0.9, 4.5, 1.8, 1.6, 0.0]]), np.zeros((1, 2)), np.array([0.9]),
                          np.array([0]), np.array([7]), features.features[:, 32, 32][None])

    def obstacles(self, frame: SensorFrame) -> np.ndarray:
        return np.zeros((0, 7))

    def feature_grid(self, side: str) -> BevGrid:
        return {INFRASTRUCTURE: UNIT_GRID, VEHICLE: OWN_GRID}[side]

    def fuse_features(self, own: BevFeatures, warped: np.ndarray, coverage: np.ndarray, T_inf_veh: np.ndarray,
                      age_s: float) -> BevFeatures:
        self.fused.append((warped, coverage, T_inf_veh, age_s))
        return BevFeatures(np.maximum(own.features, warped), own.ground_z)

    def confidence(self, features: BevFeatures) -> np.ndarray:
        return np.zeros(features.features.shape[1:], np.float32)

    def occupancy(self, features: BevFeatures, grid: BevGrid) -> np.ndarray:
        return np.zeros(grid.shape, np.float32)   # its stack's occupancy heads make P0 themselves

    def p0(self, frame: SensorFrame) -> np.ndarray:
        return self.occupancy(self.features(frame), BEV_GRIDS[frame.side])

    def summary(self) -> dict:
        return {"backend": "staged"}


def _sensor() -> SensorFrame:
    return SensorFrame(VEHICLE, "000001", np.eye(4), 1_000_000, points=np.zeros((0, 4), np.float32))


def test_the_vehicle_decodes_its_features_fused_with_each_units_warped_map():
    own, union = StagedBackend(), StagedBackend()
    assert isinstance(own, BevStages)
    T_inf_veh = yaw_transform(-16.0, -32.0, 1.5, np.pi / 2)
    frames = [replace(feature_frame(relu_features(seed), seq), t_i=t_i)
              for seq, (seed, t_i) in enumerate(((2, 800_000), (3, 700_000)))]
    pipeline = VehiclePipeline("feature", None, 0, own, union_perception=union)
    scene = pipeline.fuse(_sensor(), [UnitView(frame, T_inf_veh) for frame in frames])
    assert len(own.seen) == 1 and len(union.seen) == 1   # the own detector once, the second on the fused map
    expected = own.own
    whole = coverage_in_vehicle(np.ones(UNIT_GRID.shape, np.float32), T_inf_veh, UNIT_GRID, OWN_GRID)
    # the perception's fusion, once per unit, told the unit's whole grid as its cells and each map's age
    assert [age for *_, age in own.fused] == pytest.approx([0.2, 0.3]) and not union.fused
    for frame, (warped, coverage, T, _) in zip(frames, own.fused):
        np.testing.assert_array_equal(warped, warp_features_to_vehicle(frame.bev_features.values("features"),
                                                                       T_inf_veh, UNIT_GRID, OWN_GRID))
        np.testing.assert_array_equal(coverage, whole)
        np.testing.assert_array_equal(T, T_inf_veh)
        expected = np.maximum(expected, warped)
    np.testing.assert_array_equal(union.seen[0].features, expected)
    assert union.seen[0].ground_z == -1.9            # the vehicle's ground
    assert (expected >= own.own).all() and (expected > own.own).any()
    # a fused object the vehicle does not track shows the union's track, apart from the vehicle's; the features
    # at its peak stay
    assert scene.detections.track_ids.tolist() == [1_000_007] and scene.from_infra.tolist() == [True]
    np.testing.assert_array_equal(scene.detections.features, expected[:, 32, 32][None])


# --- refused at start without a BEV detector --------------------------------------------------
def test_both_nodes_refuse_feature_fusion_without_a_bev_detector():
    assert has_bev_features("lidar") and not has_bev_features("emulated")
    with pytest.raises(PerceptionError, match="--fusion feature .* needs a perception backend with a BEV detector"):
        run(InfraConfig(scene="occluded-crossing", fusion="feature", perception="emulated"))
    with pytest.raises(PerceptionError, match="'results:out' has none"):
        VehicleNode(VehicleConfig(scene="occluded-crossing", fusion="feature", perception="results:out"))


def test_both_nodes_refuse_feature_fusion_where_auto_resolves_to_a_backend_without_a_bev_detector(tmp_path):
    """A root without its clouds (copied without them: another test may have generated the scene
    with them): auto is emulated on both sides."""
    scene, endpoint = str(tmp_path / "root"), f"tcp/127.0.0.1:{free_port()}"
    shutil.copytree(resolve_scene("occluded-crossing@6s").root, scene, ignore=shutil.ignore_patterns("*.pcd"))
    commands = [[sys.executable, "-m", "infra_node.cli", "--scene", scene, "--fusion", "feature", "--listen", endpoint],
                [sys.executable, "-m", "vehicle_node.cli", "--scene", scene, "--fusion", "feature", "--wait-infra", "0",
                 "--connect", endpoint]]
    nodes = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for c in commands]
    for node, side in zip(nodes, (INFRASTRUCTURE, VEHICLE)):
        out, _ = node.communicate(timeout=60)
        assert node.returncode == 2, out
        assert f"--perception auto: emulated for the {side} side (its frames have no point clouds)" in out
        assert "needs a perception backend with a BEV detector (lidar), and --perception 'emulated' has none" in out
        assert "Traceback" not in out
