"""MTPnav's cost terms (the paper's appendix A), vectorised over modes.

J = w_sm * J_sm + w_ref * J_ref + w_col * J_col + w_p * J_p, evaluated for each of M
predicted modes on the ego's predicted trajectory in that mode:

* J_sm  = sum_t gamma^t ||v_{t+1} - v_t||          (smoothness; v from finite differences, m/s)
* J_ref = sum_t gamma^t |dist(tau^t, X^t) sin(psi_tau^t - psi_X^t)|   (cross-track error to the ego's
  reference path tau; the paper writes the per-step term, we discount and sum it like the others)
* J_col = sum_t gamma^t c_t, c_t = 1 if any other agent's three circles come within d_min of the ego's
* J_p   = 1 / p(mode)

Shapes: ``ego_xy`` (M, T, 2) (or C candidates, each following one mode), ``others_xy`` (M, K, T, 2),
``probabilities`` (M,).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from mtp_sumo.network import Movement
from mtp_sumo.plan.circles import footprints_collide, group_hits


@dataclass(frozen=True)
class CostWeights:
    """The paper's weights: w_sm 50, w_ref 100, w_col 10000, w_p 1."""

    smooth: float = 50.0
    reference: float = 100.0
    collision: float = 10000.0
    probability: float = 1.0
    discount: float = 0.95
    collision_margin_m: float = 0.3  #: d_min = two circle radii + this margin


def headings_from_positions(xy: np.ndarray, initial_heading: np.ndarray | float, min_step_m: float = 0.05
                            ) -> np.ndarray:
    """(..., T, 2) positions -> (..., T) headings of the step into each point.

    The first point (and any step shorter than ``min_step_m``, where the direction is noise)
    keeps the previous heading, starting from ``initial_heading`` (...,). A compiled loop (the tests
    hold its definition in array operations).
    """
    xy = np.asarray(xy, dtype=float)
    lead = xy.shape[:-2]
    init = np.asarray(initial_heading, dtype=float)
    if init.shape != lead:
        init = np.broadcast_to(init, lead)
    rows = np.ascontiguousarray(xy.reshape((-1,) + xy.shape[-2:]))
    return _headings(rows, np.ascontiguousarray(init.reshape(-1)), float(min_step_m)).reshape(xy.shape[:-1])


@njit(cache=True)
def _headings(xy, init, min_step_m):
    """Per row of ``xy (R, T, 2)``: the heading of each step that is at least ``min_step_m`` long, held over
    the shorter ones, from ``init (R,)``."""
    rows, steps = xy.shape[0], xy.shape[1]
    out = np.empty((rows, steps))
    for r in range(rows):
        last = init[r]
        if steps > 0:
            out[r, 0] = last
        for t in range(1, steps):
            dx, dy = xy[r, t, 0] - xy[r, t - 1, 0], xy[r, t, 1] - xy[r, t - 1, 1]
            if math.hypot(dx, dy) >= min_step_m:
                last = math.atan2(dy, dx)
            out[r, t] = last
    return out


def smoothness(ego_xy: np.ndarray, dt: float, discount: float) -> np.ndarray:
    v = np.diff(ego_xy, axis=1) / dt  # (M, T-1, 2)
    dv = np.linalg.norm(np.diff(v, axis=1), axis=-1)  # (M, T-2)
    return (dv * discount ** np.arange(dv.shape[1])).sum(axis=1)


def cross_track(ego_xy: np.ndarray, ego_heading: np.ndarray, path: Movement, discount: float) -> np.ndarray:
    """Discounted |distance to the nearest path point x sin(heading difference)| per mode."""
    s_nearest = path.project(ego_xy)  # (M, T) arc length of the nearest point on the path polyline
    dist = np.linalg.norm(ego_xy - path.position(s_nearest), axis=-1)
    psi_ref = path.heading(s_nearest)
    err = np.abs(dist * np.sin(psi_ref - ego_heading))
    return (err * discount ** np.arange(err.shape[1])).sum(axis=1)


def collision(ego_xy: np.ndarray, ego_heading: np.ndarray, others_xy: np.ndarray, others_heading: np.ndarray,
              discount: float, margin_m: float) -> np.ndarray:
    """Discounted count of steps at which any other agent's circles touch the ego's, per mode."""
    if others_xy.shape[1] == 0:
        return np.zeros(ego_xy.shape[0])
    hit = footprints_collide(ego_xy[:, None], ego_heading[:, None], others_xy, others_heading,
                             margin_m).any(axis=1)  # (M, K, T) -> (M, T)
    return (hit * discount ** np.arange(hit.shape[1])).sum(axis=1)


def _discounted_hits(ego_xy: np.ndarray, ego_heading: np.ndarray, others_xy: np.ndarray, others_heading: np.ndarray,
                     discount: float, margin_m: float) -> np.ndarray:
    """Discounted count of steps at which candidate c (``ego_xy`` (C, T, 2)) touches any agent of group g
    (``others_xy`` (G, K, T, 2): a mode's K others, or one hypothesis with K = 1): (C, G)."""
    hit = group_hits(ego_xy, ego_heading, others_xy, others_heading, margin_m)  # (C, G, T): any of the K
    return (hit * discount ** np.arange(hit.shape[-1])).sum(axis=-1)


