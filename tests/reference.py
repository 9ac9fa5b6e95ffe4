"""Reference definitions in plain numpy that the package's compiled loops are tested against (the same
arrays out, bit for bit where the tests say so). They live here, beside the tests, and nowhere in the
package: the compiled loops are the implementation."""

from __future__ import annotations

import numpy as np


def headings_from_positions(xy: np.ndarray, initial_heading: np.ndarray | float, min_step_m: float = 0.05
                            ) -> np.ndarray:
    """``mtp_sumo.plan.costs.headings_from_positions`` in numpy array operations."""
    d = np.diff(xy, axis=-2)
    h = np.arctan2(d[..., 1], d[..., 0])
    moving = np.hypot(d[..., 0], d[..., 1]) >= min_step_m
    init = np.broadcast_to(np.asarray(initial_heading, dtype=float), h.shape[:-1])
    h = np.concatenate([init[..., None], h], axis=-1)
    valid = np.concatenate([np.ones(h.shape[:-1] + (1,), bool), moving], axis=-1)
    idx = np.where(valid, np.arange(h.shape[-1]), 0)
    idx = np.maximum.accumulate(idx, axis=-1)  # index of the last valid heading
    return np.take_along_axis(h, idx, axis=-1)


def position(path, s: np.ndarray | float) -> np.ndarray:
    """``Movement.position`` in numpy (``np.interp`` per coordinate)."""
    s = np.asarray(s, dtype=float)
    return np.stack([np.interp(s, path.s, path.xy[:, 0]), np.interp(s, path.s, path.xy[:, 1])], axis=-1)


def heading(path, s: np.ndarray | float) -> np.ndarray:
    """``Movement.heading`` in numpy."""
    s = np.asarray(s, dtype=float)
    seg = np.clip(np.searchsorted(path.s, s, side="right") - 1, 0, len(path.s) - 2)
    d = path.xy[seg + 1] - path.xy[seg]
    return np.arctan2(d[..., 1], d[..., 0])


def project(path, xy: np.ndarray) -> np.ndarray:
    """``Movement.project`` in numpy array operations."""
    xy = np.asarray(xy, dtype=float)
    a, d, seg_len2, seg_len = path._segments
    rel = xy[..., None, :] - a  # (..., S, 2)
    u = np.clip((rel * d).sum(axis=-1) / seg_len2, 0.0, 1.0)  # (..., S)
    nearest = a + u[..., None] * d
    dist2 = ((xy[..., None, :] - nearest) ** 2).sum(axis=-1)
    k = dist2.argmin(axis=-1)
    u_k = np.take_along_axis(u, k[..., None], axis=-1)[..., 0]
    return path.s[k] + u_k * seg_len[k]


def distinct_classes(edge_classes: np.ndarray, destinations: np.ndarray, origins: np.ndarray,
                     ego_destination: np.ndarray, reverse: np.ndarray, ego_index: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``mtp_sumo.predict.distinct_classes`` (its arguments, returns and order) written as numpy array
    operations, to check the compiled loop against."""
    ec, dn = np.asarray(edge_classes, np.int64), np.asarray(destinations, np.int64)
    b, _, e = ec.shape
    n = dn.shape[2]
    origins = np.asarray(origins, np.int64)
    ego = np.asarray(ego_destination, np.int64)[:, None]
    valid = (ec == ec[..., reverse]).all(-1) & (dn != origins[:, None]).all(-1)
    valid &= (ego < 0) | (dn[..., ego_index] == ego)
    kept = valid.sum(1)
    w_edge = 2 ** np.arange(e, dtype=np.int64)
    w_node = 4 ** np.arange(n, dtype=np.int64) * (2 ** e)
    code = ec @ w_edge + dn @ w_node  # (B, S)
    base = 2 ** (e + 2 * n)
    key = (np.arange(b, dtype=np.int64)[:, None] * base + code)[valid]
    uniq, counts = np.unique(key, return_counts=True)
    window = uniq // base
    code = uniq % base
    prob = counts.astype(np.float64) / kept[window].astype(np.float64)
    order = np.lexsort((-prob, window))
    window, code, prob = window[order], code[order], prob[order]
    return window, (code[:, None] // w_edge) % 2, (code[:, None] // w_node) % 4, prob, kept


def non_yielding(planner, obs, history: np.ndarray, origins, pred) -> tuple[np.ndarray, np.ndarray]:
    """``MTPnav._non_yielding`` in numpy and Python."""
    steps = pred.trajectories.shape[2]
    t_s = obs.step_s * np.arange(1, steps + 1)
    xys, weights = [], []
    from mtp_sumo.plan.mtpnav import STANDING_MPS, STANDING_START_S, braking

    brakes = braking(history, obs.step_s)
    for k in range(1, len(origins)):
        pos, speed = history[k, -1, :2], max(float(history[k, -1, 3]), 0.0)
        accel = 0.0 if planner.yield_cues and brakes[k] else planner.non_yielding_accel
        delay = STANDING_START_S if planner.yield_cues and speed < STANDING_MPS else 0.0
        p_dest: dict[int, float] = {}
        for mode, p in zip(pred.modes or (), pred.probabilities):
            p_dest[mode.destinations[k]] = p_dest.get(mode.destinations[k], 0.0) + float(p)
        # the same speed profile on every path the agent may be on
        v = np.minimum(speed + accel * np.maximum(t_s - delay, 0.0), max(speed, planner.non_yielding_max_speed))
        ahead_m = np.cumsum(v) * obs.step_s
        for (o, d), path in obs.intersection.movements.items():
            if o != origins[k]:
                continue
            s_now = float(path.project(pos))
            if np.linalg.norm(path.position(s_now) - pos) > 1.5:  # not on this path (any more)
                continue
            xys.append(path.position(s_now + ahead_m))
            weights.append(p_dest.get(d, 0.0) if p_dest else 1.0)
    if not xys:
        return np.zeros((0, steps, 2)), np.zeros(0)
    return np.stack(xys), np.asarray(weights)
