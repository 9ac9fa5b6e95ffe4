"""The paper's purely reactive MPC baseline.

The other vehicles are obstacles extrapolated at constant velocity (straight lines
along their current heading). The ego's speed profile along its own path is
optimised over a short horizon by evaluating a grid of two-phase acceleration
profiles (a1 for the first second, a2 after) in one vectorised batch, scoring
progress, speed tracking, smoothness and a three-circle collision cost, and
keeping the cheapest. Only the first step is executed (receding horizon).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from mtp_sumo.plan.base import Observation, OverlayLine, PlannedTrajectory, Planner
from mtp_sumo.plan.circles import group_hits
from mtp_sumo.state import CAR_LENGTH_M


@dataclass(frozen=True)
class MPCConfig:
    horizon_s: float = 3.0
    switch_s: float = 1.0  #: when the second acceleration of a profile starts
    n_accels: int = 11  #: grid size per phase
    safety_margin_m: float = 0.5  #: added to the circles' radii sum
    discount: float = 0.95  #: gamma per step in the collision cost
    w_collision: float = 1000.0
    w_progress: float = 1.0
    w_speed: float = 0.5
    w_smooth: float = 0.2


@njit(cache=True)
def integrate_speeds(accel: np.ndarray, v0: float, dt: float, v_max: float) -> np.ndarray:
    """Speeds ``(K, n)`` of K acceleration profiles ``accel (K, n)`` (m/s^2) from ``v0``, each step
    ``v = clip(v + a dt, 0, v_max)``: the numpy loop's operations and results (no fused multiply-add),
    element by element."""
    out = np.empty_like(accel)
    for k in range(accel.shape[0]):
        v = v0
        for t in range(accel.shape[1]):
            v = min(max(v + accel[k, t] * dt, 0.0), v_max)
            out[k, t] = v
    return out


class ReactiveMPC(Planner):
    name = "mpc"

    def __init__(self, config: MPCConfig | None = None):
        super().__init__()
        self.config = config or MPCConfig()

    def compute_trajectory(self, obs: Observation) -> PlannedTrajectory:
        cfg = self.config
        dt = obs.step_s
        n = int(round(cfg.horizon_s / dt))
        p = obs.ego_params
        v_ref = p.target_speed_mps
        accels = np.linspace(-1.5 * p.decel_mps2, p.accel_mps2, cfg.n_accels)
        a1, a2 = np.meshgrid(accels, accels, indexing="ij")
        a1, a2 = a1.ravel(), a2.ravel()  # (K,)
        switch = int(round(cfg.switch_s / dt))
        a = np.where(np.arange(n)[None, :] < switch, a1[:, None], a2[:, None])  # (K, n)
        # integrate speed (clamped to [0, v_ref]) and arc length
        v = integrate_speeds(a, obs.ego.speed_mps, dt, max(v_ref, obs.ego.speed_mps))
        s = obs.ego.s_m + np.cumsum(v, axis=1) * dt  # front bumper (K, n)
        centre_s = s - 0.5 * CAR_LENGTH_M
        path = obs.ego_movement
        ego_xy = path.position(centre_s)  # (K, n, 2)
        ego_h = path.heading(centre_s)  # (K, n)
        times = dt * np.arange(1, n + 1)
        # others at constant velocity
        if obs.others:
            oxy = np.array([[o.x_m, o.y_m] for o in obs.others])  # (M, 2)
            ovel = np.array([o.velocity for o in obs.others])  # (M, 2)
            oh = np.array([o.heading_rad for o in obs.others])  # (M,)
            other_xy = oxy[None, :, :] + times[:, None, None] * ovel[None, :, :]  # (n, M, 2)
            # every profile's ego against the M obstacles as one group: (K, 1, n), True where any circles touch
            hit = group_hits(ego_xy, ego_h, other_xy.transpose(1, 0, 2)[None],
                             np.broadcast_to(oh[None, :, None], (1, len(oh), n)), cfg.safety_margin_m)[:, 0]
            col = (hit * cfg.discount ** np.arange(n)[None, :]).sum(axis=1)
        else:
            col = np.zeros(a.shape[0])
        progress = s[:, -1] - obs.ego.s_m
        speed_err = ((v - v_ref) ** 2).mean(axis=1)
        smooth = np.abs(np.diff(np.concatenate([np.full((a.shape[0], 1), obs.ego.speed_mps), v], axis=1),
                                axis=1)).sum(axis=1)
        cost = (cfg.w_collision * col - cfg.w_progress * progress + cfg.w_speed * speed_err
                + cfg.w_smooth * smooth)
        best = int(np.argmin(cost))
        self._last = PlannedTrajectory(times_s=times, s_m=s[best], speed_mps=v[best], xy_m=ego_xy[best],
                                       heading_rad=ego_h[best])
        self._last_obstacles = other_xy if obs.others else None
        return self._last

    def overlay(self) -> list[OverlayLine]:
        """The chosen ego plan (green) and the constant-velocity obstacle predictions (grey)."""
        lines: list[OverlayLine] = []
        if getattr(self, "_last_obstacles", None) is not None:
            for m in range(self._last_obstacles.shape[1]):
                lines.append(([tuple(p) for p in self._last_obstacles[:, m]], (160, 160, 160, 200), 0.4))
        if getattr(self, "_last", None) is not None:
            lines.append(([tuple(p) for p in self._last.xy_m], (0, 200, 0, 255), 0.8))
        return lines
