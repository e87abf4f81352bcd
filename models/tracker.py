"""A multi-object tracker for detectors that give no track ids (after AB3DMOT, on the ground plane).

Each track is a constant-velocity Kalman filter over its world position, state (x, y, vx, vy).
Per frame: every track is predicted to the capture time; detections are associated with
tracks of their class by Hungarian matching on centre distance inside a gate that widens
with the track's predicted position uncertainty; matched tracks are updated, every unmatched
detection starts a track (its velocity unknown, reported as zero until a second
measurement), and a track unseen for longer than ``max_age_s`` ends. Working in the world
frame keeps the ego's own motion out of the filter. Velocities come from the filter.

Where the detector gives an object's id, ``update`` associates that object by it and keeps
it, so that its velocity still comes from the same filter; ids the tracker makes start at
``first_id``, far above any a detector file is expected to use.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class TrackerConfig:
    gate_m: float = 1.5              # the association gate of a track whose position is known exactly
    max_gate_m: float = 4.0          # however uncertain a track, no farther than this
    gate_sigmas: float = 3.0         # the gate widens by this many predicted position deviations
    max_age_s: float = 1.5           # a track unseen for longer ends (the emulated backend's rule)
    measurement_std_m: float = 0.3   # a detection's centre error
    accel_std: float = 3.0           # m/s^2, white-noise acceleration of the constant-velocity model
    birth_speed_std: float = 8.0     # m/s, what a new track's velocity may be

    def __post_init__(self):
        values = (self.gate_m, self.max_gate_m, self.max_age_s, self.measurement_std_m, self.accel_std,
                  self.birth_speed_std, self.gate_sigmas)
        if min(values) <= 0 or self.max_gate_m < self.gate_m:
            raise ValueError(f"TrackerConfig needs positive values and max_gate_m >= gate_m, got {self}")


_TRACK_ARRAYS = ("states", "covariances", "classes", "ids", "last_us", "updates", "keyed")   # one row per track


@dataclass
class MultiObjectTracker:
    config: TrackerConfig = field(default_factory=TrackerConfig)
    first_id: int = 1 << 40

    def __post_init__(self):
        self.states = np.zeros((0, 4))           # (T, 4) x, y, vx, vy in the world frame
        self.covariances = np.zeros((0, 4, 4))
        self.classes = np.zeros(0, np.int64)
        self.ids = np.zeros(0, np.int64)
        self.last_us = np.zeros(0, np.int64)     # last update of each track
        self.updates = np.zeros(0, np.int64)     # measurements each track has had
        self.keyed = np.zeros(0, bool)           # its id came from the detector
        self.t_us: int | None = None
        self.next_id = self.first_id

    def state(self) -> dict[str, np.ndarray]:
        """What it carries from one frame to the next, as arrays (copies)."""
        return {**{name: getattr(self, name).copy() for name in _TRACK_ARRAYS},
                "t_us": np.array([] if self.t_us is None else [self.t_us], np.int64),
                "next_id": np.array(self.next_id, np.int64)}

    def restore(self, state: dict[str, np.ndarray]) -> None:
        """Back to a ``state()``."""
        for name in _TRACK_ARRAYS:
            setattr(self, name, np.array(state[name]))
        self.t_us = int(state["t_us"][0]) if len(state["t_us"]) else None
        self.next_id = int(state["next_id"])

    def update(self, t_us: int, world_xy: np.ndarray, classes: np.ndarray,
               detector_ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Track ids (N,) and world velocities (N, 2) of one frame's detections, frames in time order.
        ``detector_ids`` (N,) are the detector's own ids, unique in the frame, -1 where it gave none."""
        world_xy = np.asarray(world_xy, np.float64).reshape(-1, 2)
        classes = np.asarray(classes, np.int64).reshape(-1)
        given = np.full(len(world_xy), -1, np.int64) if detector_ids is None else np.asarray(detector_ids, np.int64)
        if self.t_us is not None and t_us < self.t_us:
            raise ValueError(f"frames must come in time order: {t_us} after {self.t_us}")
        self._predict(t_us)
        self._end_stale(t_us)
        track_of = np.full(len(world_xy), -1, np.int64)
        column = {t: c for c, t in enumerate(self.ids.tolist()) if self.keyed[c]}
        for r in np.flatnonzero(given >= 0):
            track_of[r] = column.get(int(given[r]), -1)
        free = np.flatnonzero(given < 0)
        open_tracks = np.flatnonzero(~self.keyed)
        rows, cols = self._associate(world_xy[free], classes[free], open_tracks)
        track_of[free[rows]] = open_tracks[cols]
        for r in np.flatnonzero(track_of >= 0):
            self._correct(track_of[r], world_xy[r], t_us)
        for r in np.flatnonzero(track_of < 0):
            keyed = bool(given[r] >= 0)
            track_of[r] = self._birth(world_xy[r], int(classes[r]), t_us,
                                      int(given[r]) if keyed else self._new_id(), keyed)
        seen_twice = self.updates[track_of] > 1
        velocities = np.where(seen_twice[:, None], self.states[track_of, 2:], 0.0)
        return self.ids[track_of].copy(), velocities

    def _predict(self, t_us: int) -> None:
        if self.t_us is not None and len(self.states):
            dt = (t_us - self.t_us) / 1e6
            F = np.eye(4)
            F[0, 2] = F[1, 3] = dt
            q = self.config.accel_std ** 2
            block = np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]]) * q
            Q = np.zeros((4, 4))
            Q[np.ix_([0, 2], [0, 2])] = block
            Q[np.ix_([1, 3], [1, 3])] = block
            self.states = self.states @ F.T
            self.covariances = F @ self.covariances @ F.T + Q
        self.t_us = t_us

    def _end_stale(self, t_us: int) -> None:
        alive = (t_us - self.last_us) <= self.config.max_age_s * 1e6
        if not alive.all():
            for name in _TRACK_ARRAYS:
                setattr(self, name, getattr(self, name)[alive])

    def _associate(self, world_xy: np.ndarray, classes: np.ndarray,
                   tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Hungarian on centre distance between detections and ``tracks`` (indices), same class
        only, each track inside its own gate: (detection rows, positions in ``tracks``)."""
        if len(world_xy) == 0 or len(tracks) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        # imported here: scipy.optimize takes most of a second to import, and a side whose labels
        # or detector give every id (the infra-node on SPD data) never associates
        from scipy.optimize import linear_sum_assignment

        cfg = self.config
        distance = np.linalg.norm(world_xy[:, None, :] - self.states[None, tracks, :2], axis=2)
        P = self.covariances[tracks]
        sigma = np.sqrt(np.maximum(P[:, 0, 0], P[:, 1, 1]))
        gate = np.minimum(cfg.gate_m + cfg.gate_sigmas * sigma, cfg.max_gate_m)
        allowed = (distance <= gate[None, :]) & (classes[:, None] == self.classes[None, tracks])
        cost = np.where(allowed, distance, 1e6)
        rows, cols = linear_sum_assignment(cost)
        ok = allowed[rows, cols]
        return rows[ok], cols[ok]

    def _new_id(self) -> int:
        self.next_id += 1
        return self.next_id - 1

    def _correct(self, c: int, z: np.ndarray, t_us: int) -> None:
        H = np.eye(2, 4)
        P, x = self.covariances[c], self.states[c]
        S = H @ P @ H.T + np.eye(2) * self.config.measurement_std_m ** 2
        K = P @ H.T @ np.linalg.inv(S)
        self.states[c] = x + K @ (z - H @ x)
        self.covariances[c] = (np.eye(4) - K @ H) @ P
        self.last_us[c] = t_us
        self.updates[c] += 1

    def _birth(self, z: np.ndarray, cls: int, t_us: int, track_id: int, keyed: bool) -> int:
        cfg = self.config
        P = np.diag([cfg.measurement_std_m ** 2] * 2 + [cfg.birth_speed_std ** 2] * 2)
        self.states = np.vstack([self.states, [z[0], z[1], 0.0, 0.0]])
        self.covariances = np.concatenate([self.covariances, P[None]])
        self.classes = np.append(self.classes, cls)
        self.ids = np.append(self.ids, track_id)
        self.last_us = np.append(self.last_us, t_us)
        self.updates = np.append(self.updates, 1)
        self.keyed = np.append(self.keyed, keyed)
        return len(self.ids) - 1
