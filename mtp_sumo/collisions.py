"""The project's own geometric collision check: oriented boxes (separating axes).

SUMO misses collisions off the lanes and for vehicles moved by moveToXY, so every
step every pair of vehicles is checked here too. Boxes are the vehicles' exact
footprints (``CAR_LENGTH_M`` x ``CAR_WIDTH_M``); pairs whose centres are farther
apart than the footprints' diagonals are skipped without the full test.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from mtp_sumo.state import CAR_LENGTH_M, CAR_WIDTH_M, VehicleState

_REACH_M = math.hypot(CAR_LENGTH_M, CAR_WIDTH_M)  # two half-diagonals


def box_corners(x: float, y: float, heading: float, length: float = CAR_LENGTH_M,
                width: float = CAR_WIDTH_M) -> np.ndarray:
    """(4, 2) corners of a box centred at (x, y) with the given heading (rad)."""
    c, s = math.cos(heading), math.sin(heading)
    hl, hw = 0.5 * length, 0.5 * width
    local = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([x, y])


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test for two convex quadrilaterals given as (4, 2) corners."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        pa, pb = a @ normals.T, b @ normals.T
        if np.any(pa.max(axis=0) < pb.min(axis=0)) or np.any(pb.max(axis=0) < pa.min(axis=0)):
            return False
    return True


def _boxes_overlap_scalar(a: VehicleState, b: VehicleState) -> bool:
    """Separating-axis test of two car footprints in plain floats (the hot-loop twin of boxes_overlap)."""
    hl, hw = 0.5 * CAR_LENGTH_M, 0.5 * CAR_WIDTH_M
    ca, sa = math.cos(a.heading_rad), math.sin(a.heading_rad)
    cb, sb = math.cos(b.heading_rad), math.sin(b.heading_rad)
    dx, dy = b.x_m - a.x_m, b.y_m - a.y_m
    # the four candidate axes: each box's length and width directions
    for ux, uy in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = hl * abs(ux * ca + uy * sa) + hw * abs(-ux * sa + uy * ca)
        rb = hl * abs(ux * cb + uy * sb) + hw * abs(-ux * sb + uy * cb)
        if abs(dx * ux + dy * uy) > ra + rb:
            return False
    return True


def colliding_pairs(states: dict[str, VehicleState]) -> list[tuple[str, str]]:
    """Pairs (sorted ids) of vehicles whose footprints overlap now."""
    out = []
    for a, b in itertools.combinations(states.values(), 2):
        if abs(a.x_m - b.x_m) > _REACH_M or abs(a.y_m - b.y_m) > _REACH_M:
            continue
        if _boxes_overlap_scalar(a, b):
            out.append(tuple(sorted((a.vehicle_id, b.vehicle_id))))
    return out
