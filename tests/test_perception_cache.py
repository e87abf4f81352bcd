"""The perception cache: what a cached run perceives is what an uncached one does, frame by frame
and in both nodes' reports, whether every frame, a first part or none was cached before."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from evaluation.pair import run_pair
from models.perception import PerceptionSource, SensorFrame, build_perception, can_cache
from models.perception.cache import CACHE_ENV, CachedPerception
from models.fusion_modes import MODES
from scenarios.dataset import INFRASTRUCTURE, VEHICLE
from scenarios.resolve import resolve_scene

CLOUDS = "occluded-crossing@2s"   # tests/test_lidar_perception.py's: generated once with its clouds
# the two-node runs: the clouds scene too, so that no other test's scene gets its clouds (a test run's
# scenes have none, and ``auto`` then runs emulated on them)
PAIR_SCENE = CLOUDS
FIELDS = ("boxes", "velocities", "scores", "classes", "track_ids", "features")


@pytest.fixture(autouse=True)
def own_cache(tmp_path, monkeypatch):
    """Every test its own cache, which the node processes it starts inherit."""
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "perception-cache"))


def _perceive(side: str, cached: bool, frames: int | None = None):
    resolved = resolve_scene(CLOUDS, pointclouds=True)
    dataset = resolved.open()
    backend = build_perception("lidar", PerceptionSource(dataset, side, 0, CLOUDS), cached=cached)
    sensors = [SensorFrame.of(dataset, f) for f in dataset.sequence_frames(side, resolved.sequence)][:frames]
    return [(backend.perceive(s), backend.obstacles(s), backend.p0(s)) for s in sensors], backend.summary()


def _assert_same(expected, got):
    assert len(got) == len(expected)
    for (dets, obstacles, p0), (cached_dets, cached_obstacles, cached_p0) in zip(expected, got):
        for name in FIELDS:
            a, b = getattr(dets, name), getattr(cached_dets, name)
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        np.testing.assert_array_equal(obstacles, cached_obstacles)
        assert p0.dtype == cached_p0.dtype and np.array_equal(p0, cached_p0)


@pytest.mark.parametrize("side", [VEHICLE, INFRASTRUCTURE])
def test_a_cached_run_perceives_what_an_uncached_one_does_from_a_part_or_all_of_it_cached(side):
    expected, summary = _perceive(side, cached=False)
    assert sum(len(d) for d, _, _ in expected) > 0
    part, _ = _perceive(side, cached=True, frames=8)    # the first frames cached
    resumed, resumed_summary = _perceive(side, cached=True)   # those taken, the rest perceived from their state
    warm, warm_summary = _perceive(side, cached=True)
    _assert_same(expected[:8], part)
    _assert_same(expected, resumed)
    _assert_same(expected, warm)
    frames = len(expected)
    assert resumed_summary.pop("cache") == {"hits": 8, "misses": frames - 8}
    assert warm_summary.pop("cache") == {"hits": frames, "misses": 0}
    assert resumed_summary == warm_summary == summary   # the counts of the frames taken included


def test_a_broken_entry_is_a_miss_and_another_cloud_another_chain():
    resolved = resolve_scene(CLOUDS, pointclouds=True)
    dataset = resolved.open()
    frames = [SensorFrame.of(dataset, f) for f in dataset.sequence_frames(VEHICLE, resolved.sequence)[:2]]
    first = build_perception("lidar", PerceptionSource(dataset, VEHICLE, 0, CLOUDS), cached=True)
    assert isinstance(first, CachedPerception)
    for frame in frames:
        first.perceive(frame)
    entries = sorted(path for path in first.root.rglob("*") if path.is_file())
    assert len(entries) == 2
    for entry in entries:
        entry.write_bytes(entry.read_bytes()[:100])   # cut short
    again = build_perception("lidar", PerceptionSource(dataset, VEHICLE, 0, CLOUDS), cached=True)
    for frame in frames:
        again.perceive(frame)
    assert again.summary()["cache"] == {"hits": 0, "misses": 2}
    other = build_perception("lidar", PerceptionSource(dataset, VEHICLE, 0, CLOUDS), cached=True)
    other.perceive(replace(frames[0], points=frames[0].cloud()[::2]))
    assert other.summary()["cache"] == {"hits": 0, "misses": 1}


def test_the_lidar_backend_is_cached_and_feature_fusion_goes_without():
    said = []
    assert can_cache("lidar") and not can_cache("emulated") and not can_cache("results:out")
    assert MODES["univ2x"].uses_perception_cache(True, said.append) and not said
    assert not MODES["feature"].uses_perception_cache(True, said.append) and "--fusion feature" in said[0]
    assert not MODES["univ2x"].uses_perception_cache(False, said.append)


def _figures(run) -> tuple[dict, dict, dict]:
    """The vehicle's metrics and both nodes' perception counts."""
    return (run.vehicle.metrics, *({k: v for k, v in report.perception.items() if k != "cache"}
                                   for report in (run.infra, run.vehicle)))


def test_a_warm_cache_gives_a_two_node_run_the_figures_of_a_cold_one(tmp_path):
    """Lockstep univ2x on the lidar stack, both nodes cached: a cold run (every frame perceived,
    so its figures are an uncached run's), then a warm one (every frame taken from the cache)."""
    resolve_scene(PAIR_SCENE, pointclouds=True)   # the nodes find the scene with its clouds
    cached = ["--perception", "lidar", "--perception-cache"]
    cold, warm = (run_pair(PAIR_SCENE, tmp_path, cached, cached, tag=tag) for tag in ("cold", "warm"))
    for side in ("infra", "vehicle"):
        frames = getattr(cold, side).perception["frames"]
        assert getattr(cold, side).perception["cache"] == {"hits": 0, "misses": frames}
        assert getattr(warm, side).perception["cache"] == {"hits": frames, "misses": 0}
    assert cold.vehicle.metrics.detection.car_gt > 0 and cold.vehicle.frames.with_infra > 0
    assert _figures(warm) == _figures(cold)
