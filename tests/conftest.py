"""Shared fixtures: repo paths, YAML writing, the bundled intersection, one-trial runs, the CLI; and
how the suite runs on several cores (pytest-xdist, ``-n auto`` in pyproject.toml):

* the tests that share a fixture of a test module scoped wider than a test (a dataset generated once
  for the module, a built wheel) go to one worker together (:func:`pytest_collection_modifyitems`), so
  that the fixture is built once;
* each numba kernel is compiled by one worker while the others wait for it and then load it from
  numba's cache (:func:`_compile_each_kernel_once`): a cold cache costs about a minute and a half
  of CPU, which every worker would otherwise spend on the same kernels at once.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import yaml

from mtp_sumo.config import parse_scenario
from mtp_sumo.network import resolve_intersection
from mtp_sumo.rollout import run_trial
from mtp_sumo.sim.session import SumoSession
from mtp_sumo.state import CAR_LENGTH_M
from mtp_sumo.trial import sample_trial

def pytest_configure(config):
    if hasattr(config, "workerinput"):  # a pytest-xdist worker
        _compile_each_kernel_once()


def _compile_each_kernel_once() -> None:
    """Make a numba compile in this process wait for any other process compiling the same function
    (one file lock per function beside numba's cache, ``NUMBA_CACHE_DIR``, which ``mtp_sumo`` sets),
    then run as before: numba looks in its cache first, so the waiter loads what the other wrote.

    numba's cache itself is safe for processes that compile and read it at once (each file is written
    to a temporary name and renamed); this only saves the repeated work. The file lock is taken under
    numba's own compiler lock, so that two threads of one process never wait for each other's file lock."""
    from filelock import FileLock
    from numba.core import sigutils
    from numba.core.compiler_lock import global_compiler_lock
    from numba.core.dispatcher import Dispatcher

    locks = Path(os.environ["NUMBA_CACHE_DIR"]) / "compile-locks"
    locks.mkdir(parents=True, exist_ok=True)
    compile_alone = Dispatcher.compile

    def compile(self, sig):
        args, _ = sigutils.normalize_signature(sig)
        if tuple(args) in self.overloads or not self._can_compile:
            return compile_alone(self, sig)
        with global_compiler_lock, FileLock(locks / f"{self.py_func.__module__}.{self.py_func.__qualname__}.lock"):
            return compile_alone(self, sig)

    Dispatcher.compile = compile


def pytest_collection_modifyitems(config, items):
    """Put the tests that share a fixture of a test module scoped wider than a test (module, class or
    session; one group per parameter of a parametrized one) in one ``xdist_group``, joining groups that
    a test links, so that ``--dist loadgroup`` builds each such fixture on one worker only. Fixtures of
    conftest.py files are not grouped on: theirs are cheap and built by each worker."""
    parent: dict[str, str] = {}

    def find(key: str) -> str:
        while parent.setdefault(key, key) != key:
            parent[key] = parent[parent[key]]
            key = parent[key]
        return key

    keys_of = {}
    for item in items:
        keys = []
        params = getattr(getattr(item, "callspec", None), "params", {})
        for name, defs in item._fixtureinfo.name2fixturedefs.items():
            fixture = defs[-1]
            if fixture.scope != "function" and fixture.baseid.endswith(".py"):
                keys.append(f"{fixture.baseid}::{name}" + (f"[{params[name]}]" if name in params else ""))
        for key in keys[1:]:
            parent[find(key)] = find(keys[0])
        keys_of[item] = keys
    for item, keys in keys_of.items():
        if keys:
            item.add_marker(pytest.mark.xdist_group(find(keys[0])))
    # the long tests first: a worker free near the end would otherwise wait for one of them on the other
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


TRAJECTORY_COLUMNS = ["time_s", "vehicle_id", "x_m", "y_m", "heading_rad", "speed_mps", "controlled_by"]


@pytest.fixture(scope="session")
def repo_root() -> Path:
    """The repository root (the folder holding scenarios/ and mtp_sumo/)."""
    return Path(__file__).resolve().parents[1]


@pytest.fixture
def write_yaml(tmp_path):
    """write_yaml(data, name="scenario.yaml") -> path of ``data`` dumped as YAML under tmp_path."""

    def write(data, name: str = "scenario.yaml") -> Path:
        path = tmp_path / name
        path.write_text(yaml.safe_dump(data, sort_keys=False))
        return path

    return write


@pytest.fixture
def copies_runner():
    """copies_runner(dataset, count) -> (specs, runner): the first ``count`` selected episodes of a dataset
    config (a dict, as in the YAML) and an EpisodeRunner on ``count`` network copies of one SUMO instance,
    closed after the test."""
    from mtp_sumo.data.config import dataset_intersection, parse_dataset
    from mtp_sumo.data.episode import EpisodeRunner
    from mtp_sumo.data.grid import episode_spec, select_ids
    from mtp_sumo.sim.session import CopiesSession

    runners = []

    def make(dataset: dict, count: int):
        config = parse_dataset(dataset)
        specs = [episode_spec(config, int(i)) for i in select_ids(config, count)]
        session = CopiesSession(dataset_intersection(config), config.step_s, n_copies=count, snapshot_seed=config.seed)
        runners.append(EpisodeRunner(config, session))
        return specs, runners[-1]

    yield make
    for runner in runners:
        runner.close()


@pytest.fixture(scope="session")
def intersection():
    """The bundled cross intersection (networks/cross.net.xml, junction C)."""
    return resolve_intersection(None, "C")


def crossing_dict(regime: str = "coordinated", ignore_conflict_prob: float = 0.0, controller: str = "autopilot",
                  agents: tuple[tuple[str, str], ...] = (("west", "east"),)) -> dict:
    """Ego south->north and agents that all reach the centre at the same free-flow time.

    Every vehicle starts 50 m from the centre on a straight movement with one fixed target speed
    (30 km/h), so their arrivals at the conflict points coincide.
    """
    return {
        "name": "crossing",
        "drivers": {"regime": regime},
        "trials": 1,
        "ego": {"arm": "south", "destination": "north", "start_distance_m": 50, "profile": "fixed",
                "controller": controller},
        "agents": [{"arm": a, "destination": d, "start_distance_m": 50, "profile": "fixed"} for a, d in agents],
        "profiles": {"fixed": {"target_speed_kmh": 30, "ignore_conflict_prob": ignore_conflict_prob}},
    }


@pytest.fixture
def crossing_scenario():
    """crossing_scenario(**kw) -> validated Scenario built from :func:`crossing_dict`."""
    return lambda **kw: parse_scenario(crossing_dict(**kw))


@pytest.fixture
def run_one_trial(intersection):
    """run_one_trial(scenario, controller=None, trial=0, seed=0) -> (spec, TrialResult, trajectory frame).

    Real libsumo, one fresh session per call, closed afterwards.
    """

    def run(scenario, controller: str | None = None, trial: int = 0, seed: int = 0):
        controller = controller or scenario.ego.controller
        spec = sample_trial(scenario, intersection, trial, run_seed=seed)
        session = SumoSession(intersection, scenario.simulation.step_s)
        try:
            result = run_trial(session, scenario, intersection, spec, controller, record=True)
        finally:
            session.close()
        frame = pd.DataFrame(result.trajectory, columns=TRAJECTORY_COLUMNS)
        return spec, result, frame

    return run


def front_bumper(frame: pd.DataFrame) -> np.ndarray:
    """(N, 2) front-bumper positions from the recorded footprint centres and headings."""
    half = 0.5 * CAR_LENGTH_M
    return np.stack([frame["x_m"] + half * np.cos(frame["heading_rad"]),
                     frame["y_m"] + half * np.sin(frame["heading_rad"])], axis=1)


def arc_length_on(movement, points: np.ndarray, step_m: float = 0.01) -> np.ndarray:
    """Arc length s along ``movement``'s path of the path point nearest each of ``points`` (N, 2)."""
    ss = np.arange(0.0, movement.length_m, step_m)
    path = movement.position(ss)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        out[i] = ss[np.argmin(np.sum((path - p) ** 2, axis=1))]
    return out


