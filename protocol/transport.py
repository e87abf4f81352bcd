"""Zenoh session configuration and key expressions: the one place for both.

Keys, under one prefix per scene:

    v2x/<scene>/infra/<rsu_id>/hybrid   hybrid frames (agents, lanes, occupancy)
    v2x/<scene>/infra/<rsu_id>/tick     one small clock message per capture, sent even when
                                        the budget sent nothing (lockstep and loss counting)
    v2x/<scene>/infra/<rsu_id>/spec     queryable: the scene, its timeline and calibration
    v2x/<scene>/vehicle/<id>/progress   lockstep only: the scene time a vehicle has reached
    v2x/<scene>/vehicle/<id>/timeline   queryable: the replay spec a vehicle follows
    v2x/<scene>/alive/<role>/<id>       liveliness tokens of the nodes

Congestion control per channel, on purpose: hybrid frames and ticks BLOCK rather than
DROP, because DROP loses large messages silently under load; the vehicle drains its
subscriptions into bounded buffers at once, so a slow vehicle never blocks the
infrastructure, and whatever is lost anyway shows up as a sequence gap.
"""
from __future__ import annotations

import argparse
import json
import re
import threading

import zenoh

PREFIX = "v2x"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
INFRA, VEHICLE = "infra", "vehicle"
_KEY_UNSAFE = re.compile(r"[^A-Za-z0-9_.:=+-]")


def scene_key(scene: str | None) -> str:
    """A ``--scene`` value as one key chunk (slashes and wildcard characters replaced); None: any."""
    if scene is None:
        return "*"
    return _KEY_UNSAFE.sub("_", scene).strip("_") or "_"


def hybrid_key(scene: str | None, rsu_id: str = "*") -> str:
    return f"{PREFIX}/{scene_key(scene)}/infra/{rsu_id}/hybrid"


def tick_key(scene: str | None, rsu_id: str = "*") -> str:
    return f"{PREFIX}/{scene_key(scene)}/infra/{rsu_id}/tick"


def spec_key(scene: str | None, rsu_id: str = "*") -> str:
    return f"{PREFIX}/{scene_key(scene)}/infra/{rsu_id}/spec"


def progress_key(scene: str | None, vehicle_id: str = "*") -> str:
    """Lockstep flow control: the scene time up to which a vehicle needs data (JSON int, µs)."""
    return f"{PREFIX}/{scene_key(scene)}/vehicle/{vehicle_id}/progress"


def timeline_key(scene: str | None, vehicle_id: str = "*") -> str:
    """Queryable of a vehicle: the replay spec it follows, so a restarted infrastructure can rejoin."""
    return f"{PREFIX}/{scene_key(scene)}/vehicle/{vehicle_id}/timeline"


def alive_key(scene: str | None, role: str, node_id: str = "*") -> str:
    return f"{PREFIX}/{scene_key(scene)}/alive/{role}/{node_id}"


def node_of(key: str, role: str) -> str:
    """The node chunk after ``<role>`` in a key: ``infra/<rsu_id>/...``, ``alive/vehicle/<id>``."""
    parts = str(key).split("/")
    return parts[parts.index(role) + 1] if role in parts[:-1] else ""


def rsu_of(key: str) -> str:
    """The sender chunk of an ``infra/<rsu_id>/...`` key."""
    return node_of(key, INFRA)


def add_zenoh_arguments(parser: argparse.ArgumentParser, role: str) -> None:
    group = parser.add_argument_group("zenoh")
    group.add_argument("--mode", choices=("peer", "client"), default="peer")
    group.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help=f"endpoint to listen on (default for the infra-node: {DEFAULT_ENDPOINT})")
    group.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"endpoint to connect to (default for the vehicle-node: {DEFAULT_ENDPOINT})")
    group.add_argument("--multicast-scouting", action="store_true",
                       help="find peers by multicast (off by default, so runs on one machine never meet)")
    group.add_argument("--shared-memory", action="store_true",
                       help="let zenoh use shared memory on one host (off: behave like a network)")
    parser.set_defaults(zenoh_role=role)


def session_config(args: argparse.Namespace) -> zenoh.Config:
    """The session config from the ``add_zenoh_arguments`` flags and the node's role defaults."""
    listen, connect = args.listen, args.connect
    if listen is None and connect is None:
        listen, connect = ([DEFAULT_ENDPOINT], []) if args.zenoh_role == INFRA else ([], [DEFAULT_ENDPOINT])
    return zenoh_config(args.mode, listen or [], connect or [], args.multicast_scouting, args.shared_memory)


def zenoh_config(mode: str, listen: list[str], connect: list[str], multicast_scouting: bool = False,
                 shared_memory: bool = False) -> zenoh.Config:
    """A session's config: a node's (peer or client) or a router's, on explicit endpoints."""
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(mode))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    # retry a lost peer every second at most (zenoh's default backs off to 4 s), so that a restarted
    # infra-node (or router) is picked up again within about a second
    config.insert_json5("connect/retry", json.dumps({"period_init_ms": 250, "period_max_ms": 1000,
                                                      "period_increase_factor": 2}))
    config.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    config.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    return config


class TransportError(RuntimeError):
    """A session that could not be opened: a bad endpoint, or (a client) no router to reach."""


def open_session(args: argparse.Namespace | zenoh.Config) -> zenoh.Session:
    zenoh.init_log_from_env_or("error")
    config = args if isinstance(args, zenoh.Config) else session_config(args)
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        endpoints = {k: config.get_json(f"{k}/endpoints") for k in ("listen", "connect")}
        raise TransportError(f"cannot open a zenoh {config.get_json('mode')} session "
                             f"(listen {endpoints['listen']}, connect {endpoints['connect']}): "
                             f"{str(e).split(' at ')[0]}") from None


class LivelinessWatch:
    """The set of live tokens under a key expression, kept current by a liveliness subscriber."""

    def __init__(self, session: zenoh.Session, key_expr: str, on_change=None):
        self._lock = threading.Lock()
        self.alive: set[str] = set()
        self.gone: list[str] = []
        self._on_change = on_change
        self._subscriber = session.liveliness().declare_subscriber(key_expr, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(key)
            else:
                self.alive.discard(key)
                self.gone.append(key)
        if self._on_change is not None:
            self._on_change()

    def any(self) -> bool:
        with self._lock:
            return bool(self.alive)

    def ids(self) -> set[str]:
        """The ids of the live nodes (the last chunk of their tokens' keys)."""
        with self._lock:
            return {key.rsplit("/", 1)[-1] for key in self.alive}

    def vanished(self) -> bool:
        """Every token seen so far has gone (False while none has been seen yet)."""
        with self._lock:
            return bool(self.gone) and not self.alive
