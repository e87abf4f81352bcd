"""``v2x-router``: a Zenoh router between roadside units and vehicles, the router mode of the
zenoh package itself (nothing of the routing is written here). Nodes reach it as clients
(``--mode client --connect ENDPOINT``); routers link up with ``--connect`` to another router's
``--listen`` endpoint, so that a longer road is a chain of them. Until Ctrl-C or SIGTERM; on
the way out it says the CPU time it used (the scale benchmark reads it)."""
from __future__ import annotations

import argparse
import time
from typing import NoReturn

from .process import Console, node_main
from .transport import DEFAULT_ENDPOINT, TransportError, open_session, zenoh_config

CONSOLE = Console("v2x-router")


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="v2x-router", description=__doc__)
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"endpoint the nodes and other routers connect to (default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                        help="another router's endpoint to link up with (repeatable)")
    parser.add_argument("--multicast-scouting", action="store_true",
                        help="find routers by multicast (off by default, so runs on one machine never meet)")
    args = parser.parse_args(argv)
    args.listen = args.listen or [DEFAULT_ENDPOINT]
    return args


def route(args: argparse.Namespace) -> int:
    started = time.process_time()
    with open_session(zenoh_config("router", args.listen, args.connect, args.multicast_scouting)) as session:
        CONSOLE.say(f"routing as {session.info.zid()} on {', '.join(args.listen)}"
                    + (f", linked to {', '.join(args.connect)}" if args.connect else ""))
        try:
            while True:
                time.sleep(3600)   # the work is zenoh's, on its own threads
        finally:
            CONSOLE.say(f"cpu {time.process_time() - started:.3f} s")


def main(argv: list[str] | None = None) -> NoReturn:
    args = parse(argv)
    node_main("v2x-router", lambda: route(args), (TransportError,))


if __name__ == "__main__":
    main()
