"""Training of the BEV detector of the ``lidar`` backend (``python -m training --group detector``).

The network: the raster (``models.lidar.raster``, 7 channels, 256 x 256 at 0.4 m) through a
strided 3 x 3 convolution to 16 channels at stride 2, then two stages of two 3 x 3 convolutions
(32 channels at stride 4, 64 at stride 8), the stride-8 features up to stride 4 (a 2 x 2
transposed convolution) and joined with the stride-4 ones by a 3 x 3 convolution (the BEV
features, 32 channels at 1.6 m), 1 x 1 heads
(``models.lidar.heads``: heat map per class, offset, height, log size, the axis as sin and cos of
twice the heading, the direction logit), and the occupancy head (``models.lidar.occupancy``: a
3 x 3 convolution and 16 logits per output cell, P0 at the raster's 0.4 m). 0.25 GMAC a frame;
each convolution with batch norm and ReLU.

Targets, per frame of a side, from that side's own labels (what its sensor has at least 5 returns
on): a Gaussian peak per object on its class's heat map, at its centre's cell, its radius from
the box's footprint in output cells (CenterNet's rule: the offset at which a box still overlaps
its shifted self by ``MIN_OVERLAP``); the regressions and the direction at that cell
(``models.lidar.heads.encode_heading``); the cells of the raster under the boxes' footprints.
Loss: CenterNet's focal loss on the heat maps, L1 on the regressions and binary cross-entropy on
the direction logit at the objects' cells, and binary cross-entropy plus one minus the soft IoU
on the occupancy. Augmentation: a mirror across the sensor's x axis (y and the heading negated;
the targets are made of the mirrored boxes), half the time.

One network serves both sides and both fusions that run it on what two sensors saw: the raster's
heights are above each frame's ground, so a roof and a pole LiDAR look alike but for their
viewpoint, and it trains on four kinds of frames, each side's own (its own labels), and the
vehicle's frames with their paired unit's, against the cooperative labels (what either sensor
has returns on): ``merged``, the clouds merged as early fusion merges them, and ``fused``,
feature fusion's map, the unit's backbone features warped into the vehicle's grid
(``grid_sample`` through the pair's pose chain, as ``models.fusion.warp_features_to_vehicle``
does) and max-fused with the vehicle's (``FUSED_SHARE`` of the steps, a half batch each, both
backbones trained through the warp, each side's features only on the objects its own cloud has
returns on: ``seen``, ``taught_cells``). Evaluation, of the exported graphs as the nodes run them:
car AP (BEV IoU 0.5), headings and P0's occupancy IoU per kind of frame on the held-out sources
(``training.samples.held_out_split``'s policy).

The weights file holds the network as three ONNX graphs, the backbone (raster to features), the
heads (features to the maps) and the occupancy head (features to its logits), batch norm folded
into the convolutions, which the nodes run with OpenCV (``models.lidar.detector``).
"""
from __future__ import annotations

import functools
import io
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import nn

from evaluation.detection import DetectionSuite
from evaluation.occupancy import OccupancyAccumulator, occupancy_of_boxes
from infra_node.producer import crop_to_grid
from models.lidar.detector import FEATURES, GROUP, BevDetector
from models.lidar.heads import DIRECTION, HEADS, NUM_CLASSES, decode, encode_heading
from models.fusion import clear_ego_cells, fuse_features, vehicle_to_unit_pixels, warp_features_to_vehicle
from models.lidar.occupancy import OCCUPANCY_LOGITS, p0_map
from models.lidar.raster import CHANNELS, RASTERS, STRIDE, RasterGrid, ground_height, rasterize
from models.perception import SensorFrame
from models.perception.lidar import track_along_motion
from models.tracker import MultiObjectTracker
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import BEV_GRIDS, INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.geometry import INFRA_GRID, inside_box, transform_points, wrap_angle
from scenarios.labels import LabelSet
from scenarios.resolve import resolve_scene
from training.loop import descend
from vehicle_node.pipeline import merge_clouds
from training.samples import FromSource, TraceSource, held_out_split

