"""MTPnav: the cost-based planner over MTP's predicted modes (the paper's Sec. "Following
High-Quality Modes").

Every control step: the last 15 steps of every agent (ego first) go to the predictor,
which returns the distinct modes consistent with the ego's known destination, their
probabilities and joint trajectories. Each mode is scored with
J = w_sm J_sm + w_ref J_ref + w_col J_col + w_p J_p (:mod:`mtp_sumo.plan.costs`) on the
ego's predicted trajectory against the other agents' predicted trajectories (in that same
mode: the paper; in every mode, weighted by probability: our default), together with
braking candidates (see :class:`MTPnav`); the cheapest candidate becomes the plan, as a speed
profile along the ego's path for the tracker.
"""

from __future__ import annotations

import dataclasses
import math

from typing import Callable, Sequence

import numpy as np
from numba import njit

from mtp_sumo.network.geometry import _positions, _project_points
from mtp_sumo.plan.base import Observation, OverlayLine, PlannedTrajectory, Planner, PredictorProtocol
from mtp_sumo.plan.costs import CostWeights, collision_term, headings_from_positions, mode_costs
from mtp_sumo.plan.scene import ON_PATH_M, choose_agents
from mtp_sumo.state import CAR_LENGTH_M
from mtp_sumo.topology import N_ARMS, mode_to_key


#: m/s^2 over BRAKING_WINDOW_S: an agent whose speed fell faster than this is braking (see ``yield_cues``)
BRAKING_MPS2 = 0.5
BRAKING_WINDOW_S = 0.5
#: m/s: an agent slower than this is standing; with ``yield_cues`` it sets off only STANDING_START_S from now
STANDING_MPS = 0.5
STANDING_START_S = 1.0


def braking(history: np.ndarray, step_s: float) -> np.ndarray:
    """Per agent of ``history (K, H, 4)`` (speed last), whether its speed fell faster than :data:`BRAKING_MPS2`
    over the last :data:`BRAKING_WINDOW_S` (or over its history, if shorter)."""
    back = max(1, min(int(round(BRAKING_WINDOW_S / step_s)), history.shape[1] - 1))
    if history.shape[1] < 2:
        return np.zeros(history.shape[0], bool)
    return (history[:, -1 - back, 3] - history[:, -1, 3]) > BRAKING_MPS2 * back * step_s


