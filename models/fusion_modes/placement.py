"""Where a unit really is: the vehicle's estimate of the error in a unit's pose chain, from the
objects both of them see, applied before any mode fuses the unit's frame (CoAlign's idea, on
the detections both sides decode).

A roadside unit's pose is surveyed once and its clock and calibration drift; the pose chain
puts its frame where it says it is. Per vehicle frame, the unit's rows synchronised to ``t_v``
(``Fuser.unit_rows``) are taken through the chain into the vehicle's frame and matched to the
vehicle's own detections (Hungarian on centres, same class, within ``PAIR_GATE_M``). A rigid
2-D fit of the unit's centres onto the vehicle's (weighted least squares, ``rigid_2d``),
refitted on the pairs it explains within ``INLIER_M``, is the correction: it moves the unit's
whole frame, so every channel of it (rows, maps, clouds) lands where the vehicle sees the same
objects. It is applied only where it rests on at least ``MIN_PAIRS`` pairs and stays within
what a pose error can be (``MAX_SHIFT_M``, ``MAX_TURN_DEG``); a frame without that keeps the
chain as it is (``Placement.confirmed`` False). Where the pairs agree with the chain within
their own noise (a likelihood-ratio test of the fit against none, ``CHI2_3_DOF``), the chain
stands too, confirmed: fitted to detections alone, a correction would move a unit whose pose
is right by their noise (0.14 m and 0.12 degrees at the median on the lidar stack, which cost
car AP 0.02 on four scenes; at the 95 % point 0.01, at 99.9 % 0.004).

Each frame's fit stands alone: the sweeps' pose noise is drawn afresh for every message, and a
real unit's error moves with its clock. Smoothing over frames would suit a constant offset
only.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.detections import Detections
from models.fusion import SAME_OBJECT_M, match
from scenarios.geometry import yaw_transform

PAIR_GATE_M = 3.0      # a pose error of 1 m and 1 degree, 60 m out, moves a row 2 m; the rest is detection noise
INLIER_M = SAME_OBJECT_M   # what a pair may be off by after the fit and still be one object
MIN_PAIRS = 3          # fewer cannot tell a turn from a shift against the detections' own noise
MAX_SHIFT_M = 2.5      # a correction beyond these is a wrong match, not a pose error
MAX_TURN_DEG = 3.0
FIT_ROUNDS = 3
CHI2_3_DOF = 16.27     # chi-squared, 3 degrees of freedom, at 99.9 %: a correction noise gives 1 time in 1000


@dataclass(frozen=True)
class Placement:
    """The correction of one unit's frame in the vehicle's frame at ``t_v``: ``T_inf_veh``
    becomes ``correction @ T_inf_veh``. ``pairs``: the objects it rests on (0: not confirmed)."""

    shift_m: tuple[float, float]
    turn_deg: float
    pairs: int

    @property
    def confirmed(self) -> bool:
        return self.pairs > 0

    @property
    def corrected(self) -> bool:
        return self.shift_m != (0.0, 0.0) or self.turn_deg != 0.0

    @property
    def correction(self) -> np.ndarray:
        return yaw_transform(*self.shift_m, 0.0, np.deg2rad(self.turn_deg))


UNCONFIRMED = Placement((0.0, 0.0), 0.0, 0)


def rigid_2d(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray]:
    """The yaw and shift of the rigid motion that best takes points ``src`` onto ``dst`` (N, 2),
    in least squares: ``dst ~ R(yaw) src + shift``."""
    src_mean, dst_mean = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - src_mean, dst - dst_mean
    cross, dot = np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    yaw = float(np.arctan2(cross, dot))
    c, s = np.cos(yaw), np.sin(yaw)
    return yaw, dst_mean - np.array([[c, -s], [s, c]]) @ src_mean


def placement(own: Detections, theirs: Detections) -> Placement:
    """The correction that takes ``theirs`` (a unit's rows at ``t_v``, through its pose chain into
    the vehicle's frame) onto the vehicle's ``own`` detections of the same objects."""
    pairs = match(own, theirs, gate_m=PAIR_GATE_M)
    if len(pairs) < MIN_PAIRS:
        return UNCONFIRMED
    dst = own.boxes[[o for o, _ in pairs], :2]
    src = theirs.boxes[[t for _, t in pairs], :2]
    kept = np.ones(len(pairs), bool)
    for _ in range(FIT_ROUNDS):
        yaw, shift = rigid_2d(src[kept], dst[kept])
        c, s = np.cos(yaw), np.sin(yaw)
        residual = np.linalg.norm(src @ np.array([[c, s], [-s, c]]) + shift - dst, axis=1)
        now = residual <= INLIER_M
        if now.sum() < MIN_PAIRS:
            return UNCONFIRMED
        if (now == kept).all():
            break
        kept = now
    if np.hypot(*shift) > MAX_SHIFT_M or abs(np.rad2deg(yaw)) > MAX_TURN_DEG:
        return UNCONFIRMED
    n = int(kept.sum())
    # the chain stands unless the pairs say it is off by more than their own noise explains: the
    # fit's three parameters take about 3 noise variances off the squared residuals by chance
    fitted, chained = np.sum(residual[kept] ** 2), np.sum((src[kept] - dst[kept]) ** 2)
    if chained - fitted <= CHI2_3_DOF * fitted / max(2 * n - 3, 1):
        return Placement((0.0, 0.0), 0.0, n)
    return Placement((float(shift[0]), float(shift[1])), float(np.rad2deg(yaw)), n)
