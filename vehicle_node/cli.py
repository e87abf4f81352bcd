"""``vehicle-node``: receives hybrid frames, fuses them with its own perception and plans."""
from __future__ import annotations

import argparse


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="vehicle-node", description=__doc__)
    parser.add_argument("--scene", help="built-in scene NAME[:SEED] or data-set root PATH[:SEQUENCE]")
    parser.parse_args(argv)
    parser.exit(2, "vehicle-node: the runtime is not built yet; only --help works\n")


if __name__ == "__main__":
    main()
