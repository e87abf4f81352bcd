"""Point clouds as PCD files, the way the data set's own tools write and read them (through ``pypcd4``).

Written: ``VERSION 0.7``, ``FIELDS x y z intensity``, ``SIZE 4 4 4 4``, ``TYPE F F F F``,
``DATA binary_compressed``, intensity stored 0-255. Read: every PCD encoding (ascii, binary,
binary_compressed), fields beyond ``x y z intensity`` (``ring``, ``timestamp``...) ignored,
rows holding a NaN dropped, as the data set's readers drop them.
"""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from .errors import DatasetError

FIELDS = ("x", "y", "z", "intensity")
ENCODINGS = ("ascii", "binary", "binary_compressed")
WRITTEN_ENCODING = "binary_compressed"  # the data set's writers


def write_pcd(path: str | Path, points: np.ndarray, encoding: str = WRITTEN_ENCODING) -> None:
    """Write ``(N, 4)`` points ``x y z intensity`` as float32 in ``encoding``."""
    if encoding not in ENCODINGS:
        raise ValueError(f"unknown PCD encoding {encoding!r}; one of {', '.join(ENCODINGS)}")
    points = np.asarray(points, dtype=np.float32)
    if points.ndim != 2 or points.shape[1] != len(FIELDS):
        raise ValueError(f"expected (N, {len(FIELDS)}) points x y z intensity, got shape {points.shape}")
    from pypcd4 import Encoding, PointCloud  # here, not at the top: it imports pydantic (0.2 s), which a node
                                            # reading no clouds should not wait for
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    PointCloud.from_xyzi_points(points).save(path, encoding=Encoding(encoding))


# the header of the files the data set's writers (and write_pcd) produce, less POINTS/WIDTH/HEIGHT
_OWN_LAYOUT = {"FIELDS": " ".join(FIELDS), "SIZE": "4 4 4 4", "TYPE": "F F F F", "DATA": WRITTEN_ENCODING}


def read_pcd(path: str | Path) -> np.ndarray:
    """The ``(N, 4)`` float32 points ``x y z intensity`` of a PCD file in any encoding, without NaN rows.

    A missing, unreadable or malformed file is a ``DatasetError`` naming it.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(path, None, "point cloud file not found")
    try:
        header, body = _split_header(path.read_bytes())
        points = _own_layout(header, body) if _is_own_layout(header) else _any_layout(path, header)
    except DatasetError:
        raise
    except Exception as e:  # pypcd4 and lzf raise what they meet: a bad header, short data, bad compression
        raise DatasetError(path, None, f"not a readable PCD file ({type(e).__name__}: {e})") from None
    return points[~np.isnan(points).any(axis=1)] if np.isnan(points).any() else points


def _split_header(data: bytes) -> tuple[dict[str, str], memoryview]:
    header: dict[str, str] = {}
    at = 0
    for _ in range(32):  # a header is a dozen lines; DATA ends it
        end = data.find(b"\n", at)
        if end < 0:
            break
        line = data[at:end].decode("ascii").strip()
        at = end + 1
        if line and not line.startswith("#"):
            key, _, value = line.partition(" ")
            header[key.upper()] = " ".join(value.split())
        if line.upper().startswith("DATA"):
            return header, memoryview(data)[at:]
    raise ValueError("no DATA line in the header")


def _is_own_layout(header: dict[str, str]) -> bool:
    return all(header.get(k) == v for k, v in _OWN_LAYOUT.items()) and header.get("COUNT", "1 1 1 1") == "1 1 1 1"


def _own_layout(header: dict[str, str], body: memoryview) -> np.ndarray:
    """The data set's own files, decoded directly: their columns are x, y, z and intensity, float32,
    one after the other in one LZF block (pypcd4 would copy them through a record array first)."""
    import lzf

    n = int(header["POINTS"])
    if n == 0:
        return np.zeros((0, 4), np.float32)
    compressed, size = struct.unpack_from("II", body)
    if size != 16 * n or len(body) < 8 + compressed:
        raise ValueError(f"{n} points need {16 * n} bytes; the data holds {size} ({compressed} compressed, "
                         f"{len(body) - 8} there)")
    raw = lzf.decompress(bytes(body[8:8 + compressed]), size)
    if raw is None or len(raw) != size:
        raise ValueError("the compressed data does not decompress to its size")
    return np.frombuffer(raw, np.float32).reshape(4, n).T.copy()


def _any_layout(path: Path, header: dict[str, str]) -> np.ndarray:
    """Any other encoding, field order, type or extra field, through pypcd4."""
    from pypcd4 import PointCloud  # here, not at the top: see write_pcd

    cloud = PointCloud.from_path(path)
    missing = [f for f in FIELDS if f not in cloud.fields]
    if missing:
        raise DatasetError(path, "FIELDS", f"no {' '.join(missing)} field (has {' '.join(cloud.fields)})")
    columns = [np.asarray(cloud.pc_data[f]) for f in FIELDS]
    if any(c.ndim != 1 for c in columns):
        raise DatasetError(path, "COUNT", "x y z intensity must have COUNT 1")
    return np.stack(columns, axis=1).astype(np.float32, copy=False)


def pcd_header(path: str | Path) -> dict[str, str]:
    """The header of a PCD file, keyword -> the rest of its line (``FIELDS``, ``DATA``...)."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            return _split_header(f.read(8192))[0]  # a header is a dozen short lines
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise DatasetError(path, None, f"not a readable PCD header ({type(e).__name__}: {e})") from None
