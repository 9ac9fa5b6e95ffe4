"""Trials side by side (:func:`mtp_sumo.rollout.run_trials_side_by_side`, ``run_scenario(copies=K)``): K trials in
one SUMO instance on K copies of the network give the files of the same trials run one at a time, byte for
byte: results, collisions, vehicles, every recorded row and MTPnav's planning log. A trial's own SUMO error
fails it alone; a failure of SUMO's shared step runs the unfinished trials again alone. Each trial's MTP
predictor has its own latent generator (``Predictor.seeded``)."""

from __future__ import annotations

import filecmp

import numpy as np
import pandas as pd
import pytest
import yaml

from mtp_sumo.config import ConfigError, load_scenario, parse_scenario
from mtp_sumo.experiments.run import run_scenario
from mtp_sumo.rollout import DEFAULT_TRIAL_COPIES, default_trial_copies, side_by_side_blocker
from mtp_sumo.sim.session import CopiesSession, SumoError

from conftest import crossing_dict

QUIET = dict(progress=False, echo=lambda line: None)


def _run(scenario, controller, trials, copies, out, **kw):
    return run_scenario(scenario, controller, trials, 7, out, copies=copies, **QUIET, **kw)


def _assert_same_files(a, b):
    for name in ("results.csv", "collisions.csv", "vehicles.csv"):
        assert filecmp.cmp(a / name, b / name, shallow=False), name
    pd.testing.assert_frame_equal(pd.read_parquet(a / "trajectories.parquet"),
                                  pd.read_parquet(b / "trajectories.parquet"))
    if (a / "planning.parquet").exists():
        drop = ["runtime_ms"]  # wall clock
        pd.testing.assert_frame_equal(pd.read_parquet(a / "planning.parquet").drop(columns=drop),
                                      pd.read_parquet(b / "planning.parquet").drop(columns=drop))
    else:
        assert not (b / "planning.parquet").exists()


@pytest.mark.parametrize("name,controller,trials", [("four_agent_hard", "autopilot", 10), ("four_agent_hard", "mpc", 7),
                                                    ("three_agent_hard", "mtpnav", 5)])
def test_side_by_side_writes_the_files_of_one_trial_at_a_time(repo_root, tmp_path, name, controller, trials):
    """Batches of 4 (the last one partial) against one at a time: the same bytes, with collisions, arrivals
    and take-overs among the trials."""
    scenario = load_scenario(repo_root / "scenarios" / f"{name}.yaml")
    alone = _run(scenario, controller, trials, 1, tmp_path / "alone")
    side = _run(scenario, controller, trials, 4, tmp_path / "side")
    _assert_same_files(tmp_path / "alone", tmp_path / "side")
    pd.testing.assert_frame_equal(alone, side)
    assert (alone["error"].fillna("") == "").all()
    assert alone["arrived"].any()
    if controller != "mtpnav":
        assert alone["collided"].any()  # the stock hard scenarios collide now and then without MTPnav
    if controller != "autopilot":
        assert alone["takeover_time_s"].notna().all()


def test_late_departures_side_by_side(repo_root, tmp_path):
    """Cars that enter the network seconds after the start (a copy's clock is the shared one)."""
    scenario = load_scenario(repo_root / "scenarios" / "three_agent_hard.yaml")
    agents = tuple(a.model_copy(update={"depart_time_s": (0.5 + i, 2.0 + i)}) for i, a in enumerate(scenario.agents))
    late = scenario.model_copy(update={"agents": agents})
    _run(late, "mpc", 6, 1, tmp_path / "alone")
    _run(late, "mpc", 6, 3, tmp_path / "side")
    _assert_same_files(tmp_path / "alone", tmp_path / "side")
    vehicles = pd.read_csv(tmp_path / "side" / "vehicles.csv")
    first_seen = pd.read_parquet(tmp_path / "side" / "trajectories.parquet").groupby(["trial", "vehicle_id"])[
        "time_s"].min()
    assert vehicles["depart_time_s"].max() > 1.0 and first_seen.max() > 1.0


