"""The one error type for malformed data-set files."""
from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """A data-set file is missing or malformed; names the file and the field."""

    def __init__(self, path: str | Path, field: str | None, reason: str):
        self.path = str(path)
        self.field = field
        self.reason = reason
        where = f"{self.path}: {field}" if field else self.path
        super().__init__(f"{where}: {reason}")


class CalibrationError(DatasetError):
    """A frame's calibration file missing or malformed; ``link`` names which (``lidar_to_novatel``...)."""

    def __init__(self, link: str, error: DatasetError):
        super().__init__(error.path, error.field, error.reason)
        self.link = link
