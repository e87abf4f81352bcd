"""Encoding and decoding of wire messages: msgpack, arrays as raw little-endian bytes, never pickles.

A message is one map ``{"v", "kind", "sender", "seq", "t_i", ...}``. A hybrid frame adds ``"pose"``
and one entry per channel: nil, or a bin holding that channel's own msgpack map, so that a channel's
byte count is exactly the length of its bin and a channel can be unpacked and validated on its own.
An array is a map ``{"dtype": "<f4", "shape": [...], "data": <bin>}``; the fields whose spec says so
(the occupancy map and its flow, mostly empty) carry a zstd frame as data, whose header must declare
exactly the size the shape needs: it is inflated to that size and never beyond.

Decoded arrays are read-only views into the bins msgpack unpacked (no copy); copy one to change it.
"""
from __future__ import annotations

import math
import reprlib
import threading
from collections.abc import Collection
from dataclasses import dataclass, fields

import msgpack
import numpy as np
import zstandard

from protocol.messages import (
    CHANNEL_TYPES,
    CHANNELS,
    MAX_PAYLOAD_BYTES,
    MAX_SENDER_LEN,
    SCHEMA_VERSION,
    ArraySpec,
    Channel,
    HybridFrame,
    Reason,
    Tick,
    WireError,
    check_type,
)

_KINDS = {cls.KIND: cls for cls in (HybridFrame, Tick)}
_ENVELOPE = ("v", "kind")
_ARRAY_KEYS = ("dtype", "shape", "data")
# The fastest level, and on the uint8 map also the smallest: over the bench scene's frames, 2.6 kB
# against zlib level 1's 3.4 kB, compressed 3 times and inflated 4 times as fast.
ZSTD_LEVEL = 1
_WIRE_KEYS = {"T_inf_world": "pose"}  # the fields whose key on the wire is not their name
# For each record type, its wire keys and the field each one fills.
_FIELDS = {cls: {_WIRE_KEYS.get(f.name, f.name): f.name for f in fields(cls)}
           for cls in (*_KINDS.values(), *CHANNEL_TYPES.values())}
# No msgpack header can make the unpacker preallocate beyond these, made from the schema: its
# largest map is a record's with the envelope, its only lists are array shapes, and its longest
# string is the sender, of up to 4 UTF-8 bytes per character. The headroom lets a few stray keys,
# or a short list where an array belongs (a pose as 16 numbers), be refused by name.
_HEADROOM = 16
_UNPACK_LIMITS = dict(max_str_len=4 * MAX_SENDER_LEN,
                      max_array_len=_HEADROOM + max(len(spec.shape) for cls in _FIELDS for spec in cls.ARRAYS.values()),
                      max_map_len=_HEADROOM + len(_ENVELOPE) + max(map(len, _FIELDS.values())),
                      max_bin_len=MAX_PAYLOAD_BYTES, max_ext_len=0)


@dataclass(frozen=True)
class Encoded:
    """A payload and its size by part: each channel's bin (0 when absent) and the header, all the rest."""

    payload: bytes
    channel_bytes: dict[str, int]

    @property
    def total(self) -> int:
        return len(self.payload)


class _Zstd(threading.local):
    """One compressor and one decompressor per thread: zstandard's contexts are not thread-safe."""

    def __init__(self):
        self.compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)  # declares the content size
        self.decompressor = zstandard.ZstdDecompressor()


_ZSTD = _Zstd()


def encode(message: HybridFrame | Tick) -> Encoded:
    document = {"v": SCHEMA_VERSION, "kind": message.KIND, **_pack_record(message)}
    payload = msgpack.packb(document, use_bin_type=True)
    return Encoded(payload, _channel_bytes(document, len(payload)))


@dataclass(frozen=True)
class Decoded:
    """A message as :func:`decode_channels` read it: the channels that did not validate are None in
    ``message`` and named, with why, in ``refused_channels``."""

    message: HybridFrame | Tick
    channel_bytes: dict[str, int]
    refused_channels: dict[str, WireError]


def decode(payload: bytes) -> tuple[HybridFrame | Tick, dict[str, int]]:
    """The message in ``payload`` and its size by part, as :attr:`Encoded.channel_bytes`; a
    message with any invalid part is refused.

    Raises nothing but :class:`WireError`, whatever the bytes.
    """
    decoded = _decode(payload, None)
    return decoded.message, decoded.channel_bytes


def decode_channels(payload: bytes) -> Decoded:
    """As :func:`decode`, but a hybrid frame's channel that does not validate is left out rather
    than refusing the frame: the channels are independent, so a broken occupancy map never costs
    the agent queries. What every channel depends on (envelope, sender, seq, t_i, pose, fusion)
    still refuses the whole message.
    """
    return _decode(payload, {})