@pytest.mark.parametrize("copies", [1, 3])
def test_a_trials_own_sumo_error_fails_it_alone(repo_root, copies):
    """A real TraCIException raised at trial 1's start (in its copy): that row's error; the others as without it."""
    scenario = load_scenario(repo_root / "scenarios" / "two_agent_hard.yaml")

    def hook(session, trial):
        if trial == 1:
            session.sumo.vehicle.setSpeed("no_such_vehicle", 1.0)

    faulty = _run(scenario, "mpc", 5, copies, None, trial_hook=hook)
    clean = _run(scenario, "mpc", 5, copies, None)
    errors = faulty["error"].fillna("").tolist()
    assert "no_such_vehicle" in errors[1] and errors.count("") == 4
    pd.testing.assert_frame_equal(faulty.drop(index=1), clean.drop(index=1))


def test_a_car_sumo_never_inserts_fails_its_trial_alone_as_one_at_a_time(repo_root, monkeypatch):
    """Trial 2's agent1 is withdrawn before it departs (the error raised mid-trial, in the loop): the same row
    error side by side as one at a time, and the other trials as without it."""
    from mtp_sumo.sim.session import SumoSession

    scenario = load_scenario(repo_root / "scenarios" / "three_agent_hard.yaml")
    add = SumoSession.add_vehicle

    def add_then_withdraw(self, vehicle):
        add(self, vehicle)
        if getattr(self, "withdraw", False) and vehicle.vehicle_id == "agent1":
            self.sumo.vehicle.remove(self.fixed_state("agent1")[0])

    def hook(session, trial):
        session.withdraw = trial == 2

    monkeypatch.setattr(SumoSession, "add_vehicle", add_then_withdraw)
    alone = _run(scenario, "mpc", 5, 1, None, trial_hook=hook)
    side = _run(scenario, "mpc", 5, 3, None, trial_hook=hook)
    pd.testing.assert_frame_equal(alone, side)
    errors = side["error"].fillna("").tolist()
    assert "did not insert vehicle agent1" in errors[2] and errors.count("") == 4


def test_a_failing_shared_step_runs_the_unfinished_trials_again_alone(repo_root, monkeypatch):
    """SUMO's step for every copy fails once, mid-batch: the trials still running are run alone and every
    trial's result is as without the failure; the next batch runs side by side again."""
    scenario = load_scenario(repo_root / "scenarios" / "four_agent_hard.yaml")
    clean = _run(scenario, "mpc", 6, 1, None)
    real_step, steps = CopiesSession.step, {"n": 0}

    def flaky_step(self):
        steps["n"] += 1
        if steps["n"] == 40:
            raise SumoError("injected: SUMO's step failed")
        real_step(self)

    monkeypatch.setattr(CopiesSession, "step", flaky_step)
    flaky = _run(scenario, "mpc", 6, 4, None)
    pd.testing.assert_frame_equal(flaky, clean)
    assert steps["n"] > 60  # the second batch (trials 4 and 5) ran on the copies after the failure


def test_the_default_and_what_blocks_side_by_side(repo_root, intersection, monkeypatch):
    scenario = load_scenario(repo_root / "scenarios" / "three_agent_hard.yaml")
    assert default_trial_copies(scenario, "mtpnav", intersection) == DEFAULT_TRIAL_COPIES > 1
    assert default_trial_copies(scenario, "mtpnav", intersection, gui=True) == 1
    assert "sumo-gui" in side_by_side_blocker(scenario, "autopilot", gui=True)
    kinematic = parse_scenario(_kinematic(repo_root))
    assert "moveToXY" in side_by_side_blocker(kinematic, "mpc")
    assert "plug-in" in side_by_side_blocker(scenario, "my_module:MyPlanner")
    assert side_by_side_blocker(scenario, "autopilot") is None
    noisy = parse_scenario(crossing_dict())  # EIDM with SUMO's own error sigmas
    assert "random" in side_by_side_blocker(noisy, "autopilot")
    monkeypatch.setattr("mtp_sumo.rollout.SIDE_BY_SIDE_MAX_NET_BYTES", 1000)  # the cross is 9 kB
    assert default_trial_copies(scenario, "mtpnav", intersection) == 1
    with pytest.raises(ConfigError, match="^copies: .*moveToXY.*use copies 1$"):
        run_scenario(kinematic, "mpc", 2, 0, None, copies=2, **QUIET)
    with pytest.raises(ConfigError, match="^copies: must be at least 1, got 0$"):
        run_scenario(scenario, "mpc", 2, 0, None, copies=0, **QUIET)


