"""Prediction on flow datasets: a flow store's scenes as windows (one per scene, split by episode, cached per
agent count), `evaluate-prediction` on its test scenes, `train` on a grid set and a flow set together, and the
agent-count errors.

Data generated in real SUMO once for the module: four flow episodes on the bundled cross (300 m arms, four
Poisson flows, 30 s recorded within 50 m of the centre) and 60 episodes of the shipped three-agent grid."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from mtp_sumo.cli import main
from mtp_sumo.data.config import load_dataset_config, parse_dataset
from mtp_sumo.data.generate import generate
from mtp_sumo.data.windows import (WindowConfig, flow_scenes, iter_flow_tracks, load_episodes, load_splits,
                                   scenes_batch, split_episodes)
from mtp_sumo.model.checkpoint import BUNDLED_DIR, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
FLOWS = {
    "name": "tiny-flows", "network": {"net_file": None, "junction": "C", "arm_length_m": 300},
    "episodes": 4, "duration_s": 30.0, "recording_radius_m": 50.0, "seed": 11, "shard_size": 2,
    "traffic": {"arrivals": "poisson", "entry_distance_m": 100.0, "warmup_s": 10.0, "violator_share": 0.05,
                "flows": [{"from": "south", "to": "north", "veh_per_hour": 500},
                          {"from": "north", "to": "west", "veh_per_hour": 300},
                          {"from": "east", "to": "west", "veh_per_hour": 400},
                          {"from": "west", "to": "south", "veh_per_hour": 300}]},
}
MTP3, FC3 = str(BUNDLED_DIR / "mtp-3agents.pt"), str(BUNDLED_DIR / "mtp-fc-3agents.pt")


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("flowpred")
    flows, grid = root / "flows", root / "grid"
    generate(parse_dataset(FLOWS), flows, workers=1, progress=False)
    generate(load_dataset_config(ROOT / "scenarios" / "datasets" / "three_agent.yaml"), grid, workers=1, limit=60,
             progress=False)
    return type("Data", (), {"root": root, "flows": flows, "grid": grid})


@pytest.fixture
def cache(data, monkeypatch):
    """A cache of the module's own for the windows and scenes (the networks come from the usual one)."""
    monkeypatch.setenv("MTP_SUMO_CACHE", str(data.root / "cache"))
    return data.root / "cache" / "episodes"


def _per_window(folder: Path) -> list[dict]:
    with (folder / "per_window.csv").open() as f:
        return list(csv.DictReader(f))


def test_a_flow_store_gives_its_scenes_one_window_each_split_by_episode(data, cache):
    cfg = WindowConfig()
    tracks = list(iter_flow_tracks(data.flows))
    scenes = [s for t in tracks for s in flow_scenes(t, 3, cfg)]
    episodes, splits = load_splits(data.flows, n_agents=3)
    assert len(episodes) == len(scenes) and sum(len(w) for w in splits.values()) == len(scenes)
    every = load_splits(data.flows, n_agents=3)[1]["train"]  # from the cache now
    assert len(list(cache.glob("*-scenes-3-15-25-3.npz"))) == 1 and len(every) == len(splits["train"])
    # the windows of all splits together are the scenes, in the same order, with their episode steps
    rows = np.concatenate([w.rows for w in splits.values()])
    order = np.argsort(rows)
    got = [w.batch(np.arange(len(w))) for w in splits.values()]
    want = scenes_batch(scenes)
    for name in ("xy", "heading", "origins", "destinations", "edge_classes", "episode_ids", "starts"):
        assert np.array_equal(np.concatenate([getattr(b, name) for b in got])[order], getattr(want, name)), name
    # split by flow episode, over every episode of the store: the same split for any agent count
    split = split_episodes(np.array([t.episode_id for t in tracks]), cfg)
    for name, w in splits.items():
        assert set(np.unique(episodes.episode_ids[w.rows])) <= set(split[name])
    four, four_splits = load_splits(data.flows, n_agents=4)
    assert four.n_agents == 4 and len(four) < len(episodes)
    assert set(four.episode_ids[four_splits["test"].rows]) <= set(split["test"])
    with pytest.raises(Exception, match="give"):
        load_episodes(data.flows)


