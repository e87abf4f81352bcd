"""The BEV detector network at inference: the trained graphs, run by OpenCV's DNN module.

Training (``training.detector``) defines the network in torch, folds each batch norm into its
convolution and exports it as four ONNX graphs into the weights file ``detector.npz`` of the
``lidar`` stack (the bytes under ``detector/<graph>``, read without pickles like every weights
file): the backbone, from the raster to the BEV features (``FEATURES`` channels at the output
grid), the heads, from the features to the output maps (``models.lidar.heads``), the
occupancy head, from the features to P0's logits (``models.lidar.occupancy``), and feature
fusion's learned fusion, from the vehicle's features and a unit's warped into its grid to the
fused ones (``fusion_context``: what it is told of the unit's map). Apart, because the features
are what feature fusion sends and what the agent queries are read from.
The nodes run the graphs with OpenCV, on one thread, and never import torch: the network exists
once, as trained.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass

import cv2
import numpy as np

from ..learned.weights import WeightsError, read, weights_dir, weights_path
from .heads import HEADS
from .occupancy import OCCUPANCY_LOGITS
from .raster import CHANNELS, STRIDE, RasterGrid

GROUP = "detector"
STACK = "lidar"   # the weights folder it is shipped in
FEATURES = 32
GRAPHS = ("backbone", "heads", "occupancy", "fusion")
FUSION_INPUTS = ("own", "warped", "coverage", "context")
CONTEXT = 6   # fusion_context's values


def fusion_context(T_inf_veh: np.ndarray, age_s: float) -> np.ndarray:
    """What the learned fusion is told of a unit's warped map besides its cells: the unit's yaw in
    the vehicle's frame (the warp moves its cells but not what its channels encode in its axes: a
    heading as sin and cos of twice it, a direction), as sin and cos of it and of twice it, the
    map's age in seconds (its moving objects are that far behind), and 1."""
    yaw = float(np.arctan2(T_inf_veh[1, 0], T_inf_veh[0, 0]))
    return np.array([np.cos(yaw), np.sin(yaw), np.cos(2 * yaw), np.sin(2 * yaw), age_s, 1.0], np.float32)


def _net(graph: np.ndarray, name: str) -> cv2.dnn.Net:
    try:
        return cv2.dnn.readNetFromONNX(np.ascontiguousarray(graph, np.uint8))
    except cv2.error as e:
        raise ValueError(f"no readable {name} graph: {str(e).strip()[:200]}") from None


def _run(net: cv2.dnn.Net, *inputs: np.ndarray, names: tuple[str, ...] = ("",)) -> np.ndarray:
    for name, x in zip(names, inputs):
        net.setInput(np.ascontiguousarray(x[None], np.float32), name)
    return net.forward()[0]


@dataclass
class BevDetector:
    backbone: cv2.dnn.Net
    head: cv2.dnn.Net
    occupancy_head: cv2.dnn.Net
    fusion_net: cv2.dnn.Net
    fingerprint: str = ""   # of its graphs' bytes: which network it is (the perception cache's key)

    @classmethod
    def load(cls, raster: RasterGrid) -> "BevDetector":
        """The shipped (or ``$V2X_WEIGHTS``) detector, checked on an empty raster of ``raster``."""
        directory = weights_dir(STACK)
        state, _ = read(GROUP, [GROUP], directory)
        try:
            return cls.from_graphs(state[GROUP], raster)
        except ValueError as e:
            raise WeightsError(weights_path(GROUP, directory), str(e)) from None

    @classmethod
    def from_graphs(cls, graphs: dict[str, np.ndarray], raster: RasterGrid) -> "BevDetector":
        """A detector of the ONNX graphs' bytes; a graph missing, unreadable, or not mapping a raster
        of ``raster`` to the features and the heads' maps is a ``ValueError`` saying which."""
        missing = [name for name in GRAPHS if name not in graphs]
        if missing:
            raise ValueError(f"no {' or '.join(missing)} graph in the detector's weights (has {sorted(graphs)})")
        digest = hashlib.sha256()
        for name in GRAPHS:
            digest.update(np.ascontiguousarray(graphs[name], np.uint8).tobytes())
        detector = cls(*(_net(graphs[name], name) for name in GRAPHS), digest.hexdigest()[:16])
        rows, cols = raster.grid.shape
        out_rows, out_cols = rows // STRIDE, cols // STRIDE
        expected = {"features": (FEATURES, out_rows, out_cols), "heads": (HEADS, out_rows, out_cols),
                    "occupancy": (OCCUPANCY_LOGITS, out_rows, out_cols), "fusion": (FEATURES, out_rows, out_cols)}
        try:
            features = detector.features(np.zeros((len(CHANNELS), rows, cols), np.float32))
            shapes = {"features": features.shape, "heads": detector.heads(features).shape,
                      "occupancy": detector.occupancy(features).shape,
                      "fusion": detector.fuse(features, features, features[0], fusion_context(np.eye(4), 0.0)).shape}
        except cv2.error as e:
            raise ValueError(f"the detector graphs do not run on a {rows} x {cols} raster: "
                             f"{str(e).strip()[:200]}") from None
        if shapes != expected:
            raise ValueError(f"the detector gives {shapes}, not {expected}")
        return detector

    def features(self, raster_map: np.ndarray) -> np.ndarray:
        """``(FEATURES, R, C)`` BEV features of one ``(len(CHANNELS), rows, cols)`` raster."""
        return _run(self.backbone, raster_map)

    def heads(self, features: np.ndarray) -> np.ndarray:
        """``(HEADS, R, C)`` output maps of the features."""
        return _run(self.head, features)

    def occupancy(self, features: np.ndarray) -> np.ndarray:
        """``(OCCUPANCY_LOGITS, R, C)`` occupancy logits of the features (``models.lidar.occupancy``)."""
        return _run(self.occupancy_head, features)

    def fuse(self, own: np.ndarray, warped: np.ndarray, coverage: np.ndarray, context: np.ndarray) -> np.ndarray:
        """The ``(FEATURES, R, C)`` fused features of the vehicle's ``own`` and a unit's ``warped``
        into its grid, ``coverage`` ``(R, C)`` where the unit's map has cells (in [0, 1]: the
        warp blends them at its edges) and its ``fusion_context``."""
        return _run(self.fusion_net, own, warped, coverage[None], context, names=FUSION_INPUTS)
