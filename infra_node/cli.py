"""``infra-node``: replays the infrastructure side of a scene, runs its perception heads and
publishes hybrid frames (agent and lane queries, occupancy and its flow) over Zenoh."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import NoReturn

from models.bev_features import USED_CHANNELS
from models.fusion_modes import DEFAULT as DEFAULT_FUSION
from models.fusion_modes import CELL_THRESHOLD, MODES, SENDING
from models.perception import PerceptionError, add_perception_argument, add_perception_cache_argument
from protocol.auth import Signer
from protocol.budget import BURST_SLOTS
from protocol.messages import MAX_FEATURE_CHANNELS
from protocol.process import node_main
from protocol.transport import INFRA, TransportError, ZenohSettings, add_zenoh_arguments, node_id
from models.learned.weights import WeightsError
from scenarios.errors import DatasetError
from scenarios.resolve import SceneError

from .node import InfraConfig, run


def parse(argv: list[str] | None = None) -> InfraConfig:
    parser = argparse.ArgumentParser(prog="infra-node", description=__doc__)
    parser.add_argument("--scene", required=True,
                        help="built-in scene NAME[:SEED] or data-set root PATH[:SEQUENCE]")
    parser.add_argument("--rsu-id", type=node_id, default="rsu-0", help="this roadside unit's id (one key chunk)")
    parser.add_argument("--hz", type=float, default=2.0, help="publish rate (the paper's 2 Hz)")
    parser.add_argument("--rate", type=float, default=1.0, help="replay speed in realtime, x real time")
    parser.add_argument("--budget-bps", type=float, default=None,
                        help="byte budget per second, a token bucket: each publish slot gets B / hz bytes, and "
                             "what a frame leaves may go to the next ones (default: no budget; 0 sends nothing)")
    parser.add_argument("--budget-burst", type=float, default=BURST_SLOTS, metavar="SLOTS",
                        help="the bucket's depth in slots' worth of bytes; 1 makes B / hz a hard limit per message "
                             "(default: %(default)g)")
    parser.add_argument("--clock", choices=("realtime", "lockstep"), default="realtime")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perception noise")
    parser.add_argument("--fusion", choices=SENDING, default=DEFAULT_FUSION,
                        help="what to send: " + "; ".join(f"{name}, {MODES[name].summary}" for name in SENDING)
                             + " (default: %(default)s)")
    parser.add_argument("--feature-channels", type=int, default=64, metavar="C",
                        help=f"channels of the early-fusion map ({USED_CHANNELS} to {MAX_FEATURE_CHANNELS})")
    parser.add_argument("--cell-threshold", type=float, default=CELL_THRESHOLD, metavar="T",
                        help="where2comm: the confidence (0 to 1) a cell of the unit's BEV map needs to be sent "
                             "(default: %(default)g)")
    add_perception_argument(parser)
    add_perception_cache_argument(parser)
    parser.add_argument("--vehicles", type=int, default=1, metavar="N",
                        help="how many vehicles to wait for before the replay starts (lockstep with several: "
                             "every one from the first frame on; default: %(default)s)")
    parser.add_argument("--key", type=Path, help="Ed25519 private key (python -m protocol keygen): sign every frame")
    parser.add_argument("--report", type=Path, help="write what was sent as JSON")
    parser.add_argument("--verbose", action="store_true", help="one line per published frame")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    if args.hz <= 0 or args.rate <= 0 or (args.budget_bps is not None and args.budget_bps < 0) or args.budget_burst < 1:
        parser.error("--hz and --rate must be > 0, --budget-bps >= 0 and --budget-burst >= 1")
    if args.vehicles < 1:
        parser.error("--vehicles must be >= 1")
    if not 0.0 <= args.cell_threshold <= 1.0:
        parser.error("--cell-threshold must be in [0, 1]")
    if not USED_CHANNELS <= args.feature_channels <= MAX_FEATURE_CHANNELS:
        parser.error(f"--feature-channels must be in [{USED_CHANNELS}, {MAX_FEATURE_CHANNELS}]")
    try:
        signer = Signer(args.key) if args.key else None
    except ValueError as e:
        parser.error(str(e))
    return InfraConfig(scene=args.scene, rsu_id=args.rsu_id, hz=args.hz, rate=args.rate, budget_bps=args.budget_bps,
                       clock=args.clock, seed=args.seed, fusion=args.fusion, feature_channels=args.feature_channels,
                       cell_threshold=args.cell_threshold, signer=signer, vehicles=args.vehicles, report=args.report,
                       verbose=args.verbose,
                       zenoh=ZenohSettings.of_args(args, INFRA),
                       budget_burst=args.budget_burst, perception=args.perception,
                       perception_cache=args.perception_cache)


def main(argv: list[str] | None = None) -> NoReturn:
    config = parse(argv)

    def replay() -> int:
        run(config)
        return 0
    node_main("infra-node", replay, (SceneError, DatasetError, WeightsError, PerceptionError, TransportError))


if __name__ == "__main__":
    main()
