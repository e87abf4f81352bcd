"""The fusion modes' seam: every registered mode is whole, and a mode that is only a module and its
registry entry is sent, refused or taken in, and fused, with nothing else of the project told of it."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import pytest

from evaluation.bench import fusion_points
from infra_node.producer import Capture, HybridProducer
from models.detections import Detections
from models.fusion import spatial_sync
from models.fusion_modes import MODES, Fused, Fuser, FusionMode, Sender, Stopwatch, UnitView
from models.fusion_modes import late
from models.perception import SensorFrame
from protocol.codec import encode
from protocol.messages import CHANNEL_TYPES, Channel, HybridFrame
from protocol.process import Timeline
from protocol.transport import hybrid_key
from scenarios.dataset import INFRASTRUCTURE
from vehicle_node.config import VehicleConfig
from vehicle_node.inbox import Arrival
from vehicle_node.intake import Intake
from vehicle_node.pipeline import VehiclePipeline

from test_early_points import CloudReader, car


@pytest.mark.parametrize("name", MODES)
def test_every_mode_is_whole(name):
    mode = MODES[name]
    assert mode.name == name and mode.summary
    assert set(mode.channels) <= set(CHANNEL_TYPES) and len(set(mode.channels)) == len(mode.channels)
    assert bool(mode.channels) == mode.sends == (mode.SENDER is not None)
    assert issubclass(mode.FUSER, Fuser)


def test_the_bench_has_a_point_for_every_mode_its_backend_runs():
    assert [p.label for p in fusion_points("lidar")] == list(MODES)
    assert [p.label for p in fusion_points("emulated")] == [n for n, m in MODES.items() if not m.needs_bev_features]


class NearBoxes(Sender):
    """The toy mode's unit: only its boxes within 20 m of its sensor."""

    def channels(self, detections: Detections, kept: object, T_inf_world: np.ndarray) -> dict[str, Channel]:
        near = detections.subset(np.hypot(*detections.boxes[:, :2].T) <= 20.0)
        return late.box_channel(near)


class UnitBoxesOnly(Fuser):
    """The toy mode's vehicle: the unit's boxes instead of its own, as a plain check of what arrived."""

    def __init__(self, side):
        super().__init__(side)
        self.seen: list[HybridFrame] = []

    def fuse(self, sensor: SensorFrame, alone: Fused, units: Sequence[UnitView], clock: Stopwatch) -> Fused:
        self.seen.extend(unit.frame for unit in units)
        boxes = [spatial_sync(late.sent_boxes(u.frame), u.T_inf_veh) for u in units]
        return replace(alone, detections=Detections.concatenate(boxes)) if boxes else alone


class NearFusion(FusionMode):
    name = "near"
    summary = "the unit's boxes near its pole (a test's mode)"
    channels = ("boxes",)
    SENDER = NearBoxes
    FUSER = UnitBoxesOnly


def test_a_mode_that_is_its_module_and_a_registry_entry_goes_end_to_end(make_root, monkeypatch):
    """Plugged in by its registry entry alone: the unit's producer builds its frames, the vehicle's
    intake takes them in (and refuses another mode's), its pipeline runs its fuser."""
    monkeypatch.setitem(MODES, "near", NearFusion())
    root = make_root()
    dataset = root.dataset()
    frame = dataset.sequence_frames(INFRASTRUCTURE, root.sequence)[0]
    seen_by_unit = Detections.concatenate([car(10.0, 0.0, 1), car(40.0, 0.0, 2)])
    producer = HybridProducer(dataset, root.sequence, "rsu-0", 0, CloudReader(), fusion="near")
    sent = producer.frame(0, frame, Capture(seen_by_unit, np.eye(4)))
    assert sent.fusion == "near" and sent.boxes.track_ids.tolist() == [1]

    fusing = VehiclePipeline("near", None, 0, CloudReader())
    intake = Intake(VehicleConfig(scene="s", fusion="near", max_age_ms=1e9), Timeline("lockstep", 0, 0),
                    fuser=fusing.fuser)
    for message in (sent, replace(sent, seq=1, fusion="late"), replace(sent, seq=2, boxes=None)):
        intake.take_in(Arrival(hybrid_key("s", "rsu-0"), encode(message).payload, None, 0), sent.t_i)
    assert intake.wire.rejected == {"fusion_mismatch": 1} and len(intake.held) == 2

    units = [UnitView(held.frame, np.eye(4)) for held in intake.held]
    sensor = SensorFrame("vehicle", "000001", np.eye(4), sent.t_i, points=np.zeros((0, 4), np.float32))
    scene = fusing.fuse(sensor, units)
    assert [f.seq for f in fusing.fuser.seen] == [0]   # the frame that carries nothing is no unit's view
    assert scene.detections.track_ids.tolist() == [1] and scene.from_infra.tolist() == [True]