def test_evaluate_prediction_on_flow_test_scenes(data, cache, tmp_path, capsys):
    argv = ["evaluate-prediction", "--data", str(data.flows), "--checkpoints", MTP3, FC3, "--windows", "40",
            "--samples", "20", "--no-figure"]
    assert main(argv + ["--json", str(tmp_path / "a.json"), "--out", str(tmp_path / "a")]) == 0
    text = capsys.readouterr().out
    assert "| Three agents |" in text and "| **MTP** |" in text and "| MTP-fc |" in text and "| CV |" in text
    res = json.loads((tmp_path / "a.json").read_text())
    assert set(res["models"]) == {"MTP", "MTP-fc", "CV"} and res["details"]["n_agents"] == 3
    assert all(m["windows"] == 40 for m in res["models"].values())
    assert set(res["wilcoxon_vs_MTP"]) == {"MTP-fc", "CV"}
    assert all(0.0 <= p <= 1.0 for t in res["wilcoxon_vs_MTP"].values() for p in t.values())
    # the scenes are test scenes, drawn with the seed: the same seed the same ones, another seed others
    rows = _per_window(tmp_path / "a")
    test_ids = split_episodes(np.array([t.episode_id for t in iter_flow_tracks(data.flows)]), WindowConfig())["test"]
    assert {int(r["episode_id"]) for r in rows} <= set(test_ids)
    assert main(argv + ["--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert _per_window(tmp_path / "b") == rows
    assert main(argv + ["--out", str(tmp_path / "c"), "--quiet", "--seed", "1"]) == 0
    assert {(r["episode_id"], r["start_step"]) for r in _per_window(tmp_path / "c")} != \
        {(r["episode_id"], r["start_step"]) for r in rows}
    # without --agents the scenes take the checkpoint files' agent count
    two = str(BUNDLED_DIR / "mtp-2agents.pt")
    assert main(["evaluate-prediction", "--data", str(data.flows), "--checkpoints", two, "--windows", "20",
                 "--samples", "10", "--no-figure", "--out", str(tmp_path / "d")]) == 0
    assert "| Two agents |" in capsys.readouterr().out


def test_train_on_a_grid_and_a_flow_set_then_evaluate_its_checkpoint(data, cache, tmp_path, capsys):
    out = tmp_path / "mix.pt"
    base = ["train", "--data", str(data.grid), str(data.flows), "--model", "mtp", "--steps", "4",
            "--batch-size", "16", "--eval-every", "2", "--val-windows", "30", "--quiet"]
    assert main(base + ["--out", str(out), "--data-repeat", "2", "1"]) == 0
    ck = load_checkpoint(out, n_agents=3, kind="mtp")
    (grid, grid_splits), (flows, flow_splits) = load_splits(data.grid), load_splits(data.flows, n_agents=3)
    assert ck.meta["train"]["train_windows"] == 2 * len(grid_splits["train"]) + len(flow_splits["train"])
    test_episodes = [len(np.unique(e.episode_ids[sp["test"].rows]))
                     for e, sp in ((grid, grid_splits), (flows, flow_splits))]
    assert ck.meta["train"]["test_episodes"] == sum(test_episodes)  # episodes, not scenes
    card = json.loads(out.with_suffix(".json").read_text())
    assert [d["path"] for d in card["datasets"]] == [str(data.grid), str(data.flows)]
    assert main(["evaluate-prediction", "--data", str(data.flows), "--checkpoints", str(out), "--windows", "20",
                 "--samples", "10", "--no-figure", "--out", str(tmp_path / "ev")]) == 0
    assert "| **MTP** |" in capsys.readouterr().out
    # --init starts from a checkpoint: its normalisation and (with a learning rate of ~0) its weights
    tuned = tmp_path / "tuned.pt"
    assert main(base[:6] + ["--steps", "2", "--batch-size", "16", "--eval-every", "2", "--val-windows", "30",
                            "--quiet", "--out", str(tuned), "--init", MTP3, "--lr", "1e-12"]) == 0
    start, got = load_checkpoint(MTP3), load_checkpoint(tuned)
    assert got.config == start.config and got.config.pos_scale != ck.config.pos_scale
    for name, module in start.modules.items():
        for (k, v), w in zip(module.state_dict().items(), got.modules[name].state_dict().values()):
            assert np.allclose(v.numpy(), w.numpy(), atol=1e-6), (name, k)
    # its card holds what made the starting checkpoint, so the card says everything that made the weights
    record = json.loads(tuned.with_suffix(".json").read_text())["init"]
    assert record["checkpoint"] == Path(MTP3).name
    assert record["command"] == start.meta["train"]["command"]
    assert record["validation_history"] == start.meta["train"]["history"]


@pytest.mark.parametrize("argv, message", [
    (["evaluate-prediction", "--data", "{grid}", "--checkpoints", "bundled", "--agents", "2"],
     "{grid}: 3-agent episodes, but --agents 2"),
    (["evaluate-prediction", "--data", "{flows}", "--checkpoints", MTP3, "--agents", "2"],
     "was trained for 3 agents, but the data has 2 agents"),
    (["evaluate-prediction", "--data", "{flows}", "--checkpoints", MTP3, "--agents", "0"],
     "--agents: must be at least 1"),
    (["train", "--data", "{grid}", "{flows}", "--out", "{tmp}/x.pt", "--agents", "4"],
     "{grid}: 3-agent episodes, but 4 agents were asked for (--agents)"),
    (["train", "--data", "{flows}", "--out", "{tmp}/x.pt", "--agents", "2", "--init", MTP3],
     "was trained for 3 agents"),
])
def test_a_bad_agent_count_is_one_error_line(data, cache, tmp_path, capsys, argv, message):
    fill = {"grid": str(data.grid), "flows": str(data.flows), "tmp": str(tmp_path)}
    assert main([a.format(**fill) for a in argv] + ["--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mtp-sumo: error: ") and message.format(**fill) in err[0]
