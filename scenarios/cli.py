"""``python -m scenarios make | info | pose | points | view``."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .dataset import INFRASTRUCTURE, VEHICLE
from .errors import DatasetError
from .pcd import FIELDS, pcd_header
from .resolve import SceneError, resolve_scene
from .summary import format_summary, summarize
from .synthetic.scenes import DEFAULT_SCENE
from .synthetic.writer import SCENE_NAMES
from .synthetic.dair_layout import rewrite_as_dair_v2x_c
from .synthetic.writer import generate

LAYOUTS = ("spd", "dair-v2x-c")  # what ``make --layout`` writes: V2X-Seq-SPD, or DAIR-V2X-C as released


def _make(args) -> int:
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        raise SceneError(f"{out} exists and is not empty; choose a new folder")
    start = time.perf_counter()
    try:
        generate(args.scene, args.seed, out, args.seconds, pointclouds=not args.no_pointclouds)
    except ValueError as e:  # seconds outside the scene
        raise SceneError(str(e)) from None
    if args.layout == "dair-v2x-c":
        rewrite_as_dair_v2x_c(out)
    part = "" if args.seconds is None else f" (its first {args.seconds:g} s)"
    clouds = "without point clouds" if args.no_pointclouds else "with point clouds"
    print(f"wrote {args.scene} seed {args.seed}{part} to {out} ({args.layout}, {clouds}) "
          f"in {time.perf_counter() - start:.1f} s")
    return 0


def _info(args) -> int:
    summary = summarize(resolve_scene(args.root).open())
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def _pose(args) -> int:
    dataset = resolve_scene(args.root).open()
    chain = dataset.pose_chain(dataset.pair(args.vehicle_frame))
    if args.json:
        print(json.dumps(chain.as_dict(), indent=2))
        return 0
    pair = dataset.pair(args.vehicle_frame)
    print(f"pair: vehicle frame {pair.vehicle_frame} <-> infrastructure frame {pair.infrastructure_frame} "
          f"({chain.variant})")
    with np.printoptions(precision=6, suppress=True, linewidth=120):
        for name, value in chain.as_dict().items():
            if isinstance(value, list):
                print(f"{name}:\n{np.array(value)}")
            elif name == "system_error_offset":
                where = ("T_inf_veh translation" if chain.variant == "v2x-seq-spd"
                         else "infrastructure world translation")
                print(f"system_error_offset: dx {value['delta_x']:+.4f} m, dy {value['delta_y']:+.4f} m "
                      f"(added to the {where})")
    return 0


def _points(args) -> int:
    dataset = resolve_scene(args.root).open()
    frame = dataset.frame(args.side, args.frame)
    path = dataset.side_path(frame, frame.pointcloud_path)
    points = dataset.points(frame)
    header = pcd_header(path)
    summary = {"side": args.side, "frame": frame.frame_id, "path": str(path), "encoding": header.get("DATA"),
               "count": len(points), "fields": list(FIELDS), "file_fields": header.get("FIELDS", "").split(),
               "min": {f: float(points[:, k].min()) if len(points) else None for k, f in enumerate(FIELDS)},
               "max": {f: float(points[:, k].max()) if len(points) else None for k, f in enumerate(FIELDS)}}
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{args.side} frame {frame.frame_id}: {summary['count']} points ({summary['encoding']}, "
          f"fields in the file: {' '.join(summary['file_fields'])})")
    for f in FIELDS:
        lo, hi = summary["min"][f], summary["max"][f]
        print(f"  {f:9s} {lo if lo is None else f'{lo:10.3f}'} .. {hi if hi is None else f'{hi:10.3f}'}")
    return 0


def _view(args) -> int:
    from .view import render_pair  # matplotlib: only for this command
    drawn = render_pair(resolve_scene(args.root).open(), args.vehicle_frame, args.out, args.extent)
    print(f"wrote {args.out}: " + ", ".join(f"{n} {name}" for name, n in drawn.items()))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m scenarios", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    make = sub.add_parser("make", help="write a synthetic scene as a V2X-Seq-SPD or DAIR-V2X-C root")
    make.add_argument("--scene", choices=sorted(SCENE_NAMES), default=DEFAULT_SCENE)
    make.add_argument("--seed", type=int, default=0)
    make.add_argument("--seconds", type=float, metavar="S", help="only the scene's first S seconds (default: all)")
    make.add_argument("--out", required=True, help="folder to write (new or empty)")
    make.add_argument("--layout", choices=LAYOUTS, default="spd",
                      help="the data set's layout: V2X-Seq-SPD (default) or DAIR-V2X-C as that release ships it")
    make.add_argument("--no-pointclouds", action="store_true",
                      help="leave out the velodyne/*.pcd files (the same labels: the scans are cast either way)")
    make.set_defaults(run=_make)
    info = sub.add_parser("info", help="summarise a data-set root")
    info.add_argument("root", help="data-set root, or a built-in scene NAME[:SEED] (generated on demand)")
    info.add_argument("--json", action="store_true", help="one JSON object instead of text")
    info.set_defaults(run=_info)
    pose = sub.add_parser("pose", help="print the pose chain of one cooperative pair")
    pose.add_argument("root", help="data-set root, or a built-in scene NAME[:SEED]")
    pose.add_argument("vehicle_frame")
    pose.add_argument("--json", action="store_true", help="one JSON object with T_inf_veh and every link")
    pose.set_defaults(run=_pose)
    points = sub.add_parser("points", help="count and range of one frame's point cloud")
    points.add_argument("root", help="data-set root, or a built-in scene NAME[:SEED]")
    points.add_argument("frame", help="the side's frame id")
    points.add_argument("--side", choices=[VEHICLE, INFRASTRUCTURE], default=VEHICLE)
    points.add_argument("--json", action="store_true", help="one JSON object: count, fields, min and max per field")
    points.set_defaults(run=_points)
    view = sub.add_parser("view", help="draw a pair's two clouds in the vehicle frame with every side's labels")
    view.add_argument("root", help="data-set root, or a built-in scene NAME[:SEED]")
    view.add_argument("vehicle_frame")
    view.add_argument("--out", required=True, help="PNG to write")
    view.add_argument("--extent", type=float, default=60.0, help="half width of the drawn square, metres")
    view.set_defaults(run=_view)
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (DatasetError, SceneError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
