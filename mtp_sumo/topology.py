"""Topological modes of intersection crossing (MTP, CoRL 2020, Sec. "A Topological
Formalism of Modes for Navigation at Intersections").

Frame and units
---------------
Positions are in metres in a global, right-handed frame (x right/east, y up/north),
as SUMO reports them. Trajectories are sampled at a fixed rate (10 Hz in this
project, but nothing here depends on the rate).

Winding number and sign convention
----------------------------------
For agents i, j the *winding vector* is ``x_ij^t = x_i^t - x_j^t``. Its per-step
rotation ``dtheta^t`` is the exact signed angle from ``x_ij^t`` to ``x_ij^{t+1}``
(equivalently the difference of ``atan2`` angles wrapped into ``[-pi, pi)``), which is
counterclockwise-positive in this frame. The paper states that a right-side passing
is a *clockwise* rotation of ``x_ij`` and has a *positive* winding number, so we use

    lambda_ij = - sum_t dtheta_ij^t / (2 pi)

i.e. clockwise = positive, counterclockwise = negative. Example: agent 1 drives north
at x = -1, agent 2 south at x = +1 (each keeps the other on its right). ``x_12``
turns from south through west to north, clockwise, so ``lambda_12 -> +1/2``.

Because ``x_ji = -x_ij`` differs by a constant rotation of pi, both vectors turn by
the same angle at every step: ``lambda_ij == lambda_ji`` (symmetric, not antisymmetric).

We use the exact wrapped angle, not the first-order approximation
``dtheta ~ cross(x^t, x^{t+1}) / |x^t|^2`` of the released code, which under-counts
fast rotations. A rotation of pi or more within one step cannot be resolved (aliasing).
If the winding vector is zero at either end of a step the increment is taken as 0.

Modes
-----
A mode is ``m = (S, D, W)``: origin arms, destination arms (arms indexed 0..3) and the
winding signs ``w_ij = sgn(lambda_ij)`` for the unordered pairs ``i < j`` in
``unordered_pairs(n)`` order. Sign ties (``|lambda| <= eps``) map to -1, see
``winding_sign``.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from typing import Sequence

import numpy as np

N_ARMS = 4
TWO_PI = 2.0 * np.pi


def winding_angle_increments(xi: np.ndarray, xj: np.ndarray) -> np.ndarray:
    """Per-step rotation of the winding vector ``x_ij = x_i - x_j``.

    Args:
        xi, xj: positions in metres, shape ``(..., T, 2)`` (broadcastable).
    Returns:
        ``(..., T-1)`` increments in radians, counterclockwise-positive, in ``[-pi, pi)``.
    """
    x = np.asarray(xi, dtype=float) - np.asarray(xj, dtype=float)
    a, b = x[..., :-1, :], x[..., 1:, :]
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = np.sum(a * b, axis=-1)
    d = np.arctan2(cross, dot)  # exact signed angle a -> b, in [-pi, pi]
    return np.where(d >= np.pi, d - TWO_PI, d)


def winding_number(xi: np.ndarray, xj: np.ndarray) -> float | np.ndarray:
    """Winding number ``lambda_ij = -sum(dtheta) / 2pi`` (clockwise positive, in turns).

    Args:
        xi, xj: positions in metres, shape ``(..., T, 2)``.
    Returns:
        A float for ``(T, 2)`` inputs, else an array of shape ``(...)``.
    """
    lam = -np.sum(winding_angle_increments(xi, xj), axis=-1) / TWO_PI
    return float(lam) if np.ndim(lam) == 0 else lam


def winding_sign(lam: float | np.ndarray, eps: float = 1e-9) -> int | np.ndarray:
    """Sign ``w = sgn(lambda)`` in {+1, -1}: +1 iff ``lambda > eps``, else -1.

    Ties (``|lambda| <= eps``, e.g. agents that never move relative to each other)
    deterministically map to -1. Vectorised over arrays (returns an int array).
    """
    w = np.where(np.asarray(lam) > eps, 1, -1)
    return int(w) if w.ndim == 0 else w


def winding_class(lam: float | np.ndarray, eps: float = 1e-9) -> int | np.ndarray:
    """Class index for a 2-class one-hot: 1 if ``winding_sign(lam) == +1`` else 0."""
    c = (np.asarray(winding_sign(lam, eps)) > 0).astype(int)
    return int(c) if c.ndim == 0 else c


def ordered_pairs(n: int) -> list[tuple[int, int]]:
    """All ordered pairs ``(i, j)``, ``i != j``, row-major: the ``n(n-1)`` graph edges."""
    return [(i, j) for i in range(n) for j in range(n) if i != j]


def unordered_pairs(n: int) -> list[tuple[int, int]]:
    """All pairs ``(i, j)`` with ``i < j``, row-major: ``n(n-1)/2`` pairs."""
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def pairwise_winding_numbers(traj: np.ndarray) -> np.ndarray:
    """Winding numbers of all agent pairs.

    Args:
        traj: positions in metres, shape ``(N, T, 2)``.
    Returns:
        ``(N, N)`` symmetric matrix, ``lam[i, j] = lambda_ij = lambda_ji``, zero diagonal.
        Computed for ``i < j`` and mirrored, so symmetry holds exactly.
    """
    traj = np.asarray(traj, dtype=float)
    n = traj.shape[0]
    lam = np.zeros((n, n))
    if n < 2:
        return lam
    iu, ju = np.triu_indices(n, k=1)
    lam[iu, ju] = winding_number(traj[iu], traj[ju])
    return lam + lam.T


@dataclass(frozen=True)
class Mode:
    """A mode ``m = (S, D, W)`` of an n-agent intersection crossing.

    Attributes:
        origins: origin arm per agent, length n, values in 0..3.
        destinations: destination arm per agent, length n, values in 0..3.
        windings: sign (+1/-1) per unordered pair ``i < j``, in ``unordered_pairs(n)``
            order, length ``n(n-1)/2``.
    """

    origins: tuple[int, ...]
    destinations: tuple[int, ...]
    windings: tuple[int, ...]

    def __post_init__(self) -> None:
        n = len(self.origins)
        if len(self.destinations) != n or len(self.windings) != n * (n - 1) // 2:
            raise ValueError(f"inconsistent mode sizes: {self}")
        if any(w not in (1, -1) for w in self.windings):
            raise ValueError(f"windings must be +1/-1: {self.windings}")

    def edge_classes(self) -> np.ndarray:
        """Winding class (0/1) per ordered edge in ``ordered_pairs(n)`` order, ``(n(n-1),)``."""
        n = len(self.origins)
        idx = {p: k for k, p in enumerate(unordered_pairs(n))}
        return np.array(
            [int(self.windings[idx[(min(i, j), max(i, j))]] > 0) for i, j in ordered_pairs(n)],
            dtype=int,
        )


def episode_mode(
    traj: np.ndarray, origins: Sequence[int], destinations: Sequence[int], eps: float = 1e-9,
    lam: np.ndarray | None = None,
) -> Mode:
    """Mode of a whole episode. ``traj``: ``(N, T, 2)`` metres; origins/destinations: N arms; ``lam``:
    ``pairwise_winding_numbers(traj)`` where the caller has it already."""
    lam = pairwise_winding_numbers(traj) if lam is None else lam
    n = lam.shape[0]
    if len(origins) != n or len(destinations) != n:
        raise ValueError("origins/destinations must have one entry per agent")
    w = tuple(winding_sign(float(lam[i, j]), eps) for i, j in unordered_pairs(n))
    return Mode(tuple(int(o) for o in origins), tuple(int(d) for d in destinations), w)


def enumerate_modes(
    origins: Sequence[int],
    destination_choices: Sequence[Sequence[int]] | None = None,
    n_arms: int = N_ARMS,
) -> list[Mode]:
    """All modes for fixed origins: product of destinations x ``2^(n(n-1)/2)`` windings.

    Args:
        origins: origin arm per agent.
        destination_choices: allowed destination arms per agent; default every arm
            except the agent's origin (3 choices for 4 arms).
    Returns:
        ``prod_i |D_i| * 2^(n(n-1)/2)`` modes, destinations varying slowest, windings
        ordered with +1 before -1. With the default: n=2 -> 9*2 = 18, n=3 -> 27*8 = 216,
        n=4 -> 81*64 = 5184.
    """
    origins = tuple(int(o) for o in origins)
    if destination_choices is None:
        destination_choices = [[a for a in range(n_arms) if a != o] for o in origins]
    if len(destination_choices) != len(origins):
        raise ValueError("one destination list per agent required")
    n_pairs = len(origins) * (len(origins) - 1) // 2
    return [
        Mode(origins, tuple(int(d) for d in dests), w)
        for dests in itertools.product(*destination_choices)
        for w in itertools.product((1, -1), repeat=n_pairs)
    ]


@functools.lru_cache(maxsize=8192)  # MTPnav names every predicted mode at every call; the modes recur
def mode_to_key(mode: Mode) -> str:
    """Compact string key, e.g. ``"S=0,1,2;D=1,2,3;W=+-+"`` (Parquet-friendly)."""
    s = ",".join(map(str, mode.origins))
    d = ",".join(map(str, mode.destinations))
    w = "".join("+" if x > 0 else "-" for x in mode.windings)
    return f"S={s};D={d};W={w}"


def mode_from_key(key: str) -> Mode:
    """Inverse of ``mode_to_key``."""
    fields = dict(part.split("=", 1) for part in key.split(";"))

    def ints(text: str) -> tuple[int, ...]:
        return tuple(int(v) for v in text.split(",")) if text else ()

    w = tuple({"+": 1, "-": -1}[c] for c in fields["W"])
    return Mode(ints(fields["S"]), ints(fields["D"]), w)
