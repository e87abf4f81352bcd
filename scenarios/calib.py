"""Calibration files and the vehicle-infrastructure pose chain (the one place for it).

Every calibration file maps A to B as ``p_B = R p_A + t``; here it becomes the
4x4 ``T_A_B``. The chain of the real data set:

    T_veh_world = novatel_to_world @ lidar_to_novatel
    T_inf_world = virtuallidar_to_world
    T_inf_veh   = inv(T_veh_world) @ T_inf_world

``system_error_offset`` (metres) corrects it: on V2X-Seq-SPD it is added to the
x and y of the translation of ``T_inf_veh``; on DAIR-V2X-C to the world
translation of the infrastructure.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import DatasetError
from .geometry import invert, make_transform
from .jsonfields import get, load_json, matrix, optional_number

SPD = "v2x-seq-spd"
DAIR_V2X_C = "dair-v2x-c"


def parse_transform(obj: Any, path: Path) -> np.ndarray:
    """``{"rotation", "translation"}``, possibly wrapped in ``{"transform": ...}``."""
    field = ""
    if isinstance(obj, dict) and "transform" in obj and "rotation" not in obj:
        obj, field = obj["transform"], "transform."
    rotation = matrix(get(obj, "rotation", path, field + "rotation"), (3, 3), path, field + "rotation")
    translation = matrix(get(obj, "translation", path, field + "translation"), (3,), path, field + "translation")
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-3):
        raise DatasetError(path, field + "rotation", "not a rotation matrix (R @ R.T != I)")
    if np.linalg.det(rotation) <= 0.0:
        raise DatasetError(path, field + "rotation", "not a rotation matrix (a reflection, det(R) < 0)")
    return make_transform(rotation, translation)


def read_transform(path: Path) -> np.ndarray:
    return parse_transform(load_json(path), path)


def read_intrinsics(path: Path) -> np.ndarray:
    """The 3x3 camera matrix from ``cam_K`` (9 numbers) or ``P`` (3x4)."""
    obj = load_json(path)
    if isinstance(obj, dict) and "cam_K" in obj:
        return matrix(obj["cam_K"], (3, 3), path, "cam_K")
    if isinstance(obj, dict) and "P" in obj:
        return matrix(obj["P"], (3, 4), path, "P")[:, :3].copy()
    raise DatasetError(path, "cam_K", "missing key (neither cam_K nor P present)")


def read_offset(value: Any, path: Path, field: str = "system_error_offset") -> tuple[float, float]:
    """``{"delta_x", "delta_y"}`` with numbers, numeric strings or ``""``; or a bare 0 / ``""``."""
    if isinstance(value, dict):
        return (optional_number(get(value, "delta_x", path, f"{field}.delta_x"), path, f"{field}.delta_x"),
                optional_number(get(value, "delta_y", path, f"{field}.delta_y"), path, f"{field}.delta_y"))
    if optional_number(value, path, field) == 0.0:
        return (0.0, 0.0)
    raise DatasetError(path, field, f"expected {{delta_x, delta_y}} or 0, got {value!r}")


@dataclass(frozen=True)
class PoseChain:
    """Each link of the vehicle-infrastructure chain for one cooperative pair, and the result."""

    variant: str
    lidar_to_novatel: np.ndarray
    novatel_to_world: np.ndarray
    virtuallidar_to_world: np.ndarray
    system_error_offset: tuple[float, float]

    @property
    def T_veh_world(self) -> np.ndarray:
        return self.novatel_to_world @ self.lidar_to_novatel

    @property
    def T_inf_world(self) -> np.ndarray:
        """The infrastructure pose, with the DAIR-V2X-C world-translation correction applied."""
        T = self.virtuallidar_to_world.copy()
        if self.variant == DAIR_V2X_C:
            T[0, 3] += self.system_error_offset[0]
            T[1, 3] += self.system_error_offset[1]
        return T

    @property
    def T_inf_veh(self) -> np.ndarray:
        T = invert(self.T_veh_world) @ self.T_inf_world
        if self.variant == SPD:
            T[0, 3] += self.system_error_offset[0]
            T[1, 3] += self.system_error_offset[1]
        return T

    def as_dict(self) -> dict:
        lists = lambda T: np.round(T, 9).tolist()  # noqa: E731 - tidy JSON, far below calibration precision
        return {
            "variant": self.variant,
            "lidar_to_novatel": lists(self.lidar_to_novatel),
            "novatel_to_world": lists(self.novatel_to_world),
            "T_veh_world": lists(self.T_veh_world),
            "virtuallidar_to_world": lists(self.virtuallidar_to_world),
            "T_inf_world": lists(self.T_inf_world),
            "system_error_offset": {"delta_x": self.system_error_offset[0], "delta_y": self.system_error_offset[1]},
            "T_inf_veh": lists(self.T_inf_veh),
        }
