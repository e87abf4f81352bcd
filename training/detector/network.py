"""The detector's network in torch: the backbone (the raster to the BEV features), the heads'
1 x 1 convolution and the occupancy head, their biases at the priors CenterNet starts from, and
feature fusion's learned fusion."""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from models.lidar.detector import CONTEXT, FEATURES
from models.lidar.heads import HEADS, NUM_CLASSES
from models.lidar.occupancy import OCCUPANCY_LOGITS
from models.lidar.raster import CHANNELS

WIDTHS = (16, 32, 64)
HEAT_PRIOR = 0.05          # the heat maps' initial probability (CenterNet's bias initialisation)
OCCUPIED_PRIOR = 0.02      # and the occupancy's: the share of a frame's cells under a labelled footprint


def _conv(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class BevBackbone(nn.Module):
    """The raster to the BEV features at stride 4: what feature fusion sends and queries are read from."""

    def __init__(self, widths: tuple[int, int, int] = WIDTHS):
        super().__init__()
        a, b, c = widths
        self.stage1 = _conv(len(CHANNELS), a, 2)
        self.stage2 = nn.Sequential(_conv(a, b, 2), _conv(b, b, 1))
        self.stage3 = nn.Sequential(_conv(b, c, 2), _conv(c, c, 1))
        self.up = nn.Sequential(nn.ConvTranspose2d(c, b, 2, 2, bias=False), nn.BatchNorm2d(b), nn.ReLU(inplace=True))
        self.join = _conv(2 * b, FEATURES, 1)

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        x2 = self.stage2(self.stage1(raster))
        return self.join(torch.cat([x2, self.up(self.stage3(x2))], 1))


FUSION_WIDTH = 32


class FeatureFusionNet(nn.Module):
    """A unit's features warped into the vehicle's grid fused with the vehicle's own: F-Cooper's
    maxout plus a correction learned from both maps, where the unit's has cells, and what
    ``models.lidar.detector.fusion_context`` says of it (its yaw in the vehicle's frame, whose axes
    its channels encode directions in, and its age), two 3 x 3 convolutions and a 1 x 1 one. The
    correction is 0 where the unit's map has no cells, so there the vehicle's features stay its
    own, and it starts at 0 everywhere: training begins at the maxout."""

    def __init__(self):
        super().__init__()
        self.body = nn.Sequential(_conv(2 * FEATURES + 1 + CONTEXT, FUSION_WIDTH, 1),
                                  _conv(FUSION_WIDTH, FUSION_WIDTH, 1), nn.Conv2d(FUSION_WIDTH, FEATURES, 1))
        with torch.no_grad():
            self.body[-1].weight.zero_()
            self.body[-1].bias.zero_()

    def forward(self, own: torch.Tensor, warped: torch.Tensor, coverage: torch.Tensor,
                context: torch.Tensor) -> torch.Tensor:
        """``own``, ``warped`` ``(B, FEATURES, R, C)``, ``coverage`` ``(B, 1, R, C)``, ``context`` ``(B, CONTEXT)``."""
        told = context[:, :, None, None] * coverage
        correction = self.body(torch.cat([own, warped, coverage, told], 1)) * coverage
        return torch.relu(torch.maximum(own, warped) + correction)


class BevCenterNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = BevBackbone()
        self.fusion = FeatureFusionNet()
        self.heads = nn.Conv2d(FEATURES, HEADS, 1)
        # P0 at the raster's 0.4 m: a logit per sub-cell of each output cell (``OCCUPANCY_LOGITS``)
        self.occupancy = nn.Sequential(_conv(FEATURES, FEATURES, 1), nn.Conv2d(FEATURES, OCCUPANCY_LOGITS, 1))
        with torch.no_grad():
            self.heads.bias.zero_()
            self.heads.bias[:NUM_CLASSES] = float(np.log(HEAT_PRIOR / (1 - HEAT_PRIOR)))
            self.occupancy[-1].bias.fill_(float(np.log(OCCUPIED_PRIOR / (1 - OCCUPIED_PRIOR))))

    def forward(self, raster: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The heads' maps and the occupancy logits (per output cell) of a batch of rasters."""
        return self.decode(self.backbone(raster))

    def decode(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.heads(features), self.occupancy(features)
