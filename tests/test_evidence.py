"""The evidence command's checks, on reports whose answers are known."""
from __future__ import annotations

import pytest

from evaluation.bench import FIGURES
from evaluation.evidence import END, POINTS, START, markdown, replace_section, summarise
from evaluation.pair import PairRun


def report(values: dict) -> dict:
    """A vehicle report holding these FIGURES values (0 for the rest)."""
    out: dict = {"compute_ms": {"vehicle_frame": {"p95": 12.0}, "fusion_and_planning": {"p95": 7.0}}}
    for figure, path in FIGURES.items():
        node = out
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = values.get(figure, 0.0)
    return out


def runs(**by_label) -> dict:
    return {p.label: [PairRun({"compute_ms": {"infra_frame": {"p95": 3.0}}}, report(by_label.get(p.label, {})), "", "")]
            for p in POINTS}


def test_the_checks_hold_only_where_the_figures_say_so():
    good = runs(**{"none": {"car AP": 0.7, "AMOTA": 0.7, "collision avg %": 2.0},
                   "univ2x": {"car AP": 0.8, "AMOTA": 0.75, "collision avg %": 1.0, "infra heading err deg": 2.0},
                   "univ2x, no rotation-aware": {"car AP": 0.3, "infra heading err deg": 120.0},
                   "univ2x, 500 ms": {"car AP": 0.78},
                   "univ2x, 500 ms, no flow": {"car AP": 0.70}})
    checks = {c["claim"]: c["holds"] for c in summarise(good)["checks"]}
    assert checks["car AP: univ2x above none"] and checks["collision avg %: univ2x below none"]
    assert not checks["occ IoU far: univ2x above none"]  # equal is not higher
    assert all(v for k, v in checks.items() if k.startswith(("rotation", "500 ms")))
    summary = summarise(good)
    assert summary["compute"] == {"vehicle_frame_p95_ms": 12.0, "fusion_and_planning_p95_ms": 7.0,
                                  "infra_frame_p95_ms": 3.0}
    # flow costs 0.02 of AP, no flow 0.1: within a third; at 0.04 it is not
    worse = runs(**{"univ2x": {"car AP": 0.8}, "univ2x, 500 ms": {"car AP": 0.76},
                    "univ2x, 500 ms, no flow": {"car AP": 0.7}})
    assert not next(c for c in summarise(worse)["checks"] if c["claim"].startswith("500 ms"))["holds"]
    assert "| univ2x |" in markdown(summary, ["straight"], [100], "emulated")


def test_the_readme_section_is_replaced_between_its_markers(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{START}\nold\n{END}\nafter\n")
    replace_section(readme, "new\n")
    assert readme.read_text() == f"# x\n{START}\nnew\n{END}\nafter\n"
    (tmp_path / "plain.md").write_text("no markers")
    with pytest.raises(SystemExit):
        replace_section(tmp_path / "plain.md", "new\n")
