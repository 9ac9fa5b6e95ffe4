"""The navigation trial's step (ClosedLoop over mtp_sumo.sim.kernels.trial_step, the one implementation):
trajectories, collisions (SUMO's and the boxes', the ego's and the background's), arrivals, take-over and
hand-back, minimum distances, the planners' logs and every observation a controller is handed, with cars
that depart late and cars that leave the network, on the bundled cross and on a real T junction, with
the decentralized drivers (in the kernel) and the coordinated ones (Python, after it), pinned as digests;
and trials started from the t = 0 snapshot (trial_session) are the trials SUMO reloaded with their seeds
gives.

The digests were measured with the closed loop's former Python path of every step and its compiled twin,
which agreed bit for bit, before the Python path was removed."""

from __future__ import annotations

import dataclasses
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from mtp_sumo.config import DriverRegime, load_scenario
from mtp_sumo.network import resolve_intersection
from mtp_sumo.plan import EgoCommand
from mtp_sumo.rollout import ClosedLoop, run_trial
from mtp_sumo.sim.session import SumoSession
from mtp_sumo.trial import sample_trial

ROOT = Path(__file__).resolve().parents[1]

#: SHA-256 prefixes of the trials' results (every field but the planners' wall times), trials 0, 1, ...
#: MTPnav's re-pinned when the bundled three-agent MTP was fine-tuned on traffic (before: cd48dd4927785dcc)
GOLDEN_TRIALS = {
    ("four_agent_hard", "decentralized", "autopilot", 12): "839f0226f5795412",
    ("four_agent_hard", "decentralized", "mpc", 5): "34a2cabe11076ed1",
    ("three_agent_easy", "decentralized", "mpc", 4): "f259faa230a5950f",
    ("three_agent_hard", "decentralized", "mtpnav", 2): "9015d7e75ef87069",
    ("four_agent_hard", "coordinated", "autopilot", 8): "327a8011534fa0e2",
    ("three_agent_hard", "coordinated", "mpc", 4): "4e47b251167b2592",
}
#: the real T junction with its cars departing late (0.5 + i .. 2 + i s)
GOLDEN_LATE = {("decentralized", "autopilot", 4): "9733098335f4d682", ("decentralized", "mpc", 2): "0560ff585bea8a99",
               ("coordinated", "autopilot", 4): "076cd971480e6921", ("coordinated", "mpc", 2): "173371085d66724d"}
#: a caller-driven ego's states and observations, step by step (three trials of three_agent_hard)
GOLDEN_OBSERVATIONS = {"decentralized": "a6f1eaed8184b080", "coordinated": "a1d33b4c947b99d7"}
#: the environment's observations, rewards and ends over 150 random actions. Re-pinned when the observation
#: became mtp_sumo.features' (distances and times to the conflict zones, the most relevant cars) and the
#: collision weight 10 (before: 4eb9f6fb1552388d); the episodes' ends, times and other reward terms were
#: the same before and after
GOLDEN_ENV = "5fec27758565c818"


