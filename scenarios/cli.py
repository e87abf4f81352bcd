"""``python -m scenarios make | info | pose``."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from .errors import DatasetError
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
        generate(args.scene, args.seed, out, args.seconds)
    except ValueError as e:  # seconds outside the scene
        raise SceneError(str(e)) from None
    if args.layout == "dair-v2x-c":
        rewrite_as_dair_v2x_c(out)
    part = "" if args.seconds is None else f" (its first {args.seconds:g} s)"
    print(f"wrote {args.scene} seed {args.seed}{part} to {out} ({args.layout}) in {time.perf_counter() - start:.1f} s")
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
    args = parser.parse_args(argv)
    try:
        return args.run(args)
    except (DatasetError, SceneError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
