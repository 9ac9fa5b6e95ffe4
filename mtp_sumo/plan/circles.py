"""The paper's three-circle car footprint, shared by MPC and MTPnav's J_col: vectorised in numpy
(:func:`circle_collisions`, :func:`footprints_collide`: the definitions) and as one compiled loop over
candidates and groups of cars (:func:`group_hits`, what both planners call; tested to give the same
booleans)."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mtp_sumo.state import CAR_LENGTH_M, CAR_WIDTH_M

#: circle centres at -L/3, 0, +L/3 along the heading; radius covers the box's thirds
CIRCLE_OFFSETS_M = np.array([-CAR_LENGTH_M / 3.0, 0.0, CAR_LENGTH_M / 3.0])
CIRCLE_RADIUS_M = math.hypot(CAR_LENGTH_M / 6.0, CAR_WIDTH_M / 2.0)


def circle_centres(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """xy (..., 2), heading (...) -> (..., 3, 2) circle centres."""
    direction = np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # (..., 2)
    return xy[..., None, :] + CIRCLE_OFFSETS_M[:, None] * direction[..., None, :]


def circle_collisions(a: np.ndarray, b: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """a (..., 3, 2), b (..., 3, 2) broadcastable -> (...) True where any circle pair overlaps.

    Loops over the 9 circle pairs instead of broadcasting a (..., 3, 3, 2) temporary: the
    big temporaries cost more than the arithmetic (and evict SUMO's data from the cache).
    """
    limit2 = (2.0 * CIRCLE_RADIUS_M + margin_m) ** 2
    hit = None
    for i in range(3):
        ax, ay = a[..., i, 0], a[..., i, 1]
        for j in range(3):
            dx = ax - b[..., j, 0]
            dy = ay - b[..., j, 1]
            h = dx * dx + dy * dy < limit2
            hit = h if hit is None else (hit | h)
    return hit


#: two cars can touch only if their centres are within this much more than their circles' reach:
#: each circle centre is at most L/3 from its car's centre (the 1e-6 m keeps rounding on the safe side)
_CENTRE_REACH_M = 2.0 * CAR_LENGTH_M / 3.0 + 1e-6


def footprints_collide(xy_a: np.ndarray, heading_a: np.ndarray, xy_b: np.ndarray, heading_b: np.ndarray,
                       margin_m: float = 0.0) -> np.ndarray:
    """Cars a (centres ``xy_a`` (..., 2), headings (...)) against cars b, broadcast -> (...) True where any
    circle pair overlaps: ``circle_collisions(circle_centres(a), circle_centres(b), margin_m)``, with the
    nine circle pairs computed only where the cars' centres are near enough to touch (in the planners'
    scenes most are not). The booleans are those of the full computation: a pair left out is farther
    apart than any of its circles can reach."""
    shape = np.broadcast_shapes(np.shape(heading_a), np.shape(heading_b))
    dx = xy_a[..., 0] - xy_b[..., 0]
    dy = xy_a[..., 1] - xy_b[..., 1]
    reach = 2.0 * CIRCLE_RADIUS_M + margin_m + _CENTRE_REACH_M
    near = np.broadcast_to(dx * dx + dy * dy < reach * reach, shape)
    out = np.zeros(shape, bool)
    if not near.any():
        return out
    idx = np.nonzero(near)
    ca = circle_centres(np.broadcast_to(xy_a, shape + (2,))[idx], np.broadcast_to(heading_a, shape)[idx])
    cb = circle_centres(np.broadcast_to(xy_b, shape + (2,))[idx], np.broadcast_to(heading_b, shape)[idx])
    out[idx] = circle_collisions(ca, cb, margin_m)
    return out


def group_hits(ego_xy: np.ndarray, ego_heading: np.ndarray, others_xy: np.ndarray, others_heading: np.ndarray,
               margin_m: float = 0.0) -> np.ndarray:
    """Candidates' ego cars (``ego_xy`` (C, T, 2), headings (C, T)) against groups of other cars (``others_xy``
    (G, K, T, 2), headings (G, K, T)): (C, G, T) True where the ego touches any car of the group at that
    step. The booleans of ``footprints_collide(ego[:, None, None], ..., others[None], ...).any(axis=2)``, as
    one compiled loop (the same operations in the same order; the trigonometry only for cars near enough)."""
    reach = 2.0 * CIRCLE_RADIUS_M + margin_m + _CENTRE_REACH_M
    limit2 = (2.0 * CIRCLE_RADIUS_M + margin_m) ** 2
    return _group_hits(np.ascontiguousarray(ego_xy, dtype=float), np.ascontiguousarray(ego_heading, dtype=float),
                       np.ascontiguousarray(others_xy, dtype=float), np.ascontiguousarray(others_heading, dtype=float),
                       reach * reach, limit2, CIRCLE_OFFSETS_M)


@njit(cache=True)
def _group_hits(ego_xy, ego_h, others_xy, others_h, reach2, limit2, offsets):
    """:func:`group_hits` on contiguous float arrays; ``reach2`` the squared centre distance beyond which two
    cars cannot touch, ``limit2`` the squared circle distance under which they do."""
    n_c, steps = ego_h.shape
    n_g, n_k = others_h.shape[0], others_h.shape[1]
    out = np.zeros((n_c, n_g, steps), np.bool_)
    for c in range(n_c):
        for t in range(steps):
            ex, ey = ego_xy[c, t, 0], ego_xy[c, t, 1]
            for g in range(n_g):
                for k in range(n_k):
                    ox, oy = others_xy[g, k, t, 0], others_xy[g, k, t, 1]
                    dx, dy = ex - ox, ey - oy
                    if not dx * dx + dy * dy < reach2:
                        continue
                    if _cars_touch(ex, ey, ego_h[c, t], ox, oy, others_h[g, k, t], limit2, offsets):
                        out[c, g, t] = True
                        break
    return out


@njit(cache=True)
def _cars_touch(ax, ay, ah, bx, by, bh, limit2, offsets):
    """Any of the nine circle pairs of two cars closer than ``sqrt(limit2)`` (as :func:`circle_collisions`)."""
    ca, sa, cb, sb = math.cos(ah), math.sin(ah), math.cos(bh), math.sin(bh)
    for i in range(3):
        px, py = ax + offsets[i] * ca, ay + offsets[i] * sa
        for j in range(3):
            dx = px - (bx + offsets[j] * cb)
            dy = py - (by + offsets[j] * sb)
            if dx * dx + dy * dy < limit2:
                return True
    return False