def test_side_by_side_starts_no_session_for_trials_alone(repo_root, monkeypatch):
    """The session of trials alone is built only when a trial runs alone: never when all run side by side."""
    import mtp_sumo.experiments.run as run_module

    built, real = [], run_module.trial_session
    monkeypatch.setattr(run_module, "trial_session", lambda *a, **kw: built.append(1) or real(*a, **kw))
    scenario = load_scenario(repo_root / "scenarios" / "two_agent_hard.yaml")
    side = _run(scenario, "autopilot", 5, 5, None)
    assert built == []
    alone = _run(scenario, "autopilot", 5, 1, None)
    assert built == [1]
    pd.testing.assert_frame_equal(side, alone)


def test_cli_rejects_copies_it_cannot_use(run_cli, write_yaml, repo_root):
    proc = run_cli("run", repo_root / "scenarios" / "two_agent_hard.yaml", "--copies", "0", "--quiet")
    assert proc.returncode == 2 and proc.stderr.strip().splitlines() == [
        "mtp-sumo: error: --copies: must be at least 1, got 0"]
    kinematic = write_yaml(_kinematic(repo_root))
    proc = run_cli("run", kinematic, "--copies", "2", "--controller", "mpc", "--quiet")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
    assert "--copies" in proc.stderr and "moveToXY" in proc.stderr


def test_seeded_predictors_draw_as_each_would_alone():
    """Two trials' predictors interleaved give what each gives alone; the shared predictor is untouched."""
    from mtp_sumo.predict import Predictor

    shared = Predictor.bundled(2, samples=30)
    state = shared.generator.get_state().clone()
    rng = np.random.default_rng(0)
    scenes = [rng.normal(size=(2, 15, 4)).astype(np.float32) * 5 for _ in range(3)]
    origins = np.array([0, 1])

    def calls(predictor, scene_order):
        return [predictor.predict(scenes[i], origins) for i in scene_order]

    alone_a, alone_b = calls(shared.seeded(11), [0, 1, 2]), calls(shared.seeded(12, latent_temperature=2.5), [2, 1, 0])
    a, b = shared.seeded(11), shared.seeded(12, latent_temperature=2.5)
    together = [(a.predict(scenes[i], origins), b.predict(scenes[2 - i], origins)) for i in range(3)]
    for (pa, pb), qa, qb in zip(together, alone_a, alone_b):
        for p, q in ((pa, qa), (pb, qb)):
            np.testing.assert_array_equal(p.probabilities, q.probabilities)
            np.testing.assert_array_equal(p.trajectories, q.trajectories)
    assert b.latent_temperature == 2.5 and shared.latent_temperature == 1.0
    assert torch_equal(shared.generator.get_state(), state)
    with pytest.raises(ValueError):
        shared.seeded(1, latent_temperature=0.0)


def _kinematic(repo_root) -> dict:
    """three_agent_hard with the ego placed by moveToXY."""
    data = yaml.safe_load((repo_root / "scenarios" / "three_agent_hard.yaml").read_text())
    data["ego"]["control_mode"] = "kinematic"
    return data


def torch_equal(a, b) -> bool:
    import torch

    return bool(torch.equal(a, b))


def test_each_trial_reports_when_it_is_done(repo_root, intersection):
    """``on_done(i)`` once per trial, as it finishes (the progress bar), the errored one included."""
    from mtp_sumo.rollout import run_trials_side_by_side
    from mtp_sumo.trial import sample_trial

    scenario = load_scenario(repo_root / "scenarios" / "two_agent_hard.yaml")
    specs = [sample_trial(scenario, intersection, k) for k in range(4)]
    owner = CopiesSession(intersection, scenario.simulation.step_s, n_copies=4, profiles=scenario.all_profiles())
    done: list[int] = []

    def hook(copy, trial):
        if trial == 3:
            copy.sumo.vehicle.setSpeed("no_such_vehicle", 1.0)

    try:
        outcomes = run_trials_side_by_side(owner, scenario, intersection, specs, "autopilot", before_trial=hook,
                                           on_done=done.append)
    finally:
        owner.close()
    assert done[0] == 3 and sorted(done) == [0, 1, 2, 3]  # the failed start first, the others as they end
    assert isinstance(outcomes[3], Exception) and all(o.trial == k for k, o in enumerate(outcomes[:3]))


def test_trial_numbers_are_checked_before_anything_runs():
    from mtp_sumo.experiments.run import trial_numbers

    assert trial_numbers(3) == [0, 1, 2]
    assert trial_numbers([17, 3, 17]) == [3, 17]
    for bad in (0, -2, [], [3, -1]):
        with pytest.raises(ValueError):
            trial_numbers(bad)
