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
    assert main(["dataset", "info", str(small_dataset)]) == 0
    assert "distinct modes" in capsys.readouterr().out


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
