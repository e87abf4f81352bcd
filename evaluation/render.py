"""Bird's-eye-view pictures of one vehicle frame: a PNG still or a video over a run.

The picture covers ``VEHICLE_GRID`` with the ego's ``+x`` (forward) up the image and ``+y``
(left) to the left, so it reads like a driver's map. Drawn bottom to top: the fused occupancy as a
heat map, lanes (grey) and crosswalks (white), ground-truth boxes (green), the ego's own detections
(blue), fused detections only the infrastructure saw (orange), the ego (white), the expert
trajectory (yellow) and the plan (magenta), then a text panel and a legend.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from models.detections import Detections
from models.mapping import CROSSWALK, LANE, MapElements
from scenarios.geometry import VEHICLE_GRID, box_corners_bev

from .planning import EGO_LENGTH_M, EGO_WIDTH_M

GRID = VEHICLE_GRID

# BGR.
BACKGROUND = (28, 28, 28)
LANE_GREY = (130, 130, 130)
CROSSWALK_WHITE = (255, 255, 255)
GROUND_TRUTH_GREEN = (0, 210, 0)
OWN_BLUE = (255, 150, 30)     # a light blue: pure blue is near invisible on the dark background
INFRA_ORANGE = (0, 140, 255)
EGO_WHITE = (255, 255, 255)
PLAN_MAGENTA = (255, 0, 255)
EXPERT_YELLOW = (0, 255, 255)
TEXT_WHITE = (235, 235, 235)

# Occupancy is blended over the background with its probability as the weight, at most this much,
# so that outlines drawn over a certain cell stay readable.
MAX_OCCUPANCY_ALPHA = 0.85
INFRA_FILL_ALPHA = 0.4
FONT = cv2.FONT_HERSHEY_SIMPLEX
FONT_SCALE = 0.45
LINE_HEIGHT_PX = 17
LEGEND = (("ground truth", GROUND_TRUTH_GREEN), ("own perception", OWN_BLUE), ("infra only", INFRA_ORANGE),
          ("ego", EGO_WHITE), ("plan", PLAN_MAGENTA), ("expert", EXPERT_YELLOW), ("lane", LANE_GREY),
          ("crosswalk", CROSSWALK_WHITE))


@dataclass(frozen=True)
class FrameView:
    """Everything one picture shows, all in the vehicle frame at ``t_v``."""

    t_v: int                     # µs since the start of the run
    fusion: str
    own: Detections              # the vehicle's own perception
    fused: Detections
    from_infra: np.ndarray       # (len(fused),) bool: the detection came only from the infrastructure
    ground_truth: np.ndarray     # (M, 7) boxes
    occupancy: np.ndarray        # GRID.shape probability
    lanes: MapElements
    plan: np.ndarray             # (10, 2)
    expert: np.ndarray | None    # (10, 2)
    bps: float                   # bytes per second received so far
    latency_ms: float | None     # age of the infrastructure frame used, None without one

    def __post_init__(self):
        if np.shape(self.from_infra) != (len(self.fused),):
            raise ValueError(f"FrameView.from_infra has shape {np.shape(self.from_infra)}, "
                             f"expected ({len(self.fused)},)")
        if np.shape(self.occupancy) != GRID.shape:
            raise ValueError(f"FrameView.occupancy has shape {np.shape(self.occupancy)}, expected {GRID.shape}")


def pixel_of(xy: np.ndarray, scale: int) -> np.ndarray:
    """``(col, row)`` int32 of the image pixel holding each metric ``(x, y)``, as cv2 takes points."""
    xy = np.asarray(xy, dtype=np.float64)
    col = (GRID.y_max - xy[..., 1]) * scale / GRID.cell
    row = (GRID.x_max - xy[..., 0]) * scale / GRID.cell
    return np.floor(np.stack([col, row], axis=-1)).astype(np.int32)


def image_shape(scale: int) -> tuple[int, int]:
    """``(rows, cols)``: x runs down the image and y across it, the grid's ``(y, x)`` shape swapped."""
    cells_y, cells_x = GRID.shape
    return cells_x * scale, cells_y * scale


