"""``infra-node``: replays the infrastructure side of a scene and publishes hybrid frames."""
from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="infra-node", description=__doc__)
    parser.add_argument("--scene", default="occluded-crossing",
                        help="built-in scene NAME[:SEED] or data-set root PATH[:SEQUENCE]")
    parser.parse_args(argv)
    parser.exit(2, "infra-node: the runtime is not built yet; only --help works\n")


if __name__ == "__main__":
    main()