WIDTHS = (16, 32, 64)
FRAME_STRIDE = 2           # frames between samples of one side (neighbouring frames are much alike)
BATCH = 8
LEARNING_RATE = 2e-3
MAX_STEPS = 3000           # about 13 minutes here; the time budget is a safety stop
MIN_OVERLAP = 0.1
HEAT_PRIOR = 0.05          # the heat maps' initial probability (CenterNet's bias initialisation)
OCCUPIED_PRIOR = 0.02      # and the occupancy's: the share of a frame's cells under a labelled footprint
FUSED_SHARE = 0.25         # of the training steps, those on feature fusion's fused maps
SEEN_RETURNS = 5           # a sensor saw an object with this many returns in its box (the labels' rule)
SEEN_MARGIN_M = 0.5        # added to the box's length and width: the unit's cloud is of an earlier time
CURVE_EVERY = 25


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


class BevCenterNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.backbone = BevBackbone()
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


# --- samples ---------------------------------------------------------------------------------
MERGED = "merged"   # early fusion's input: the vehicle's cloud with its paired unit's moved in
FUSED = "fused"     # feature fusion's: the vehicle's features with its paired unit's warped in


@dataclass
class Frames:
    """Sample frames of one kind (a side's own, ``MERGED`` or ``FUSED``) of one sequence, in time
    order: rasters as uint8 (their channels lie in [0, 1]) over the grid of ``side``, the ground of
    each, each frame's labelled boxes and classes in that side's sensor frame, and the sensor's
    world pose and capture time (what the tracker of the held-out evaluation needs). ``FUSED``
    frames also hold the paired unit's raster (over its own grid), ``T_inf_veh`` and which sensor
    saw each labelled object (``seen_by``)."""

    kind: str
    side: str
    rasters: list[np.ndarray] = field(default_factory=list)
    grounds: list[float] = field(default_factory=list)
    boxes: list[np.ndarray] = field(default_factory=list)
    classes: list[np.ndarray] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)   # T_sensor_world
    t_us: list[int] = field(default_factory=list)
    unit_rasters: list[np.ndarray] = field(default_factory=list)
    T_inf_veh: list[np.ndarray] = field(default_factory=list)
    seen_by: list[np.ndarray] = field(default_factory=list)   # (N, 2) bool: the vehicle's cloud, the unit's

    def __len__(self) -> int:
        return len(self.rasters)

    def add(self, points: np.ndarray, labels: LabelSet, sensor: SensorFrame) -> None:
        ground = ground_height(points)
        known = [o for o in labels.objects if o.category in CLASS_INDEX]
        self.rasters.append(_raster(points, self.side, ground))
        self.grounds.append(ground)
        self.poses.append(sensor.T_sensor_world)
        self.t_us.append(sensor.t_us)
        self.boxes.append(np.array([o.box for o in known], np.float64).reshape(-1, 7))
        self.classes.append(np.array([CLASS_INDEX[o.category] for o in known], np.int64))

    def add_unit(self, points: np.ndarray, T_inf_veh: np.ndarray, own_points: np.ndarray) -> None:
        """The unit's cloud of the frame added last (whose own cloud was ``own_points``), as its
        backbone sees it."""
        self.unit_rasters.append(_raster(points, INFRASTRUCTURE, ground_height(points)))
        self.T_inf_veh.append(T_inf_veh)
        boxes = self.boxes[-1]
        self.seen_by.append(np.stack([seen(boxes, own_points), seen(boxes, transform_points(T_inf_veh, points[:, :3]))],
                                     axis=1).reshape(-1, 2))


