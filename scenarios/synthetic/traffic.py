"""Kinematic agents that follow their paths and yield to each other.

Each agent drives along its polyline with an intelligent-driver-model (IDM)
speed law. Its obstacle is the nearest point ahead on its own path where
another agent is now, or is predicted (at constant speed along its own path)
to be before this agent gets there: first come, first served, with margins
that make vehicles give way to pedestrians and the ego expert give way to
everyone. The ego is simulated like any agent but knows where everything is,
so its recorded trajectory is an expert's, whatever its sensor sees.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .polyline import Polyline

VEHICLE, PEDESTRIAN, STATIC = "vehicle", "pedestrian", "static"


@dataclass(frozen=True)
class IdmParams:
    accel: float
    decel: float
    headway_s: float
    min_gap: float
    max_brake: float


IDM = {VEHICLE: IdmParams(2.0, 3.0, 1.2, 2.0, 9.0),
       PEDESTRIAN: IdmParams(1.0, 2.0, 0.5, 0.5, 4.0)}


@dataclass(frozen=True)
class AgentSpec:
    raw_type: str
    kind: str                 # VEHICLE, PEDESTRIAN or STATIC
    size: tuple[float, float, float]  # l, w, h
    path: Polyline
    s0: float                 # start position along the path
    speed: float              # desired speed, m/s
    appear: float = 0.0       # scene time it appears at s0
    depart: float = 0.0       # scene time it starts moving (dwelling until then)
    is_ego: bool = False

    def __post_init__(self):
        if self.kind not in (VEHICLE, PEDESTRIAN, STATIC):
            raise ValueError(f"unknown agent kind {self.kind!r}")
        if min(self.size) <= 0 or not 0.0 <= self.s0 <= self.path.length:
            raise ValueError(f"bad agent spec: size {self.size}, s0 {self.s0} on a {self.path.length:.1f} m path")


@dataclass
class Trajectories:
    """Simulated states: ``t`` (T,), and per agent ``s``, ``v`` and ``active`` over (A, T)."""

    t: np.ndarray
    s: np.ndarray
    v: np.ndarray
    active: np.ndarray

    def poses_at(self, agents: list[AgentSpec], t: float):
        """Positions ``(A, 2)``, headings, speeds and presence of every agent at time ``t``."""
        t = float(np.clip(t, self.t[0], self.t[-1]))
        i = min(int(np.searchsorted(self.t, t, side="right")) - 1, len(self.t) - 2)
        f = (t - self.t[i]) / (self.t[i + 1] - self.t[i])
        s = self.s[:, i] * (1 - f) + self.s[:, i + 1] * f
        v = self.v[:, i] * (1 - f) + self.v[:, i + 1] * f
        active = self.active[:, i] & (self.active[:, i + 1] | (f == 0))
        xy, yaw = np.zeros((len(agents), 2)), np.zeros(len(agents))
        for a, spec in enumerate(agents):
            xy[a], yaw[a] = spec.path.pose(s[a])
        return xy, yaw, v, active


def _priority_margin(me: AgentSpec, other: AgentSpec) -> float:
    """Seconds by which ``other`` may arrive after me at a conflict and still go first."""
    if me.is_ego:
        return 1.5
    if other.kind == PEDESTRIAN and me.kind == VEHICLE:
        return 1.5
    if me.kind == PEDESTRIAN and other.kind == VEHICLE:
        return -1.0
    return 0.0


def simulate(agents: list[AgentSpec], duration: float, dt: float = 0.1,
             lookahead: float = 40.0, horizon: float = 4.0) -> Trajectories:
    n = len(agents)
    steps = int(round(duration / dt)) + 1
    t = np.arange(steps) * dt
    size = np.array([a.size for a in agents])
    moving = np.array([a.kind != STATIC for a in agents])
    s = np.array([a.s0 for a in agents], dtype=np.float64)
    v = np.array([a.speed if a.depart <= 0 and a.kind != STATIC else 0.0 for a in agents])
    length = np.array([a.path.length for a in agents])
    ahead = np.linspace(1.0, lookahead, 40)
    taus = np.linspace(0.0, horizon, 9)
    out_s, out_v, out_active = np.zeros((n, steps)), np.zeros((n, steps)), np.zeros((n, steps), bool)
    margins = np.array([[_priority_margin(a, b) for b in agents] for a in agents])
    is_ped = np.array([a.kind == PEDESTRIAN for a in agents])
    desired = np.array([a.speed for a in agents])
    curve_s = [a.path.s for a in agents]
    curve_v = [a.path.curve_speed() for a in agents]
    gone, started = np.zeros(n, bool), np.zeros(n, bool)
    here = np.array([a.path.pose(a.s0)[0] for a in agents]).reshape(n, 2)  # current positions

    for step, now in enumerate(t):
        # an agent due to appear waits until its start point is clear of everyone present
        for a in np.flatnonzero(~started & np.array([a.appear <= now for a in agents])):
            present = started & ~gone
            room = size[a, 0] / 2 + size[present, 0] / 2 + 4.0
            if step == 0 or (np.linalg.norm(here[present] - here[a], axis=1) > room).all():
                started[a] = True
        active = started & ~gone
        out_s[:, step], out_v[:, step], out_active[:, step] = s, v, active
        if step == steps - 1:
            break
        idx = np.flatnonzero(active)
        # my path ahead (K points) and everyone's predicted poses (M horizons), once per step
        P, P_yaw = np.zeros((n, len(ahead), 2)), np.zeros((n, len(ahead)))
        Q, Q_yaw = np.zeros((n, len(taus), 2)), np.zeros((n, len(taus)))
        for a in idx:
            P[a], P_yaw[a] = agents[a].path.pose(s[a] + ahead)
            # a pedestrian who has set off is read by its intent: walking at its pace
            v_pred = max(v[a], desired[a]) if is_ped[a] and now >= agents[a].depart else v[a]
            Q[a], Q_yaw[a] = agents[a].path.pose(s[a] + v_pred * taus)
        xy, yaw = Q[:, 0], Q_yaw[:, 0]
        block_at = np.full((n, n), np.inf)   # [i, j]: distance ahead at which j blocks i
        there_now = np.zeros((n, n), bool)   # [i, j]: j stands on i's path ahead right now
        for i in idx:
            if not moving[i] or now < agents[i].depart:
                continue
            near = idx[(idx != i) & (np.linalg.norm(xy[idx] - xy[i], axis=1) < lookahead + 25.0)
                       & ~(is_ped[idx] & is_ped[i])]  # pedestrians step around each other
            to_j = xy[near] - xy[i]
            forward = np.array([np.cos(yaw[i]), np.sin(yaw[i])])
            follower = (to_j @ forward < 0) & (np.abs(to_j @ np.array([-forward[1], forward[0]])) < 2.0)
            near = near[~follower]  # behind me in my lane: never my obstacle
            if len(near) == 0:
                continue
            rel = P[i][None, :, None, :] - Q[near][:, None, :, :]               # (J, K, M, 2)
            c, sn = np.cos(Q_yaw[near])[:, None, :], np.sin(Q_yaw[near])[:, None, :]
            lon = rel[..., 0] * c + rel[..., 1] * sn
            lat = -rel[..., 0] * sn + rel[..., 1] * c
            hit = ((np.abs(lon) < size[near, 0, None, None] / 2 + size[i, 1] / 2 + 0.3)
                   & (np.abs(lat) < size[near, 1, None, None] / 2 + size[i, 1] / 2 + 0.3))
            if not hit.any():
                continue
            heading_gap = np.abs((Q_yaw[near][:, None, :] - P_yaw[i][None, :, None] + np.pi) % (2 * np.pi) - np.pi)
            cross = heading_gap > np.pi / 6  # same-direction traffic only counts where it is now
            arrival = (ahead / max(v[i], 1.0))[None, :, None] + margins[i, near][:, None, None]
            first = taus[None, None, :] < arrival
            tie = (np.abs(taus[None, None, :] - arrival) < 0.25) & (near < i)[:, None, None]
            blocking = (hit & ((np.arange(len(taus)) == 0)[None, None, :] | (cross & (first | tie)))).any(axis=2)
            blocked = blocking.any(axis=1)
            block_at[i, near[blocked]] = ahead[np.argmax(blocking[blocked], axis=1)]
            there_now[i, near] = hit[:, :, 0].any(axis=1)
        # two agents each on the other's path would wait for ever: the lower id goes first
        mutual = np.triu(there_now & there_now.T, k=1)
        block_at[mutual] = np.inf
        gap = block_at.min(axis=1) - size[:, 0] / 2
        # IDM speed update
        for i in idx:
            if not moving[i] or now < agents[i].depart:
                continue
            prm = IDM[agents[i].kind]
            # slow down ahead of bends: the speed from which a comfortable stop reaches each bend's limit
            bend = np.interp(s[i] + ahead, curve_s[i], curve_v[i])
            v0 = min(desired[i], np.min(np.sqrt(bend ** 2 + 2 * prm.decel * 0.5 * ahead)),
                     np.interp(s[i], curve_s[i], curve_v[i]))
            free = 1.0 - (v[i] / max(v0, 0.1)) ** 4
            wanted_gap = prm.min_gap + v[i] * prm.headway_s + v[i] ** 2 / (2 * np.sqrt(prm.accel * prm.decel))
            interaction = (wanted_gap / max(gap[i], 0.1)) ** 2 if np.isfinite(gap[i]) else 0.0
            acc = np.clip(prm.accel * (free - interaction), -prm.max_brake, prm.accel)
            v_new = max(0.0, v[i] + acc * dt)
            s[i] += 0.5 * (v[i] + v_new) * dt
            v[i] = v_new
        gone |= s >= length - 1e-6
        for a in idx:
            here[a] = agents[a].path.pose(s[a])[0]
    return Trajectories(t, out_s, out_v, out_active)
