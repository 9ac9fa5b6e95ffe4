"""Tests for mtp_sumo.topology with literal trajectories and analytically known answers.

Frame: x east, y north (right-handed). Convention under test: a clockwise rotation of
x_ij = x_i - x_j (right-side passing, each agent keeps the other on its right) gives
lambda > 0; counterclockwise gives lambda < 0.
"""

import numpy as np
import pytest

from mtp_sumo.topology import (
    Mode,
    enumerate_modes,
    episode_mode,
    mode_from_key,
    mode_to_key,
    ordered_pairs,
    pairwise_winding_numbers,
    unordered_pairs,
    winding_angle_increments,
    winding_class,
    winding_number,
    winding_sign,
)


def line(p0, p1, T=201):
    """Straight constant-speed trajectory from p0 to p1, shape (T, 2)."""
    s = np.linspace(0.0, 1.0, T)[:, None]
    return (1 - s) * np.asarray(p0, float) + s * np.asarray(p1, float)


def circle(turns, n_steps, radius=5.0, clockwise=True):
    """Positions on a circle about the origin, n_steps+1 samples, shape (n_steps+1, 2)."""
    th = np.linspace(0.0, 2 * np.pi * turns, n_steps + 1) * (-1 if clockwise else 1)
    return radius * np.stack([np.cos(th), np.sin(th)], axis=-1)


def first_order_winding(xi, xj):
    """Released-code reference: dtheta ~ cross(x_t, x_{t+1}) / |x_t|^2, same sign convention."""
    x = xi - xj
    a, b = x[:-1], x[1:]
    cross = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return -np.sum(cross / np.sum(a * a, axis=1)) / (2 * np.pi)


def test_increments_shape_and_range():
    rng = np.random.default_rng(0)
    xi, xj = rng.normal(size=(3, 50, 2)), rng.normal(size=(3, 50, 2))
    d = winding_angle_increments(xi, xj)
    assert d.shape == (3, 49)
    assert np.all(d >= -np.pi) and np.all(d < np.pi)
    # Exactly a half turn in one step is wrapped to -pi.
    half_turn = np.array([[1.0, 0.0], [-1.0, 0.0]])
    assert winding_angle_increments(half_turn, np.zeros((2, 2)))[0] == -np.pi


@pytest.mark.parametrize("L", [10.0, 100.0, 1e4])
def test_head_on_right_and_left_side_passing(L):
    # Right-side passing: agent 1 north at x=-1, agent 2 south at x=+1. Agent 1 (facing
    # north) has agent 2 on its right (east); agent 2 (facing south) has agent 1 on its
    # right (west). x_12 = (-2, 2y), y: -L -> L, turns south -> west -> north: clockwise.
    # Its angle sweeps 2*atan(L) (offset 2 m, half-length 2L), so lambda = +atan(L)/pi.
    x1, x2 = line((-1, -L), (-1, L)), line((1, L), (1, -L))
    lam = winding_number(x1, x2)
    assert lam > 0 and winding_sign(lam) == 1 and winding_class(lam) == 1
    assert lam == pytest.approx(np.arctan(L) / np.pi, abs=1e-12)
    # Left-side passing (mirror image: agent 1 at x=+1, agent 2 at x=-1): counterclockwise.
    y1, y2 = line((1, -L), (1, L)), line((-1, L), (-1, -L))
    lam_left = winding_number(y1, y2)
    assert lam_left < 0 and winding_sign(lam_left) == -1 and winding_class(lam_left) == 0
    assert lam_left == pytest.approx(-np.arctan(L) / np.pi, abs=1e-12)


def test_head_on_magnitude_tends_to_half():
    lam = winding_number(line((-1, -1e6), (-1, 1e6)), line((1, 1e6), (1, -1e6)))
    assert lam == pytest.approx(0.5, abs=1e-6)


def test_crossing_order_of_arrival_gives_opposite_signs():
    # Agent 1 drives north along x=0, agent 2 east along y=0, same speed (20 m / 200 steps).
    # Agent 1 first (5 m ahead): x_12 goes (10,-5) [SE] -> (5,0) [E] -> (-10,15) [NW]:
    # counterclockwise, and x_12 moves on a straight segment not through 0, so the swept
    # angle is exactly the angle between the end vectors (< pi): lambda in (-0.5, 0).
    x1, x2 = line((0, -5), (0, 15)), line((-10, 0), (10, 0))
    lam1 = winding_number(x1, x2)
    expected = -(np.arctan2(15, -10) - np.arctan2(-5, 10)) / (2 * np.pi)
    assert lam1 == pytest.approx(expected, abs=1e-12)
    assert -0.5 < lam1 < 0
    # Agent 2 first (5 m ahead): x_12 goes (5,-10) [SSE] -> (0,-5) [S] -> (-5,0) [W]
    # -> (-15,10) [WNW]: clockwise, lambda in (0, 0.5); by the mirror symmetry y <-> x
    # of this set-up it is exactly -lam1.
    z1, z2 = line((0, -10), (0, 10)), line((-5, 0), (15, 0))
    lam2 = winding_number(z1, z2)
    assert 0 < lam2 < 0.5
    assert lam2 == pytest.approx(-lam1, abs=1e-12)
    assert winding_sign(lam1) == -winding_sign(lam2)


