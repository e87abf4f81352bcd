"""``--record`` and ``--replay``: every message as it arrived, and the frame it was taken in for.

A recording is a msgpack stream: a header (the scene and the replay spec), then one record per
vehicle frame with the messages the vehicle took in before processing it (key, payload,
attachment, arrival wall time) and whether the infrastructure's liveliness was gone, then the
messages taken in after the last frame. Replaying feeds the same messages at the same frames
through the same checks, so the run's results are identical, without zenoh or waiting.
"""
from __future__ import annotations

from pathlib import Path

import msgpack

from protocol.spec import ReplaySpec

from .inbox import Arrival

FORMAT = "v2x-vehicle-recording/1"


class RecordingError(ValueError):
    """A recording that cannot be replayed; names the file."""


class Recorder:
    def __init__(self, path: Path, scene: str, spec: ReplaySpec | None):
        self._file = open(path, "wb")
        self._packer = msgpack.Packer(use_bin_type=True)
        self._pending: list[Arrival] = []
        self._write({"format": FORMAT, "scene": scene, "spec": None if spec is None else spec.to_json()})

    def _write(self, record: dict) -> None:
        self._file.write(self._packer.pack(record))

    def took_in(self, items: list[Arrival]) -> None:
        self._pending.extend(items)

    def frame_done(self, t_v: int | None, infra_gone: bool) -> None:
        """Close the record of frame ``t_v`` (None: what came in after the last frame)."""
        self._write({"t_v": t_v, "gone": infra_gone,
                     "items": [[a.key, a.payload, a.attachment, a.wall_us] for a in self._pending]})
        self._pending = []
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class Playback:
    """A recording read back: its scene and spec, then one frame record after another."""

    def __init__(self, path: Path):
        try:
            self._file = open(path, "rb")
            self._unpacker = msgpack.Unpacker(self._file, raw=False, max_buffer_size=64 * 1024 * 1024)
            header = next(self._unpacker)
        except (StopIteration, ValueError, msgpack.UnpackException) as e:
            raise RecordingError(f"{path}: not a vehicle recording ({e})") from None
        except OSError as e:
            raise RecordingError(f"{path}: cannot read ({e.strerror})") from None
        if not isinstance(header, dict) or header.get("format") != FORMAT:
            raise RecordingError(f"{path}: not a {FORMAT} file")
        self.path = path
        self.scene = header["scene"]
        self.spec = None if header["spec"] is None else ReplaySpec.from_json(header["spec"])

    def next_frame(self, t_v: int | None) -> tuple[list[Arrival], bool] | None:
        """The messages taken in for frame ``t_v`` and whether the infrastructure was gone; None
        where the recording ends (the recorded run was stopped there)."""
        try:
            record = next(self._unpacker)
        except StopIteration:
            return None
        if record.get("t_v") != t_v:
            raise RecordingError(f"{self.path}: holds frame {record.get('t_v')} where {t_v} was expected "
                                 "(replay with the scene and flags it was recorded with)")
        return [Arrival(*item) for item in record["items"]], bool(record["gone"])

    def close(self) -> None:
        self._file.close()
