"""The reader over the real cooperative pairing records of DAIR-V2X-C and V2X-Seq-SPD.

The records live in ``tests/fixtures/dair-v2x-real/`` (its README.md says where each came from).
"""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from scenarios.calib import DAIR_V2X_C, SPD, read_offset
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, CooperativePair, read_pairs

FIXTURES = Path(__file__).resolve().parent / "fixtures" / "dair-v2x-real"

SPD_FILE = FIXTURES / "derived_excerpts" / "v2x-seq-spd__cooperative__data_info.first20_val.json"
DAIR_FILE = FIXTURES / "derived_excerpts" / "dair-v2x-c-example__cooperative__data_info.subset.json"
FFNET_FILE = FIXTURES / "haibao-yu__FFNet-VIC3D/data/dair-v2x/flow_data_jsons/example_flow_data_info_train.json"
SPLIT_FILE = FIXTURES / "AIR-THU__DAIR-V2X/data/split_datas/example-cooperative-split-data.json"
DAIR_OFFSET = 0.6600000000000001  # as the file stores it
FIRST_DAIR_ZERO = 17  # the first DAIR-V2X-C record whose offset is {"delta_x": 0, "delta_y": 0}


def load(path: Path):
    return json.loads(path.read_text())


def by_vehicle_frame(pairs):
    return sorted(pairs, key=lambda p: p.vehicle_frame)


@pytest.mark.parametrize("path, variant, count", [(SPD_FILE, SPD, 20), (DAIR_FILE, DAIR_V2X_C, 46),
                                                  (FFNET_FILE, DAIR_V2X_C, 46)], ids=["spd", "dair-v2x-c", "ffnet"])
def test_variant_and_pair_count(path, variant, count):
    got, pairs = read_pairs(path)
    assert got == variant
    assert len(pairs) == count == len({p.vehicle_frame for p in pairs})


def test_spd_pairs_keep_frames_sequences_and_offsets():
    _, pairs = read_pairs(SPD_FILE)
    assert pairs[0] == CooperativePair("000871", "000903", "0003", "0003", (-1.02, -0.62),
                                       "cooperative/label/000871.json")
    assert pairs[-1] == CooperativePair("000891", "000924", "0003", "0003", (-1.1, -0.21999999999999995),
                                        "cooperative/label/000891.json")
    for pair, raw in zip(pairs, load(SPD_FILE)):
        offset = raw["system_error_offset"]
        assert (pair.vehicle_frame, pair.infrastructure_frame) == (raw["vehicle_frame"], raw["infrastructure_frame"])
        assert pair.system_error_offset == (offset["delta_x"], offset["delta_y"])


def test_dair_frame_ids_come_from_the_paths():
    _, pairs = read_pairs(DAIR_FILE)
    assert pairs[0] == CooperativePair("015372", "000016", None, None, (DAIR_OFFSET, DAIR_OFFSET),
                                       "cooperative/label_world/015372.json")
    split = load(SPLIT_FILE)  # the data set's own split names the same 46 cooperative vehicle frames
    assert {p.vehicle_frame for p in pairs} == set(split["cooperative_split"]["train"])
    assert {p.infrastructure_frame for p in pairs} <= set(split["infrastructure_split"]["train"])


def test_ffnet_records_extra_keys_are_ignored():
    _, pairs = read_pairs(FFNET_FILE)
    raw = load(FFNET_FILE)
    # FFNet-VIC3D added the frame ids as keys of their own: they agree with the ids taken from the paths
    assert [(p.vehicle_frame, p.infrastructure_frame) for p in pairs] == \
        [(r["vehicle_idx"], r["infrastructure_idx"]) for r in raw]
    assert [p.label_path for p in pairs] == [r["cooperative_label_path"] for r in raw]
    assert by_vehicle_frame(pairs) == by_vehicle_frame(read_pairs(DAIR_FILE)[1])


