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
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import zenoh

from .messages import WireError
from .spec import Preparing, ReplaySpec, answer_of

PREFIX = "v2x"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
INFRA, VEHICLE = "infra", "vehicle"
_KEY_UNSAFE = re.compile(r"[^A-Za-z0-9_.:=+-]")


def scene_key(scene: str | None) -> str:
    """A ``--scene`` value as one key chunk (slashes and wildcard characters replaced); None: any."""
    if scene is None:
        return "*"
    return _KEY_UNSAFE.sub("_", scene).strip("_") or "_"


def node_id(value: str) -> str:
    """A node's id as one key chunk (an ``argparse`` type): an ``ArgumentTypeError`` otherwise."""
    if not value or any(c in value for c in "/*$?#"):
        raise argparse.ArgumentTypeError(f"{value!r} is not one key chunk (non-empty, no / * $ ? #)")
    return value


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


@dataclass(frozen=True)
class ZenohSettings:
    """A node's session: peer or client, its endpoints, and whether it finds peers by multicast
    or uses shared memory. ``for_role`` gives a node's defaults: the infra-node listens on
    DEFAULT_ENDPOINT, the vehicle-node connects there."""

    mode: str = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    shared_memory: bool = False

    @classmethod
    def for_role(cls, role: str, **given) -> "ZenohSettings":
        """``role``'s settings: the endpoints given, or where none is, its default one."""
        if not given.get("listen") and not given.get("connect"):
            given = {**given, ("listen" if role == INFRA else "connect"): (DEFAULT_ENDPOINT,)}
        return cls(**given)

    @classmethod
    def of_args(cls, args: argparse.Namespace, role: str) -> "ZenohSettings":
        """The settings of the ``add_zenoh_arguments`` flags."""
        return cls.for_role(role, mode=args.mode, listen=tuple(args.listen or ()), connect=tuple(args.connect or ()),
                            multicast_scouting=args.multicast_scouting, shared_memory=args.shared_memory)

    def config(self) -> zenoh.Config:
        return zenoh_config(self.mode, list(self.listen), list(self.connect), self.multicast_scouting,
                            self.shared_memory)


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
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


def open_session(settings: ZenohSettings | zenoh.Config) -> zenoh.Session:
    zenoh.init_log_from_env_or("error")
    config = settings if isinstance(settings, zenoh.Config) else settings.config()
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        endpoints = {k: config.get_json(f"{k}/endpoints") for k in ("listen", "connect")}
        raise TransportError(f"cannot open a zenoh {config.get_json('mode')} session "
                             f"(listen {endpoints['listen']}, connect {endpoints['connect']}): "
                             f"{str(e).split(' at ')[0]}") from None


def spec_answers(session: zenoh.Session, key: str, say: Callable[[str], None] | None = None,
                 timeout_s: float = 1.0) -> Iterator[ReplaySpec | Preparing]:
    """What the spec queryables under ``key`` answer, each checked (``answer_of``); one that does
    not read is left out, and told to ``say`` if given."""
    for reply in session.get(key, timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            yield answer_of(reply.ok.payload.to_bytes())
        except WireError as e:
            if say is not None:
                say(f"ignoring a malformed spec: {e}")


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