def _occupancy_layer(occupancy: np.ndarray, scale: int) -> np.ndarray:
    """The background with the heat map blended in by probability: a zero cell stays background."""
    cells = pixel_of(GRID.cell_centres(), 1)
    probability = np.zeros(image_shape(1))
    probability[cells[..., 1], cells[..., 0]] = np.clip(occupancy, 0.0, 1.0)
    probability = cv2.resize(probability, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    heat = cv2.applyColorMap(np.round(probability * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    alpha = (MAX_OCCUPANCY_ALPHA * probability)[..., None]
    background = np.broadcast_to(np.array(BACKGROUND, np.float64), heat.shape)
    return np.round(background * (1.0 - alpha) + heat * alpha).astype(np.uint8)


def _draw_boxes(image: np.ndarray, boxes: np.ndarray, colour: tuple[int, int, int], scale: int) -> None:
    """Footprint outlines with a tick from the centre to the front, to show the heading."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    cv2.polylines(image, list(pixel_of(box_corners_bev(boxes), scale)), isClosed=True, color=colour)
    heading = np.stack([np.cos(boxes[:, 6]), np.sin(boxes[:, 6])], axis=-1)
    fronts = pixel_of(boxes[:, :2] + 0.5 * boxes[:, 3:4] * heading, scale)
    for centre, front in zip(pixel_of(boxes[:, :2], scale), fronts):
        cv2.line(image, tuple(int(v) for v in centre), tuple(int(v) for v in front), colour)


def _fill_boxes(image: np.ndarray, boxes: np.ndarray, colour: tuple[int, int, int], scale: int) -> None:
    """Translucent filled footprints, so that what lies under them still shows."""
    overlay = image.copy()
    cv2.fillPoly(overlay, list(pixel_of(box_corners_bev(boxes), scale)), colour)
    cv2.addWeighted(overlay, INFRA_FILL_ALPHA, image, 1.0 - INFRA_FILL_ALPHA, 0.0, dst=image)


def _draw_map(image: np.ndarray, lanes: MapElements, scale: int) -> None:
    for polyline, cls in zip(lanes.polylines, lanes.classes):
        if cls == LANE:
            cv2.polylines(image, [pixel_of(polyline, scale)], isClosed=False, color=LANE_GREY)
        elif cls == CROSSWALK:
            cv2.polylines(image, [pixel_of(polyline, scale)], isClosed=True, color=CROSSWALK_WHITE)


def _draw_trajectory(image: np.ndarray, waypoints: np.ndarray, colour: tuple[int, int, int], scale: int,
                     dots: bool) -> None:
    points = pixel_of(waypoints, scale)
    cv2.polylines(image, [points], isClosed=False, color=colour, thickness=2)
    if dots:
        for point in points:
            cv2.circle(image, (int(point[0]), int(point[1])), 3, colour, thickness=-1)


def format_bps(bps: float) -> str:
    """``7.55e5 B/s``: a plain exponent, shorter than Python's ``7.55e+05``."""
    mantissa, exponent = f"{bps:.2e}".split("e")
    return f"{mantissa}e{int(exponent)} B/s"


def _draw_panel(image: np.ndarray, lines: list[str], swatches: list[tuple[int, int, int]] | None,
                top_left: tuple[int, int]) -> None:
    """Text lines on a darkened box; with ``swatches``, each line after a square of its colour."""
    swatch_px = 0 if swatches is None else LINE_HEIGHT_PX
    width = swatch_px + max(cv2.getTextSize(line, FONT, FONT_SCALE, 1)[0][0] for line in lines) + 12
    height = LINE_HEIGHT_PX * len(lines) + 8
    x0, y0 = top_left
    region = image[y0:y0 + height, x0:x0 + width]
    region[:] = (region * 0.35).astype(np.uint8)  # darkened, not hidden: the scene stays faintly visible
    for i, line in enumerate(lines):
        baseline = y0 + 4 + LINE_HEIGHT_PX * (i + 1) - 5
        if swatches is not None:
            cv2.rectangle(image, (x0 + 6, baseline - 10), (x0 + 16, baseline), swatches[i], thickness=-1)
        cv2.putText(image, line, (x0 + 6 + swatch_px, baseline), FONT, FONT_SCALE, TEXT_WHITE, 1, cv2.LINE_AA)


def render(view: FrameView, scale: int = 4) -> np.ndarray:
    """A BGR uint8 picture of ``view``, ``image_shape(scale)`` pixels (800 x 800 at scale 4)."""
    image = _occupancy_layer(view.occupancy, scale)
    _draw_map(image, view.lanes, scale)
    _draw_boxes(image, view.ground_truth, GROUND_TRUTH_GREEN, scale)
    _draw_boxes(image, view.own.boxes, OWN_BLUE, scale)
    infra_only = view.fused.boxes[np.asarray(view.from_infra, dtype=bool)]
    _fill_boxes(image, infra_only, INFRA_ORANGE, scale)
    _draw_boxes(image, infra_only, INFRA_ORANGE, scale)
    ego = np.array([[0.0, 0.0, 0.0, EGO_LENGTH_M, EGO_WIDTH_M, 0.0, 0.0]])
    cv2.fillPoly(image, list(pixel_of(box_corners_bev(ego), scale)), EGO_WHITE)
    if view.expert is not None:
        _draw_trajectory(image, view.expert, EXPERT_YELLOW, scale, dots=False)
    _draw_trajectory(image, view.plan, PLAN_MAGENTA, scale, dots=True)
    latency = "n/a" if view.latency_ms is None else f"{view.latency_ms:.0f} ms"
    _draw_panel(image, [f"t {view.t_v / 1e6:.2f} s", f"fusion {view.fusion}", f"BPS {format_bps(view.bps)}",
                        f"latency {latency}"], None, (6, 6))
    legend_top = image.shape[0] - 6 - (LINE_HEIGHT_PX * len(LEGEND) + 8)
    _draw_panel(image, [name for name, _ in LEGEND], [colour for _, colour in LEGEND], (6, legend_top))
    return image


class BevVideo:
    """Rendered frames written to a video: MPEG-4 in ``.mp4`` where this OpenCV build writes it,
    else Motion JPEG in ``.avi``; ``path`` is the file actually written (its suffix may change)."""

    # Both are encoders OpenCV carries itself, so neither needs a system ffmpeg.
    _CANDIDATES = ((".mp4", "mp4v"), (".avi", "MJPG"))

    def __init__(self, path: Path, fps: float = 10.0, scale: int = 4):
        self.scale = scale
        rows, cols = image_shape(scale)
        for suffix, codec in self._CANDIDATES:
            self.path = Path(path).with_suffix(suffix)
            self._writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*codec), fps, (cols, rows))
            if self._writer.isOpened():
                return
            self._writer.release()
        raise ValueError(f"no video writer opens for {path} (tried mp4v in .mp4 and MJPG in .avi; "
                         "does its folder exist?)")

    def add(self, view: FrameView) -> None:
        self._writer.write(render(view, self.scale))

    def close(self) -> None:
        self._writer.release()

    def __enter__(self) -> "BevVideo":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
