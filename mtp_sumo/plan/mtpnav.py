"""MTPnav: the cost-based planner over MTP's predicted modes (the paper's Sec. "Following
High-Quality Modes").

Every control step: the last 15 steps of every agent (ego first) go to the predictor,
which returns the distinct modes consistent with the ego's known destination, their
probabilities and joint trajectories. Each mode is scored with
J = w_sm J_sm + w_ref J_ref + w_col J_col + w_p J_p (:mod:`mtp_sumo.plan.costs`) on the
ego's predicted trajectory against the other agents' predicted trajectories in that
same mode; the ego trajectory of the cheapest mode becomes the plan, as a speed profile
along the ego's path for the tracker.
"""

from __future__ import annotations

from typing import Protocol, Sequence

import numpy as np

from mtp_sumo.plan.base import Observation, OverlayLine, PlannedTrajectory, Planner
from mtp_sumo.plan.costs import CostWeights, headings_from_positions, mode_costs
from mtp_sumo.state import CAR_LENGTH_M
from mtp_sumo.topology import mode_to_key


class ModePredictor(Protocol):
    """What MTPnav needs of :class:`mtp_sumo.predict.Predictor`."""

    n_agents: int

    def predict(self, history: np.ndarray, origins: Sequence[int], ego_destination: int | None = None):
        """history (n, H, 4) of x_m, y_m, heading_rad, speed_mps, oldest first; agent 0 is the ego.
        Returns a Prediction with ``modes`` (list of topology.Mode or None), ``probabilities`` (M,)
        and ``trajectories`` (M, n, T, 2)."""


def _speed_profile_along(path, ego_xy: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Project predicted centre positions (T, 2) onto the path: front-bumper arc length and speed per step
    (speeds from the predicted points themselves, so an offset of the first point does not matter)."""
    s_centre = np.maximum.accumulate(path.project(ego_xy))  # never backwards
    speeds = np.diff(s_centre, prepend=s_centre[0] - (s_centre[1] - s_centre[0] if len(s_centre) > 1 else 0.0)) / dt
    return s_centre + 0.5 * CAR_LENGTH_M, speeds


class MTPnav(Planner):
    name = "mtpnav"

    def __init__(self, predictor: ModePredictor, weights: CostWeights | None = None, speed_smoothing_steps: int = 5,
                 collision_against: str = "mode"):
        super().__init__()
        self.predictor = predictor
        self.collision_against = collision_against
        self.weights = weights or CostWeights()
        self.speed_smoothing_steps = speed_smoothing_steps
        #: one entry per call: time, modes, probabilities, costs per term, chosen index
        self.log: list[dict] = []

    def _scene(self, obs: Observation) -> tuple[np.ndarray, list[int], list[str]]:
        """(n, H, 4) history with the ego first and the others in id order, their origin arms, their ids."""
        ego_id = obs.ego.vehicle_id
        others = sorted(vid for vid in obs.history if vid != ego_id)  # present or gone, not yet departed: absent
        ids = [ego_id] + others
        n_model = self.predictor.n_agents
        if len(ids) != n_model:
            raise ValueError(f"the MTP model predicts {n_model} agents but the scene has {len(ids)} "
                             f"(the ego and {len(ids) - 1} others)")
        steps = max(len(obs.history[i]) for i in ids)
        hist = np.empty((len(ids), steps, 4))
        for k, vid in enumerate(ids):
            h = obs.history[vid]
            hist[k, steps - len(h):] = h
            hist[k, : steps - len(h)] = h[0]  # a car that just appeared: pad with its first state
        origins = [obs.ego.movement[0]] + [obs.origin_arms[vid] for vid in others]
        return hist, origins, ids

    def compute_trajectory(self, obs: Observation) -> PlannedTrajectory:
        history, origins, _ids = self._scene(obs)
        pred = self.predictor.predict(history, origins, ego_destination=obs.ego_movement.destination)
        mode_keys = ([mode_to_key(m) for m in pred.modes] if pred.modes is not None
                     else [f"future{k}" for k in range(len(pred.probabilities))])
        ego_xy = pred.trajectories[:, 0]
        others_xy = pred.trajectories[:, 1:]
        others_heading = history[1:, -1, 2]
        costs = mode_costs(ego_xy, others_xy, pred.probabilities, obs.ego_movement, obs.step_s, self.weights,
                           float(history[0, -1, 2]), others_heading, self.collision_against)
        best = int(np.argmin(costs["total"]))
        s_front, speeds = _speed_profile_along(obs.ego_movement, ego_xy[best], obs.step_s)
        k = max(1, min(self.speed_smoothing_steps, len(speeds)))
        speeds[0] = float(speeds[:k].mean())  # the tracker follows the mean of the first k planned steps
        self._last = (pred.trajectories, np.asarray(pred.probabilities, dtype=float), best)
        self.log.append({"time_s": obs.time_s, "mode_keys": mode_keys,
                         "probabilities": pred.probabilities.astype(float).tolist(),
                         **{f"cost_{name}": values.astype(float).tolist() for name, values in costs.items()},
                         "chosen": best})
        times = obs.step_s * np.arange(1, len(speeds) + 1)
        heading = headings_from_positions(ego_xy[best][None], history[0, -1, 2])[0]
        return PlannedTrajectory(times_s=times, s_m=s_front, speed_mps=speeds, xy_m=ego_xy[best],
                                 heading_rad=heading)


    def overlay(self) -> list[OverlayLine]:
        """A polyline per agent per predicted mode, shaded by the mode's probability; the chosen mode
        thick and green (the ego) / orange (the others)."""
        last = getattr(self, "_last", None)
        if last is None:
            return []
        trajectories, probabilities, best = last
        lines: list[OverlayLine] = []
        for m in np.argsort(probabilities):  # most probable drawn last, on top
            if m == best:
                continue
            alpha = int(60 + 195 * float(probabilities[m]))
            for a in range(trajectories.shape[1]):
                lines.append(([tuple(p) for p in trajectories[m, a]], (90, 140, 255, alpha), 0.3))
        for a in range(trajectories.shape[1]):
            color = (0, 200, 0, 255) if a == 0 else (255, 140, 0, 255)
            lines.append(([tuple(p) for p in trajectories[best, a]], color, 0.7))
        return lines
