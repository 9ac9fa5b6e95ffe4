"""Dataset generation on real libsumo: the grid, one episode, determinism across workers and
executors, resume after SIGKILL and Ctrl-C, retries, corrupt and foreign shards, the CLI.

The small dataset used throughout: two agents, 2 target speeds x 2 accelerations (27 x 4 x 4 = 432
grid episodes), shards of 50 episodes, a --limit subset of a few hundred.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import pytest
import yaml

from mtp_sumo.data.config import dataset_intersection, load_dataset_config, parse_dataset
from mtp_sumo.data.episode import STATUS_OK, EpisodeRunner, SnapshotSession, run_with_retry
from mtp_sumo.data.generate import generate, parse_injections
from mtp_sumo.data.grid import configurations, episode_spec, grid_shape, grid_size, select_ids
from mtp_sumo.data.store import StoreError, open_dataset, sha256_file
from mtp_sumo.sim.session import SumoSession
from mtp_sumo.topology import episode_mode, mode_to_key, pairwise_winding_numbers

SMALL = {
    "name": "small", "n_agents": 2, "seed": 7, "arm_length_m": 500,
    "target_speeds_mps": [5.6, 11.2], "accels_mps2": [1.0, 4.0],
    "start_distance_m": [35, 65], "end_distance_m": 30, "time_limit_s": 60, "shard_size": 50,
    "drivers": {"regime": "decentralized"},  # the shipped configs' drivers (the traffic the ego meets)
}


def _config(**overrides):
    return parse_dataset({**SMALL, **overrides})


def _write_config(path: Path, **overrides) -> Path:
    path.write_text(yaml.safe_dump({**SMALL, **overrides}, sort_keys=False))
    return path


def _content(out: Path) -> dict:
    """Everything a dataset's content is: the manifest and every shard's bytes."""
    return {"manifest": (out / "manifest.json").read_text(),
            **{p.name: sha256_file(p) for p in sorted((out / "shards").iterdir())}}


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory):
    """The reference: limit 200 (4 shards), one worker, local."""
    out = tmp_path_factory.mktemp("clean") / "ds"
    summary = generate(_config(), out, workers=1, limit=200, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def long_clean_run(tmp_path_factory):
    """A reference long enough (limit 1000, 20 shards) that a run interrupted after its first shard is
    always interrupted mid-way, however loaded the machine (with 4 shards a busy test process could
    see the interrupted run finish first)."""
    out = tmp_path_factory.mktemp("clean_long") / "ds"
    generate(_config(), out, workers=1, limit=1000, progress=False)
    return out


# ----------------------------------------------------------------------------- grid
@pytest.mark.parametrize("name, total, n_conf", [("two", 132_300, 27), ("three", 1_296_000, 162),
                                                   ("four", 531_441, 81)])
def test_shipped_datasets_have_the_papers_totals(repo_root, name, total, n_conf):
    config = load_dataset_config(repo_root / "scenarios" / "datasets" / f"{name}_agent.yaml")
    assert grid_size(config) == total
    assert grid_shape(config)[0] == n_conf == len(configurations(config.n_agents))


@pytest.mark.parametrize("n", [2, 3, 4])
def test_configurations_are_distinct_origins_and_other_destinations(n):
    confs = configurations(n)
    assert len(set(confs)) == len(confs)
    for origins, dests in confs:
        assert origins[0] == 0 and len(set(origins)) == n
        assert all(o != d for o, d in zip(origins, dests))


@pytest.mark.parametrize("n, count", [(2, 8), (3, 16)])
def test_t_junction_configurations_use_its_three_arms(n, count):
    confs = configurations(n, (0, 1, 3))
    assert len(confs) == len(set(confs)) == count
    for origins, dests in confs:
        assert origins[0] == 0 and len(set(origins)) == n
        assert set(origins) | set(dests) <= {0, 1, 3}
        assert all(o != d for o, d in zip(origins, dests))
    assert configurations(n) == configurations(n, (0, 1, 2, 3))  # four arms: the grid as before
    with pytest.raises(ValueError, match="do not fit"):
        configurations(4, (0, 1, 3))


def test_t_junction_config_errors_are_one_line_on_the_field(repo_root):
    from mtp_sumo.config import ConfigError
    from mtp_sumo.data.config import check_geometry

    config = _config(arms=[3, 0, 1])
    assert config.arms == (0, 1, 3) and grid_shape(config)[0] == 8
    assert "arms" not in _config().model_dump(mode="json")  # four arms: the JSON and hash as before
    with pytest.raises(ConfigError, match="arms: must include arm 0"):
        _config(arms=[1, 2, 3])
    with pytest.raises(ConfigError, match="arms: a junction has three or four arms"):
        _config(arms=[0, 1])
    with pytest.raises(ConfigError, match="n_agents: 4 agents need 4 arms"):
        _config(n_agents=4, arms=[0, 1, 2])
    with pytest.raises(ConfigError, match=r"arms: junction C has the arms south, east, north, west \(\[0, 1, 2, 3\]\), "
                                          r"the config says \[0, 1, 3\]: leave it out"):
        check_geometry(config)


def test_episode_spec_decodes_every_combination_once():
    config = _config()
    seen = set()
    for k in range(grid_size(config)):
        s = episode_spec(config, k)
        seen.add((s.configuration, s.target_speeds_mps, s.accels_mps2))
        assert s.decels_mps2 == tuple(max(a, 3.0) for a in s.accels_mps2)
        assert all(35 <= d <= 65 for d in s.start_distances_m)
    assert len(seen) == grid_size(config) == 27 * 4 * 4
    assert episode_spec(config, 123) == episode_spec(config, 123)
    with pytest.raises(IndexError):
        episode_spec(config, grid_size(config))


def test_limit_is_reproducible_sorted_and_nested():
    config = _config()
    a, b = select_ids(config, 100), select_ids(config, 200)
    assert np.array_equal(a, select_ids(config, 100))
    assert np.all(np.diff(a) > 0) and len(a) == 100
    assert set(a) <= set(b)
    assert len(select_ids(config, 10_000)) == grid_size(config)


def test_config_errors_name_the_field():
    from mtp_sumo.config import ConfigError

    with pytest.raises(ConfigError, match="expected_episodes"):
        _config(expected_episodes=5)
    with pytest.raises(ConfigError, match="accels_mps2"):
        _config(accels_mps2={"start": 1, "stop": 5})
    with pytest.raises(ConfigError, match="n_agents"):
        _config(n_agents=5)
    with pytest.raises(ConfigError, match="unknown key"):
        _config(speed=3)
    with pytest.raises(ConfigError, match="drivers.profiles.1: unknown driver profile 'sleepy'"):
        _config(drivers={"regime": "decentralized", "profiles": ["normal", "sleepy"]})
    with pytest.raises(ConfigError, match="drivers.regime"):
        _config(drivers={"regime": "anarchic"})
    with pytest.raises(ConfigError, match="profiles.p.reaction_time_s"):
        _config(profiles={"p": {"target_speed_kmh": 30, "reaction_time_s": -1}})
    assert _config(accels_mps2={"start": 1, "stop": 4, "num": 2}).accels_mps2 == (1.0, 4.0)


# ----------------------------------------------------------------------------- one episode
@pytest.fixture(scope="module")
def runner():
    config = _config()
    r = EpisodeRunner(config, SnapshotSession(dataset_intersection(config), config.step_s, snapshot_seed=config.seed))
    yield r
    r.close()


def test_episode_records_every_agent_to_the_end_and_labels_its_mode(runner):
    config = runner.config
    spec = episode_spec(config, 77)
    result = runner.run(spec)
    assert result.status == STATUS_OK, result.reason
    n, T, _ = result.traj.shape
    assert n == 2 and T > 50
    assert np.allclose(np.diff(result.time_s), config.step_s)
    assert result.time_s[0] == pytest.approx(config.step_s)
    # first sample: each agent just past its start (footprint centre 2.5 m behind the front), at its target speed
    for i in range(n):
        assert np.hypot(*result.traj[i, 0, :2]) == pytest.approx(spec.start_distances_m[i] + 2.5, abs=2.0)
        assert result.traj[i, 0, 3] == pytest.approx(spec.target_speeds_mps[i], abs=0.05)
    # last sample: both past the end distance (front bumper 30 m past the centre)
    assert np.all(np.hypot(result.traj[:, -1, 0], result.traj[:, -1, 1]) >= config.end_distance_m - 2.5 - 0.5)
    lam = pairwise_winding_numbers(result.traj[:, :, :2])
    assert result.windings == (pytest.approx(lam[0, 1]),)
    assert result.mode_key == mode_to_key(episode_mode(result.traj[:, :, :2], spec.origins, spec.destinations))


def test_snapshot_reset_gives_the_same_episodes_as_a_full_reload_in_any_order(runner):
    """SnapshotSession restores one t=0 state; episodes must not depend on what ran before."""
    config = runner.config
    ids = [int(i) for i in select_ids(config, 24)]
    runner.session.abandon()  # libsumo holds one simulation per process: the reference takes it over
    fresh = SumoSession(runner.intersection, config.step_s)
    try:
        reference = {}
        for eid in ids:  # a brand-new libsumo load for every episode
            fresh.abandon()
            reference[eid] = EpisodeRunner(config, fresh).run(episode_spec(config, eid))
    finally:
        fresh.close()
    shuffled = ids[:]
    random.Random(3).shuffle(shuffled)
    for eid in shuffled + shuffled[:5]:
        got = runner.run(episode_spec(config, eid))
        ref = reference[eid]
        assert got.status == ref.status and got.reason == ref.reason
        assert np.array_equal(got.traj, ref.traj), f"episode {eid} differs after other episodes"
        assert got.mode_key == ref.mode_key


def test_an_episode_that_raises_is_retried_once_on_a_fresh_instance(runner):
    spec = episode_spec(runner.config, 5)
    ok = run_with_retry(runner, spec, inject_failures=1)
    assert ok.status == STATUS_OK
    assert np.array_equal(ok.traj, runner.run(spec).traj)
    failed = run_with_retry(runner, spec, inject_failures=2)
    assert failed.status == "failed"
    assert "InjectedFailure" in failed.reason and "2 attempts" in failed.reason
    assert runner.run(spec).status == STATUS_OK  # the runner still works afterwards


def test_timeout_is_a_failure_with_its_reason():
    config = _config(time_limit_s=3.0)
    r = EpisodeRunner(config, SnapshotSession(dataset_intersection(config), config.step_s))
    try:
        result = r.run(episode_spec(config, 0))
    finally:
        r.close()
    assert result.status == "timeout" and result.reason.startswith("timeout:")


# ----------------------------------------------------------------------------- whole runs
def test_clean_run_counts_and_manifest(clean_run):
    out, summary = clean_run
    manifest = json.loads((out / "manifest.json").read_text())
    for key in ("schema_version", "config_hash", "config", "episodes", "pruned_collisions", "failed", "shards"):
        assert key in manifest
    assert manifest["selected"] == 200 and len(manifest["shards"]) == 4
    assert manifest["episodes"] + manifest["pruned_collisions"] + manifest["failed"]["count"] == 200
    assert summary.episodes == manifest["episodes"]
    assert sum(manifest["mode_counts"].values()) == manifest["episodes"]
    ds = open_dataset(out)
    assert sorted(ds.episodes_table()["episode_id"]) == sorted(
        set(int(i) for i in select_ids(_config(), 200))
        - {f["episode_id"] for f in manifest["failed"]["episodes"]} - {p["episode_id"] for p in ds.pruned()})


def test_two_workers_give_identical_content(clean_run, tmp_path):
    out, _ = clean_run
    other = tmp_path / "two"
    generate(_config(), other, workers=2, limit=200, progress=False)
    assert _content(other) == _content(out)


def test_ray_executor_gives_identical_content(clean_run, tmp_path):
    ray = pytest.importorskip("ray")
    out, _ = clean_run
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        other = tmp_path / "ray"
        generate(_config(), other, workers=2, executor="ray", limit=200, progress=False)
    finally:
        ray.shutdown()
    assert _content(other) == _content(out)


def test_failed_episodes_are_retried_then_recorded_and_the_run_goes_on(clean_run, tmp_path):
    out, _ = clean_run
    ids = [int(i) for i in select_ids(_config(), 200)]
    recovers, fails = ids[3], ids[120]
    other = tmp_path / "faults"
    summary = generate(_config(), other, workers=2, limit=200, progress=False,
                       inject_failures={recovers: 1, fails: 2})
    manifest = json.loads((other / "manifest.json").read_text())
    reference = json.loads((out / "manifest.json").read_text())
    failed = {f["episode_id"]: f["reason"] for f in manifest["failed"]["episodes"]}
    assert fails in failed and "InjectedFailure" in failed[fails]
    assert recovers not in failed
    assert summary.failed == reference["failed"]["count"] + 1
    assert manifest["episodes"] == reference["episodes"] - 1
    ds, ref = open_dataset(other), open_dataset(out)
    assert np.array_equal(ds.trajectories(recovers), ref.trajectories(recovers))
    # every shard but the one holding the failed episode is byte-identical to the clean run
    differing = [e["file"] for e, r in zip(manifest["shards"], reference["shards"]) if e["sha256"] != r["sha256"]]
    assert differing == [f"shards/shard-{ids.index(fails) // 50:05d}.parquet"]


def test_inject_env_var_parses():
    assert parse_injections("12:1, 40:2,7") == {12: 1, 40: 2, 7: 1}
    assert parse_injections("") == {}


# ----------------------------------------------------------------------------- resume
def _cli(*args, **kw):
    return [sys.executable, "-m", "mtp_sumo.cli", "generate", *map(str, args)]


def _wait_for_shards(out: Path, n: int, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"generate finished before it could be interrupted: {proc.stderr.read()}")
        if len(list((out / "shards").glob("shard-*.parquet"))) >= n:
            return
        time.sleep(0.05)
    pytest.fail("no shards appeared")


def _group_alive(proc: subprocess.Popen) -> bool:
    try:
        os.killpg(proc.pid, 0)
        return True
    except ProcessLookupError:
        return False


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


@pytest.mark.parametrize("how", ["sigkill", "ctrl-c"])
@pytest.mark.slow
def test_killed_run_resumes_to_exactly_the_clean_runs_content(long_clean_run, tmp_path, how):
    ref_out = long_clean_run
    cfg = _write_config(tmp_path / "small.yaml")
    out = tmp_path / "ds"
    cmd = _cli(cfg, "--out", out, "--limit", 1000, "--workers", 2, "--quiet")
    # a test runner started in the background (`cmd &` in a script) passes SIGINT on as ignored, and a
    # Python started with SIGINT ignored never raises KeyboardInterrupt: give the CLI a terminal's default
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        _wait_for_shards(out, 1, proc)
        if how == "sigkill":
            os.kill(proc.pid, signal.SIGKILL)  # the parent only, as `kill -9 PID` does
        else:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole foreground group
        proc.wait(timeout=60)
        if how == "sigkill":  # the orphaned workers notice and exit by themselves
            deadline = time.monotonic() + 10
            while _group_alive(proc) and time.monotonic() < deadline:
                time.sleep(0.1)
            assert not _group_alive(proc), "worker processes outlived the killed parent"
    finally:
        _kill_group(proc)
    if how == "ctrl-c":
        stderr = proc.stderr.read()
        assert proc.returncode == 130, stderr
        assert stderr.splitlines() == ["mtp-sumo: interrupted; rerun the same command to resume"]
    else:
        assert proc.returncode == -signal.SIGKILL
    written = sorted(p.name for p in (out / "shards").glob("shard-*.parquet"))
    assert 1 <= len(written) < 20, written
    assert not (out / "manifest.json").exists()
    with pytest.raises(StoreError, match="did not finish"):
        open_dataset(out)
    # a temporary file of an interrupted write is cleaned up, never read
    (out / "shards" / ".shard-00003.parquet.abc123.tmp").mkdir()
    (out / "shards" / ".shard-00003.parquet.abc123.tmp" / "shard-00003.parquet.tmp").write_bytes(b"partial")

    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert not list((out / "shards").glob(".*.tmp"))
    assert _content(out) == _content(ref_out)


def test_ctrl_c_that_a_library_wraps_into_its_own_error_still_exits_130(tmp_path, capsys, monkeypatch):
    """Ctrl-C that lands inside a pydantic serializer comes out of pydantic as PydanticSerializationError
    (CI saw it: Ctrl-C during generate's config hash, exit 1 and a traceback). The CLI notes the Ctrl-C
    itself, so the run still exits 130 with its one line."""
    import pydantic
    import pydantic_core

    import mtp_sumo.data.generate as generate_module
    from mtp_sumo.cli import main

    class Hashed(pydantic.BaseModel):
        x: int = 0

        @pydantic.model_serializer(mode="wrap")
        def _dump(self, handler):
            os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C, delivered between this callback's bytecodes
            for _ in range(1000):
                pass
            return handler(self)

    def generate_interrupted_in_a_serializer(*args, **kwargs):
        Hashed().model_dump(mode="json")
        raise AssertionError("the Ctrl-C never arrived")

    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # a terminal's, even under `make test &`
    try:
        with pytest.raises(pydantic_core.PydanticSerializationError, match="KeyboardInterrupt"):
            Hashed().model_dump(mode="json")  # what pydantic makes of it, outside the CLI
        monkeypatch.setattr(generate_module, "generate", generate_interrupted_in_a_serializer)
        code = main(["generate", str(_write_config(tmp_path / "small.yaml")), "--out", str(tmp_path / "ds"),
                     "--quiet"])
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the CLI put it back
    finally:
        signal.signal(signal.SIGINT, previous)
    assert code == 130
    assert capsys.readouterr().err.splitlines() == ["mtp-sumo: interrupted; rerun the same command to resume"]


# ----------------------------------------------------------------------------- bad shards
def test_corrupt_shard_is_a_clear_error_on_resume_and_on_open(clean_run, tmp_path):
    import shutil

    ref_out, _ = clean_run
    out = tmp_path / "ds"
    shutil.copytree(ref_out, out)
    shard = out / "shards" / "shard-00001.parquet"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) - 100])  # truncated: the footer is gone
    with pytest.raises(StoreError, match=r"shard-00001\.parquet.*(corrupt|SHA-256)"):
        open_dataset(out)
    with pytest.raises(StoreError, match=r"shard-00001\.parquet: corrupt shard"):
        generate(_config(), out, workers=1, limit=200, progress=False)

    cfg = _write_config(tmp_path / "small.yaml")
    proc = subprocess.run(_cli(cfg, "--out", out, "--limit", 200, "--workers", 1, "--quiet"), capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "shard-00001.parquet" in lines[0] and "corrupt" in lines[0], proc.stderr


def test_foreign_shard_is_a_clear_error(clean_run, tmp_path):
    import shutil

    ref_out, _ = clean_run
    foreign = tmp_path / "foreign"
    generate(_config(seed=8), foreign, workers=1, limit=60, progress=False)
    out = tmp_path / "ds"
    shutil.copytree(ref_out, out)
    (out / "manifest.json").unlink()  # as after a killed run
    shutil.copy(foreign / "shards" / "shard-00000.parquet", out / "shards" / "shard-00000.parquet")
    with pytest.raises(StoreError, match=r"shard-00000\.parquet: belongs to another dataset"):
        generate(_config(), out, workers=1, limit=200, progress=False)
    # and into a complete folder: the manifest's checksum catches it on open
    shutil.copytree(ref_out, tmp_path / "ds2")
    shutil.copy(foreign / "shards" / "shard-00000.parquet", tmp_path / "ds2" / "shards" / "shard-00000.parquet")
    with pytest.raises(StoreError, match="shard-00000.parquet"):
        open_dataset(tmp_path / "ds2")
    with pytest.raises(StoreError, match="belongs to another dataset"):
        open_dataset(tmp_path / "ds2", verify=False)


def test_other_limit_or_config_in_the_same_folder_is_refused(clean_run, tmp_path):
    import shutil

    ref_out, _ = clean_run
    out = tmp_path / "ds"
    shutil.copytree(ref_out, out)
    with pytest.raises(StoreError, match="--limit"):
        generate(_config(), out, workers=1, limit=100, progress=False)
    with pytest.raises(StoreError, match="another dataset"):
        generate(_config(seed=9), out, workers=1, limit=200, progress=False)


def test_rerun_of_a_complete_dataset_reuses_every_shard(clean_run, tmp_path):
    import shutil

    ref_out, _ = clean_run
    out = tmp_path / "ds"
    shutil.copytree(ref_out, out)
    summary = generate(_config(), out, workers=1, limit=200, progress=False)
    assert summary.shards_reused == 4 and summary.episodes_run == 0
    assert _content(out) == _content(ref_out)


# ----------------------------------------------------------------------------- CLI
def test_cli_errors_are_one_line_exit_2(tmp_path):
    cfg = _write_config(tmp_path / "bad.yaml", accels_mps2="fast")
    proc = subprocess.run(_cli(cfg, "--out", tmp_path / "o"), capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [proc.stderr.strip()] and "accels_mps2" in proc.stderr
    good = _write_config(tmp_path / "good.yaml")
    proc = subprocess.run(_cli(good, "--out", tmp_path / "o", "--ray-address", "auto"), capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2 and "--executor ray" in proc.stderr


def test_add_parsers_registers_generate(tmp_path):
    import argparse

    from mtp_sumo.data.cli import add_parsers

    parser = argparse.ArgumentParser()
    add_parsers(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["generate", "x.yaml", "--out", "d", "--workers", "2", "--executor", "ray",
                              "--ray-address", "auto", "--limit", "10"])
    assert (args.workers, args.executor, args.ray_address, args.limit) == (2, "ray", "auto", 10)
    with pytest.raises(SystemExit):
        parser.parse_args(["generate", "x.yaml", "--out", "d", "--workers", "0"])


def test_cli_generate_with_env_injection(tmp_path):
    cfg = _write_config(tmp_path / "small.yaml")
    ids = [int(i) for i in select_ids(_config(), 30)]
    env = {**os.environ, "MTP_SUMO_INJECT_FAILURES": f"{ids[0]}:2"}
    proc = subprocess.run(_cli(cfg, "--out", tmp_path / "o", "--limit", 30, "--workers", 1, "--quiet"),
                          capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout == "" and proc.stderr.strip() == (
        f"mtp-sumo: 1 episodes failed (listed in {tmp_path / 'o' / 'manifest.json'})")
    manifest = json.loads((tmp_path / "o" / "manifest.json").read_text())
    assert [f["episode_id"] for f in manifest["failed"]["episodes"]] == [ids[0]]


# ----------------------------------------------------------------------------- executors
def _crashy(arg):
    """Kills its worker process for x == 3 always, for x == 5 the first time only (marker file)."""
    x, marker_dir = arg
    if x == 3:
        os._exit(1)
    if x == 5:
        marker = Path(marker_dir) / "five"
        if not marker.exists():
            marker.write_text("crashed once")
            os._exit(1)
    time.sleep(0.05)
    return x * 10


@pytest.mark.parametrize("kind", ["local", "ray"])
def test_a_task_that_kills_its_worker_fails_alone_and_the_rest_complete(kind, tmp_path):
    from mtp_sumo.parallel import TaskFailed, make_executor

    if kind == "ray":
        ray = pytest.importorskip("ray")
        from ray import cloudpickle

        cloudpickle.register_pickle_by_value(sys.modules[__name__])  # Ray workers cannot import tests/
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="ERROR")
    try:
        with make_executor(kind, workers=2) as ex:
            results = dict(ex.imap_unordered(_crashy, [(x, str(tmp_path)) for x in range(12)]))
    finally:
        if kind == "ray":
            ray.shutdown()
            cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    assert isinstance(results.pop(3), TaskFailed)
    assert results == {x: x * 10 for x in range(12) if x != 3}  # 5 recovered, bystanders unharmed


def _slow(x):
    time.sleep(0.05 if x == 0 else 120)
    return x


def test_ctrl_c_in_a_with_block_stops_the_workers_at_once():
    """Leaving ``with make_executor(...)`` on an exception (Ctrl-C in a benchmark) does not wait for the
    tasks in flight: they would sleep two minutes here."""
    from mtp_sumo.parallel import make_executor

    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        with make_executor("local", workers=2) as ex:
            for _, result in ex.imap_unordered(_slow, range(4)):
                assert result == 0
                raise KeyboardInterrupt
    assert time.monotonic() - t0 < 60


def _half_sent_result(_):
    """Writes the first bytes of a result message into the pool's result pipe, then stays busy: a worker
    stopped at that moment (Ctrl-C while it sends a finished chunk) leaves half a message there."""
    import struct

    frame = sys._getframe()
    while frame.f_code.co_name != "_process_worker":  # concurrent.futures' worker loop holds the pipe
        frame = frame.f_back
    os.write(frame.f_locals["result_queue"]._writer.fileno(), struct.pack("!i", 1 << 20) + b"half a result")
    time.sleep(120)


def _frames_of(thread) -> list[str]:
    frame, names = sys._current_frames().get(thread.ident), []
    while frame is not None:
        names.append(frame.f_code.co_name)
        frame = frame.f_back
    return names


def test_stopping_workers_while_one_sends_its_result_leaves_no_thread_behind():
    """The CI hang of the Ctrl-C test: the pool's manager thread waited for the rest of a message that a
    stopped worker never sent, and the interpreter's exit waits for that thread. After terminate() it is gone."""
    from mtp_sumo.parallel import LocalExecutor

    ex = LocalExecutor(1)
    ex.warmup(len, "x")
    pool = ex._get_pool()
    future = pool.submit(_half_sent_result, None)
    manager, result_pipe = pool._executor_manager_thread, pool._result_queue._writer
    try:
        deadline = time.monotonic() + 60
        while "_recv_bytes" not in _frames_of(manager):  # the manager thread is reading the half message
            assert time.monotonic() < deadline and not future.done(), "the half message never reached the parent"
            time.sleep(0.01)
        t0 = time.monotonic()
        ex.terminate()
        assert not manager.is_alive(), f"the pool's manager thread still waits: {_frames_of(manager)}"
        assert time.monotonic() - t0 < 10
        assert isinstance(future.exception(timeout=5), BrokenProcessPool)
    finally:  # were it still waiting, pytest's own exit would hang: release it
        ex.terminate()
        result_pipe.close()


def test_decentralized_episodes_draw_each_agents_driver_from_its_seed():
    """Each agent gets a profile from the config's list and that profile's traits, drawn from the episode's
    seed alone (the same spec gives the same drivers); the grid's speed and acceleration are kept."""
    from mtp_sumo.data.episode import draw_drivers

    config = _config(drivers={"regime": "decentralized", "profiles": ["normal", "aggressive"]})
    drawn = [draw_drivers(config, episode_spec(config, k)) for k in range(40)]
    assert drawn[7] == draw_drivers(config, episode_spec(config, 7))
    profiles = {p.profile for d in drawn for p in d}
    assert profiles == {"normal", "aggressive"}
    spec = episode_spec(config, 3)
    for p, v, a in zip(draw_drivers(config, spec), spec.target_speeds_mps, spec.accels_mps2):
        assert (p.target_speed_mps, p.accel_mps2) == (v, a)
    assert any(p.ignores_conflicts for d in drawn for p in d) and not all(p.ignores_conflicts for d in drawn for p in d)
    coordinated = draw_drivers(_config(drivers={"regime": "coordinated"}), spec)
    assert {p.profile for p in coordinated} == {"grid"} and not any(p.ignores_conflicts for p in coordinated)


def test_coordinated_regime_episode_runs_and_nobody_collides(runner):
    """The paper's protocol (central priority, PID speed tracking) on the same grid: episodes finish, and
    its always-yielding drivers do not collide."""
    config = _config(drivers={"regime": "coordinated"})
    r = EpisodeRunner(config, SnapshotSession(dataset_intersection(config), config.step_s, snapshot_seed=config.seed))
    try:
        statuses = [run_with_retry(r, episode_spec(config, k)).status for k in range(0, 64, 4)]
    finally:
        r.close()
    assert statuses.count(STATUS_OK) == len(statuses), statuses


@pytest.mark.slow
def test_episodes_side_by_side_give_identical_content(clean_run, tmp_path):
    """The default runs 12 episodes side by side per SUMO instance; 1 (the network itself) and 3 copies
    with 2 workers (chunks of 42 episodes instead of 48 and 40) give the same bytes."""
    out, _ = clean_run
    for copies, workers in ((1, 1), (3, 2)):
        other = tmp_path / f"copies{copies}"
        generate(_config(), other, workers=workers, limit=200, progress=False, copies=copies)
        assert _content(other) == _content(out), f"copies={copies}"
