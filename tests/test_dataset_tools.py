"""`mtp-sumo dataset info`, `plot episode`, `plot dataset` on a small real dataset."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from mtp_sumo.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "three"
    assert main(["generate", str(ROOT / "scenarios/datasets/three_agent.yaml"), "--out", str(out), "--limit", "40",
                 "--workers", "1", "--quiet"]) == 0
    return out


def test_dataset_info_counts_and_modes(small_dataset, capsys):
    """The JSON info agrees with the manifest; mode shares sum to at most 1; speeds are physical."""
    assert main(["dataset", "info", str(small_dataset), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    manifest = json.loads((small_dataset / "manifest.json").read_text())
    assert info["episodes"] == manifest["episodes"] > 0
    assert info["n_agents"] == 3
    assert info["episodes"] + info["pruned_collisions"] + info["failed"] == 40
    assert 0 < sum(m["share"] for m in info["top_modes"]) <= 1.0 + 1e-9
    assert 0 <= info["speed_mps"]["min"] and info["speed_mps"]["max"] < 13.0
    assert len(info["positive_winding_share_per_pair"]) == 3
    assert info["drivers"]["regime"] == "decentralized"
    assert set(info["history"]) >= {"ade_last_state_m", "ade_history_m", "history_gain"} or "error" in info["history"]
    assert main(["dataset", "info", str(small_dataset)]) == 0
    out = capsys.readouterr().out
    assert "distinct modes" in out and "history" in out
    assert main(["dataset", "info", str(small_dataset), "--json", "--no-history"]) == 0
    assert json.loads(capsys.readouterr().out)["history"] is None


def _synthetic_windows(n_windows: int, oscillating: bool, seed: int):
    """Two agents on straight crossing paths; speeds constant per window, or 5 + 2 sin(2 pi k / 20 + phase)
    (at a given speed the last state cannot tell speeding up from slowing down)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    k = np.arange(40)
    if oscillating:
        phase = rng.uniform(0, 2 * np.pi, (n_windows, 2, 1))
        v = 5 + 2 * np.sin(2 * np.pi * k / 20 + phase)
    else:
        v = np.repeat(rng.uniform(3, 7, (n_windows, 2, 1)), 40, axis=2)
    s = rng.uniform(-40, -20, (n_windows, 2, 1)) + np.cumsum(0.1 * v, axis=2)
    xy = np.zeros((n_windows, 2, 40, 2))
    xy[:, 0, :, 0], xy[:, 1, :, 1] = s[:, 0], s[:, 1]
    return xy, np.array([[3, 0]] * n_windows), np.array([[1, 2]] * n_windows)


def test_history_figure_sees_what_only_the_history_holds():
    """The history figure is near 0 where the last state holds everything (constant speeds) and large
    where only the past tells (oscillating speeds with a random phase)."""
    from mtp_sumo.data.history import _ade, _agent_frame_features, _fit

    def ades(oscillating: bool) -> tuple[float, float]:
        last, hist, y = _agent_frame_features(*_synthetic_windows(4000, oscillating, 0), past=15)
        t_last, t_hist, t_y = _agent_frame_features(*_synthetic_windows(1000, oscillating, 1), past=15)
        return _ade(_fit(last, y), t_last, t_y), _ade(_fit(hist, y), t_hist, t_y)

    last, hist = ades(True)
    assert 1 - hist / last > 0.5
    last, hist = ades(False)
    assert last < 0.01 and hist < 0.01  # the last state already holds it all: nothing for the past to add


def test_plot_episode_and_dataset(small_dataset, tmp_path, capsys):
    """Both figures are written; an unknown episode id is one error line, exit 2."""
    from mtp_sumo.data.store import open_dataset

    episode = int(open_dataset(small_dataset).episodes_table()["episode_id"].iloc[0])
    assert main(["plot", "episode", str(small_dataset), "--episode", str(episode), "--out",
                 str(tmp_path / "e.png")]) == 0
    assert (tmp_path / "e.png").stat().st_size > 20_000
    assert main(["plot", "dataset", str(small_dataset), "--out", str(tmp_path / "d.png")]) == 0
    assert (tmp_path / "d.png").stat().st_size > 20_000
    assert main(["plot", "episode", str(small_dataset), "--episode", "-5", "--out", str(tmp_path / "x.png")]) == 2
    assert capsys.readouterr().err.strip().startswith("mtp-sumo: error: episode -5")