def _digest(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _comparable(result) -> str:
    """Every field of a TrialResult but the planners' wall times."""
    d = dataclasses.asdict(result)
    d.pop("planning_runtimes_s")
    for entry in d["planning_log"]:
        entry.pop("runtime_ms", None)
    return repr(d)


def _regime(scenario, regime: str):
    return scenario.model_copy(update={"drivers": scenario.drivers.model_copy(update={"regime": DriverRegime(regime)})})


def _trials(scenario, controller: str, trials: int):
    intersection = resolve_intersection(scenario.network.net_file, scenario.network.junction)
    session = SumoSession(intersection, scenario.simulation.step_s)
    try:
        return [run_trial(session, scenario, intersection, sample_trial(scenario, intersection, i), controller)
                for i in range(trials)]
    finally:
        session.close()


def _left_early(result) -> bool:
    """A car's last recorded step is before the trial's last: it left the network."""
    end = result.trajectory[-1][0]
    last: dict[str, float] = {}
    for row in result.trajectory:
        last[row[1]] = row[0]
    return any(t < end - 1e-6 for t in last.values())


@pytest.mark.parametrize("name, regime, controller, trials", sorted(GOLDEN_TRIALS))
def test_trials_are_the_pinned_trials(name, regime, controller, trials):
    scenario = _regime(load_scenario(ROOT / "scenarios" / f"{name}.yaml"), regime)
    results = _trials(scenario, controller, trials)
    assert _digest("".join(map(_comparable, results))) == GOLDEN_TRIALS[(name, regime, controller, trials)]
    # what the trials went through, so that each part of the step was pinned
    if controller == "autopilot" and regime == "coordinated":  # the central priority: nobody collides
        assert not any(r.collisions for r in results) and all(r.arrived for r in results)
    elif controller == "autopilot":
        events = [e for r in results for e in r.collisions]
        assert {e.source for e in events if e.involves_ego} == {"sumo", "geometric"}
        assert any(r.background_collisions for r in results)
        assert any(r.arrived for r in results) and any(_left_early(r) for r in results if r.arrived)
    else:
        assert any(not math.isnan(r.handback_time_s) for r in results)
        assert all(r.planning_runtimes_s for r in results)
        if controller == "mtpnav":
            assert all(r.planning_log for r in results)


@pytest.mark.parametrize("regime, controller, trials", sorted(GOLDEN_LATE))
def test_cars_that_depart_late_and_a_real_t_junction(regime, controller, trials):
    scenario = load_scenario(ROOT / "scenarios" / "real" / "drt_t_junction.yaml")
    agents = [a.model_copy(update={"depart_time_s": (0.5 + i, 2.0 + i)}) for i, a in enumerate(scenario.agents)]
    late = _regime(scenario.model_copy(update={"agents": agents}), regime)
    results = _trials(late, controller, trials)
    assert _digest("".join(map(_comparable, results))) == GOLDEN_LATE[(regime, controller, trials)]
    for result in results:
        first = {}
        for row in result.trajectory:
            first.setdefault(row[1], row[0])
        assert max(first.values()) > 1.0  # a car that entered late


@pytest.mark.parametrize("regime", sorted(GOLDEN_OBSERVATIONS))
def test_every_observation_is_the_pinned_one(regime):
    """A caller-driven ego (as the Gymnasium environment drives it): the states and observations, step by step."""
    scenario = _regime(load_scenario(ROOT / "scenarios" / "three_agent_hard.yaml"), regime)
    intersection = resolve_intersection(scenario.network.net_file, scenario.network.junction)
    session = SumoSession(intersection, scenario.simulation.step_s)
    parts, controlled = [], 0
    try:
        for trial in range(3):
            spec = sample_trial(scenario, intersection, trial)
            loop = ClosedLoop(session, scenario, intersection, spec, None, "env", record=False, takes_over=True)
            loop.reset()
            assert loop._step.compiled_drivers == (regime == "decentralized")  # else Python, after the kernel
            while not loop.done:
                obs = loop.advance()
                parts.append(repr(sorted(loop.states.items())))
                if obs is not None:
                    controlled += 1
                    parts.append(repr((obs.time_s, obs.ego, obs.others, list(obs.history))))
                    parts += [repr((a.dtype.str, a.tolist())) for a in obs.history.values()]
                    loop.apply(EgoCommand(speed_mps=max(0.0, obs.ego.speed_mps - 0.3)))
            parts.append(_comparable(loop.finish()))
    finally:
        session.close()
    assert controlled > 30
    assert _digest("".join(parts)) == GOLDEN_OBSERVATIONS[regime]


def test_trials_start_from_the_snapshot_where_sumo_draws_nothing():
    """Built-in profiles: every trial restores the t = 0 state instead of reloading SUMO with its seed, and
    comes out as with the reload. A profile with SUMO's own randomness gets the reload with the seed."""
    from mtp_sumo.config import DriverProfile
    from mtp_sumo.sim.session import SnapshotSession, trial_session

    scenario = load_scenario(ROOT / "scenarios" / "four_agent_hard.yaml")
    intersection = resolve_intersection(scenario.network.net_file, scenario.network.junction)
    session = trial_session(intersection, 0.1, scenario.all_profiles())
    reload = SumoSession(intersection, 0.1)
    try:
        assert isinstance(session, SnapshotSession)
        for controller in ("autopilot", "mpc"):
            for k in range(6):
                spec = sample_trial(scenario, intersection, k)
                assert (_comparable(run_trial(session, scenario, intersection, spec, controller))
                        == _comparable(run_trial(reload, scenario, intersection, spec, controller))), (controller, k)
    finally:
        session.close()
        reload.close()
    assert not any(p.sumo_draws_random for p in scenario.all_profiles().values())
    assert DriverProfile(target_speed_kmh=(20, 30), car_following_model="Krauss", imperfection=(0, 0.3)).sumo_draws_random
    assert DriverProfile(target_speed_kmh=(20, 30)).sumo_draws_random  # EIDM with SUMO's own error defaults
    assert not DriverProfile(target_speed_kmh=(20, 30), car_following_model="IDM").sumo_draws_random
    noisy = {"noisy": DriverProfile(target_speed_kmh=(20, 30), car_following_model="Krauss", imperfection=(0.2, 0.5))}
    other = trial_session(intersection, 0.1, {**scenario.all_profiles(), **noisy})
    try:
        assert type(other) is SumoSession
    finally:
        other.close()


def test_a_car_sumo_never_inserts_is_an_error_naming_it(intersection, monkeypatch):
    from mtp_sumo.sim.session import SumoError

    scenario = load_scenario(ROOT / "scenarios" / "three_agent_hard.yaml")
    spec = sample_trial(scenario, intersection, 0)
    add = SumoSession.add_vehicle

    def add_then_withdraw(self, vehicle):  # agent1 is withdrawn before it departs: it never appears
        add(self, vehicle)
        if vehicle.vehicle_id == "agent1":
            self.sumo.vehicle.remove(self.fixed_state("agent1")[0])

    monkeypatch.setattr(SumoSession, "add_vehicle", add_then_withdraw)
    session = SumoSession(intersection, 0.1)
    try:
        with pytest.raises(SumoError, match=r"did not insert vehicle agent1 at its departure time 0 s \([0-9.]+ m "
                           r"before the centre, on lane \S+ at [0-9.]+ m, at [0-9.]+ m/s\): .*start_distance_m"):
            run_trial(session, scenario, intersection, spec, "autopilot")
    finally:
        session.close()


def test_the_environment_gives_the_pinned_episodes():
    import gymnasium as gym

    import mtp_sumo.env  # noqa: F401

    env = gym.make("mtp_sumo/Intersection-v0", scenario=str(ROOT / "scenarios" / "three_agent_hard.yaml"))
    try:
        obs, _ = env.reset(seed=3)
        seen, rng = [obs], np.random.default_rng(0)
        for _ in range(150):
            obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 1).astype(np.float32))
            seen += [obs, reward, terminated, truncated, info["time_s"]]
            if terminated or truncated:
                seen.append(env.reset()[0])
    finally:
        env.close()
    assert sum(1 for x in seen if x is True) >= 2  # episodes ended and the environment was reset
    assert _digest(repr([np.asarray(x).tolist() for x in seen])) == GOLDEN_ENV