def test_non_interacting_parallel_agents():
    # Same direction, 100 m apart, slightly different speeds: x_12 = (-100, -dy), dy <= 10.
    x1, x2 = line((0, 0), (0, 100)), line((100, 0), (100, 110))
    lam = winding_number(x1, x2)
    assert abs(lam) < 0.05
    # x_12 turns from W to slightly south of W: counterclockwise by atan(10/100).
    assert lam == pytest.approx(-np.arctan2(10, 100) / (2 * np.pi), abs=1e-12)
    # Identical velocities: x_12 constant, no rotation at all; tie maps to -1.
    assert winding_number(x1, x1 + [100, 0]) == 0.0
    assert winding_sign(0.0) == -1 and winding_class(0.0) == 0


@pytest.mark.parametrize("clockwise,expected", [(True, 1.0), (False, -1.0)])
def test_full_circle(clockwise, expected):
    xi = circle(1, 64, clockwise=clockwise)
    xj = np.zeros_like(xi)
    assert winding_number(xi, xj) == pytest.approx(expected, abs=1e-12)
    # A moving reference point changes nothing as long as the relative vector is the same.
    shift = line((3, -7), (40, 12), T=len(xi))
    assert winding_number(xi + shift, xj + shift) == pytest.approx(expected, abs=1e-9)


def test_fast_rotation_exact_vs_first_order():
    zero = np.zeros((4, 2))
    # A clockwise circle in 3 steps (2.09 rad/step): exact method gives 1 turn.
    xi = circle(1, 3)
    assert winding_number(xi, zero) == pytest.approx(1.0, abs=1e-12)
    approx = first_order_winding(xi, zero)
    assert abs(approx - 1.0) > 0.1  # sin(2pi/3)*3/(2pi) = 0.41: badly under-counted
    # 2.5 rad/step clockwise over 4 steps: total 10 rad.
    th = -2.5 * np.arange(5)
    xi = 2.0 * np.stack([np.cos(th), np.sin(th)], axis=-1)
    zero5 = np.zeros((5, 2))
    assert winding_number(xi, zero5) == pytest.approx(10 / (2 * np.pi), abs=1e-12)
    assert abs(first_order_winding(xi, zero5) - 10 / (2 * np.pi)) > 0.1 * 10 / (2 * np.pi)
    # Aliasing (documented, not a bug): 3/4 turn clockwise per step reads as 1/4 turn ccw.
    th = -1.5 * np.pi * np.arange(3)
    xi = np.stack([np.cos(th), np.sin(th)], axis=-1)
    assert winding_number(xi, np.zeros((3, 2))) == pytest.approx(-0.5, abs=1e-12)


def test_symmetry_and_batching():
    rng = np.random.default_rng(1)
    traj = np.cumsum(rng.normal(size=(4, 80, 2)), axis=1)
    lam = pairwise_winding_numbers(traj)
    assert lam.shape == (4, 4)
    assert np.array_equal(lam, lam.T) and np.all(np.diag(lam) == 0)
    for i, j in ordered_pairs(4):
        assert winding_number(traj[i], traj[j]) == pytest.approx(lam[i, j], abs=1e-12)
    # Batched input (..., T, 2) matches the per-pair loop.
    iu = np.array(unordered_pairs(4))
    batched = winding_number(traj[iu[:, 0]], traj[iu[:, 1]])
    assert batched.shape == (6,)
    assert np.allclose(batched, lam[iu[:, 0], iu[:, 1]])
    assert pairwise_winding_numbers(traj[:1]).shape == (1, 1)


def test_pairs():
    assert ordered_pairs(3) == [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
    assert unordered_pairs(3) == [(0, 1), (0, 2), (1, 2)]
    assert len(ordered_pairs(4)) == 12 and len(unordered_pairs(4)) == 6


def test_episode_mode_literal():
    L = 50.0
    traj = np.stack(
        [
            line((-1, -L), (-1, L)),  # agent 0: north at x=-1
            line((1, L), (1, -L)),  # agent 1: south at x=+1 -> right-side with 0: +
            np.tile([10.0, 0.0], (201, 1)),  # agent 2: parked east of the road
        ]
    )
    # Agent 0 (facing north) keeps agent 2 (east) on its right: x_02 SW -> W -> NW, cw: +.
    # Agent 1 (facing south) keeps agent 2 (east) on its left: x_12 NW -> W -> SW, ccw: -.
    m = episode_mode(traj, origins=(2, 0, 1), destinations=(0, 2, 3))
    assert m == Mode((2, 0, 1), (0, 2, 3), (1, 1, -1))
    assert mode_to_key(m) == "S=2,0,1;D=0,2,3;W=++-"
    assert m.edge_classes().tolist() == [1, 1, 1, 0, 1, 0]  # (0,1)(0,2)(1,0)(1,2)(2,0)(2,1)
    with pytest.raises(ValueError):
        episode_mode(traj, origins=(0, 1), destinations=(1, 2, 3))


def test_enumerate_modes_counts():
    assert len(enumerate_modes((0, 1))) == 9 * 2
    modes = enumerate_modes((0, 1, 2))
    assert len(modes) == 27 * 8 == 216
    assert len(set(modes)) == 216
    assert all(d != o for m in modes for o, d in zip(m.origins, m.destinations))
    assert len(enumerate_modes((0, 1, 2, 3))) == 81 * 64
    assert len(enumerate_modes((0, 1), destination_choices=[[2], [0, 3]])) == 2 * 2
    assert enumerate_modes((0,)) == [Mode((0,), (d,), ()) for d in (1, 2, 3)]


def test_key_round_trip_and_validation():
    for m in enumerate_modes((3, 0, 1)):
        assert mode_from_key(mode_to_key(m)) == m
    assert mode_from_key("S=0;D=2;W=") == Mode((0,), (2,), ())
    with pytest.raises(ValueError):
        Mode((0, 1), (1, 2), (1, -1))
    with pytest.raises(ValueError):
        Mode((0, 1), (1, 2), (0,))