def expected_collision(ego_xy: np.ndarray, ego_heading: np.ndarray, others_xy: np.ndarray,
                       others_heading: np.ndarray, probabilities: np.ndarray, discount: float, margin_m: float
                       ) -> np.ndarray:
    """J_col of mode i's ego trajectory against the others' trajectories of EVERY mode j, weighted by
    p_j (M,): the ego can choose its own behaviour, not the other drivers' intentions."""
    if others_xy.shape[1] == 0:
        return np.zeros(ego_xy.shape[0])
    per_pair = _discounted_hits(ego_xy, ego_heading, others_xy, others_heading, discount, margin_m)
    return per_pair @ (probabilities / probabilities.sum())


def collision_term(ego_xy: np.ndarray, ego_heading: np.ndarray, others_xy: np.ndarray, probabilities: np.ndarray,
                   weights: CostWeights, others_heading_now: np.ndarray, collision_against: str = "all",
                   candidate_mode: np.ndarray | None = None, hypotheses_xy: np.ndarray | None = None,
                   hypotheses_weight: np.ndarray | None = None, cv_weight: float = 0.0) -> np.ndarray:
    """J_col (C,) of candidates ``ego_xy`` (C, T, 2) with headings ``ego_heading`` (C, T); the arguments
    as in :func:`mode_costs`, which adds the other terms."""
    if candidate_mode is None:
        candidate_mode = np.arange(ego_xy.shape[0])
    oth_h = headings_from_positions(others_xy, np.broadcast_to(others_heading_now, others_xy.shape[:2]))
    if collision_against == "all":
        col = expected_collision(ego_xy, ego_heading, others_xy, oth_h, probabilities, weights.discount,
                                 weights.collision_margin_m)
    else:
        col = collision(ego_xy, ego_heading, others_xy[candidate_mode], oth_h[candidate_mode], weights.discount,
                        weights.collision_margin_m)
    if hypotheses_xy is not None and len(hypotheses_xy) and cv_weight > 0.0:
        hyp_h = headings_from_positions(hypotheses_xy, np.zeros(len(hypotheses_xy)))  # (H, T)
        per_hyp = _discounted_hits(ego_xy, ego_heading, hypotheses_xy[:, None], hyp_h[:, None], weights.discount,
                                   weights.collision_margin_m)  # (C, H)
        col = (1.0 - cv_weight) * col + cv_weight * (per_hyp @ np.asarray(hypotheses_weight, dtype=float))
    return col


def mode_costs(ego_xy: np.ndarray, others_xy: np.ndarray, probabilities: np.ndarray, path: Movement, dt: float,
               weights: CostWeights, ego_heading_now: float, others_heading_now: np.ndarray,
               collision_against: str = "all", candidate_mode: np.ndarray | None = None,
               hypotheses_xy: np.ndarray | None = None, hypotheses_weight: np.ndarray | None = None,
               cv_weight: float = 0.0) -> dict[str, np.ndarray]:
    """Every term (unweighted) and the weighted total of C candidate ego trajectories ``ego_xy`` (C, T, 2),
    each (C,), given M predicted modes (``others_xy`` (M, K, T, 2), ``probabilities`` (M,)).

    ``candidate_mode`` (C,): the mode each candidate follows, whose probability gives its J_p (default:
    candidate i is mode i's ego trajectory, C = M). ``collision_against``: "mode" (the paper: a
    candidate against the others of its own mode) or "all" (the expectation over every mode's others,
    see :func:`expected_collision`). ``hypotheses_xy`` (H, T, 2): single other agents' trajectories
    outside the modes (e.g. a driver who ignores the ego), each weighted by ``hypotheses_weight`` (H,);
    their weighted collision count gets weight ``cv_weight`` in J_col, the modes' 1 - that.
    """
    if candidate_mode is None:
        candidate_mode = np.arange(ego_xy.shape[0])
    ego_h = headings_from_positions(ego_xy, np.full(ego_xy.shape[0], ego_heading_now))
    col = collision_term(ego_xy, ego_h, others_xy, probabilities, weights, others_heading_now, collision_against,
                         candidate_mode, hypotheses_xy, hypotheses_weight, cv_weight)
    terms = {
        "smooth": smoothness(ego_xy, dt, weights.discount),
        "reference": cross_track(ego_xy, ego_h, path, weights.discount),
        "collision": col,
        "probability": 1.0 / np.maximum(probabilities[candidate_mode], 1e-6),
    }
    terms["total"] = (weights.smooth * terms["smooth"] + weights.reference * terms["reference"]
                      + weights.collision * terms["collision"] + weights.probability * terms["probability"])
    return terms
