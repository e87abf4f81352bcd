"""One held-out policy for every training group, and the shipped weights trained under it."""
from __future__ import annotations

import json
from types import SimpleNamespace

from models.learned.weights import weights_dir
from training.samples import TRAIN_SEED_BASE, held_out_split

EVALUATED_SEEDS = set(range(10)) | {100, 101, 102}   # what the tests, sweeps and evidence report on


def test_the_highest_training_seed_of_every_scene_is_held_out():
    traces = [SimpleNamespace(name=n, seed=s) for n, s in
              (("a", 1000), ("a", 1002), ("a", 1001), ("b", 1000), ("b", 1001), ("c", 1000))]
    fitted, held = held_out_split(traces)
    assert {(t.name, t.seed) for t in held} == {("a", 1002), ("b", 1001)}
    assert {(t.name, t.seed) for t in fitted} == {("a", 1000), ("a", 1001), ("b", 1000), ("c", 1000)}


def test_every_shipped_group_was_scored_on_the_same_training_seeds_and_none_evaluated_elsewhere():
    record = json.loads((weights_dir() / "training.json").read_text())
    groups = record["groups"]
    held = {"queries": {tuple(t) for t in groups["queries"]["held_out_traces"]},
            "occupancy": {tuple(t) for t in groups["occupancy"]["heldout"]["traces"]},
            "planner": {tuple(t) for t in groups["planner"]["heldout"]["traces"]}}
    assert held["queries"] == held["occupancy"] == held["planner"]
    assert set(groups["flow_basis"]["heldout"]["seeds"]) == {seed for _, seed in held["queries"]}
    trained = {tuple(t) for t in record["training_scenes"]}
    assert held["queries"] <= trained
    assert all(seed >= TRAIN_SEED_BASE and seed not in EVALUATED_SEEDS for _, seed in trained)
