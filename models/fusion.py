"""Cross-view fusion on the vehicle: temporal and spatial sync, ego removal, Hungarian agent
fusion, lane fusion, occupancy max-fusion and BEV feature max-fusion.

Everything here works in metres and seconds on decoded detections; the learned UniV2X
modules (rotation-aware transform, query flow, fusion MLPs) replace the interim rules behind
the same functions.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import cv2
import numpy as np

from scenarios.geometry import BevGrid, invert, transform_points

from .detections import Detections
from .mapping import MapElements

EGO_FOOTPRINT = (4.084, 1.85)
EGO_MARGIN_M = 1.0
MATCH_GATE_M = 2.0
MIN_FUSED_SCORE = 0.1
# what two detections of one object may lie apart once the unit is placed: a pair further apart
# is more likely a misplaced or stale row than the detections' own noise
SAME_OBJECT_M = 1.0
# a row only the units saw ranks below the vehicle's own of the same score: it crossed a pose chain
# and a link, the vehicle's own did neither (DAIR-V2X's late fusion lowers infra-only boxes so)
INFRA_ONLY_SCORE_FACTOR = 0.8
INFRA_TRACK_OFFSET = 1_000_000   # infra track ids kept apart from the vehicle's own
HANDOVER_TRACK_BASE = 3_000_000  # and ids made up when a handover would repeat one


def temporal_sync(agents: Detections, dt_s: float) -> Detections:
    """Agents captured ``dt_s`` seconds before the vehicle frame, moved to its time."""
    return agents.moved(dt_s)


def spatial_sync(agents: Detections, T_inf_veh: np.ndarray) -> Detections:
    return agents.transformed(T_inf_veh)


def in_ego_region(xy: np.ndarray) -> np.ndarray:
    """Points (..., 2) in the vehicle frame inside the ego's footprint plus a margin."""
    half_l, half_w = EGO_FOOTPRINT[0] / 2 + EGO_MARGIN_M, EGO_FOOTPRINT[1] / 2 + EGO_MARGIN_M
    return (np.abs(xy[..., 0]) <= half_l) & (np.abs(xy[..., 1]) <= half_w)


def remove_ego(agents: Detections) -> Detections:
    """Infrastructure detections of the ego itself (centre inside its footprint plus a margin)."""
    return agents.subset(~in_ego_region(agents.boxes[:, :2]))


def clear_ego_cells(occupancy: np.ndarray, grid: BevGrid) -> np.ndarray:
    out = occupancy.copy()
    out[_ego_cells(grid)] = 0.0
    return out


@functools.lru_cache(maxsize=4)
def _ego_cells(grid: BevGrid) -> np.ndarray:
    cells = in_ego_region(grid.cell_centres())
    cells.setflags(write=False)
    return cells


def match(vehicle: Detections, infra: Detections, gate_m: float = MATCH_GATE_M) -> list[tuple[int, int]]:
    """Hungarian matching on centre distance, same class only, pairs within the gate."""
    # imported here: scipy.optimize takes most of a second to import, and the infra-node never matches
    from scipy.optimize import linear_sum_assignment

    if len(vehicle) == 0 or len(infra) == 0:
        return []
    cost = np.linalg.norm(vehicle.boxes[:, None, :2] - infra.boxes[None, :, :2], axis=2)
    cost[vehicle.classes[:, None] != infra.classes[None, :]] = 1e6
    rows, cols = linear_sum_assignment(cost)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if cost[r, c] <= gate_m]


