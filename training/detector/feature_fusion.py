"""Feature fusion in torch as the vehicle runs it (``models.fusion``), which the backbones train
through: the unit's features warped into the vehicle's grid and max-fused with the vehicle's own,
each side's gradient kept to its taught cells."""
from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn

from models.fusion import clear_ego_cells, vehicle_to_unit_pixels
from models.lidar.raster import RASTERS
from scenarios.dataset import INFRASTRUCTURE, VEHICLE

from .network import BevCenterNet


def unit_theta(T_inf_veh: np.ndarray) -> np.ndarray:
    """``T_inf_veh`` as the 2 x 3 map of ``torch.nn.functional.affine_grid`` (normalised coordinates,
    corners not aligned) from the vehicle's feature grid into the unit's: the resampling
    ``models.fusion.warp_features_to_vehicle`` does at inference."""
    veh, inf = RASTERS[VEHICLE].output, RASTERS[INFRASTRUCTURE].output
    (veh_rows, veh_cols), (inf_rows, inf_cols) = veh.shape, inf.shape
    from_normalised = np.array([[veh_cols / 2, 0.0, veh_cols / 2 - 0.5], [0.0, veh_rows / 2, veh_rows / 2 - 0.5],
                                [0.0, 0.0, 1.0]])
    to_normalised = np.array([[2 / inf_cols, 0.0, 1 / inf_cols - 1], [0.0, 2 / inf_rows, 1 / inf_rows - 1]])
    pixels = np.vstack([vehicle_to_unit_pixels(T_inf_veh, inf, veh), [0.0, 0.0, 1.0]])
    return to_normalised @ pixels @ from_normalised


@functools.lru_cache(maxsize=1)
def _off_ego() -> torch.Tensor:
    """1 on the vehicle's feature cells, 0 on the ego's own (which the warp clears)."""
    grid = RASTERS[VEHICLE].output
    return torch.from_numpy(clear_ego_cells(np.ones(grid.shape, np.float32), grid))


def fused_features(net: BevCenterNet, inputs: torch.Tensor, unit_inputs: torch.Tensor,
                   theta: torch.Tensor, taught: torch.Tensor | None = None) -> torch.Tensor:
    """Feature fusion as the vehicle runs it (``models.fusion``): each unit's features warped into
    the vehicle's grid (bilinear, 0 outside and on the ego's cells), max-fused with the vehicle's own.
    With ``taught``, each side's features get the gradient only on its cells there: otherwise the
    shared backbone learns to show, in the vehicle's own frames, objects only the unit saw."""
    own, theirs = net.backbone(inputs), net.backbone(unit_inputs)
    sampling = nn.functional.affine_grid(theta, list(own.shape), align_corners=False)
    warped = nn.functional.grid_sample(theirs, sampling, mode="bilinear", padding_mode="zeros", align_corners=False)
    if taught is not None:
        own, warped = (_taught_only(x, taught[:, i:i + 1]) for i, x in enumerate((own, warped)))
    return torch.maximum(own, warped * _off_ego())


def _taught_only(x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """``x``, with its gradient kept where ``keep`` is 1 and stopped where it is 0."""
    return x * keep + x.detach() * (1 - keep)