def _decode(payload: bytes, refused: dict[str, WireError] | None) -> Decoded:
    """With ``refused`` None, the first invalid part refuses the message."""
    check_type("payload", payload, bytes)
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(Reason.TOO_LARGE, f"payload: {len(payload)} bytes, over the limit of {MAX_PAYLOAD_BYTES}")
    document = _unpack(payload, "payload")
    for key in _ENVELOPE:
        if key not in document:
            raise WireError(Reason.MISSING_FIELD, f"{key}: missing")
    version, kind = document["v"], document["kind"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise WireError(Reason.VERSION, f"v: version {reprlib.repr(version)}, only {SCHEMA_VERSION} is known")
    cls = _KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise WireError(Reason.KIND, f"kind: {reprlib.repr(kind)} is not one of {tuple(_KINDS)}")
    body = {key: value for key, value in document.items() if key not in _ENVELOPE}
    message = _decode_record(cls, body, "", refused)
    return Decoded(message, _channel_bytes(document, len(payload)), refused or {})


def _channel_bytes(document: dict, payload_bytes: int) -> dict[str, int]:
    sizes = {name: len(value) if isinstance(value := document.get(name), bytes) else 0 for name in CHANNELS}
    return {**sizes, "header": payload_bytes - sum(sizes.values())}


def _pack_record(record: HybridFrame | Tick | Channel) -> dict:
    return {key: _pack_value(getattr(record, name), record.ARRAYS.get(name))
            for key, name in _FIELDS[type(record)].items()}


def _pack_value(value: object, spec: ArraySpec | None) -> object:
    if isinstance(value, np.ndarray):  # msgpack packs the memoryview as a bin without copying it first
        data = np.ascontiguousarray(value).data
        if spec is not None and spec.compressed:
            data = _ZSTD.compressor.compress(data)
        return {"dtype": value.dtype.str, "shape": list(value.shape), "data": data}
    if isinstance(value, Channel):
        return msgpack.packb(_pack_record(value), use_bin_type=True)
    return value


def _unpack(data: bytes, where: str) -> dict:
    try:
        document = msgpack.unpackb(data, raw=False, strict_map_key=True, **_UNPACK_LIMITS)
    except (ValueError, msgpack.UnpackException) as error:  # ValueError covers trailing data, depth, UTF-8
        raise WireError(Reason.MALFORMED, f"{where}: not one msgpack object within the limits ({error})") from error
    if not isinstance(document, dict):
        raise WireError(Reason.MALFORMED, f"{where}: a {type(document).__name__}, not a map")
    return document


def _check_keys(document: dict, expected: Collection[str], where: str) -> None:
    for key in expected:
        if key not in document:
            raise WireError(Reason.MISSING_FIELD, f"{_label(where, key)}: missing")
    for key in document:
        if key not in expected:
            raise WireError(Reason.UNKNOWN_FIELD, f"{where or 'message'}: unexpected field {reprlib.repr(key)}")


def _label(where: str, key: str) -> str:
    return f"{where}.{key}" if where else key


def _decode_record(cls: type, document: dict, where: str, refused: dict | None = None) -> HybridFrame | Tick | Channel:
    """Build ``cls`` from its map; its own validation then checks what only it knows (types, values).
    A channel that does not validate is None in the result and its error goes into ``refused``
    (without ``refused``, it refuses the record)."""
    wire = _FIELDS[cls]
    _check_keys(document, wire, where)
    sizes: dict[str, int] = {}
    values = {}
    for key, name in wire.items():
        value, label = document[key], _label(where, key)
        if name in cls.ARRAYS:
            if value is not None or not cls.ARRAYS[name].optional:
                value = _decode_array(value, cls.ARRAYS[name], label, sizes)
        elif name in CHANNEL_TYPES and value is not None:
            try:
                check_type(label, value, bytes)
                value = _decode_record(CHANNEL_TYPES[name], _unpack(value, label), label)
            except WireError as error:
                if refused is None:
                    raise
                refused[name] = error
                value = None
        values[name] = value
    return cls(**values)


def _decode_array(value: object, spec: ArraySpec, label: str, sizes: dict[str, int]) -> np.ndarray:
    check_type(label, value, dict)
    _check_keys(value, _ARRAY_KEYS, label)
    dtype, shape, data = value["dtype"], value["shape"], value["data"]
    check_type(f"{label}.dtype", dtype, str)
    spec.check_dtype(label, dtype)  # before np.dtype() ever sees a string from the wire
    check_type(f"{label}.shape", shape, list)
    for size in shape:
        check_type(f"{label}.shape", size, int)
    spec.check_shape(label, tuple(shape), sizes)  # bounds every size before anything is sized by them
    check_type(f"{label}.data", data, bytes)
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if spec.compressed:
        data = _inflate(data, expected, label)
    if len(data) != expected:
        raise WireError(Reason.SHAPE, f"{label}: {len(data)} bytes of data, shape {shape} needs {expected}")
    return np.frombuffer(data, dtype).reshape(shape)


def _inflate(data: bytes, expected: int, label: str) -> bytes:
    """A zstd frame inflated to exactly ``expected`` bytes. Its header's content size is checked
    before anything is allocated (zstandard allocates what the header declares), so a bomb is
    refused unopened; zstd itself refuses a frame whose content differs from its declared size."""
    try:
        declared = zstandard.frame_content_size(data)
    except zstandard.ZstdError as error:
        raise WireError(Reason.MALFORMED, f"{label}: not a zstd frame ({error})") from None
    if declared != expected:
        size = "no content size" if declared == zstandard.CONTENTSIZE_UNKNOWN else f"{declared} bytes"
        raise WireError(Reason.SHAPE, f"{label}: the zstd frame declares {size}, its shape needs {expected}")
    try:
        return _ZSTD.decompressor.decompress(data, max_output_size=expected, allow_extra_data=False)
    except zstandard.ZstdError as error:
        raise WireError(Reason.MALFORMED, f"{label}: the zstd frame does not inflate ({error})") from None
