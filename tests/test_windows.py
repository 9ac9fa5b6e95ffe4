"""Windows and graphs from a tiny fake store with exactly the store's columns (pyarrow).

``write_fake_store`` is shared with test_model.py and test_predict.py: agents drive at constant
speed along polylines (approach lane, a straight chord through the junction, exit lane) of the
right-hand traffic cross, sampled at 10 Hz; labels come from the topology module.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from mtp_sumo.data.windows import (
    DataError,
    WindowConfig,
    Windows,
    edge_classes_from_signs,
    load_episodes,
    load_splits,
    normalisation_stats,
    split_episodes,
)
from mtp_sumo.model.graph import CompleteGraph, graph_sequence, node_features
from mtp_sumo.topology import Mode, episode_mode, mode_from_key, mode_to_key, ordered_pairs, pairwise_winding_numbers

ARM_DIRS = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # centre -> arm: S, E, N, W
LANE_M = 1.6


def _right(v: np.ndarray) -> np.ndarray:
    return np.array([v[1], -v[0]])


def movement_path(origin: int, dest: int, start_m: float, end_m: float = 60.0) -> np.ndarray:
    """Polyline (K, 2) from ``start_m`` before the centre on ``origin`` to ``end_m`` after it on ``dest``."""
    u_in, u_out = ARM_DIRS[origin], ARM_DIRS[dest]
    inbound = _right(-u_in) * LANE_M
    outbound = _right(u_out) * LANE_M
    return np.array([u_in * start_m + inbound, u_in * 8.0 + inbound, u_out * 8.0 + outbound, u_out * end_m + outbound])


def along(path: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    seg = np.diff(path, axis=0)
    length = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(length)])
    s = np.clip(s, 0.0, cum[-1] - 1e-9)
    k = np.searchsorted(cum, s, side="right") - 1
    frac = (s - cum[k]) / length[k]
    xy = path[k] + frac[:, None] * seg[k]
    heading = np.arctan2(seg[k, 1], seg[k, 0])
    return xy, heading


def fake_episode(rng: np.random.Generator, n: int, steps: int):
    origins = [0] + list(rng.choice([1, 2, 3], size=n - 1, replace=False))
    dests = [int(rng.choice([a for a in range(4) if a != o])) for o in origins]
    speeds = rng.uniform(4.0, 10.0, size=n)
    starts = rng.uniform(30.0, 50.0, size=n)
    t = np.arange(1, steps + 1) * 0.1
    traj = np.zeros((n, steps, 4))
    for i in range(n):
        xy, head = along(movement_path(origins[i], dests[i], starts[i]), speeds[i] * t)
        traj[i, :, :2], traj[i, :, 2], traj[i, :, 3] = xy, head, speeds[i]
    return origins, dests, speeds, starts, traj


def write_fake_store(root: Path, n_agents: int = 3, episodes: int = 30, steps: int = 70, seed: int = 0,
                     shards: int = 2, drop: tuple[int, int, int] | None = None) -> Path:
    """A store at ``root``: manifest.json + shards/shard-XXXXX.parquet with the contract's columns.

    ``drop``: (episode, agent, step) of one row to leave out (a hole in the recording).
    """
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in ("episode_id", "agent", "step", "time_s", "x_m", "y_m", "heading_rad", "speed_mps",
                            "n_agents", "configuration", "seed", "origin", "destination", "target_speed_mps",
                            "accel_mps2", "decel_mps2", "start_distance_m", "mode_key", "windings",
                            "winding_signs", "collided")}
    shard_of = []
    for e in range(episodes):
        origins, dests, speeds, starts, traj = fake_episode(rng, n_agents, steps)
        mode = episode_mode(traj[:, :, :2], origins, dests)
        lam = pairwise_winding_numbers(traj[:, :, :2])
        wind = [float(lam[i, j]) for i in range(n_agents) for j in range(i + 1, n_agents)]
        for i in range(n_agents):
            for k in range(steps):
                if drop is not None and (e, i, k) == tuple(drop):
                    continue
                rows["episode_id"].append(1000 + e)
                rows["agent"].append(i)
                rows["step"].append(k)
                rows["time_s"].append(0.1 * (k + 1))
                rows["x_m"].append(traj[i, k, 0])
                rows["y_m"].append(traj[i, k, 1])
                rows["heading_rad"].append(traj[i, k, 2])
                rows["speed_mps"].append(traj[i, k, 3])
                rows["n_agents"].append(n_agents)
                rows["configuration"].append(e % 7)
                rows["seed"].append(seed * 1000 + e)
                rows["origin"].append(origins[i])
                rows["destination"].append(dests[i])
                rows["target_speed_mps"].append(speeds[i])
                rows["accel_mps2"].append(2.0)
                rows["decel_mps2"].append(3.0)
                rows["start_distance_m"].append(starts[i])
                rows["mode_key"].append(mode_to_key(mode))
                rows["windings"].append(wind)
                rows["winding_signs"].append(list(mode.windings))
                rows["collided"].append(False)
                shard_of.append(e * shards // episodes)
    types = {"episode_id": pa.int64(), "agent": pa.int8(), "step": pa.int16(), "n_agents": pa.int8(),
             "configuration": pa.int32(), "seed": pa.int64(), "origin": pa.int8(), "destination": pa.int8(),
             "mode_key": pa.string(), "windings": pa.list_(pa.float32()), "winding_signs": pa.list_(pa.int8()),
             "collided": pa.bool_()}
    shard_of = np.array(shard_of)
    (root / "shards").mkdir(parents=True, exist_ok=True)
    for s in range(shards):
        sel = np.flatnonzero(shard_of == s)
        arrays = {k: pa.array([v[i] for i in sel], type=types.get(k, pa.float32())) for k, v in rows.items()}
        pq.write_table(pa.table(arrays), root / "shards" / f"shard-{s:05d}.parquet")
    (root / "manifest.json").write_text(json.dumps({"name": "fake", "n_agents": n_agents, "episodes": episodes}))
    return root


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("MTP_SUMO_CACHE", str(tmp_path / "cache"))
    return write_fake_store(tmp_path / "data", n_agents=3, episodes=30, steps=70)


def test_episodes_match_rows(store):
    ep = load_episodes(store)
    assert ep.n_agents == 3 and len(ep) == 30
    assert np.all(ep.lengths == 70)
    table = pq.read_table(store / "shards" / "shard-00001.parquet").to_pandas()
    row = table[(table.episode_id == ep.episode_ids[20]) & (table.agent == 2) & (table.step == 33)].iloc[0]
    np.testing.assert_allclose(ep.xyh[ep.offsets[20] + 33, 2], [row.x_m, row.y_m, row.heading_rad], rtol=1e-6)
    mode = mode_from_key(row.mode_key)
    assert list(ep.destinations[20]) == list(mode.destinations)
    assert list(ep.origins[20]) == list(mode.origins)
    assert list(ep.edge_classes[20]) == list(mode.edge_classes())


def test_cache_round_trip(store, tmp_path):
    a = load_episodes(store)
    assert any((tmp_path / "cache" / "episodes").glob("*.npz"))
    b = load_episodes(store)
    np.testing.assert_array_equal(a.xyh, b.xyh)
    np.testing.assert_array_equal(a.edge_classes, b.edge_classes)
    assert list(a.mode_keys) == list(b.mode_keys)


def test_windows_count_shape_and_content(store):
    ep = load_episodes(store)
    cfg = WindowConfig()
    w = Windows(ep, None, cfg)
    assert len(w) == 30 * ((70 - 40) // 3 + 1)
    b = w.batch(np.array([0, 5, len(w) - 1]))
    assert b.xy.shape == (3, 3, 40, 2) and b.heading.shape == (3, 3, 40)
    assert b.edge_classes.shape == (3, 6) and b.destinations.shape == (3, 3)
    # window 5 of episode 0 starts at step 15
    assert b.starts[1] == 15
    np.testing.assert_array_equal(b.xy[1, 1], ep.xyh[15:55, 1, :2])
    np.testing.assert_array_equal(b.xy[2, 0, -1], ep.xyh[-1, 0, :2])


def test_hole_splits_the_episode(tmp_path, monkeypatch):
    monkeypatch.setenv("MTP_SUMO_CACHE", str(tmp_path / "cache"))
    root = write_fake_store(tmp_path / "d", n_agents=2, episodes=4, steps=60, drop=(1, 1, 30))
    ep = load_episodes(root)
    assert len(ep) == 5  # episode 1 becomes two runs: steps 0..29 and 31..59
    w = Windows(ep, None, WindowConfig())
    steps = w.batch(np.arange(len(w)))
    assert len(w) == 3 * ((60 - 40) // 3 + 1)  # the two short runs (30, 29 steps) give no window
    assert not np.isnan(steps.xy).any()


def test_split_by_episode_is_disjoint_and_9_to_1():
    ids = np.arange(500, 1500)
    s = split_episodes(ids, WindowConfig())
    assert len(s["test"]) == 100
    assert len(s["val"]) == round(0.05 * 900)
    assert len(s["train"]) + len(s["val"]) + len(s["test"]) == 1000
    assert not set(s["test"]) & set(s["train"]) and not set(s["val"]) & set(s["train"])
    again = split_episodes(ids[::-1], WindowConfig())
    assert all(np.array_equal(s[k], again[k]) for k in s)
    other = split_episodes(ids, WindowConfig(split_seed=1))
    assert not np.array_equal(s["test"], other["test"])


def test_windows_of_a_split_come_from_its_episodes(store):
    ep, splits = load_splits(store)
    test_eps = set(ep.episode_ids[np.unique(splits["test"].rows)])
    train_eps = set(ep.episode_ids[np.unique(splits["train"].rows)])
    assert test_eps and train_eps and not test_eps & train_eps
    assert len(test_eps) == 3


def test_edge_classes_use_the_unordered_pair_sign():
    signs = np.array([[1, -1, 1]])  # pairs (0,1), (0,2), (1,2)
    cls = edge_classes_from_signs(signs)[0]
    mode = Mode((0, 1, 2), (2, 3, 0), (1, -1, 1))
    assert list(cls) == list(mode.edge_classes())
    pairs = ordered_pairs(3)
    assert cls[pairs.index((0, 1))] == cls[pairs.index((1, 0))] == 1
    assert cls[pairs.index((2, 0))] == 0


def test_graph_attributes():
    xy = torch.tensor([[[[0.0, 0.0], [1.0, 0.5], [3.0, 1.0]], [[10.0, 0.0], [10.0, 2.0], [10.0, 4.0]]]])  # (1,2,3,2)
    graph = CompleteGraph(2)
    nodes, edges = graph_sequence(xy, graph, pos_scale=10.0, disp_scale=2.0)
    assert nodes.shape == (1, 3, 2, 4) and edges.shape == (1, 3, 2, 2)
    np.testing.assert_allclose(nodes[0, 2, 0], [0.3, 0.1, 1.0, 0.25])
    np.testing.assert_allclose(nodes[0, 0, 0, 2:], nodes[0, 1, 0, 2:])  # first step takes the second's dx
    np.testing.assert_allclose(edges[0, 1, 0], [(1.0 - 10.0) / 10, (0.5 - 2.0) / 10])  # edge (0 -> 1): x_0 - x_1
    np.testing.assert_allclose(edges[0, 1, 1], -edges[0, 1, 0])
    assert node_features(xy, 1.0, 1.0).shape == (1, 3, 2, 4)


def test_normalisation_stats(store):
    _, splits = load_splits(store)
    stats = normalisation_stats(splits["train"])
    assert 10.0 < stats["pos_scale"] < 60.0
    assert 0.3 < stats["disp_scale"] < 1.2  # 4-10 m/s at 10 Hz


def test_missing_store_is_a_clear_error(tmp_path):
    with pytest.raises(DataError, match="manifest.json"):
        load_episodes(tmp_path)
    (tmp_path / "manifest.json").write_text("{}")
    with pytest.raises(DataError, match="no shards"):
        load_episodes(tmp_path, cache=False)
