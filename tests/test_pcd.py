"""PCD files: written as the data set writes them, read back in every encoding, extra fields and NaN rows."""
from __future__ import annotations

import numpy as np
import pytest
from pypcd4 import Encoding, PointCloud

from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.errors import DatasetError
from scenarios.pcd import ENCODINGS, read_pcd, write_pcd


def _points(n: int = 500, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-80.0, 80.0, (n, 3))
    return np.column_stack([xyz, rng.integers(0, 256, n)]).astype(np.float32)


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_round_trip_in_every_encoding(tmp_path, encoding):
    points = _points()
    path = tmp_path / f"{encoding}.pcd"
    write_pcd(path, points, encoding)
    back = read_pcd(path)
    assert back.dtype == np.float32 and back.shape == points.shape
    np.testing.assert_allclose(back, points, atol=1e-5 if encoding == "ascii" else 0.0)


def test_the_written_header_is_the_data_sets(tmp_path):
    path = tmp_path / "cloud.pcd"
    points = _points(1000)
    points[:, 2] = -1.95  # the ground: compressible (lzf gives up on random bytes, and pypcd4 then writes binary)
    write_pcd(path, points)
    header = path.read_bytes().split(b"DATA", 1)[0].decode()
    lines = dict(line.split(" ", 1) for line in header.strip().splitlines() if not line.startswith("#"))
    assert lines["VERSION"] == "0.7" and lines["FIELDS"] == "x y z intensity"
    assert lines["SIZE"] == "4 4 4 4" and lines["TYPE"] == "F F F F" and lines["POINTS"] == "1000"
    assert path.read_bytes().split(b"DATA ", 1)[1].startswith(b"binary_compressed\n")


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_extra_fields_are_ignored_and_nan_rows_dropped(tmp_path, encoding):
    points = _points(200, seed=1).astype(np.float64)
    points[[3, 50, 199], 0] = np.nan
    points[7, 3] = np.nan
    ring = np.arange(200) % 40
    stamp = 1.6e9 + np.arange(200) * 1e-5
    # the extra fields around and between the four, in other types, as other sensors' drivers write them
    cloud = PointCloud.from_points([ring.astype(np.uint16), points[:, 0], points[:, 1], points[:, 2], stamp,
                                    points[:, 3].astype(np.float32)],
                                   ("ring", "x", "y", "z", "timestamp", "intensity"),
                                   (np.uint16, np.float32, np.float32, np.float32, np.float64, np.float32))
    path = tmp_path / "extra.pcd"
    cloud.save(path, encoding=Encoding(encoding))
    back = read_pcd(path)
    keep = np.setdiff1d(np.arange(200), [3, 7, 50, 199])
    assert back.shape == (196, 4) and back.dtype == np.float32
    np.testing.assert_allclose(back, points[keep].astype(np.float32), atol=1e-5 if encoding == "ascii" else 0.0)


def test_an_empty_cloud_reads_as_no_points(tmp_path):
    path = tmp_path / "empty.pcd"
    write_pcd(path, np.zeros((0, 4), np.float32))
    assert read_pcd(path).shape == (0, 4)


@pytest.mark.parametrize("damage", ["missing", "truncated", "garbage", "no-intensity"])
def test_a_missing_or_corrupt_file_names_itself(tmp_path, damage):
    path = tmp_path / "cloud.pcd"
    if damage != "missing":
        write_pcd(path, _points(1000))
    if damage == "truncated":
        path.write_bytes(path.read_bytes()[:-900])
    elif damage == "garbage":
        path.write_bytes(b"\x89PNG not a point cloud at all\n" * 20)
    elif damage == "no-intensity":
        PointCloud.from_xyz_points(_points(5)[:, :3]).save(path, encoding=Encoding.BINARY)
    with pytest.raises(DatasetError) as err:
        read_pcd(path)
    assert str(path) in str(err.value)
    if damage == "no-intensity":
        assert "intensity" in str(err.value)


def test_the_dataset_reads_each_sides_cloud_from_its_record(make_root):
    root = make_root()
    ds = root.dataset()
    for side, seed in ((VEHICLE, 2), (INFRASTRUCTURE, 3)):
        frame = ds.frame(side, root.ids[side])
        assert not ds.has_points(frame)
        with pytest.raises(DatasetError, match=frame.pointcloud_path):
            ds.points(frame)
        points = _points(300, seed)
        write_pcd(ds.side_path(frame, frame.pointcloud_path), points, "binary")
        assert ds.has_points(frame)
        np.testing.assert_array_equal(ds.points(frame), points)