def fuse_agents(vehicle: Detections, infra: Detections, merge_matched: bool,
                unmatched_score: float = 1.0) -> tuple[Detections, np.ndarray]:
    """Matched pairs fused, unmatched infrastructure agents appended with their scores times
    ``unmatched_score``; with the infrastructure row each fused row holds (-1: none).

    ``merge_matched`` (the interim rule of univ2x's agent fusion): a matched pair becomes the
    score-weighted mean of the two (heading from the more confident one); else (late fusion) it
    keeps the vehicle's box.
    """
    pairs = match(vehicle, infra)
    boxes, velocities, scores = vehicle.boxes.copy(), vehicle.velocities.copy(), vehicle.scores.copy()
    if merge_matched:
        for v, i in pairs:
            wv, wi = vehicle.scores[v], infra.scores[i]
            w = wi / (wv + wi)
            boxes[v, :6] = (1 - w) * vehicle.boxes[v, :6] + w * infra.boxes[i, :6]
            if wi > wv:
                boxes[v, 6] = infra.boxes[i, 6]
            velocities[v] = (1 - w) * vehicle.velocities[v] + w * infra.velocities[i]
            scores[v] = max(wv, wi)
    fused = Detections(boxes, velocities, scores, vehicle.classes, vehicle.track_ids)
    unmatched = np.setdiff1d(np.arange(len(infra)), [i for _, i in pairs])
    extra = infra.subset(unmatched)
    extra = Detections(extra.boxes, extra.velocities,
                       extra.scores * unmatched_score, extra.classes,
                       extra.track_ids + INFRA_TRACK_OFFSET)
    infra_rows = np.full(len(vehicle) + len(unmatched), -1, np.int64)
    for v, i in pairs:
        infra_rows[v] = i
    infra_rows[len(vehicle):] = unmatched
    return Detections.concatenate([fused, extra]), infra_rows


@dataclass
class TrackHandover:
    """Ids that stay with an object when one side's track of it takes over from another's: a
    row keeps the id its vehicle track, else one of its infrastructure tracks (each unit's in
    the units' order), was last shown under, so a car first seen only by one unit keeps its id
    once the vehicle or the next unit sees it too (and the other way round). Rows are given the
    vehicle track and the track of each unit they hold, -1 for none; a row with none of its ids
    shown before gets the vehicle's id, or its first unit's plus INFRA_TRACK_OFFSET; an id never
    repeats within a frame."""

    by_vehicle: dict = field(default_factory=dict)
    by_infra: dict = field(default_factory=dict)    # (unit, its track id) -> the id shown
    next_fresh: int = HANDOVER_TRACK_BASE   # for a row whose every earlier id another row holds now

    def ids(self, vehicle_ids: np.ndarray, infra_ids: np.ndarray | dict) -> np.ndarray:
        """``infra_ids``: one unit's track per row, or per unit (in the units' order) each row's track."""
        units = {unit: np.asarray(ids).tolist() for unit, ids in
                 (infra_ids.items() if isinstance(infra_ids, dict) else [(None, infra_ids)])}
        shown = np.empty(len(vehicle_ids), np.int64)
        used: set[int] = set()
        for k, v in enumerate(vehicle_ids.tolist()):
            held = [(unit, ids[k]) for unit, ids in units.items() if ids[k] >= 0]
            candidates = [self.by_vehicle.get(v) if v >= 0 else None, *(self.by_infra.get(h) for h in held),
                          v if v >= 0 else (held[0][1] + INFRA_TRACK_OFFSET if held else None)]
            shown[k] = next((c for c in candidates if c is not None and c not in used), self.next_fresh)
            if shown[k] == self.next_fresh:
                self.next_fresh += 1
            used.add(int(shown[k]))
            if v >= 0:
                self.by_vehicle[v] = int(shown[k])
            for h in held:
                self.by_infra[h] = int(shown[k])
        return shown


def confident(dets: Detections) -> Detections:
    """The low-confidence filter every mode ends with, so that modes differ only by what they fuse."""
    return dets.subset(dets.scores >= MIN_FUSED_SCORE)


def transform_map(elements: MapElements, T: np.ndarray) -> MapElements:
    if len(elements) == 0:
        return elements
    moved = transform_points(T, elements.polylines.reshape(-1, 2).astype(np.float64))
    return MapElements(moved.reshape(elements.polylines.shape).astype(np.float32), elements.classes, elements.ids)


def fuse_lanes(vehicle: MapElements, infra: MapElements, gate_m: float = 1.5) -> MapElements:
    """Infrastructure lanes matched to the vehicle's by mean point distance are the same lane
    (the vehicle's is kept); the others extend the vehicle's map."""
    # imported here: scipy.optimize takes most of a second to import, and the infra-node never matches
    from scipy.optimize import linear_sum_assignment

    if len(infra) == 0:
        return vehicle
    if len(vehicle) == 0:
        return infra
    # mean distance of an infra polyline's points to the nearest points of a vehicle polyline,
    # on every fourth point: plenty to tell one lane from its neighbour 3.5 m away
    a, b = infra.polylines[:, ::4], vehicle.polylines[:, ::4]
    d = np.linalg.norm(a[:, None, :, None, :] - b[None, :, None, :, :], axis=-1)
    cost = d.min(axis=3).mean(axis=2)
    cost[infra.classes[:, None] != vehicle.classes[None, :]] = 1e6
    rows, cols = linear_sum_assignment(cost)
    duplicate = {int(r) for r, c in zip(rows, cols) if cost[r, c] <= gate_m}
    keep = [i for i in range(len(infra)) if i not in duplicate]
    return MapElements(np.concatenate([vehicle.polylines, infra.polylines[keep]]),
                       np.concatenate([vehicle.classes, infra.classes[keep]]))


