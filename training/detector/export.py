"""The weights file's arrays: the network as four ONNX graphs (backbone, heads, occupancy head,
feature fusion's fusion), batch norm folded into the convolutions, which the nodes run with
OpenCV (``models.lidar.detector``)."""
from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import nn

from models.lidar.detector import CONTEXT, FEATURES, FUSION_INPUTS
from models.lidar.raster import CHANNELS, RASTERS, STRIDE
from scenarios.dataset import VEHICLE

from .network import BevCenterNet


def _onnx(module: nn.Module, examples: tuple[torch.Tensor, ...], names: tuple[str, ...]) -> np.ndarray:
    buffer = io.BytesIO()
    with warnings.catch_warnings():  # torch 2.13 calls its TorchScript exporter legacy; it needs no onnxscript
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, examples, buffer, input_names=list(names), output_names=["out"], dynamo=False,
                          opset_version=17)
    return np.frombuffer(buffer.getvalue(), np.uint8)


def graphs(net: BevCenterNet) -> dict[str, np.ndarray]:
    """The network's inference graphs as ONNX, each batch norm folded into the convolution before
    it: ``backbone`` (raster to features), ``heads`` (features to the output maps), ``occupancy``
    (features to the occupancy logits) and ``fusion`` (the vehicle's and a unit's warped features,
    where the unit's have cells and its context, to the fused ones), as uint8 arrays for the
    weights file."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = BevCenterNet()
    folded.load_state_dict(net.state_dict())
    folded.eval()
    for block in folded.modules():
        if isinstance(block, nn.Sequential) and len(block) == 3 and isinstance(block[1], nn.BatchNorm2d):
            block[0] = fuse_conv_bn_eval(block[0], block[1], transpose=isinstance(block[0], nn.ConvTranspose2d))
            block[1] = nn.Identity()
    rows, cols = RASTERS[VEHICLE].grid.shape
    features = torch.zeros(1, FEATURES, rows // STRIDE, cols // STRIDE)
    fusion_inputs = (features, features, features[:, :1], torch.zeros(1, CONTEXT))
    return {"backbone": _onnx(folded.backbone, (torch.zeros(1, len(CHANNELS), rows, cols),), ("raster",)),
            "heads": _onnx(folded.heads, (features,), ("features",)),
            "occupancy": _onnx(folded.occupancy, (features,), ("features",)),
            "fusion": _onnx(folded.fusion, fusion_inputs, FUSION_INPUTS)}
