"""Trackers: turn a planned ego trajectory into a command for SUMO."""

from __future__ import annotations

import math

import numpy as np

from mtp_sumo.plan.base import EgoCommand, Observation, PlannedTrajectory, Tracker
from mtp_sumo.state import CAR_LENGTH_M

WHEELBASE_M = 2.8
MAX_STEER_RAD = math.radians(35.0)


class SpeedTracker(Tracker):
    """Speed along the route: command the planned speed of the next step (SUMO follows the lanes)."""

    def command(self, trajectory: PlannedTrajectory, obs: Observation) -> EgoCommand:
        return EgoCommand(speed_mps=float(trajectory.speed_mps[0]))


class PurePursuitTracker(Tracker):
    """Kinematic mode: a kinematic bicycle steered by pure pursuit toward the planned path,
    with the planned speed; the resulting pose is placed in SUMO with moveToXY."""

    def __init__(self, lookahead_min_m: float = 4.0, lookahead_time_s: float = 0.8):
        self.lookahead_min_m = lookahead_min_m
        self.lookahead_time_s = lookahead_time_s
        self._pose: tuple[float, float, float] | None = None

    def reset(self) -> None:
        self._pose = None

    def command(self, trajectory: PlannedTrajectory, obs: Observation) -> EgoCommand:
        ego = obs.ego
        if self._pose is None:
            self._pose = (ego.x_m, ego.y_m, ego.heading_rad)
        x, y, theta = self._pose
        v = float(trajectory.speed_mps[0])
        # rear axle of the bicycle, target on the path ahead of the current arc length
        rear_x = x - 0.5 * WHEELBASE_M * math.cos(theta)
        rear_y = y - 0.5 * WHEELBASE_M * math.sin(theta)
        lookahead = max(self.lookahead_min_m, v * self.lookahead_time_s)
        path = obs.ego_movement
        centre_s = ego.s_m - 0.5 * CAR_LENGTH_M
        tx, ty = path.position(centre_s + lookahead)
        alpha = math.atan2(ty - rear_y, tx - rear_x) - theta
        steer = float(np.clip(math.atan2(2.0 * WHEELBASE_M * math.sin(alpha), lookahead),
                              -MAX_STEER_RAD, MAX_STEER_RAD))
        dt = obs.step_s
        theta_new = theta + v / WHEELBASE_M * math.tan(steer) * dt
        x_new = x + v * math.cos(theta_new) * dt
        y_new = y + v * math.sin(theta_new) * dt
        theta_new = (theta_new + math.pi) % (2 * math.pi) - math.pi
        self._pose = (x_new, y_new, theta_new)
        return EgoCommand(speed_mps=v, pose=self._pose)
