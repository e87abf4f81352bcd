"""A hostile peer for the tests: listens on ENDPOINT and publishes garbage on an infrastructure's
keys for a while, to whoever connects.

    python tests/garbage_publisher.py ENDPOINT SCENE SECONDS

Random bytes, truncated and bit-flipped copies of a real encoded frame, and well-formed frames
under another rsu id, on the real rsu's hybrid and tick keys and under the other id's.
"""
import sys
import time

import numpy as np
import zenoh

from protocol.codec import encode
from protocol.messages import HybridFrame, Tick
from protocol.transport import hybrid_key, tick_key

endpoint, scene, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
rng = np.random.default_rng(7)
real = encode(HybridFrame("rsu-0", 3, 1626155122500000, np.eye(4))).payload
forged = [encode(HybridFrame("rsu-evil", 3, 1626155122500000, np.eye(4))).payload,
          encode(Tick("rsu-0", 999, 1626155199000000, True, True)).payload]  # a final tick from far ahead


def garbage() -> bytes:
    kind = rng.integers(4)
    if kind == 0:
        return rng.bytes(int(rng.integers(1, 4096)))
    if kind == 1:
        return real[: int(rng.integers(1, len(real)))]
    if kind == 2:
        flipped = bytearray(real)
        flipped[int(rng.integers(len(flipped)))] ^= 1 << int(rng.integers(8))
        return bytes(flipped)
    return forged[int(rng.integers(len(forged)))]


config = zenoh.Config()
config.insert_json5("mode", '"peer"')
config.insert_json5("listen/endpoints", f'["{endpoint}"]')  # the vehicle connects here too
config.insert_json5("scouting/multicast/enabled", "false")
sent = 0
with zenoh.open(config) as session:
    keys = [hybrid_key(scene, "rsu-0"), tick_key(scene, "rsu-0"), hybrid_key(scene, "rsu-evil")]
    publishers = [session.declare_publisher(k) for k in keys]
    print(f"listening on {endpoint}", flush=True)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and sent < 5000:
        publishers[sent % len(publishers)].put(garbage())
        sent += 1
        time.sleep(0.005)
print(sent)