def seen(boxes: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Which of ``boxes`` (their length and width grown by ``SEEN_MARGIN_M``) hold at least
    ``SEEN_RETURNS`` of ``points`` (the same frame)."""
    if not len(boxes):
        return np.zeros(0, bool)
    tree = cKDTree(points[:, :2])
    grown = boxes + np.array([0, 0, 0, SEEN_MARGIN_M, SEEN_MARGIN_M, 0, 0])
    near = tree.query_ball_point(grown[:, :2], np.hypot(grown[:, 3], grown[:, 4]) / 2)
    return np.array([len(idx) >= SEEN_RETURNS and int(inside_box(box, points[idx]).sum()) >= SEEN_RETURNS
                     for box, idx in zip(grown, near)], bool)


def _raster(points: np.ndarray, side: str, ground: float) -> np.ndarray:
    return np.round(rasterize(points, RASTERS[side], ground) * 255).astype(np.uint8)


def side_frames(dataset: Dataset, sequence: str | None, side: str, stride: int = FRAME_STRIDE) -> Frames:
    """A side's own frames, labelled with its own labels (what its sensor has returns on)."""
    out = Frames(side, side)
    for frame in dataset.sequence_frames(side, sequence)[::stride]:
        out.add(dataset.points(frame), dataset.labels(frame), SensorFrame.of(dataset, frame))
    return out


def cooperative_frames(dataset: Dataset, sequence: str | None, kind: str, stride: int = FRAME_STRIDE) -> Frames:
    """Each vehicle frame with its paired unit's, labelled with the cooperative labels (what either
    sensor has returns on): ``MERGED``, the clouds merged as early fusion merges them (the unit's
    cropped as it sends it, moved in through the pair's pose chain); ``FUSED``, the vehicle's cloud
    with the unit's whole one beside it, whose features the network warps in itself."""
    out = Frames(kind, VEHICLE)
    for pair in dataset.sequence_pairs(sequence)[::stride]:
        theirs = dataset.points(dataset.frame(INFRASTRUCTURE, pair.infrastructure_frame))
        T_inf_veh = dataset.pose_chain(pair).T_inf_veh
        ours = dataset.frame(VEHICLE, pair.vehicle_frame)
        points = dataset.points(ours)
        if kind == MERGED:
            points = merge_clouds(points, [(crop_to_grid(theirs, INFRA_GRID), T_inf_veh)])
        out.add(points, dataset.cooperative_labels(pair), SensorFrame.of(dataset, ours))
        if kind == FUSED:
            out.add_unit(theirs, T_inf_veh, points)
    return out


@dataclass
class SceneFrames(FromSource):
    """The sample frames of one training source (a built-in scene at a training seed, or a data-set
    root's sequence): each side's own, the merged and the fused ones."""

    source: TraceSource
    sides: list[Frames]


def scene_frames(source: TraceSource) -> SceneFrames:
    """A source's frames with their point clouds; a built-in scene is generated with them (or taken
    from the scene cache)."""
    resolved = resolve_scene(source.value, pointclouds=True)
    dataset = resolved.open()
    sequence = resolved.sequence
    return SceneFrames(source, [side_frames(dataset, sequence, VEHICLE), side_frames(dataset, sequence, INFRASTRUCTURE),
                                *(cooperative_frames(dataset, sequence, kind) for kind in (MERGED, FUSED))])


def gaussian_radius(length: np.ndarray, width: np.ndarray, min_overlap: float = MIN_OVERLAP) -> np.ndarray:
    """CenterNet's heat-map radius (in the units of the sizes): the largest corner shift at which
    a box still has IoU ``min_overlap`` with itself shifted, the smallest of its three cases."""
    h, w = length, width
    b1, c1 = h + w, w * h * (1 - min_overlap) / (1 + min_overlap)
    r1 = (b1 + np.sqrt(b1 ** 2 - 4 * c1)) / 2
    b2, c2 = 2 * (h + w), (1 - min_overlap) * w * h
    r2 = (b2 + np.sqrt(b2 ** 2 - 16 * c2)) / 2
    a3, b3, c3 = 4 * min_overlap, -2 * min_overlap * (h + w), (min_overlap - 1) * w * h
    r3 = (b3 + np.sqrt(b3 ** 2 - 4 * a3 * c3)) / 2
    return np.minimum(np.minimum(r1, r2), r3)


def targets(boxes: np.ndarray, classes: np.ndarray, ground: float, raster: RasterGrid):
    """Heat maps ``(NUM_CLASSES, R, C)``, the targets of the other heads ``(HEADS - NUM_CLASSES, R, C)``
    (in their order; the direction as +1 or -1) and the mask of the objects' cells ``(R, C)`` of one
    frame, on the output grid."""
    grid = raster.output
    rows, cols = grid.shape
    heat = np.zeros((NUM_CLASSES, rows, cols), np.float32)
    regression = np.zeros((HEADS - NUM_CLASSES, rows, cols), np.float32)
    mask = np.zeros((rows, cols), np.float32)
    u, v = (boxes[:, 0] - grid.x_min) / grid.cell, (boxes[:, 1] - grid.y_min) / grid.cell
    inside = (u >= 0) & (u < cols) & (v >= 0) & (v < rows)
    radius = np.maximum(np.floor(gaussian_radius(boxes[:, 3] / grid.cell, boxes[:, 4] / grid.cell)), 0).astype(int)
    yy, xx = np.mgrid[0:rows, 0:cols]
    for k in np.flatnonzero(inside):
        col, row, r = int(u[k]), int(v[k]), radius[k]
        sigma = (2 * r + 1) / 6
        lo_r, hi_r, lo_c, hi_c = max(row - r, 0), min(row + r + 1, rows), max(col - r, 0), min(col + r + 1, cols)
        patch = np.exp(-((yy[lo_r:hi_r, lo_c:hi_c] - row) ** 2 + (xx[lo_r:hi_r, lo_c:hi_c] - col) ** 2)
                       / (2 * sigma ** 2))
        c = classes[k]
        heat[c, lo_r:hi_r, lo_c:hi_c] = np.maximum(heat[c, lo_r:hi_r, lo_c:hi_c], patch)
        x, y, z, length, width, height, yaw = boxes[k]
        regression[:, row, col] = (u[k] - col - 0.5, v[k] - row - 0.5, z - ground,
                                   np.log(length), np.log(width), np.log(height), *encode_heading(yaw))
        mask[row, col] = 1.0
    return heat, regression, mask


def mirrored(raster_map: np.ndarray, boxes: np.ndarray, raster: RasterGrid) -> tuple[np.ndarray, np.ndarray]:
    """The frame mirrored across the sensor's x axis: y and the heading negated (its targets, axis and
    direction, are those of the mirrored heading). Both sides' grids are symmetric in y, so the
    raster's rows reverse."""
    flipped = boxes.copy()
    flipped[:, 1] = raster.grid.y_min + raster.grid.y_max - flipped[:, 1]
    flipped[:, 6] = -flipped[:, 6]
    return raster_map[:, ::-1].copy(), flipped


@dataclass
class Batch:
    """Network inputs and targets of a batch: rasters, and for ``FUSED`` frames the units' rasters,
    the affine maps that warp their features into the vehicle's (``unit_theta``) and where each
    side's features may learn from the fused map's loss (``taught_cells``); the heads' targets
    (``targets``) and the occupied cells of the raster grid."""

    inputs: torch.Tensor
    heat: torch.Tensor
    wanted: torch.Tensor
    mask: torch.Tensor
    occupied: torch.Tensor
    unit_inputs: torch.Tensor | None = None
    unit_theta: torch.Tensor | None = None
    taught: torch.Tensor | None = None     # (B, 2, R, C): the vehicle's features, the unit's


MIRROR = np.diag([1.0, -1.0, 1.0, 1.0])   # across a sensor's x axis


def _batch(frames: list[Frames], picks: list[tuple[int, int]], rng: np.random.Generator | None) -> Batch:
    """The batch of frames ``picks`` (index into ``frames``, frame), each mirrored half the time
    by ``rng`` (never without one)."""
    columns: dict[str, list[np.ndarray]] = {name: [] for name in ("inputs", "heat", "wanted", "mask", "occupied",
                                                                  "unit_inputs", "unit_theta", "taught")}
    for f, k in picks:
        side = frames[f]
        raster = RASTERS[side.side]
        raster_map, boxes = side.rasters[k].astype(np.float32) / 255.0, side.boxes[k]
        unit_map = side.unit_rasters[k].astype(np.float32) / 255.0 if side.kind == FUSED else None
        mirror = rng is not None and rng.random() < 0.5
        if mirror:
            raster_map, boxes = mirrored(raster_map, boxes, raster)
        heat, regression, mask = targets(boxes, side.classes[k], side.grounds[k], raster)
        columns["inputs"].append(raster_map)
        columns["heat"].append(heat)
        columns["wanted"].append(regression)
        columns["mask"].append(mask)
        columns["occupied"].append(occupancy_of_boxes(boxes, raster.grid).astype(np.float32))
        if unit_map is not None:
            T_inf_veh = side.T_inf_veh[k]
            if mirror:  # both frames mirrored: the chain between them is too
                unit_map, T_inf_veh = unit_map[:, ::-1].copy(), MIRROR @ T_inf_veh @ MIRROR
            columns["unit_inputs"].append(unit_map)
            columns["unit_theta"].append(unit_theta(T_inf_veh))
            columns["taught"].append(np.stack([taught_cells(boxes[~seen_by], raster)
                                               for seen_by in side.seen_by[k].T]))
    return Batch(**{name: torch.from_numpy(np.stack(values).astype(np.float32)) if values else None
                    for name, values in columns.items()})


def taught_cells(unseen: np.ndarray, raster: RasterGrid) -> np.ndarray:
    """1 on the output grid's cells, but 0 on and next to the boxes ``unseen`` (by one side's
    sensor): the cells from which the heads (1 x 1) and the occupancy head (3 x 3) read an object
    that side's features could not show, so those features are not taught it."""
    grid = raster.output
    keep = np.ones(grid.shape, np.float32)
    rows, cols = grid.shape
    centres = np.floor(grid.to_pixels(unseen[:, :2])).astype(np.int64)
    for (col, row), (length, width) in zip(centres, unseen[:, 3:5]):
        reach = int(np.ceil(np.hypot(length, width) / 2 / grid.cell)) + 1
        r0, r1 = np.clip([row - reach, row + reach + 1], 0, rows)
        c0, c1 = np.clip([col - reach, col + reach + 1], 0, cols)
        keep[r0:r1, c0:c1] = 0.0
    return keep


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


def outputs(net: BevCenterNet, batch: Batch) -> tuple[torch.Tensor, torch.Tensor]:
    """The heads' maps and the occupancy logits of a batch (all of one kind: fused or not)."""
    if batch.unit_inputs is None:
        return net(batch.inputs)
    return net.decode(fused_features(net, batch.inputs, batch.unit_inputs, batch.unit_theta, batch.taught))


def focal_loss(logits: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), per object."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    positive = heat.eq(1.0).float()
    pos = torch.log(p) * (1 - p) ** 2 * positive
    neg = torch.log(1 - p) * p ** 2 * (1 - heat) ** 4 * (1 - positive)
    return -(pos.sum() + neg.sum()) / positive.sum().clamp(min=1.0)


REGRESSED = slice(NUM_CLASSES, DIRECTION.start)   # the heads learnt by L1: offset, height, log size, axis


LOSSES = ("heat", "regression", "direction", "occupancy")


def loss_of(net: BevCenterNet, batch: Batch) -> tuple[torch.Tensor, ...]:
    """The loss of a batch and its parts (``LOSSES``): heat maps, regressions (per object), direction
    (per object), and occupancy (binary cross-entropy per cell plus one minus the batch's soft IoU:
    the cells under footprints are a few in a hundred, and the metric is their IoU)."""
    out, occupancy = outputs(net, batch)
    heat_loss = focal_loss(out[:, :NUM_CLASSES], batch.heat)
    mask, wanted = batch.mask, batch.wanted
    objects = mask.sum().clamp(min=1.0)
    # ``wanted`` holds the targets of the heads after the heat maps, in their order
    regression_loss = (torch.abs(out[:, REGRESSED] - wanted[:, :REGRESSED.stop - NUM_CLASSES])
                       * mask[:, None]).sum() / objects
    faces_along = (wanted[:, DIRECTION.start - NUM_CLASSES] > 0).float()
    direction_loss = (nn.functional.binary_cross_entropy_with_logits(out[:, DIRECTION.start], faces_along,
                                                                     reduction="none") * mask).sum() / objects
    logits, occupied = nn.functional.pixel_shuffle(occupancy, STRIDE)[:, 0], batch.occupied
    p = torch.sigmoid(logits)
    soft_iou = (p * occupied).sum() / (p + occupied - p * occupied).sum().clamp(min=1e-6)
    occupancy_loss = nn.functional.binary_cross_entropy_with_logits(logits, occupied) + (1.0 - soft_iou)
    parts = (heat_loss, regression_loss, direction_loss, occupancy_loss)
    return (sum(parts), *parts)


# --- evaluation and export -------------------------------------------------------------------
CAR = CLASS_INDEX["car"]
HEADING_GATE_M = 1.0              # a detected car this close to a labelled one is scored on its heading
HEADING_WITHIN_DEG, HEADING_FLIPPED_DEG = 15.0, 165.0


def car_heading_errors(boxes: np.ndarray, classes: np.ndarray, truth_boxes: np.ndarray,
                       truth_classes: np.ndarray) -> np.ndarray:
    """The heading error (degrees, 0 to 180) of each detected car whose centre lies within
    ``HEADING_GATE_M`` of a labelled car's, against the nearest one."""
    cars, truth = boxes[classes == CAR], truth_boxes[truth_classes == CAR]
    if not len(cars) or not len(truth):
        return np.zeros(0)
    distance = np.hypot(*(cars[:, None, :2] - truth[None, :, :2]).transpose(2, 0, 1))
    nearest = distance.argmin(axis=1)
    matched = distance[np.arange(len(cars)), nearest] <= HEADING_GATE_M
    return np.degrees(np.abs(wrap_angle(cars[matched, 6] - truth[nearest[matched], 6])))


def heading_shares(errors_deg: np.ndarray) -> dict:
    """How many cars were scored, and the shares of them within ``HEADING_WITHIN_DEG`` of their
    label, flipped (over ``HEADING_FLIPPED_DEG``) and in between."""
    n = len(errors_deg)
    within, flipped = int((errors_deg <= HEADING_WITHIN_DEG).sum()), int((errors_deg > HEADING_FLIPPED_DEG).sum())
    shares = {"within_15": within, "flipped_over_165": flipped, "in_between": n - within - flipped}
    return {"cars": n, **{name: round(count / max(n, 1), 3) for name, count in shares.items()}}


OutputsFn = Callable[[Frames, int], tuple[np.ndarray, np.ndarray]]


def graph_outputs(detector: BevDetector) -> OutputsFn:
    """The exported graphs as the nodes run them, as a function of a frame (``Frames`` and its index)
    to its ``(HEADS, R, C)`` maps and ``(OCCUPANCY_LOGITS, R, C)`` occupancy logits; a ``FUSED``
    frame's with its unit's features warped and fused in by ``models.fusion``, as the vehicle does."""

    def of(part: Frames, k: int) -> tuple[np.ndarray, np.ndarray]:
        features = detector.features(part.rasters[k].astype(np.float32) / 255.0)
        if part.kind == FUSED:
            theirs = detector.features(part.unit_rasters[k].astype(np.float32) / 255.0)
            features = fuse_features(features, warp_features_to_vehicle(
                theirs, part.T_inf_veh[k], RASTERS[INFRASTRUCTURE].output, RASTERS[VEHICLE].output))
        return detector.heads(features), detector.occupancy(features)
    return of




def held_out_ap(outputs_of: OutputsFn, frames: list[Frames]) -> dict:
    """Per kind of frame (each side's own, merged, fused) over every frame of ``frames``: car AP and
    AP per class (BEV IoU 0.5) of the decoded peaks of ``outputs_of`` against each frame's labels,
    the heading of the detected cars matched to a labelled one (``car_heading_errors``,
    ``heading_shares``), raw and turned along its track's motion as the backend does
    (``track_along_motion``, each part's frames through a tracker of its own), and the occupancy
    IoU near and far (``evaluation.occupancy``) of P0 in the side's occupancy grid."""
    suites: dict[str, DetectionSuite] = {}
    errors: dict[str, dict[str, list[np.ndarray]]] = {}
    occupancy: dict[str, OccupancyAccumulator] = {}
    for part in frames:
        suite = suites.setdefault(part.kind, DetectionSuite())
        kind_errors = errors.setdefault(part.kind, {"raw": [], "along_motion": []})
        grid = BEV_GRIDS[part.side]
        accumulator = occupancy.setdefault(part.kind, OccupancyAccumulator(grid))
        tracker = MultiObjectTracker()
        for k in range(len(part)):
            heads, logits = outputs_of(part, k)
            peaks = decode(heads, RASTERS[part.side], part.grounds[k])
            suite.add_frame(peaks.boxes, peaks.scores, peaks.classes, part.boxes[k], part.classes[k])
            turned, *_ = track_along_motion(tracker, peaks.boxes, peaks.classes, part.poses[k], part.t_us[k])
            for name, boxes in (("raw", peaks.boxes), ("along_motion", turned)):
                kind_errors[name].append(car_heading_errors(boxes, peaks.classes, part.boxes[k], part.classes[k]))
            accumulator.add_frame(p0_map(logits, RASTERS[part.side], grid), part.boxes[k])
    return {kind: {"car_ap": summary["car_ap"], "ap_by_class": summary["ap_by_class"],
                   "frames": sum(len(f) for f in frames if f.kind == kind),
                   "car_heading": {name: heading_shares(np.concatenate(e)) for name, e in errors[kind].items()},
                   "occupancy_p0": {key: occupancy[kind].summary()[key] for key in ("iou_near", "iou_far")}}
            for kind, summary in ((kind, suite.summary()) for kind, suite in suites.items())}


def _onnx(module: nn.Module, example: torch.Tensor, name: str) -> np.ndarray:
    buffer = io.BytesIO()
    with warnings.catch_warnings():  # torch 2.13 calls its TorchScript exporter legacy; it needs no onnxscript
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(module, example, buffer, input_names=[name], output_names=["out"], dynamo=False,
                          opset_version=17)
    return np.frombuffer(buffer.getvalue(), np.uint8)


def graphs(net: BevCenterNet) -> dict[str, np.ndarray]:
    """The network's inference graphs as ONNX, each batch norm folded into the convolution before
    it: ``backbone`` (raster to features), ``heads`` (features to the output maps) and ``occupancy``
    (features to the occupancy logits), as uint8 arrays for the weights file."""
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
    return {"backbone": _onnx(folded.backbone, torch.zeros(1, len(CHANNELS), rows, cols), "raster"),
            "heads": _onnx(folded.heads, features, "features"),
            "occupancy": _onnx(folded.occupancy, features, "features")}


# --- the group -------------------------------------------------------------------------------
def train(scenes: list[SceneFrames], budget_s: float, seed: int, max_steps: int = MAX_STEPS,
          batch: int = BATCH) -> tuple[dict[str, dict[str, np.ndarray]], dict]:
    """The detector trained on ``scenes`` less the held-out ones within ``budget_s``: its weights
    file's arrays and its record (curves, held-out car AP, times)."""
    fitting, held = held_out_split(scenes)
    training = [side for scene in fitting for side in scene.sides]
    held_out = [side for scene in held for side in scene.sides]
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    started = time.monotonic()
    net = BevCenterNet()
    optimiser = torch.optim.AdamW(net.parameters(), lr=LEARNING_RATE, weight_decay=1e-4)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, LEARNING_RATE, total_steps=max_steps, pct_start=0.1)
    plain = [(f, k) for f, side in enumerate(training) if side.kind != FUSED for k in range(len(side))]
    fused = [(f, k) for f, side in enumerate(training) if side.kind == FUSED for k in range(len(side))]
    parts: dict[str, list[float]] = {name: [] for name in LOSSES}

    def step_loss() -> torch.Tensor:
        # a fused sample runs the backbone twice: half as many of them make a step of the same cost
        pool, size = (fused, max(batch // 2, 1)) if fused and rng.random() < FUSED_SHARE else (plain, batch)
        picks = [pool[i] for i in rng.choice(len(pool), min(size, len(pool)), replace=False)]
        total, *losses = loss_of(net, _batch(training, picks, rng))
        for name, loss in zip(parts, losses):
            parts[name].append(float(loss.detach()))
        return total

    curve = descend(step_loss, optimiser, schedule, max_steps, started + budget_s, CURVE_EVERY)
    trained_s = time.monotonic() - started
    record = {"loss": curve, "steps": len(parts["heat"]), "batch": batch, "train_frames": len(plain) + len(fused),
              **{f"{name}_loss_last": float(np.mean(values[-CURVE_EVERY:])) for name, values in parts.items()},
              "train_s": round(trained_s, 1)}
    exported = graphs(net)
    record["held_out"] = held_out_ap(graph_outputs(BevDetector.from_graphs(exported, RASTERS[VEHICLE])),
                                     held_out) if held_out else None
    record["traces"] = {"trained": [scene.source.record() for scene in fitting],
                        "held_out": [scene.source.record() for scene in held]}
    return {GROUP: exported}, record

