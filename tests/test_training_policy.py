"""One held-out policy for every training group, the shipped weights trained under it, and a stage
cut short by its deadline saying so."""
from __future__ import annotations

import json
from types import SimpleNamespace

import torch

from models.learned.weights import weights_dir
from training.loop import descend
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


def test_a_stage_cut_by_its_deadline_says_so(capsys):
    weight = torch.nn.Parameter(torch.zeros(1))
    optimiser = torch.optim.SGD([weight], lr=0.1)
    schedule = torch.optim.lr_scheduler.StepLR(optimiser, 1000)
    curve = descend(lambda: (weight - 1.0).pow(2).sum(), optimiser, schedule, steps=100, deadline=0.0,
                    curve_every=1, min_steps=3)   # the deadline long past: the minimum only
    assert len(curve) == 3
    assert "stopped at its deadline after 3 of 100 steps" in capsys.readouterr().err
    descend(lambda: (weight - 1.0).pow(2).sum(), optimiser, schedule, steps=5, deadline=float("inf"), curve_every=1)
    assert capsys.readouterr().err == ""