@pytest.mark.parametrize("name, controller, kinematic", [("four_agent_hard", "autopilot", False),
                                                        ("three_agent_hard", "mpc", True),
                                                        ("flows/cross_heavy", "autopilot", False)])
def test_what_the_session_does_not_ask_sumo_again_changes_no_trial(name, controller, kinematic, monkeypatch):
    """SumoSession.read reuses a stopped car's values and a moving car's lane (sim/session.py): trials, a
    kinematic ego placed with moveToXY and a heavy flow's included, are the same when SUMO is asked every
    value of every car at every step."""
    from mtp_sumo.config import ControlMode, scenario_intersection

    scenario = load_scenario(ROOT / "scenarios" / f"{name}.yaml")
    if kinematic:
        scenario = scenario.model_copy(update={"ego": scenario.ego.model_copy(
            update={"control_mode": ControlMode.kinematic})})
    if scenario.traffic is not None:  # a short warm-up and limit: the flow's queues are there after 40 s
        scenario = scenario.model_copy(update={
            "traffic": scenario.traffic.model_copy(update={"warmup_s": 40.0}),
            "simulation": scenario.simulation.model_copy(update={"time_limit_s": 20.0})})
    intersection = scenario_intersection(scenario)
    runs = []
    for reuse in (True, False):
        monkeypatch.setattr(SumoSession, "reuse_unchanged", reuse)
        session = SumoSession(intersection, scenario.simulation.step_s, profiles=scenario.all_profiles())
        try:
            results = [run_trial(session, scenario, intersection, sample_trial(scenario, intersection, i), controller)
                       for i in range(3)]
        finally:
            session.close()
        runs.append("".join(map(_comparable, results)))
    assert runs[0] == runs[1]
    if kinematic:
        assert all(not math.isnan(r.takeover_time_s) for r in results)  # moveToXY placed the ego