def _speed_profile_along(path, ego_xy: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Project predicted centre positions (..., T, 2) onto the path: front-bumper arc length and speed per
    step, (..., T) each (speeds from the predicted points themselves, so an offset of the first point does
    not matter)."""
    s_centre = np.maximum.accumulate(path.project(ego_xy), axis=-1)  # never backwards
    first = s_centre[..., :1]
    step = s_centre[..., 1:2] - first if s_centre.shape[-1] > 1 else np.zeros_like(first)
    speeds = np.diff(s_centre, axis=-1, prepend=first - step) / dt
    return s_centre + 0.5 * CAR_LENGTH_M, speeds


@njit(cache=True)
def _non_yielding_paths(pos, speeds, origins, dest_prob, has_modes, accels, delays, max_speed, step_s, steps,
                        origin_of, destination_of, seg, starts, vectors, len2, lengths, knot, knot_s, knot_x, knot_y):
    """:meth:`MTPnav._non_yielding`'s hypotheses in one compiled call: for each agent k (``pos (K, 2)`` m, ``speeds
    (K,)`` m/s, ``origins (K,)``), in order, and each path of its origin arm (the order of :class:`~mtp_sumo.network.geometry.PackedPaths`) that
    it is on (within 1.5 m of its nearest point), its trajectory (steps, 2) speeding up at ``accels[k]`` from
    ``delays[k]`` (s) on to at most ``max_speed`` (or its own speed), weighted by ``dest_prob[k, destination]`` (1 where there are no modes),
    and its agent k (``accels`` and ``max_speed`` 0: each at its own constant speed).
    The calls and operations of :meth:`Movement.project` and :meth:`Movement.position`, so the same bits."""
    n_paths = origin_of.shape[0]
    out = np.empty((pos.shape[0] * n_paths, steps, 2))
    weights = np.empty(pos.shape[0] * n_paths)
    owner = np.empty(pos.shape[0] * n_paths, np.int64)
    t_s = step_s * np.arange(1, steps + 1)
    h = 0
    for k in range(pos.shape[0]):
        speed = speeds[k]
        v = np.minimum(speed + accels[k] * np.maximum(t_s - delays[k], 0.0), max(speed, max_speed))
        ahead_m = np.cumsum(v) * step_s
        for p in range(n_paths):
            if origin_of[p] != origins[k]:
                continue
            a, b, c, e = seg[p], seg[p + 1], knot[p], knot[p + 1]
            s_now = _project_points(pos[k:k + 1], starts[a:b], vectors[a:b], len2[a:b], lengths[a:b], knot_s[c:e])[0]
            at = np.empty(steps + 1)
            at[0] = s_now
            at[1:] = s_now + ahead_m
            points = _positions(at, knot_s[c:e], knot_x[c:e], knot_y[c:e])
            if math.hypot(points[0, 0] - pos[k, 0], points[0, 1] - pos[k, 1]) > 1.5:  # not on this path
                continue
            out[h] = points[1:]
            weights[h] = dest_prob[k, destination_of[p]] if has_modes else 1.0
            owner[h] = k
            h += 1
    return out[:h], weights[:h], owner[:h]


def _along_paths(obs: Observation, pos, speeds, origins, dest_prob, has_modes: bool, accels, max_speed: float,
                 steps: int, delays=0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_non_yielding_paths` on the observation's junction: per agent (``pos (K, 2)``, ``speeds (K,)``,
    ``origins (K,)``; an origin of -1 is on no path; ``accels`` and ``delays``: one value for all or ``(K,)``) and
    path of its arm it is on, its trajectory (H, steps, 2), weight (H,) and agent index (H,)."""
    paths = obs.intersection.packed_paths
    return _non_yielding_paths(
        np.ascontiguousarray(pos, dtype=float), np.ascontiguousarray(speeds, dtype=float),
        np.asarray(origins, dtype=np.int64), dest_prob, has_modes,
        np.ascontiguousarray(np.broadcast_to(np.asarray(accels, dtype=float), (len(pos),))),
        np.ascontiguousarray(np.broadcast_to(np.asarray(delays, dtype=float), (len(pos),))), float(max_speed),
        float(obs.step_s),
        int(steps), paths.origins, paths.destinations, paths.seg, paths.starts, paths.vectors, paths.len2,
        paths.lengths, paths.knot, paths.s, paths.x, paths.y)


def _without_missing_arms(pred, arms: set[int]):
    """On a T junction: the predicted modes whose destinations all exist (probabilities renormalised);
    the prediction as it is if it has no modes (MFP) or none would be left."""
    if pred.modes is None or len(arms) == 4:
        return pred
    keep = [k for k, mode in enumerate(pred.modes) if all(d in arms for d in mode.destinations)]
    if not keep or len(keep) == len(pred.modes):
        return pred
    p = np.asarray(pred.probabilities, dtype=float)[keep]
    return dataclasses.replace(pred, modes=[pred.modes[k] for k in keep], probabilities=p / p.sum(),
                               trajectories=np.asarray(pred.trajectories)[keep])


def _driven_along_path(obs: Observation, speeds_mps: np.ndarray) -> np.ndarray:
    """Centre positions (..., T, 2) of the ego driving its path from now at ``speeds_mps`` (..., T), one per
    step (the speeds of several plans at once: one per row)."""
    return obs.ego_movement.position(obs.ego.s_m - 0.5 * CAR_LENGTH_M + np.cumsum(speeds_mps, axis=-1) * obs.step_s)


def commit_s(obs: Observation, margin_m: float = 1.0) -> float:
    """Arc length (m) along the ego's path that its front must not pass if it is to stop out of every other
    agent's way: the first conflict zone of its path with any movement from the others' origin arms
    (destinations unknown), less ``margin_m``; the end of the path if there is none."""
    ego_key = obs.ego_movement.key
    arms = {obs.origin_arms[v] for v in obs.history if v != obs.ego.vehicle_id and v in obs.origin_arms}
    starts = [zone.a_in_s for (a, b), zone in obs.intersection.conflicts.items() if a == ego_key and b[0] in arms]
    return (min(starts) if starts else obs.ego_movement.length_m) - margin_m


