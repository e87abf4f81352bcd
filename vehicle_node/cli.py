"""``vehicle-node``: receives hybrid frames over Zenoh, fuses them with its own perception
under an emulated link, plans, and reports bytes, latency and detection quality."""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import NoReturn

from models.fusion_modes import DEFAULT as DEFAULT_FUSION
from models.fusion_modes import MODES
from models.perception import PerceptionError, add_perception_argument, add_perception_cache_argument
from protocol.auth import Verifier
from protocol.process import node_main
from protocol.transport import VEHICLE, TransportError, ZenohSettings, add_zenoh_arguments, node_id
from models.learned.weights import WeightsError, use_node_threads
from scenarios.errors import DatasetError
from scenarios.resolve import SceneError

from .link import Corruption, LinkModel
from .config import VehicleConfig
from .node import VehicleNode
from .recording import RecordingError


def parse(argv: list[str] | None = None) -> VehicleConfig:
    parser = argparse.ArgumentParser(prog="vehicle-node", description=__doc__)
    parser.add_argument("--scene", help="built-in scene NAME[:SEED] or data-set root PATH[:SEQUENCE] "
                                        "(default: ask the infrastructure)")
    parser.add_argument("--report", type=Path, help="write the run's report as JSON")
    parser.add_argument("--fusion", choices=tuple(MODES), default=DEFAULT_FUSION,
                        help="what to fuse: " + "; ".join(f"{name}, {m.summary}" for name, m in MODES.items())
                             + " (default: %(default)s)")
    add_perception_argument(parser)
    add_perception_cache_argument(parser)
    parser.add_argument("--latency-ms", type=float, default=0.0, help="emulated link latency")
    parser.add_argument("--jitter-ms", type=float, default=0.0, help="uniform jitter around the latency")
    parser.add_argument("--drop", type=float, default=0.0, help="share of frames lost")
    parser.add_argument("--burst", type=int, default=1, metavar="N", help="frames are lost in bursts of N")
    parser.add_argument("--duplicate", type=float, default=0.0, metavar="P",
                        help="probability that the link delivers a frame twice (the copy is refused)")
    parser.add_argument("--clock", choices=("realtime", "lockstep"), help="default: the infrastructure's")
    parser.add_argument("--rate", type=float, help="replay speed in realtime (default: the infrastructure's)")
    parser.add_argument("--no-flow", action="store_true", help="no latency compensation, in any mode (the ablation)")
    parser.add_argument("--no-rotation-aware", action="store_true",
                        help="univ2x without the rotation-aware query transform (the ablation)")
    parser.add_argument("--fusion-mlp", action="store_true",
                        help="univ2x with its learned agent fusion of matched pairs (the paper's): by default a "
                             "matched pair keeps the vehicle's query at the pair's robust mean centre and the larger "
                             "score; the learned one hurts at units' poses it was not trained at")
    parser.add_argument("--no-age-trust", action="store_true",
                        help="fuse a unit's frame whole however old it is, instead of trusting it less past the ages "
                             "its fusion learned (the control)")
    parser.add_argument("--no-pose-correction", action="store_true",
                        help="fuse a unit's frame where its pose chain puts it, instead of correcting its pose "
                             "from the objects both see (the control)")
    parser.add_argument("--query-drop", type=float, default=0.0, metavar="P",
                        help="drop each infrastructure query, box and dense map with probability P (corruption sweep)")
    parser.add_argument("--pose-noise-m", type=float, default=0.0, help="Gaussian error on the infrastructure's x, y")
    parser.add_argument("--pose-noise-deg", type=float, default=0.0, help="Gaussian error on the infrastructure's yaw")
    parser.add_argument("--dump", type=Path, help="one JSON line per vehicle frame: detections, ground truth, plan")
    parser.add_argument("--record", type=Path, help="store every received message as it arrived")
    parser.add_argument("--replay", type=Path, help="rerun offline from a --record file (same other flags)")
    parser.add_argument("--video", type=Path, help="a bird's-eye-view video of the run (mp4, or avi where mp4 fails)")
    parser.add_argument("--trust", action="append", metavar="[RSU_ID=]PUB",
                        help="an infrastructure's public key (repeatable): accept only frames it signed; with "
                             "RSU_ID= only on that unit's keys")
    parser.add_argument("--max-age-ms", type=float, default=1500.0, help="never use a frame older than this")
    parser.add_argument("--seed", type=int, default=0, help="seed of perception noise, link model and corruption")
    parser.add_argument("--vehicle-id", type=node_id, default="ego",
                        help="this vehicle's id (one key chunk); veh-<k> replays the scene's k-th vehicle sequence")
    parser.add_argument("--units", type=int, metavar="N",
                        help="lockstep: how many roadside units to wait for in every frame (default: as many as "
                             "the data set pairs this vehicle with)")
    parser.add_argument("--wait-infra", type=float, default=15.0, metavar="S",
                        help="how long to wait for an infrastructure to answer before driving alone")
    parser.add_argument("--wait-ready", type=float, default=600.0, metavar="S",
                        help="how long at most to wait for an infrastructure that says it is getting ready "
                             "(generating its scene, loading its weights; default: %(default)g)")
    parser.add_argument("--verbose", action="store_true", help="one line per frame")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    try:
        link = LinkModel(latency_ms=args.latency_ms, jitter_ms=args.jitter_ms, drop=args.drop, burst=args.burst,
                         duplicate=args.duplicate, seed=args.seed)
        corruption = Corruption(query_drop=args.query_drop, pose_noise_m=args.pose_noise_m,
                                pose_noise_deg=args.pose_noise_deg, seed=args.seed)
        verifier = Verifier.from_arguments(args.trust) if args.trust else None
    except ValueError as e:
        parser.error(str(e))
    if args.units is not None and args.units < 0:
        parser.error("--units must be >= 0")
    if args.max_age_ms <= 0:
        parser.error("--max-age-ms must be > 0")
    if args.rate is not None and args.rate <= 0:
        parser.error("--rate must be > 0")
    return VehicleConfig(scene=args.scene, report=args.report, fusion=args.fusion, link=link, corruption=corruption,
                         flow=not args.no_flow, dump=args.dump, video=args.video, record=args.record,
                         replay=args.replay, verifier=verifier, max_age_ms=args.max_age_ms, clock=args.clock,
                         rate=args.rate, seed=args.seed, vehicle_id=args.vehicle_id,
                         units=args.units, wait_infra_s=args.wait_infra, wait_ready_s=args.wait_ready,
                         verbose=args.verbose, zenoh=ZenohSettings.of_args(args, VEHICLE),
                         rotation_aware=not args.no_rotation_aware, fusion_mlp=args.fusion_mlp,
                         age_trust=not args.no_age_trust, pose_correction=not args.no_pose_correction,
                         perception=args.perception, perception_cache=args.perception_cache)


def main(argv: list[str] | None = None) -> NoReturn:
    config = parse(argv)
    use_node_threads()
    node_main("vehicle-node", lambda: 130 if VehicleNode(config).run().interrupted else 0,
              (SceneError, DatasetError, RecordingError, WeightsError, PerceptionError, TransportError))


if __name__ == "__main__":
    main()
