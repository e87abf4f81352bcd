"""Training of the BEV detector of the ``lidar`` backend (``python -m training --group detector``).

The network: the raster (``models.lidar.raster``, 7 channels, 256 x 256 at 0.4 m) through a
strided 3 x 3 convolution to 16 channels at stride 2, then two stages of two 3 x 3 convolutions
(32 channels at stride 4, 64 at stride 8), the stride-8 features up to stride 4 (a 2 x 2
transposed convolution) and joined with the stride-4 ones by a 3 x 3 convolution (the BEV
features, 32 channels at 1.6 m), and 1 x 1 heads
(``models.lidar.heads``: heat map per class, offset, height, log size, the axis as sin and cos of
twice the heading, the direction logit). 0.21 GMAC a frame; each convolution with batch norm and ReLU.

Targets, per frame of a side, from that side's own labels (what its sensor has at least 5 returns
on): a Gaussian peak per object on its class's heat map, at its centre's cell, its radius from
the box's footprint in output cells (CenterNet's rule: the offset at which a box still overlaps
its shifted self by ``MIN_OVERLAP``); the regressions and the direction at that cell
(``models.lidar.heads.encode_heading``). Loss: CenterNet's focal loss on the heat maps, L1 on the
regressions and binary cross-entropy on the direction logit at the objects' cells. Augmentation: a
mirror across the sensor's x axis (y and the heading negated; the targets are made of the mirrored
boxes), half the time.

One network serves both sides and early fusion: the raster's heights are above each frame's
ground, so a roof and a pole LiDAR look alike but for their viewpoint, and it trains on three
kinds of frames: each side's own (its own labels), and the vehicle's cloud with its paired
unit's moved in as early fusion merges them (``merged``, the cooperative labels: what either
sensor has returns on). Evaluation: car AP (BEV IoU 0.5) per kind of frame on the held-out
sources (``training.samples.held_out_split``'s policy).

The weights file holds the network as two ONNX graphs, the backbone (raster to features) and the
heads (features to the maps), batch norm folded into the convolutions, which the nodes run with
OpenCV (``models.lidar.detector``).
"""
from __future__ import annotations

import io
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
from torch import nn

from evaluation.detection import DetectionSuite
from infra_node.producer import crop_to_grid
from models.lidar.detector import FEATURES, GROUP
from models.lidar.heads import DIRECTION, HEADS, NUM_CLASSES, decode, encode_heading
from models.lidar.raster import CHANNELS, RASTERS, STRIDE, RasterGrid, ground_height, rasterize
from models.perception import SensorFrame
from models.perception.lidar import track_along_motion
from models.tracker import MultiObjectTracker
from scenarios.classes import CLASS_INDEX
from scenarios.dataset import INFRASTRUCTURE, VEHICLE, Dataset
from scenarios.geometry import INFRA_GRID, wrap_angle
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
        with torch.no_grad():
            self.heads.bias.zero_()
            self.heads.bias[:NUM_CLASSES] = float(np.log(HEAT_PRIOR / (1 - HEAT_PRIOR)))

    def forward(self, raster: torch.Tensor) -> torch.Tensor:
        return self.heads(self.backbone(raster))


# --- samples ---------------------------------------------------------------------------------
MERGED = "merged"   # early fusion's input: the vehicle's cloud with its paired unit's moved in


@dataclass
class Frames:
    """Sample frames of one kind (a side's own, or ``MERGED``) of one sequence, in time order:
    rasters as uint8 (their channels lie in [0, 1]) over the grid of ``side``, the ground of each,
    each frame's labelled boxes and classes in that side's sensor frame, and the sensor's world pose
    and capture time (what the tracker of the held-out evaluation needs)."""

    kind: str
    side: str
    rasters: list[np.ndarray] = field(default_factory=list)
    grounds: list[float] = field(default_factory=list)
    boxes: list[np.ndarray] = field(default_factory=list)
    classes: list[np.ndarray] = field(default_factory=list)
    poses: list[np.ndarray] = field(default_factory=list)   # T_sensor_world
    t_us: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.rasters)

    def add(self, points: np.ndarray, labels: LabelSet, sensor: SensorFrame) -> None:
        ground = ground_height(points)
        known = [o for o in labels.objects if o.category in CLASS_INDEX]
        self.rasters.append(np.round(rasterize(points, RASTERS[self.side], ground) * 255).astype(np.uint8))
        self.grounds.append(ground)
        self.poses.append(sensor.T_sensor_world)
        self.t_us.append(sensor.t_us)
        self.boxes.append(np.array([o.box for o in known], np.float64).reshape(-1, 7))
        self.classes.append(np.array([CLASS_INDEX[o.category] for o in known], np.int64))