def leader_gap(obs: Observation, margin_m: float = 1.0, on_path_m: float = ON_PATH_M) -> float | None:
    """The room (m) between the ego's front and the rear of the nearest car ahead of it on its own path
    (its centre within ``on_path_m`` of the path, heading within 45 degrees of the path's), less
    ``margin_m``; None where there is no such car."""
    if not obs.others:
        return None
    path = obs.ego_movement
    xy = np.array([(c.x_m, c.y_m) for c in obs.others])
    s_centre = path.project(xy)
    off_m = np.hypot(*(path.position(s_centre) - xy).T)
    heading = np.array([c.heading_rad for c in obs.others])
    aligned = np.cos(heading - path.heading(s_centre)) > math.cos(math.pi / 4)
    rear = s_centre - 0.5 * CAR_LENGTH_M
    ahead = (off_m <= on_path_m) & aligned & (s_centre > obs.ego.s_m - 0.5 * CAR_LENGTH_M)  # centre before the ego's
    if not ahead.any():
        return None
    return float(rear[ahead].min() - obs.ego.s_m - margin_m)


def braking_candidates(path, front_s_m: float, speed_mps: float, decels_mps2: Sequence[float], dt: float,
                       steps: int) -> np.ndarray:
    """Centre positions (D, T, 2) of the ego braking along its path from now at each deceleration
    (m/s^2) until it stops (T = ``steps``, first entry one step ahead)."""
    t = dt * np.arange(1, steps + 1)
    a = np.asarray(decels_mps2, dtype=float)[:, None]
    t_stop = speed_mps / a
    tc = np.minimum(t[None], t_stop)
    s_centre = front_s_m - 0.5 * CAR_LENGTH_M + speed_mps * tc - 0.5 * a * tc ** 2
    return path.position(s_centre)


