"""A cooperative pair at a glance: both sides' points in the vehicle frame, with their labels.

The infrastructure's cloud and labels go through the pair's pose chain (``T_inf_veh``), so a
root whose calibration is right shows the two clouds' kerbs, buildings and objects on top of
each other, and each side's boxes on its own points.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .dataset import INFRASTRUCTURE, VEHICLE, Dataset
from .geometry import box_corners_bev, transform_boxes, transform_points

STYLE = {  # what -> (colour, line width)
    "vehicle points": ("#1f77b4", 0.0), "infrastructure points": ("#ff7f0e", 0.0),
    "vehicle labels": ("#0b3d91", 1.2), "infrastructure labels": ("#b35900", 1.2),
    "cooperative labels": ("#2ca02c", 2.0),
}


def render_pair(dataset: Dataset, vehicle_frame: str, out: str | Path, extent: float = 60.0,
                max_points: int = 60_000) -> dict[str, int]:
    """Draw the pair of ``vehicle_frame`` within ``extent`` metres of the vehicle into the PNG
    ``out``; returns how many points and boxes of each kind it drew."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pair = dataset.pair(vehicle_frame)
    veh = dataset.frame(VEHICLE, pair.vehicle_frame)
    inf = dataset.frame(INFRASTRUCTURE, pair.infrastructure_frame)
    T_inf_veh = dataset.pose_chain(pair).T_inf_veh
    points = {"vehicle points": dataset.points(veh)[:, :3],
              "infrastructure points": transform_points(T_inf_veh, dataset.points(inf)[:, :3].astype(np.float64))}
    boxes = {"vehicle labels": dataset.labels(veh).boxes(),
             "infrastructure labels": transform_boxes(T_inf_veh, dataset.labels(inf).boxes()),
             "cooperative labels": dataset.cooperative_labels(pair).boxes()}
    drawn: dict[str, int] = {}
    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    rng = np.random.default_rng(0)  # a fixed thinning, so the same root draws the same picture
    for name, xyz in points.items():
        near = xyz[(np.abs(xyz[:, 0]) <= extent) & (np.abs(xyz[:, 1]) <= extent)]
        if len(near) > max_points:
            near = near[rng.choice(len(near), max_points, replace=False)]
        ax.scatter(near[:, 0], near[:, 1], s=0.15, c=STYLE[name][0], label=f"{name} ({len(near)})", linewidths=0)
        drawn[name] = len(near)
    for name, side_boxes in boxes.items():
        corners = box_corners_bev(side_boxes) if len(side_boxes) else np.zeros((0, 4, 2))
        colour, width = STYLE[name]
        style = "--" if name == "cooperative labels" else "-"
        for k, c in enumerate(corners):
            ring = np.vstack([c, c[:1]])
            ax.plot(ring[:, 0], ring[:, 1], style, color=colour, linewidth=width, label=name if k == 0 else None)
        drawn[name] = len(corners)
    ax.plot([0.0], [0.0], marker="^", color="black", markersize=8, label="ego LiDAR")
    ax.set_xlim(-extent, extent)
    ax.set_ylim(-extent, extent)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, vehicle LiDAR frame, forward)")
    ax.set_ylabel("y (m, left)")
    ax.set_title(f"vehicle frame {pair.vehicle_frame} + infrastructure frame {pair.infrastructure_frame}")
    legend = ax.legend(loc="upper right", fontsize=7)
    for handle in legend.legend_handles:
        if hasattr(handle, "set_sizes"):  # the point clouds' dots, legible
            handle.set_sizes([12.0])
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return drawn
