"""Feature fusion in torch as the vehicle runs it (``models.fusion``, the detector's fusion graph),
which the backbones and the fusion train through: the unit's features warped into the vehicle's
grid with where they have cells, sent whole (feature fusion) or only where the unit's heads are
confident (where2comm), fused with the vehicle's own by the learned fusion, each side's backbone's
gradient kept to its taught cells."""
from __future__ import annotations

import functools

import numpy as np
import torch
from torch import nn

from models.fusion import clear_ego_cells, vehicle_to_unit_pixels
from models.lidar.heads import MIN_SCORE, NUM_CLASSES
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


def fused_features(net: BevCenterNet, inputs: torch.Tensor, unit_inputs: torch.Tensor, theta: torch.Tensor,
                   context: torch.Tensor, sparse: torch.Tensor | None = None,
                   taught: torch.Tensor | None = None) -> torch.Tensor:
    """Feature fusion as the vehicle runs it: each unit's features (of the samples ``sparse`` marks,
    only the cells where2comm sends at its default threshold, the heads' own of an object) warped
    into the vehicle's grid (bilinear, 0 outside and on the ego's cells) with where they have
    cells, fused with the vehicle's own by ``net.fusion`` told ``context``
    (``models.lidar.detector.fusion_context``). With ``taught``, each side's backbone gets the
    gradient only on its cells there: otherwise the shared backbone learns to show, in the
    vehicle's own frames, objects only the unit saw."""
    own, theirs = net.backbone(inputs), net.backbone(unit_inputs)
    cells = torch.ones_like(theirs[:, :1])
    if sparse is not None:
        with torch.no_grad():
            confident = (torch.sigmoid(net.heads(theirs)[:, :NUM_CLASSES]).amax(1, keepdim=True) >= MIN_SCORE).float()
        cells = torch.where(sparse[:, None, None, None] > 0, confident, cells)
        theirs = theirs * cells
    sampling = nn.functional.affine_grid(theta, list(own.shape), align_corners=False)
    warped, coverage = (nn.functional.grid_sample(x, sampling, mode="bilinear", padding_mode="zeros",
                                                  align_corners=False) * _off_ego() for x in (theirs, cells))
    if taught is not None:
        own, warped = (_taught_only(x, taught[:, i:i + 1]) for i, x in enumerate((own, warped)))
    return net.fusion(own, warped, coverage, context)


def _taught_only(x: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """``x``, with its gradient kept where ``keep`` is 1 and stopped where it is 0."""
    return x * keep + x.detach() * (1 - keep)