class MTPnav(Planner):
    """The paper's MTPnav, with four additions that make it robust to drivers who do not yield (each
    configurable; ``collision_against="mode"``, ``brake_decels=()``, ``accelerate=False`` and
    ``constant_velocity_weight=0`` give the paper's planner):

    * ``collision_against="all"``: J_col of a candidate is its expected collision over every
      predicted mode's other agents (weighted by p), not only those of its own mode;
    * ``brake_decels``: when every mode's ego trajectory is predicted to collide (J_col > 0 for all),
      candidates that brake along the path (at the deceleration that stops just before the first
      conflict zone, and at these multiples of the ego's own) join them, scored with the same J and
      the J_p of the most probable mode: the ego can stop and wait instead. Only while it can still
      stop before the first place where its path can meet another agent's: past that point it is
      committed and follows the cheapest mode.
    * ``accelerate``: the chosen mode's ego trajectory is predicted from the ego's own past, so an ego
      that slowed down is predicted (and would plan) to stay slow. The plan is that trajectory retimed
      to be never slower than the ego accelerating toward its target speed, if that is predicted to be
      collision-free (J_col = 0); otherwise the mode's own trajectory.
    * ``constant_velocity_weight``: J_col also counts each other agent not yielding along each path
      it may take (drivers who ignore the ego: from its current speed, speeding up at
      ``non_yielding_accel_mps2`` toward the fastest target speed of the scenario's agent profiles; each path weighted by the modes' probability of that
      destination), with this weight (the modes get 1 minus it). With ``yield_cues``, the hypothesis
      reads two cues of a driver who is giving way: one that is braking (its speed falling faster than
      :data:`BRAKING_MPS2`) is not assumed to speed up, since a driver who ignores the ego does not brake
      as it nears the junction (so it at most stops braking and keeps its speed); one that stands (slower
      than :data:`STANDING_MPS`) sets off only after :data:`STANDING_START_S`, a driver's reaction from a
      standstill (SUMO's own start-up delay models the same lag).

    A fifth lives in the predictor: the scenario's ``ego.mtpnav.latent_temperature`` (default 2.5; 1 is
    the paper's) widens the latent samples so that the modes a confident model under-samples are found.

    Which cars the predictor sees: with ``predictor`` (a fixed agent count), every car of the scene, which
    must have exactly that many (the staged scenarios: the ego and every agent). With ``predictor_for``
    instead (a scene of any size, the traffic scenarios), each step :func:`mtp_sumo.plan.scene.choose_agents`
    picks at most ``max_others`` cars that matter to the ego and ``predictor_for(1 + chosen)`` predicts them
    (none chosen: no prediction; the ego's one candidate is then its driving toward its target speed); every
    other car near enough to meet the ego within the horizon, except those behind it on its own arm, is
    predicted at its constant speed along every path it may be on (straight ahead where it is on none), and
    those trajectories join the other agents of every mode in J_col.
    """

    name = "mtpnav"

    def __init__(self, predictor: PredictorProtocol | None, weights: CostWeights | None = None,
                 speed_smoothing_steps: int = 5, collision_against: str = "all",
                 brake_decels: Sequence[float] = (1.0, 1.5), accelerate: bool = True,
                 constant_velocity_weight: float = 0.3, non_yielding_accel_mps2: float = 2.0,
                 non_yielding_max_speed_mps: float = 12.5, yield_cues: bool = False,
                 predictor_for: Callable[[int], PredictorProtocol] | None = None, max_others: int = 3,
                 horizon_steps: int = 25):
        super().__init__()
        if (predictor is None) == (predictor_for is None):
            raise ValueError("MTPnav takes exactly one of predictor (a fixed agent count) and predictor_for (any "
                             "scene)")
        #: per agent count (the ego included), the predictor of the scenes with that many (``predictor_for``)
        self.predictor_for = predictor_for
        self._predictors: dict[int, PredictorProtocol] = {}
        self.max_others = int(max_others)
        #: steps of the plan when no car is chosen, and the horizon within which a car is chosen (x step_s)
        self.horizon_steps = int(horizon_steps)
        self.accelerate = accelerate
        self.cv_weight = constant_velocity_weight
        self.non_yielding_accel = non_yielding_accel_mps2
        #: m/s, the fastest target speed of the scenario's drivers (:func:`fastest_target_speed_mps`)
        self.non_yielding_max_speed = float(non_yielding_max_speed_mps)
        #: in the non-yielding hypothesis, an agent that is braking (:func:`braking`) keeps its speed
        self.yield_cues = bool(yield_cues)
        self.predictor = predictor
        self.collision_against = collision_against
        self.brake_decels = tuple(brake_decels)  #: multiples of the ego's deceleration
        self.weights = weights or CostWeights()
        self.speed_smoothing_steps = speed_smoothing_steps
        #: one entry per call: time, modes, probabilities, candidates, costs per term, chosen candidate
        self.log: list[dict] = []

    def _braking_decels(self, obs: Observation, leader_gap_m: float | None = None) -> list[float]:
        """Decelerations (m/s^2) of the braking candidates: one that stops the ego's front just before the
        first place where its path can meet another agent's (:func:`commit_s`), and the configured
        multiples of its own deceleration that stop it before there. None once it cannot stop there any
        more: an ego that is committed to crossing never stops in the other drivers' way.

        ``leader_gap_m``: the room (m) to a car ahead on the ego's own path (:func:`leader_gap`), if any.
        Behind it the ego may stop anywhere (car-following, not yielding): the room is that gap where it is
        the shorter or the ego is past its commit point, and the multiples stay candidates however short."""
        if not self.brake_decels:
            return []
        v = max(obs.ego.speed_mps, 0.0)
        room_m = commit_s(obs) - obs.ego.s_m
        multiples = [f * obs.ego_params.decel_mps2 for f in self.brake_decels]
        if leader_gap_m is not None and (room_m <= 0.0 or leader_gap_m < room_m):
            if leader_gap_m <= 0.0:
                return multiples
            needed = v * v / (2.0 * leader_gap_m)  # stops just behind the leader as it is now
            return ([needed] if 0.0 < needed < max(multiples) else []) + multiples  # braking harder never hurts
        if room_m <= 0.0:
            return []
        hardest = max(self.brake_decels) * obs.ego_params.decel_mps2
        needed = v * v / (2.0 * room_m)  # stops exactly there
        decels = [a for a in multiples if a >= needed]
        if 0.0 < needed <= hardest:
            decels.insert(0, needed)
        return decels

    def _scene(self, obs: Observation) -> tuple[np.ndarray, list[int], list[str]]:
        """(n, H, 4) history with the ego first and the others in id order, their origin arms, their ids."""
        ego_id = obs.ego.vehicle_id
        others = sorted(vid for vid in obs.history if vid != ego_id)  # present or gone, not yet departed: absent
        n_model = self.predictor.n_agents
        if len(others) + 1 != n_model:
            raise ValueError(f"the MTP model predicts {n_model} agents but the scene has {len(others) + 1} "
                             f"(the ego and {len(others)} others)")
        return self._history(obs, others)

    def _chosen_scene(self, obs: Observation) -> tuple[np.ndarray, list[int], list[str]]:
        """:meth:`_scene` of the ego and the cars :func:`~mtp_sumo.plan.scene.choose_agents` picks, ordered by
        their arm counterclockwise from the ego's (the four-agent model's training order: agent i on arm i)."""
        chosen = choose_agents(obs, self.max_others, self.horizon_steps * obs.step_s, self.non_yielding_accel,
                               self.non_yielding_max_speed)
        ego_arm = obs.ego.movement[0]
        ordered = sorted(chosen, key=lambda a: ((a.origin - ego_arm) % N_ARMS, a.vehicle_id))
        return self._history(obs, [a.vehicle_id for a in ordered])

    @staticmethod
    def _history(obs: Observation, others: list[str]) -> tuple[np.ndarray, list[int], list[str]]:
        """The (n, H, 4) history of the ego and ``others`` in that order, their origin arms, their ids."""
        ids = [obs.ego.vehicle_id] + others
        steps = max(len(obs.history[i]) for i in ids)
        hist = np.empty((len(ids), steps, 4))
        for k, vid in enumerate(ids):
            h = obs.history[vid]
            hist[k, steps - len(h):] = h
            hist[k, : steps - len(h)] = h[0]  # a car that just appeared: pad with its first state
        origins = [obs.ego.movement[0]] + [obs.origin_arms[vid] for vid in others]
        return hist, origins, ids

    def _predictor_of(self, n_agents: int) -> PredictorProtocol:
        """``predictor_for(n_agents)``, asked once per count."""
        predictor = self._predictors.get(n_agents)
        if predictor is None:
            predictor = self._predictors[n_agents] = self.predictor_for(n_agents)
        self.predictor = predictor  # the last one asked for
        return predictor

    def _driving_on(self, obs: Observation):
        """The ego's one candidate where no car is chosen: driving its path toward its target speed
        (:meth:`_free_speeds`), as a :class:`~mtp_sumo.predict.Prediction` of one agent, the ego, with
        probability 1."""
        from mtp_sumo.predict import Prediction  # not at the top: it imports torch, which MTPnav itself never needs

        plan = _driven_along_path(obs, self._free_speeds(obs, self.horizon_steps))
        return Prediction(None, np.ones(1), plan[None, None], 0)

    def _constant_speed_others(self, obs: Observation, chosen: set[str], steps: int
                               ) -> tuple[np.ndarray, np.ndarray]:
        """Every car but the ego and ``chosen`` that could come within reach of the ego in ``steps`` steps (at
        its speed and the ego's fastest), except those behind the ego on its own arm (they follow it), at its
        constant speed along every path of its arm that it is on (straight ahead where it is on none):
        trajectories (H, steps, 2) and each one's heading now (H,)."""
        ego, path = obs.ego, obs.ego_movement
        ego_arm = ego.movement[0]
        v_ego = max(ego.speed_mps, obs.ego_params.target_speed_mps)
        horizon_s = steps * obs.step_s
        cars = [c for c in obs.others if c.vehicle_id not in chosen
                and math.hypot(c.x_m - ego.x_m, c.y_m - ego.y_m) <= (max(c.speed_mps, 0.0) + v_ego) * horizon_s
                + CAR_LENGTH_M + 1.0]
        origins = [obs.origin_arms.get(c.vehicle_id, -1) for c in cars]
        behind = [o == ego_arm for o in origins]
        if any(behind):
            mine = np.array([(c.x_m, c.y_m) for c, b in zip(cars, behind) if b])
            fronts = iter((path.project(mine) + 0.5 * CAR_LENGTH_M).tolist())
            behind = [b and next(fronts) < ego.s_m for b in behind]
            cars = [c for c, b in zip(cars, behind) if not b]
            origins = [o for o, b in zip(origins, behind) if not b]
        if not cars:
            return np.zeros((0, steps, 2)), np.zeros(0)
        pos = np.array([(c.x_m, c.y_m) for c in cars])
        speeds = np.array([max(c.speed_mps, 0.0) for c in cars])
        heading = np.array([c.heading_rad for c in cars])
        xy, _w, owner = _along_paths(obs, pos, speeds, origins, np.zeros((len(cars), N_ARMS)), False, 0.0, 0.0,
                                     steps)
        lost = np.setdiff1d(np.arange(len(cars)), owner)  # on no path of its arm: straight ahead
        if len(lost):
            t = obs.step_s * np.arange(1, steps + 1)
            v = speeds[lost, None] * np.stack([np.cos(heading[lost]), np.sin(heading[lost])], axis=-1)
            xy = np.concatenate([xy, pos[lost, None] + t[None, :, None] * v[:, None]])
            owner = np.concatenate([owner, lost])
        return xy, heading[owner]

    def compute_trajectory(self, obs: Observation) -> PlannedTrajectory:
        if self.predictor_for is None:  # every agent of the scene, to the one predictor
            history, origins, _ids = self._scene(obs)
            pred = self._predict(obs, history, origins)
        else:
            history, origins, _ids = self._chosen_scene(obs)
            if len(_ids) > 1:
                pred = self._predict(obs, history, origins, self._predictor_of(len(_ids)))
            else:
                pred = self._driving_on(obs)
        mode_keys = ([mode_to_key(m) for m in pred.modes] if pred.modes is not None
                     else [f"future{k}" for k in range(len(pred.probabilities))])
        probabilities = np.asarray(pred.probabilities, dtype=float)
        others_xy = pred.trajectories[:, 1:]
        others_heading = history[1:, -1, 2]
        if self.predictor_for is not None:
            steps = pred.trajectories.shape[2]
            if len(_ids) == 1:
                mode_keys = ["drive on"]
            cheap_xy, cheap_heading = self._constant_speed_others(obs, set(_ids), steps)
            if len(cheap_xy):
                others_xy = np.concatenate([others_xy, np.broadcast_to(cheap_xy, (len(others_xy),) + cheap_xy.shape)],
                                           axis=1)
                others_heading = np.concatenate([others_heading, cheap_heading])
        hyp_xy, hyp_w = (self._non_yielding(obs, history, origins, pred) if self.cv_weight > 0 and len(origins) > 1
                         else (None, None))
        cv = dict(hypotheses_xy=hyp_xy, hypotheses_weight=hyp_w, cv_weight=self.cv_weight)
        # candidates: each mode's ego trajectory, then braking along the path
        decels = self._braking_decels(obs, leader_gap(obs) if self.predictor_for is not None else None)
        brakes = braking_candidates(obs.ego_movement, obs.ego.s_m, obs.ego.speed_mps, decels, obs.step_s,
                                    pred.trajectories.shape[2])
        mode_plans = self._within_target_speed(obs, pred.trajectories[:, 0])
        candidates = np.concatenate([mode_plans, brakes]) if len(decels) else mode_plans
        candidate_mode = np.concatenate([np.arange(len(probabilities)),
                                         np.full(len(decels), int(np.argmax(probabilities)))])
        candidate_keys = mode_keys + [f"brake {a:.1f} m/s2" for a in decels]
        costs = mode_costs(candidates, others_xy, probabilities, obs.ego_movement, obs.step_s, self.weights,
                           float(history[0, -1, 2]), others_heading, self.collision_against, candidate_mode, **cv)
        # braking is a fallback: a candidate only when every mode's ego trajectory is predicted to collide
        # (J has no progress term, so a stopped ego would otherwise always win on smoothness)
        m = len(probabilities)
        allowed = (np.arange(len(candidates)) < m if (costs["collision"][:m] <= 0).any()
                   else np.ones(len(candidates), bool))
        best = int(np.argmin(np.where(allowed, costs["total"], np.inf)))
        plan_xy, accelerated = candidates[best], False
        if best < m and self.accelerate:
            faster = self._accelerated(obs, plan_xy)
            if faster is not None:
                faster_h = headings_from_positions(faster[None], np.array([history[0, -1, 2]]))
                col = collision_term(faster[None], faster_h, others_xy, probabilities, self.weights, others_heading,
                                     self.collision_against, np.array([best]), **cv)
                if col[0] <= 0.0:
                    plan_xy, accelerated = faster, True
        s_front, speeds = _speed_profile_along(obs.ego_movement, plan_xy, obs.step_s)
        k = max(1, min(self.speed_smoothing_steps, len(speeds)))
        speeds[0] = float(speeds[:k].mean())  # the tracker follows the mean of the first k planned steps
        self._last = (pred.trajectories, probabilities, plan_xy, best if best < m else None,
                      others_xy[0, len(origins) - 1:] if self.predictor_for is not None else None)
        entry = {"time_s": obs.time_s, "mode_keys": mode_keys, "probabilities": probabilities.tolist(),
                 "candidates": candidate_keys,
                 **{f"cost_{name}": values.astype(float).tolist() for name, values in costs.items()},
                 "chosen": best, "accelerated": accelerated}
        if self.predictor_for is not None:  # which cars MTP predicted (in the modes' agent order after the ego)
            entry["agents"] = _ids[1:]
            entry["constant_speed_paths"] = int(others_xy.shape[1] - (len(origins) - 1))
        self.log.append(entry)
        times = obs.step_s * np.arange(1, len(speeds) + 1)
        heading = headings_from_positions(plan_xy[None], history[0, -1, 2])[0]
        return PlannedTrajectory(times_s=times, s_m=s_front, speed_mps=speeds, xy_m=plan_xy, heading_rad=heading)

    def _predict(self, obs: Observation, history: np.ndarray, origins: list[int],
                 predictor: PredictorProtocol | None = None):
        """The answer of ``predictor`` (default: the planner's) for the scene, asked in the intersection frame
        (the junction centre at the origin, arm 0 along -y: the frame the models were trained in, whatever
        the net's coordinates) and turned back into net coordinates."""
        inter = obs.intersection
        predictor = self.predictor if predictor is None else predictor
        if inter.frame_is_identity:
            pred = predictor.predict(history, origins, ego_destination=obs.ego_movement.destination)
        else:
            local = history.copy()
            local[..., :2], local[..., 2] = inter.to_frame(history[..., :2], history[..., 2])
            pred = predictor.predict(local, origins, ego_destination=obs.ego_movement.destination)
            pred = dataclasses.replace(pred, trajectories=inter.from_frame(pred.trajectories))
        return _without_missing_arms(pred, set(inter.arm_slots))

    def _non_yielding(self, obs: Observation, history: np.ndarray, origins: Sequence[int], pred
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Each other agent not yielding along each path it may be on (every movement from its origin arm
        whose path it is on now): from its current speed, speeding up at ``non_yielding_accel_mps2`` (with
        ``yield_cues``, an agent that is braking keeps its speed instead, and one that stands sets off only
        :data:`STANDING_START_S` from now), weighted by the modes'
        probability of that destination: trajectories (H, T, 2) and weights (H,)."""
        steps = pred.trajectories.shape[2]
        others = len(origins) - 1
        # each destination's probability per agent, summed over the modes in their order
        dest_prob = np.zeros((others, N_ARMS))
        probabilities = np.asarray(pred.probabilities).tolist()  # Python floats: float(p) of each
        for mode, p in zip(pred.modes or (), probabilities):
            for k in range(others):
                d = mode.destinations[k + 1]
                dest_prob[k, d] = dest_prob[k, d] + p
        speeds = np.maximum(history[1:, -1, 3], 0.0)
        accels, delays = np.full(others, float(self.non_yielding_accel)), np.zeros(others)
        if self.yield_cues:
            accels[braking(history[1:], obs.step_s)] = 0.0
            delays[speeds < STANDING_MPS] = STANDING_START_S
        xy, weights, _owner = _along_paths(obs, history[1:, -1, :2], speeds, origins[1:], dest_prob, bool(pred.modes),
                                           accels, self.non_yielding_max_speed, steps, delays)
        return xy, weights

    @staticmethod
    def _within_target_speed(obs: Observation, plans_xy: np.ndarray) -> np.ndarray:
        """Each mode's predicted ego trajectory (M, T, 2), retimed along the ego's path where it is faster
        than the ego's target speed (the speed of the driver it replaces, at most the lane speed limit),
        so that MTPnav never plans faster than the autopilot and MPC may drive: the model's ego
        futures come from drivers up to 12.5 m/s and ran at up to twice the target (and the limit)."""
        v_max = float(obs.ego_params.target_speed_mps)
        out = np.array(plans_xy, dtype=float)
        _s, v = _speed_profile_along(obs.ego_movement, out, obs.step_s)  # every mode at once: (M, T)
        fast = np.flatnonzero(v.max(axis=-1) > v_max + 1e-6)
        if len(fast):  # the too-fast modes retimed at once (row by row the same sums as one at a time)
            out[fast] = _driven_along_path(obs, np.clip(v[fast], 0.0, v_max))
        return out

    @staticmethod
    def _free_speeds(obs: Observation, steps: int) -> np.ndarray:
        """The ego's speeds (steps,) accelerating at its own acceleration toward its target speed (or holding
        a faster speed), one per step from the next."""
        t = obs.step_s * np.arange(1, steps + 1)
        p = obs.ego_params
        return np.minimum(max(p.target_speed_mps, obs.ego.speed_mps), obs.ego.speed_mps + p.accel_mps2 * t)

    def _accelerated(self, obs: Observation, plan_xy: np.ndarray) -> np.ndarray | None:
        """The chosen mode's ego trajectory retimed along the path so that it is never slower than the ego
        accelerating (at its own acceleration) toward its target speed; None if it already is."""
        _s, v_mode = _speed_profile_along(obs.ego_movement, plan_xy, obs.step_s)
        v_free = self._free_speeds(obs, len(v_mode))
        if np.all(v_free <= v_mode + 0.05):
            return None
        v = np.maximum(v_mode, v_free)
        return _driven_along_path(obs, v)

    def overlay(self) -> list[OverlayLine]:
        """A polyline per agent per predicted mode, shaded by the mode's probability; the chosen plan
        thick and green (the ego) with the others of the chosen mode (if a mode was chosen) in orange."""
        last = getattr(self, "_last", None)
        if last is None:
            return []
        trajectories, probabilities, ego_plan, chosen_mode, constant_speed = last
        lines: list[OverlayLine] = []
        for xy in () if constant_speed is None else constant_speed:  # the cars MTP did not predict, grey
            lines.append(([tuple(p) for p in xy], (160, 160, 160, 200), 0.3))
        for m in np.argsort(probabilities):  # most probable drawn last, on top
            if m == chosen_mode:
                continue
            alpha = int(60 + 195 * float(probabilities[m]))
            for a in range(trajectories.shape[1]):
                lines.append(([tuple(p) for p in trajectories[m, a]], (90, 140, 255, alpha), 0.3))
        if chosen_mode is not None:
            for a in range(1, trajectories.shape[1]):
                lines.append(([tuple(p) for p in trajectories[chosen_mode, a]], (255, 140, 0, 255), 0.7))
        lines.append(([tuple(p) for p in ego_plan], (0, 200, 0, 255), 0.7))
        return lines