def vehicle_to_unit_pixels(T_inf_veh: np.ndarray, inf_grid: BevGrid, veh_grid: BevGrid) -> np.ndarray:
    """The 2 x 3 affine map from a vehicle-grid pixel (col, row; centres at integers) to where it
    lies in the infrastructure grid's pixels, through ``T_inf_veh`` (x, y and yaw): how every
    infrastructure map is resampled into the vehicle's grid (and how training does the same)."""
    T_veh_inf = invert(T_inf_veh)
    # vehicle pixel (col, row) -> vehicle metres -> infrastructure metres -> infrastructure pixel
    to_metres = np.array([[veh_grid.cell, 0.0, veh_grid.x_min + veh_grid.cell / 2],
                          [0.0, veh_grid.cell, veh_grid.y_min + veh_grid.cell / 2], [0.0, 0.0, 1.0]])
    rigid = np.array([[T_veh_inf[0, 0], T_veh_inf[0, 1], T_veh_inf[0, 3]],
                      [T_veh_inf[1, 0], T_veh_inf[1, 1], T_veh_inf[1, 3]], [0.0, 0.0, 1.0]])
    to_pixels = np.array([[1 / inf_grid.cell, 0.0, -inf_grid.x_min / inf_grid.cell - 0.5],
                          [0.0, 1 / inf_grid.cell, -inf_grid.y_min / inf_grid.cell - 0.5], [0.0, 0.0, 1.0]])
    return (to_pixels @ rigid @ to_metres)[:2]


def warp_to_vehicle(p_inf: np.ndarray, T_inf_veh: np.ndarray, inf_grid: BevGrid, veh_grid: BevGrid,
                    nearest: bool = False) -> np.ndarray:
    """An infrastructure-grid map (H, W) or (H, W, C) resampled into the vehicle grid (0 outside);
    bilinear, or ``nearest`` where cells hold attributes that must not be blended."""
    rows, cols = veh_grid.shape
    interpolation = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(p_inf.astype(np.float32), vehicle_to_unit_pixels(T_inf_veh, inf_grid, veh_grid),
                          (cols, rows), flags=interpolation | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)


def fuse_occupancy(own: np.ndarray, infra_in_vehicle_grid: np.ndarray) -> np.ndarray:
    return np.maximum(own, infra_in_vehicle_grid)


def warp_features_to_vehicle(features: np.ndarray, T_inf_veh: np.ndarray, inf_grid: BevGrid,
                             veh_grid: BevGrid) -> np.ndarray:
    """A unit's ``(C, rows, cols)`` BEV feature map resampled into the vehicle's grid through
    ``T_inf_veh`` (x, y and yaw), bilinear, 0 outside the unit's grid and on the ego's cells (the
    unit's view of the ego itself, as late fusion leaves out its box of the ego). The values stay
    as the unit's backbone computed them, in its axes: what encodes a direction (a heading)
    is not turned with the map."""
    warped = warp_to_vehicle(np.moveaxis(features, 0, -1), T_inf_veh, inf_grid, veh_grid)
    warped = warped.reshape(*veh_grid.shape, len(features))   # OpenCV drops a single channel's axis
    return np.ascontiguousarray(np.moveaxis(clear_ego_cells(warped, veh_grid), -1, 0))


def coverage_in_vehicle(sent: np.ndarray, T_inf_veh: np.ndarray, inf_grid: BevGrid, veh_grid: BevGrid) -> np.ndarray:
    """Where a unit's warped map carries cells it sent (``sent``: 1 on them over its grid), in
    the vehicle's grid, in [0, 1] (the bilinear warp blends it at the edges): 0 outside the
    unit's grid and on the ego's cells, as ``warp_features_to_vehicle`` leaves its features."""
    return clear_ego_cells(warp_to_vehicle(sent, T_inf_veh, inf_grid, veh_grid), veh_grid)