@pytest.fixture(scope="session")
def traj_tools():
    """Namespace with ``front_bumper(frame)`` and ``arc_length_on(movement, points)``."""
    return SimpleNamespace(front_bumper=front_bumper, arc_length_on=arc_length_on)


@pytest.fixture
def run_cli(tmp_path):
    """run_cli(*args, env_drop=(), cwd=tmp_path) -> CompletedProcess of ``python -m mtp_sumo.cli ...``."""

    def run(*args: str, env_drop: tuple[str, ...] = (), cwd: Path | None = None, timeout: float = 120):
        env = {k: v for k, v in os.environ.items() if k not in env_drop}
        return subprocess.run([sys.executable, "-m", "mtp_sumo.cli", *map(str, args)], cwd=cwd or tmp_path,
                              env=env, capture_output=True, text=True, timeout=timeout)

    return run


# ----------------------------------------------------------------------------- synthetic flow datasets
#: a flow dataset config on the bundled cross (100 m arms): cars enter 90 m out, recorded within 60 m
FLOW_DATASET = {
    "name": "synthetic-flows", "episodes": 3, "duration_s": 40.0, "recording_radius_m": 60.0, "seed": 5,
    "shard_size": 2,
    "traffic": {"warmup_s": 5.0, "entry_distance_m": 90.0, "violator_share": 0.2,
                "flows": [{"from": "south", "to": "north", "veh_per_hour": 400},
                          {"from": "west", "to": "east", "veh_per_hour": 300},
                          {"from": "east", "to": "south", "veh_per_hour": 200},
                          {"from": "north", "to": "west", "veh_per_hour": 200}]},
}