def test_dair_offsets_are_floats_or_integer_zero():
    raw = load(DAIR_FILE)
    zero = raw[FIRST_DAIR_ZERO]["system_error_offset"]
    assert zero == {"delta_x": 0, "delta_y": 0} and type(zero["delta_x"]) is int  # the file as shipped
    _, pairs = read_pairs(DAIR_FILE)
    assert Counter(p.system_error_offset for p in pairs) == {(DAIR_OFFSET, DAIR_OFFSET): 17, (0.0, 0.0): 29}
    assert all(type(v) is float for p in pairs for v in p.system_error_offset)
    assert read_offset(zero, DAIR_FILE) == (0.0, 0.0)
    assert read_offset(raw[0]["system_error_offset"], DAIR_FILE) == (DAIR_OFFSET, DAIR_OFFSET)
    assert read_offset(load(SPD_FILE)[1]["system_error_offset"], SPD_FILE) == (-1.1, -0.9400000000000001)


@pytest.mark.parametrize("source", [SPD_FILE, DAIR_FILE], ids=["spd", "dair-v2x-c"])
@pytest.mark.parametrize("offset, expected", [
    ("", (0.0, 0.0)),
    ({"delta_x": "", "delta_y": ""}, (0.0, 0.0)),
    ({"delta_x": "", "delta_y": -0.62}, (0.0, -0.62)),
    (0, (0.0, 0.0)),
    ({"delta_x": "0.66", "delta_y": "-1.1"}, (0.66, -1.1)),
], ids=["bare-empty", "empty-strings", "one-empty", "bare-int-zero", "numeric-strings"])
def test_offsets_written_otherwise_in_a_real_record(tmp_path, source, offset, expected):
    records = load(source)
    records[0]["system_error_offset"] = offset
    path = tmp_path / "data_info.json"
    path.write_text(json.dumps(records))
    _, pairs = read_pairs(path)
    _, original = read_pairs(source)
    assert pairs[0].system_error_offset == expected
    assert pairs[0].vehicle_frame == original[0].vehicle_frame
    assert pairs[1:] == original[1:]


def hand_chain(calib: dict, variant: str, offset: np.ndarray) -> np.ndarray:
    """T_inf_veh as the data set's authors compute it, with numpy's own inverse."""
    T_inf_world = calib["virtuallidar_to_world"].copy()
    if variant == DAIR_V2X_C:  # corrects the infrastructure's world translation
        T_inf_world[:2, 3] += offset
    T = np.linalg.inv(calib["novatel_to_world"] @ calib["lidar_to_novatel"]) @ T_inf_world
    if variant == SPD:  # corrects the result
        T[:2, 3] += offset
    return T


@pytest.mark.parametrize("source, variant, index, offset", [
    (SPD_FILE, SPD, 0, None),
    (DAIR_FILE, DAIR_V2X_C, 0, None),
    (DAIR_FILE, DAIR_V2X_C, FIRST_DAIR_ZERO, None),
    (DAIR_FILE, DAIR_V2X_C, 0, {"delta_x": "1.5", "delta_y": "-2.25"}),  # dx != dy: catches a swap
], ids=["spd", "dair-v2x-c", "dair-v2x-c-int-zero", "dair-v2x-c-unequal"])
def test_pose_chain_of_a_real_pair(make_root, source, variant, index, offset):
    record = load(source)[index]
    if offset is not None:
        record["system_error_offset"] = offset
    root = make_root(variant, pair=record)
    ds = root.dataset()
    assert ds.variant == variant
    assert (list(ds.frames[VEHICLE]), list(ds.frames[INFRASTRUCTURE])) == ([root.veh_id], [root.inf_id])
    chain = ds.pose_chain(ds.pair(root.veh_id))
    delta = np.array(ds.pair(root.veh_id).system_error_offset)
    expected = hand_chain(root.calib, variant, delta)
    np.testing.assert_allclose(chain.T_inf_veh, expected, rtol=0, atol=1e-9)
    assert 10.0 < np.linalg.norm(expected[:3, 3]) < 100.0  # thousands of metres cancel to an intersection's size
    if delta.any():  # the two corrections are told apart by far more than the tolerance
        other = hand_chain(root.calib, SPD if variant == DAIR_V2X_C else DAIR_V2X_C, delta)
        assert np.linalg.norm(other[:3, 3] - expected[:3, 3]) > 0.5
