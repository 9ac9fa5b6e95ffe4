"""A 30-line custom planner: drive at the target speed, but wait before the stop line while another car is
in the junction or will reach its centre within ``gap_s``.

    mtp-sumo run scenarios/three_agent_hard.yaml --controller examples.custom_planner:GapPlanner

(from the repository root, or with the file anywhere on PYTHONPATH). The scenario's ``ego.planner_options``
become keyword arguments, e.g. ``planner_options: {gap_s: 5}``.
"""

import math

import numpy as np

from mtp_sumo.plan import Observation, PlannedTrajectory, Planner


class GapPlanner(Planner):
    name = "gap"

    def __init__(self, gap_s: float = 4.0, horizon_steps: int = 25):
        super().__init__()
        self.gap_s, self.horizon_steps = gap_s, horizon_steps

    def compute_trajectory(self, obs: Observation) -> PlannedTrajectory:
        cx, cy = obs.intersection.centre
        def threat(o):  # in the junction, or heading for its centre and there within gap_s
            d = math.hypot(cx - o.x_m, cy - o.y_m)
            closing = o.speed_mps * ((cx - o.x_m) * math.cos(o.heading_rad) + (cy - o.y_m) * math.sin(o.heading_rad)) / max(d, 1e-3)
            return d < 10.0 or (closing > 0.5 and d / closing < self.gap_s)
        p, v = obs.ego_params, obs.ego.speed_mps
        wait = obs.ego.s_m < obs.ego_movement.stop_line_s and any(threat(o) for o in obs.others)
        ahead = max(0.0, obs.ego_movement.stop_line_s - 0.5 - obs.ego.s_m)
        wanted = min(p.target_speed_mps, math.sqrt(2 * p.decel_mps2 * ahead)) if wait else p.target_speed_mps
        k = np.arange(1, self.horizon_steps + 1)
        speeds = np.clip(v + np.clip(wanted - v, -p.decel_mps2 * obs.step_s, p.accel_mps2 * obs.step_s) * k, 0, p.target_speed_mps)
        s = obs.ego.s_m + np.cumsum(speeds) * obs.step_s
        centre = s - 2.5  # the path is of front bumpers; positions are of footprint centres
        return PlannedTrajectory(times_s=obs.step_s * k, s_m=s, speed_mps=speeds, xy_m=obs.ego_movement.position(centre),
                                 heading_rad=obs.ego_movement.heading(centre))
