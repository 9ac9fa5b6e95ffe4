"""How much an agent's past predicts its next seconds beyond its last state (``mtp-sumo dataset info``).

Before training anything, a user can see whether a dataset can separate MTP (a recurrence over the
whole 15-step history) from MTP-fc (the last graph only). Two ridge regressors are fitted on the
training episodes and scored on the held-out test episodes (the 9:1 split by episode of
:mod:`mtp_sumo.data.windows`). Both predict an agent's 25 future positions, relative to its last
observed position and rotated into its heading there, from:

* **last state**: what MTP-fc's last graph holds of the agent, in the same frame: its last
  displacement (speed along and across its heading, m per step), its position relative to the
  centre (m), and the one-hot origin and destination arms; plus the last states of the other agents
  (relative position and displacement in this agent's frame), so interaction is in both;
* **history**: all of that plus the agent's own 15 past positions and the others' past positions
  (relative to the agent's last position, in its frame).

Each regressor is linear in these features and their squares (so v^2 = 2ad kinematics can show).
The figure is ``history_gain = 1 - ADE_history / ADE_last_state``: 0 means the past adds nothing
beyond the last state (a last-graph model can do as well), larger means the recurrence has
something to learn.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mtp_sumo.data.windows import N_ARMS, WindowConfig, load_splits

RIDGE = 1e-3  #: ridge penalty, relative to the mean feature variance


def _agent_frame_features(xy: np.ndarray, origins: np.ndarray, destinations: np.ndarray, past: int
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per (window, agent): last-state features, history features and the future target.

    ``xy``: (B, n, T, 2) positions. Returns (B*n, F_last), (B*n, F_hist), (B*n, 2*future).
    """
    b, n, t, _ = xy.shape
    last = xy[:, :, past - 1]  # (B, n, 2)
    disp = xy[:, :, past - 1] - xy[:, :, past - 2]  # (B, n, 2)
    heading = np.arctan2(disp[..., 1], disp[..., 0])
    slow = np.hypot(disp[..., 0], disp[..., 1]) < 1e-3
    # a standing car: take the heading over the whole history (or along +x if it never moved)
    span = xy[:, :, past - 1] - xy[:, :, 0]
    heading = np.where(slow, np.arctan2(span[..., 1], span[..., 0]), heading)
    c, s = np.cos(heading), np.sin(heading)

    def rotate(v: np.ndarray) -> np.ndarray:  # v (B, n, ..., 2) into each agent's frame
        extra = v.ndim - 3
        cc = c.reshape(b, n, *([1] * extra))
        ss = s.reshape(b, n, *([1] * extra))
        return np.stack([cc * v[..., 0] + ss * v[..., 1], -ss * v[..., 0] + cc * v[..., 1]], axis=-1)

    own_disp = rotate(disp)  # (B, n, 2)
    own_pos = last  # relative to the centre, intersection frame
    one_hot = np.concatenate([np.eye(N_ARMS)[origins], np.eye(N_ARMS)[destinations]], axis=-1)  # (B, n, 8)
    rel_last = last[:, None, :, :] - last[:, :, None, :]  # (B, n_i, n_j, 2): j relative to i
    rel_disp = disp[:, None, :, :] - 0 * disp[:, :, None, :]
    others_last = np.concatenate([rotate(rel_last), rotate(rel_disp)], axis=-1)  # (B, n, n, 4)
    mask = ~np.eye(n, dtype=bool)
    others_last = others_last[:, mask].reshape(b, n, -1) if n > 1 else np.zeros((b, n, 0))
    base = np.concatenate([own_disp, own_pos, one_hot, others_last], axis=-1)
    hist_rel = xy[:, None, :, :past] - last[:, :, None, None, :]  # (B, n_i, n_j, past, 2)
    hist = rotate(hist_rel.reshape(b, n, n * past, 2)).reshape(b, n, -1)
    future = rotate(xy[:, :, past:] - last[:, :, None, :]).reshape(b, n, -1)
    flat = lambda a: a.reshape(b * n, -1)  # noqa: E731
    return flat(base), flat(np.concatenate([base, hist], axis=-1)), flat(future)


def _design(features: np.ndarray) -> np.ndarray:
    return np.concatenate([features, features ** 2, np.ones((len(features), 1))], axis=1)


def _fit(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    mean, std = x.mean(axis=0), x.std(axis=0) + 1e-9
    a = _design((x - mean) / std)
    gram = a.T @ a
    gram[np.diag_indices_from(gram)] += RIDGE * np.trace(gram) / len(gram)
    return np.linalg.solve(gram, a.T @ y), mean, std


def _ade(model, x: np.ndarray, y: np.ndarray) -> float:
    w, mean, std = model
    pred = _design((x - mean) / std) @ w
    err = np.hypot(*(pred - y).reshape(len(y), -1, 2).transpose(2, 0, 1))
    return float(err.mean())


def _sample(windows, count: int, rng: np.random.Generator, past: int):
    idx = np.sort(rng.choice(len(windows), size=min(count, len(windows)), replace=False))
    batch = windows.batch(idx)
    return _agent_frame_features(batch.xy.astype(np.float64), batch.origins, batch.destinations, past)


def history_gain(root: Path | str, train_windows: int = 20000, test_windows: int = 5000, seed: int = 0,
                 cfg: WindowConfig = WindowConfig()) -> dict:
    """Fit both regressors on training windows and score them on test windows (see the module doc).

    Returns ``{"ade_last_state_m", "ade_history_m", "history_gain", "train_windows", "test_windows"}``,
    or ``{"error": ...}`` if the dataset has too few windows.
    """
    _, splits = load_splits(root, cfg)
    train, test = splits["train"], splits["test"]
    if len(train) < 50 or len(test) < 10:
        return {"error": f"too few windows ({len(train)} train, {len(test)} test) for the history figure"}
    rng = np.random.default_rng(seed)
    x_last, x_hist, y = _sample(train, train_windows, rng, cfg.past)
    t_last, t_hist, t_y = _sample(test, test_windows, rng, cfg.past)
    ade_last = _ade(_fit(x_last, y), t_last, t_y)
    ade_hist = _ade(_fit(x_hist, y), t_hist, t_y)
    return {"ade_last_state_m": round(ade_last, 4), "ade_history_m": round(ade_hist, 4),
            "history_gain": round(1.0 - ade_hist / max(ade_last, 1e-9), 4),
            "train_windows": int(min(train_windows, len(train))), "test_windows": int(min(test_windows, len(test)))}