def side_frames(dataset: Dataset, sequence: str | None, side: str, stride: int = FRAME_STRIDE) -> Frames:
    """A side's own frames, labelled with its own labels (what its sensor has returns on)."""
    out = Frames(side, side)
    for frame in dataset.sequence_frames(side, sequence)[::stride]:
        out.add(dataset.points(frame), dataset.labels(frame), SensorFrame.of(dataset, frame))
    return out


def merged_frames(dataset: Dataset, sequence: str | None, stride: int = FRAME_STRIDE) -> Frames:
    """Early fusion's input as the vehicle builds it: each vehicle frame's cloud with its paired
    unit's (cropped as the unit sends it) moved in through the pair's pose chain, labelled with the
    cooperative labels (what either sensor has returns on)."""
    out = Frames(MERGED, VEHICLE)
    for pair in dataset.sequence_pairs(sequence)[::stride]:
        theirs = crop_to_grid(dataset.points(dataset.frame(INFRASTRUCTURE, pair.infrastructure_frame)), INFRA_GRID)
        ours = dataset.frame(VEHICLE, pair.vehicle_frame)
        merged = merge_clouds(dataset.points(ours), [(theirs, dataset.pose_chain(pair).T_inf_veh)])
        out.add(merged, dataset.cooperative_labels(pair), SensorFrame.of(dataset, ours))
    return out


@dataclass
class SceneFrames(FromSource):
    """The sample frames of one training source (a built-in scene at a training seed, or a data-set
    root's sequence): each side's own and the merged ones."""

    source: TraceSource
    sides: list[Frames]


def scene_frames(source: TraceSource) -> SceneFrames:
    """A source's frames with their point clouds; a built-in scene is generated with them (or taken
    from the scene cache)."""
    resolved = resolve_scene(source.value, pointclouds=True)
    dataset = resolved.open()
    sequence = resolved.sequence
    return SceneFrames(source, [side_frames(dataset, sequence, VEHICLE), side_frames(dataset, sequence, INFRASTRUCTURE),
                                merged_frames(dataset, sequence)])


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


def _batch(frames: list[Frames], picks: list[tuple[int, int]], rng: np.random.Generator):
    inputs, heats, regressions, masks = [], [], [], []
    for f, k in picks:
        side = frames[f]
        raster = RASTERS[side.side]
        raster_map, boxes = side.rasters[k].astype(np.float32) / 255.0, side.boxes[k]
        if rng.random() < 0.5:
            raster_map, boxes = mirrored(raster_map, boxes, raster)
        heat, regression, mask = targets(boxes, side.classes[k], side.grounds[k], raster)
        inputs.append(raster_map)
        heats.append(heat)
        regressions.append(regression)
        masks.append(mask)
    return tuple(torch.from_numpy(np.stack(a)) for a in (inputs, heats, regressions, masks))


def focal_loss(logits: torch.Tensor, heat: torch.Tensor) -> torch.Tensor:
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), per object."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    positive = heat.eq(1.0).float()
    pos = torch.log(p) * (1 - p) ** 2 * positive
    neg = torch.log(1 - p) * p ** 2 * (1 - heat) ** 4 * (1 - positive)
    return -(pos.sum() + neg.sum()) / positive.sum().clamp(min=1.0)


REGRESSED = slice(NUM_CLASSES, DIRECTION.start)   # the heads learnt by L1: offset, height, log size, axis