def synthetic_flow_episode(config, intersection, episode_id: int):
    """A flow-like episode without SUMO: the config's cars (:func:`mtp_sumo.trial.draw_traffic`) drive their
    movements' paths at their target speeds, each held back to keep 2.5 s behind the car ahead on its
    movement, and are recorded as the store expects (after the warm-up, within the recording radius); cars
    enter and leave the window at different steps."""
    from mtp_sumo.data.flows import FlowEpisodeResult, RecordedCar, flow_episode_spec, in_recording_window
    from mtp_sumo.trial import draw_traffic

    spec = flow_episode_spec(config, episode_id)
    scenario = config.scenario()
    dt = config.step_s
    steps = int(round(config.episode_s / dt))
    time_s = dt * np.arange(1, steps + 1)
    first_recorded = int(round(config.traffic.warmup_s / dt))
    last_entry: dict[tuple[int, int], float] = {}
    cars = []
    for v in draw_traffic(scenario, intersection, spec.seed):
        movement = intersection.movements[v.movement]
        t0 = max(v.depart_time_s, last_entry.get(v.movement, -1e9) + 2.5)
        last_entry[v.movement] = t0
        s = v.start_s + v.params.target_speed_mps * (time_s - t0) - 0.5 * CAR_LENGTH_M
        on = (time_s >= t0) & (s < movement.length_m - 1.0)
        xy = movement.position(np.clip(s, 0.0, movement.length_m))
        recorded = on & in_recording_window(xy, config.recording_radius_m)
        recorded[:first_recorded] = False
        idx = np.flatnonzero(recorded)
        if len(idx) == 0:
            continue
        idx = idx[: np.argmax(np.diff(np.r_[idx, 10**9]) != 1) + 1]  # the first run of consecutive steps
        heading = movement.heading(np.clip(s[idx], 0.0, movement.length_m))
        traj = np.column_stack([xy[idx], heading, np.full(len(idx), v.params.target_speed_mps)])
        cars.append(RecordedCar(vehicle=v, first_step=int(idx[0]), traj=traj))
    return FlowEpisodeResult(spec=spec, status="ok", cars=tuple(cars), time_s=time_s)


def write_flow_dataset(root: Path, config, results) -> Path:
    """A dataset folder of ``results`` written by the store's own functions (shards of ``shard_size``)."""
    from mtp_sumo.data.store import (build_manifest, episode_rows, read_shard_info, shard_path, write_manifest,
                                     write_shard)

    shards = []
    for k in range(0, len(results), config.shard_size):
        block = results[k:k + config.shard_size]
        meta = {"config_hash": config.config_hash, "limit": None, "shard": k // config.shard_size,
                "episode_ids": [r.spec.episode_id for r in block], "kept": len(block), "pruned": [], "failed": [],
                "mode_counts": {}}
        path = shard_path(root, k // config.shard_size)
        path.parent.mkdir(parents=True, exist_ok=True)
        digest = write_shard(path, episode_rows(block), meta)
        info = read_shard_info(path)
        shards.append(info.__class__(**{**info.__dict__, "sha256": digest}))
    write_manifest(root, build_manifest(config, None, config.episodes, len(results), shards))
    return root


@pytest.fixture(scope="session")
def flow_dataset(tmp_path_factory, intersection):
    """A synthetic flow dataset folder: namespace with ``root``, ``config`` and the ``results`` written."""
    from mtp_sumo.data.config import parse_dataset

    config = parse_dataset(FLOW_DATASET)
    results = [synthetic_flow_episode(config, intersection, k) for k in range(config.episodes)]
    root = write_flow_dataset(tmp_path_factory.mktemp("flows") / "ds", config, results)
    return SimpleNamespace(root=root, config=config, results=results)
