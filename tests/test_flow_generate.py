"""Flow datasets generated in real SUMO: `mtp-sumo generate` on a flow dataset config (the traffic of a scenario,
no ego, every car near the junction recorded), read back with open_dataset; the same bytes for any number of
workers; a killed run resumes to the clean run's bytes; failed episodes; `dataset info` and `plot dataset`.

The tiny dataset used throughout: the bundled cross with 300 m arms, four Poisson flows of 250-400 veh/h, cars
entering 100 m before the centre, 10 s of warm-up and 20 s recorded within 40 m of the centre."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from mtp_sumo.cli import main
from mtp_sumo.data.config import dataset_intersection, parse_dataset
from mtp_sumo.data.episode import FlowEpisodeRunner, SnapshotSession
from mtp_sumo.data.generate import generate
from mtp_sumo.data.grid import episode_spec
from mtp_sumo.data.store import FLOW_SCHEMA_VERSION, StoreError, open_dataset, sha256_file
from mtp_sumo.trial import draw_traffic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_generate import _group_alive, _kill_group, _wait_for_shards  # noqa: E402

TINY = {
    "name": "tiny-flows", "network": {"net_file": None, "junction": "C", "arm_length_m": 300},
    "episodes": 3, "duration_s": 20.0, "recording_radius_m": 40.0, "seed": 3, "shard_size": 2,
    "traffic": {"arrivals": "poisson", "entry_distance_m": 100.0, "warmup_s": 10.0, "violator_share": 0.05,
                "profile": {"cautious": 1, "normal": 2, "aggressive": 1},
                "flows": [{"from": "south", "to": "north", "veh_per_hour": 400},
                          {"from": "north", "to": "west", "veh_per_hour": 300},
                          {"from": "east", "to": "west", "veh_per_hour": 300},
                          {"from": "west", "to": "south", "veh_per_hour": 250}]},
}
STEP_S, WARMUP_STEPS, LAST_STEP = 0.1, 100, 299  # 10 s of warm-up, 20 s recorded


def _config(**overrides):
    return parse_dataset({**TINY, **overrides})


def _content(out: Path) -> dict:
    return {"manifest": (out / "manifest.json").read_text(),
            **{p.name: sha256_file(p) for p in sorted((out / "shards").iterdir())}}


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    out = tmp_path_factory.mktemp("flows") / "ds"
    summary = generate(_config(), out, workers=1, progress=False)
    return out, summary


def test_a_flow_dataset_is_generated_and_reads_back(clean):
    out, summary = clean
    assert (summary.episodes, summary.failed, summary.pruned_collisions, summary.shards) == (3, 0, 0, 2)
    ds = open_dataset(out)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["schema_version"] == FLOW_SCHEMA_VERSION and manifest["mode_counts"] == {}
    cars = ds.cars_table()
    per_episode = cars.groupby("episode_id").size()
    assert sorted(per_episode.index) == [0, 1, 2]
    assert per_episode.min() >= 4 and per_episode.nunique() > 1  # a variable number of cars per episode
    rows = ds.read()
    assert set(rows["n_agents"].groupby(rows["episode_id"]).first()) == set(per_episode)
    # the vehicle-steps: every car in the network at every step, warm-up included, more than were recorded
    assert summary.vehicle_steps > len(rows)


def test_every_car_is_recorded_at_every_step_inside_the_circle_after_the_warm_up(clean):
    out, _ = clean
    config = _config()
    rows = open_dataset(out).read()
    assert rows["step"].min() >= WARMUP_STEPS and rows["step"].max() == LAST_STEP
    assert np.allclose(rows["time_s"], (rows["step"] + 1) * STEP_S, atol=1e-4)
    assert (np.hypot(rows["x_m"], rows["y_m"]) <= config.recording_radius_m + 1e-3).all()
    entered = left = 0
    for (eid, agent), car in rows.groupby(["episode_id", "agent"]):
        steps = car["step"].to_numpy()
        assert (np.diff(steps) == 1).all()  # one run of consecutive steps
        d = np.hypot(car["x_m"].to_numpy(), car["y_m"].to_numpy())
        v = car["speed_mps"].to_numpy()
        assert (v >= 0).all() and (v <= car["target_speed_mps"].iloc[0] + 1e-3).all()
        step_m = np.hypot(np.diff(car["x_m"]), np.diff(car["y_m"]))
        assert (step_m <= 0.1 * v.max() + 0.05).all()  # it drives: no jumps
        if steps[0] > WARMUP_STEPS:  # came in during the recording: seen first at the circle's edge
            assert d[0] > config.recording_radius_m - 1.5
            entered += 1
        if steps[-1] < LAST_STEP:  # left before the end: last seen at the edge, on its exit
            assert d[-1] > config.recording_radius_m - 1.5
            left += 1
    assert entered >= 3 and left >= 3


def test_the_cars_are_the_drawn_traffic_in_departure_order(clean):
    out, _ = clean
    config = _config()
    intersection = dataset_intersection(config)
    cars = open_dataset(out).cars_table()
    for eid, got in cars.groupby("episode_id"):
        drawn = {c.vehicle_id: c for c in draw_traffic(config.scenario(), intersection, episode_spec(config, eid).seed)}
        got = got.sort_values("agent")
        assert set(got["vehicle_id"]) <= set(drawn)
        departs = [drawn[v].depart_time_s for v in got["vehicle_id"]]
        assert departs == sorted(departs)
        for vid, origin, dest in zip(got["vehicle_id"], got["origin"], got["destination"]):
            assert (origin, dest) == drawn[vid].movement


def test_an_episode_alone_is_the_generated_one(clean):
    """The runner on its own (a fresh session) gives the rows the generator wrote."""
    out, _ = clean
    config = _config()
    runner = FlowEpisodeRunner(config, SnapshotSession(dataset_intersection(config), config.step_s,
                                                       snapshot_seed=config.seed))
    try:
        result = runner.run(episode_spec(config, 1))
        again = runner.run(episode_spec(config, 1))
    finally:
        runner.close()
    rows = open_dataset(out).read()
    rows = rows[rows["episode_id"] == 1]
    assert len(rows) == sum(c.steps for c in result.cars)
    for car, again_car in zip(result.cars, again.cars):
        assert np.array_equal(car.traj, again_car.traj) and car.first_step == again_car.first_step
    first = result.cars[0]
    mine = rows[rows["agent"] == 0]
    assert list(mine["step"]) == list(range(first.first_step, first.first_step + first.steps))
    assert np.allclose(mine[["x_m", "y_m", "heading_rad", "speed_mps"]].to_numpy(), first.traj, atol=1e-4)


def test_two_workers_give_the_same_bytes(clean, tmp_path):
    out, _ = clean
    generate(_config(), tmp_path / "ds", workers=2, progress=False)
    assert _content(tmp_path / "ds") == _content(out)


def test_a_failed_episode_is_retried_then_recorded_and_the_rest_are_kept(clean, tmp_path):
    out, _ = clean
    summary = generate(_config(), tmp_path / "ds", workers=1, progress=False, inject_failures={0: 1, 2: 2})
    assert (summary.episodes, summary.failed) == (2, 1)  # episode 0 retried once and kept, 2 failed twice
    manifest = json.loads((tmp_path / "ds" / "manifest.json").read_text())
    assert [f["episode_id"] for f in manifest["failed"]["episodes"]] == [2]
    assert "injected failure" in manifest["failed"]["episodes"][0]["reason"]
    ref = open_dataset(out).read()
    got = open_dataset(tmp_path / "ds").read()
    assert got.equals(ref[ref["episode_id"] < 2].reset_index(drop=True))


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_clean_runs_bytes(tmp_path):
    data = {**TINY, "episodes": 12, "shard_size": 1}
    ref = tmp_path / "ref"
    generate(parse_dataset(data), ref, workers=1, progress=False)
    cfg = tmp_path / "flows.yaml"
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    out = tmp_path / "ds"
    cmd = [sys.executable, "-m", "mtp_sumo.cli", "generate", str(cfg), "--out", str(out), "--workers", "1", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        _wait_for_shards(out, 1, proc)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        deadline = time.monotonic() + 10
        while _group_alive(proc) and time.monotonic() < deadline:
            time.sleep(0.1)
    finally:
        _kill_group(proc)
    written = sorted(p.name for p in (out / "shards").glob("shard-*.parquet"))
    assert 1 <= len(written) < 12 and not (out / "manifest.json").exists()
    with pytest.raises(StoreError, match="did not finish"):
        open_dataset(out)
    summary = generate(parse_dataset(data), out, workers=2, progress=False)
    assert summary.shards_reused == len(written) and summary.episodes_run == 12 - len(written)
    assert _content(out) == _content(ref)


def test_dataset_info_and_plot_dataset_read_the_generated_flows(clean, tmp_path, capsys):
    out, _ = clean
    assert main(["dataset", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "flow dataset" in text and "cars per episode" in text
    assert main(["plot", "dataset", str(out), "--out", str(tmp_path / "ds.png")]) == 0
    assert (tmp_path / "ds.png").stat().st_size > 10_000


def test_collisions_are_flagged_on_the_cars_and_the_episode_is_kept(tmp_path):
    """Every driver a violator under heavy crossing flows: cars collide; their episode is kept and the cars
    that collided while recorded carry ``collided``."""
    data = {**TINY, "episodes": 2, "recording_radius_m": 60.0}
    data["traffic"] = {**TINY["traffic"], "violator_share": 1.0, "flows": [
        {"from": "south", "to": "north", "veh_per_hour": 1500}, {"from": "east", "to": "west", "veh_per_hour": 1500}]}
    summary = generate(parse_dataset(data), tmp_path / "ds", workers=1, progress=False)
    assert summary.episodes == 2 and summary.pruned_collisions == 0
    rows = open_dataset(tmp_path / "ds").read()
    collided = rows.groupby(["episode_id", "agent"])["collided"].agg(["min", "max"])
    assert (collided["min"] == collided["max"]).all()  # a car's own flag, on all its rows
    assert collided["max"].any() and not collided["max"].all()
    assert math.isclose(rows["violator"].mean(), 1.0)


@pytest.mark.parametrize("dataset", ["flows_cross.yaml", "real/flows_drt_priority_a.yaml"])
def test_what_the_session_does_not_ask_sumo_again_is_what_sumo_would_say(dataset, monkeypatch):
    """SumoSession.read reuses a stopped car's values and a moving car's lane until it nears the lane's end: a
    minute of heavy flows (the shipped dataset's, doubled; on the cross and on a real junction whose lanes'
    lengths differ from their shapes') comes out the same, bit for bit, when SUMO is asked every value of every
    car at every step."""
    from mtp_sumo.data.config import load_dataset_config
    from mtp_sumo.sim.session import SumoSession

    config = load_dataset_config(Path(__file__).resolve().parents[1] / "scenarios" / "datasets" / dataset)
    traffic = config.traffic
    flows = tuple(f.model_copy(update={"veh_per_hour": 2 * f.veh_per_hour}) for f in traffic.flows)
    config = config.model_copy(update={"duration_s": 60.0, "traffic": traffic.model_copy(
        update={"flows": flows, "warmup_s": 30.0})})
    results = []
    for reuse in (True, False):
        monkeypatch.setattr(SumoSession, "reuse_unchanged", reuse)
        runner = FlowEpisodeRunner(config, SnapshotSession(dataset_intersection(config), config.step_s,
                                                           snapshot_seed=config.seed))
        try:
            results.append(runner.run(episode_spec(config, 0)))
        finally:
            runner.close()
    fast, full = results
    assert fast.vehicle_steps == full.vehicle_steps and len(fast.cars) == len(full.cars) > 20
    for a, b in zip(fast.cars, full.cars):
        assert (a.vehicle.vehicle_id, a.first_step, a.collided) == (b.vehicle.vehicle_id, b.first_step, b.collided)
        assert np.array_equal(a.traj, b.traj)
    stopped = sum(int((c.traj[:, 3] == 0).sum()) for c in fast.cars)
    assert stopped > 100  # queues: cars standing still, whose values were reused
