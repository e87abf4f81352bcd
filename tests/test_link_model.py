"""The emulated link on its own: loss in bursts, jitter, duplication, all seeded per message."""
from __future__ import annotations

import numpy as np
import pytest

from vehicle_node.link import LinkModel


def _lost(link: LinkModel, n: int = 4000) -> np.ndarray:
    return np.array([link.delay_us("rsu-0", seq) is None for seq in range(n)])


def test_a_perfect_link_delays_by_the_latency_exactly():
    link = LinkModel(latency_ms=100.0)
    assert {link.delay_us("rsu-0", seq) for seq in range(100)} == {100_000}
    assert not any(link.duplicated("rsu-0", seq) for seq in range(100))


def test_loss_comes_at_the_rate_asked_and_in_bursts_of_the_length_asked():
    single, bursty = _lost(LinkModel(drop=0.2, seed=1)), _lost(LinkModel(drop=0.2, burst=5, seed=1))
    assert single.mean() == pytest.approx(0.2, abs=0.03)
    assert 0.12 < bursty.mean() < 0.25  # bursts overlap, so a little under the rate
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], bursty.astype(int), [0]]))))[::2]
    assert runs.min() >= 5 and np.median(runs) >= 5  # never a loss shorter than a burst


def test_jitter_stays_in_its_band_and_reorders():
    link = LinkModel(latency_ms=100.0, jitter_ms=40.0, seed=2)
    delays = np.array([link.delay_us("rsu-0", seq) for seq in range(500)])
    assert delays.min() >= 60_000 and delays.max() <= 140_000
    arrivals = np.arange(500) * 20_000 + delays  # frames 20 ms apart arrive out of order
    assert (np.diff(arrivals) < 0).any()


def test_the_same_message_meets_the_same_fate():
    a, b = LinkModel(drop=0.3, duplicate=0.2, seed=5), LinkModel(drop=0.3, duplicate=0.2, seed=5)
    for seq in range(200):
        assert a.delay_us("rsu-0", seq) == b.delay_us("rsu-0", seq)
        assert a.duplicated("rsu-0", seq) == b.duplicated("rsu-0", seq)
    assert 0.1 < np.mean([a.duplicated("rsu-0", s) for s in range(2000)]) < 0.3
    assert _lost(a, 200).tolist() != _lost(LinkModel(drop=0.3, seed=6), 200).tolist()


@pytest.mark.parametrize("bad", [dict(drop=1.5), dict(burst=0), dict(duplicate=-0.1), dict(latency_ms=-1.0)])
def test_impossible_links_are_refused(bad):
    with pytest.raises(ValueError):
        LinkModel(**bad)