def loss_of(net: BevCenterNet, batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The loss of a batch and its parts: heat maps, regressions (per object), direction (per object)."""
    inputs, heat, wanted, mask = batch
    out = net(inputs)
    heat_loss = focal_loss(out[:, :NUM_CLASSES], heat)
    objects = mask.sum().clamp(min=1.0)
    # ``wanted`` holds the targets of the heads after the heat maps, in their order
    regression_loss = (torch.abs(out[:, REGRESSED] - wanted[:, :REGRESSED.stop - NUM_CLASSES])
                       * mask[:, None]).sum() / objects
    faces_along = (wanted[:, DIRECTION.start - NUM_CLASSES] > 0).float()
    direction_loss = (nn.functional.binary_cross_entropy_with_logits(out[:, DIRECTION.start], faces_along,
                                                                     reduction="none") * mask).sum() / objects
    return heat_loss + regression_loss + direction_loss, heat_loss, regression_loss, direction_loss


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


def net_heads(net: BevCenterNet) -> Callable[[np.ndarray], np.ndarray]:
    """The network in evaluation mode as a function of one raster to its ``(HEADS, R, C)`` maps."""
    net.eval()

    def heads(raster_map: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return net(torch.from_numpy(raster_map[None]))[0].numpy()
    return heads


def held_out_ap(heads_of: Callable[[np.ndarray], np.ndarray], frames: list[Frames]) -> dict:
    """Per kind of frame (each side's own, merged) over every frame of ``frames``: car AP and AP per
    class (BEV IoU 0.5) of the decoded peaks of ``heads_of`` (a raster to its output maps) against
    each frame's labels, and the heading of the detected cars matched to a labelled one
    (``car_heading_errors``, ``heading_shares``), raw and turned along its track's motion as the
    backend does (``track_along_motion``, each part's frames through a tracker of its own)."""
    suites: dict[str, DetectionSuite] = {}
    errors: dict[str, dict[str, list[np.ndarray]]] = {}
    for part in frames:
        suite = suites.setdefault(part.kind, DetectionSuite())
        kind_errors = errors.setdefault(part.kind, {"raw": [], "along_motion": []})
        tracker = MultiObjectTracker()
        for k in range(len(part)):
            peaks = decode(heads_of(part.rasters[k].astype(np.float32) / 255.0), RASTERS[part.side], part.grounds[k])
            suite.add_frame(peaks.boxes, peaks.scores, peaks.classes, part.boxes[k], part.classes[k])
            turned, *_ = track_along_motion(tracker, peaks.boxes, peaks.classes, part.poses[k], part.t_us[k])
            for name, boxes in (("raw", peaks.boxes), ("along_motion", turned)):
                kind_errors[name].append(car_heading_errors(boxes, peaks.classes, part.boxes[k], part.classes[k]))
    return {kind: {"car_ap": summary["car_ap"], "ap_by_class": summary["ap_by_class"],
                   "frames": sum(len(f) for f in frames if f.kind == kind),
                   "car_heading": {name: heading_shares(np.concatenate(e)) for name, e in errors[kind].items()}}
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
    it: ``backbone`` (raster to features) and ``heads`` (features to the output maps), as uint8
    arrays for the weights file."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = BevCenterNet()
    folded.load_state_dict(net.state_dict())
    folded.eval()
    for block in folded.modules():
        if isinstance(block, nn.Sequential) and len(block) == 3 and isinstance(block[1], nn.BatchNorm2d):
            block[0] = fuse_conv_bn_eval(block[0], block[1], transpose=isinstance(block[0], nn.ConvTranspose2d))
            block[1] = nn.Identity()
    rows, cols = RASTERS[VEHICLE].grid.shape
    return {"backbone": _onnx(folded.backbone, torch.zeros(1, len(CHANNELS), rows, cols), "raster"),
            "heads": _onnx(folded.heads, torch.zeros(1, FEATURES, rows // STRIDE, cols // STRIDE), "features")}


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
    everything = [(f, k) for f, side in enumerate(training) for k in range(len(side))]
    parts: dict[str, list[float]] = {"heat": [], "regression": [], "direction": []}

    def step_loss() -> torch.Tensor:
        picks = [everything[i] for i in rng.choice(len(everything), batch, replace=False)]
        total, *losses = loss_of(net, _batch(training, picks, rng))
        for name, loss in zip(parts, losses):
            parts[name].append(float(loss.detach()))
        return total

    curve = descend(step_loss, optimiser, schedule, max_steps, started + budget_s, CURVE_EVERY)
    trained_s = time.monotonic() - started
    record = {"loss": curve, "steps": len(parts["heat"]), "batch": batch, "train_frames": len(everything),
              **{f"{name}_loss_last": float(np.mean(values[-CURVE_EVERY:])) for name, values in parts.items()},
              "train_s": round(trained_s, 1)}
    record["held_out"] = held_out_ap(net_heads(net), held_out) if held_out else None
    record["traces"] = {"trained": [scene.source.record() for scene in fitting],
                        "held_out": [scene.source.record() for scene in held]}
    return {GROUP: graphs(net)}, record

