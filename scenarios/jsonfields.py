"""Typed access to fields of the data set's JSON files, with errors that name file and field.

The released files store numbers as numbers or as strings, translations as flat
or 3x1 nested lists; these helpers accept every such variant and nothing else.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DatasetError


def load_json(path: Path) -> Any:
    try:
        with open(path, "rb") as f:
            return json.load(f)
    except FileNotFoundError:
        raise DatasetError(path, None, "file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, None, f"not valid JSON ({e})") from None
    except OSError as e:
        raise DatasetError(path, None, f"cannot read ({e.strerror})") from None


def get(obj: Any, key: str, path: Path, field: str | None = None) -> Any:
    field = field or key
    if not isinstance(obj, dict):
        raise DatasetError(path, field, f"expected an object holding '{key}', got {type(obj).__name__}")
    if key not in obj:
        raise DatasetError(path, field, "missing key")
    return obj[key]


def number(value: Any, path: Path, field: str) -> float:
    if isinstance(value, bool):
        raise DatasetError(path, field, f"expected a number, got {value!r}")
    if isinstance(value, (int, float)):
        out = float(value)
    elif isinstance(value, str):
        try:
            out = float(value.strip())
        except ValueError:
            raise DatasetError(path, field, f"not a number: {value!r}") from None
    else:
        raise DatasetError(path, field, f"expected a number, got {type(value).__name__}")
    if not math.isfinite(out):
        raise DatasetError(path, field, f"not finite: {value!r}")
    return out


def optional_number(value: Any, path: Path, field: str) -> float:
    """A number where the data set may also write ``""`` or null for zero (offsets)."""
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return 0.0
    return number(value, path, field)


def timestamp_us(value: Any, path: Path, field: str) -> int:
    """Integer microseconds, stored as an int or a string of digits."""
    if isinstance(value, bool):
        raise DatasetError(path, field, f"expected microseconds, got {value!r}")
    if isinstance(value, int):
        return value
    if isinstance(value, float) and value.is_integer():
        return int(value)
    if isinstance(value, str) and value.strip().isdigit():
        return int(value.strip())
    raise DatasetError(path, field, f"expected integer microseconds, got {value!r}")


def integer(value: Any, path: Path, field: str) -> int:
    out = number(value, path, field)
    if not out.is_integer():
        raise DatasetError(path, field, f"expected an integer, got {value!r}")
    return int(out)


def matrix(value: Any, shape: tuple[int, ...], path: Path, field: str) -> np.ndarray:
    """A numeric array of the given shape; nested or flat lists of numbers or numeric strings."""
    flat: list[Any] = []

    def walk(v: Any) -> None:
        if isinstance(v, (list, tuple)):
            for item in v:
                walk(item)
        else:
            flat.append(v)

    if not isinstance(value, (list, tuple)):
        raise DatasetError(path, field, f"expected a list of {int(np.prod(shape))} numbers, got {type(value).__name__}")
    walk(value)
    if len(flat) != int(np.prod(shape)):
        raise DatasetError(path, field, f"expected {'x'.join(map(str, shape))} numbers, got {len(flat)}")
    return np.array([number(v, path, field) for v in flat], dtype=np.float64).reshape(shape)
