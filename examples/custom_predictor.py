"""A custom predictor for MTPnav: every agent keeps its speed and heading (one mode), or also stops
(a second mode). It follows ``mtp_sumo.plan.PredictorProtocol``; MTPnav scores its modes as it scores MTP's.

In a scenario::

    ego:
      controller: mtpnav
      mtpnav: {predictor: "examples.custom_predictor:KeepOrStop"}
"""

import numpy as np

from mtp_sumo.predict import Prediction

FUTURE_STEPS, STEP_S = 25, 0.1


class KeepOrStop:
    def __init__(self, n_agents: int, p_stop: float = 0.3):
        self.n_agents, self.p_stop = n_agents, p_stop

    def predict(self, history, origins, ego_destination=None) -> Prediction:
        last = np.asarray(history, dtype=float)[:, -1]  # (n, 4): x, y, heading, speed
        t = STEP_S * np.arange(1, FUTURE_STEPS + 1)
        direction = np.stack([np.cos(last[:, 2]), np.sin(last[:, 2])], axis=1)  # (n, 2)
        keep = last[:, None, :2] + (last[:, 3, None] * t)[:, :, None] * direction[:, None, :]
        stop_dist = np.minimum(last[:, 3, None] * t, last[:, 3, None] ** 2 / (2 * 4.0))  # braking at 4 m/s^2
        stop = last[:, None, :2] + stop_dist[:, :, None] * direction[:, None, :]
        stop[0] = keep[0]  # the ego's own row is a candidate plan: keep it moving in both
        return Prediction(modes=None, probabilities=np.array([1 - self.p_stop, self.p_stop]),
                          trajectories=np.stack([keep, stop]), samples_kept=0)
