"""MTPnav in the loop: cost terms on literal trajectories, the planner with the bundled model in SUMO."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from mtp_sumo.network import resolve_intersection
from mtp_sumo.plan.costs import CostWeights, collision, headings_from_positions, mode_costs

ROOT = Path(__file__).resolve().parents[1]


def _straight(x0, y0, vx, vy, steps=25, dt=0.1):
    t = dt * np.arange(1, steps + 1)
    return np.stack([x0 + vx * t, y0 + vy * t], axis=-1)


def test_collision_term_counts_only_the_colliding_mode():
    """Two modes with the same ego path: in mode 0 the other car crosses with it, in mode 1 it waits."""
    ego = _straight(1.6, -8.0, 0.0, 8.0)  # north through the centre in 2.5 s
    crossing = _straight(-8.0, -1.6, 8.0, 0.0)  # east, reaches the ego's lane together with it
    waiting = np.repeat(np.array([[-15.0, -1.6]]), 25, axis=0)
    ego_xy = np.stack([ego, ego])
    others = np.stack([crossing[None], waiting[None]])
    h_ego = headings_from_positions(ego_xy, np.full(2, np.pi / 2))
    h_oth = headings_from_positions(others, np.zeros((2, 1)))
    c = collision(ego_xy, h_ego, others, h_oth, discount=1.0, margin_m=0.0)
    assert c[0] > 0 and c[1] == 0


def test_compiled_headings_and_positions_match_their_numpy_definitions():
    """The planner's compiled ``headings_from_positions`` and ``Movement.position`` against their numpy
    definitions: held headings over standstills (exactly the previous value), any leading shape, an empty
    batch; positions at the knots, between them and clamped beyond both ends (the same bits)."""
    import reference

    rng = np.random.default_rng(3)
    for shape in ((12, 25, 2), (3, 4, 25, 2), (25, 2), (0, 25, 2)):
        xy = np.cumsum(rng.normal(0.3, 0.4, shape), axis=-2)
        xy[..., 5:9, :] = xy[..., 4:5, :]  # standing still for four steps
        init = rng.uniform(-3, 3, shape[:-2]) if len(shape) > 2 else 0.7
        got, want = headings_from_positions(xy, init), reference.headings_from_positions(xy, init)
        assert got.shape == want.shape == shape[:-1]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)  # libm's atan2 either way
        assert (got[..., 5:9] == got[..., 4:5]).all()
    inter = resolve_intersection(None, "C")
    for m in inter.movements.values():
        s = np.concatenate([rng.uniform(-20, m.length_m + 20, 500), m.s])
        for arr in (s, s[:400].reshape(20, 20), float(s[0])):
            got, want = m.position(arr), reference.position(m, arr)
            assert got.shape == want.shape and np.array_equal(got, want)
            got, want = m.heading(arr), reference.heading(m, arr)
            assert got.shape == want.shape and np.array_equal(got, want)


def test_compiled_mpc_speeds_match_the_numpy_loop():
    """MPC's speed integration, compiled: the numpy loop's values bit for bit (clamped at 0 and v_max)."""
    from mtp_sumo.plan.mpc import integrate_speeds

    rng = np.random.default_rng(5)
    accel = rng.uniform(-6.0, 3.0, (121, 30))
    accel[:20] = rng.uniform(0.5, 3.0, (20, 30))  # profiles that reach v_max
    v0, dt, v_max = 4.3, 0.1, 8.5
    want = np.empty_like(accel)
    v = np.full(accel.shape[0], v0)
    for t in range(accel.shape[1]):
        v = np.clip(v + accel[:, t] * dt, 0.0, v_max)
        want[:, t] = v
    got = integrate_speeds(accel, v0, dt, v_max)
    assert np.array_equal(got, want)
    assert (got == 0.0).any() and (got == v_max).any()


def test_mode_costs_prefer_the_safe_likely_mode():
    """J picks the collision-free mode even when the colliding one is more probable."""
    path = resolve_intersection(None, "C").movement("south", "north")
    ego = _straight(1.6, -8.0, 0.0, 8.0)
    crossing = _straight(-8.0, -1.6, 8.0, 0.0)
    waiting = np.repeat(np.array([[-15.0, -1.6]]), 25, axis=0)
    costs = mode_costs(np.stack([ego, ego]), np.stack([crossing[None], waiting[None]]), np.array([0.7, 0.3]),
                       path, 0.1, CostWeights(), np.pi / 2, np.zeros(1), collision_against="mode")
    assert costs["total"][1] < costs["total"][0]
    assert costs["probability"][0] == pytest.approx(1 / 0.7)
    assert costs["reference"][1] < 1e-6  # the ego drives exactly on its lane centre


def test_expected_collision_yields_to_a_driver_who_may_not():
    """Mode 0 (p 0.7): the ego goes first and the other waits; mode 1 (p 0.3): the ego waits and the other
    crosses. Per mode (the paper) both are collision-free and the likelier mode 0 wins; against every
    mode's others (the default) going first collides with probability 0.3, so the ego waits."""
    path = resolve_intersection(None, "C").movement("south", "north")
    ego_go = _straight(1.6, -8.0, 0.0, 8.0)
    ego_wait = np.repeat(np.array([[1.6, -12.0]]), 25, axis=0)
    crossing = _straight(-8.0, -1.6, 8.0, 0.0)
    waiting = np.repeat(np.array([[-15.0, -1.6]]), 25, axis=0)
    args = (np.stack([ego_go, ego_wait]), np.stack([waiting[None], crossing[None]]), np.array([0.7, 0.3]),
            path, 0.1, CostWeights(), np.pi / 2, np.zeros(1))
    per_mode = mode_costs(*args, collision_against="mode")
    assert (per_mode["collision"] == 0).all() and np.argmin(per_mode["total"]) == 0
    expected = mode_costs(*args)
    assert expected["collision"][0] > 0 and expected["collision"][1] == 0
    assert np.argmin(expected["total"]) == 1


def test_mtpnav_drives_the_ego_with_the_bundled_model(tmp_path):
    """`run --controller mtpnav` on the bundled two-agent model: the ego is taken over and handed back,
    the planning log and latency are written."""
    out = tmp_path / "run"
    proc = subprocess.run([sys.executable, "-m", "mtp_sumo.cli", "run", str(ROOT / "scenarios/two_agent_hard.yaml"),
                           "--controller", "mtpnav", "--trials", "2", "--out", str(out), "--quiet"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    results = pd.read_csv(out / "results.csv")
    assert (results["controller"] == "mtpnav").all()
    assert results["takeover_time_s"].notna().all()
    traj = pd.read_parquet(out / "trajectories.parquet")
    assert (traj["controlled_by"] == "mtpnav").any()
    planning = pd.read_parquet(out / "planning.parquet")
    for col in ["trial", "time_s", "mode_keys", "probabilities", "candidates", "accelerated", "cost_smooth",
                "cost_reference", "cost_collision", "cost_probability", "cost_total", "chosen", "runtime_ms"]:
        assert col in planning.columns
    assert all(abs(sum(p) - 1.0) < 1e-5 for p in planning["probabilities"])
    assert (pd.read_csv(out / "timing.csv")["planning_calls"] > 0).all()


def test_checkpoint_for_another_agent_count_is_one_error_line(tmp_path):
    """A three-agent scenario with the two-agent checkpoint: exit 2, one line naming the mismatch."""
    from mtp_sumo.model.checkpoint import bundled_mtp

    scenario = tmp_path / "s.yaml"
    text = (ROOT / "scenarios/three_agent_hard.yaml").read_text()
    text = text.replace("  arrival_distance_m: 40\n",
                        f"  arrival_distance_m: 40\n  mtpnav:\n    checkpoint: {bundled_mtp(2)}\n")
    scenario.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "mtp_sumo.cli", "run", str(scenario), "--controller", "mtpnav",
                           "--trials", "1", "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("mtp-sumo: error:") and "agents" in lines[0], proc.stderr


class _ScriptedPredictor:
    """Stands in for MTP: returns fixed modes (probabilities, joint trajectories) whatever the history."""

    n_agents = 2

    def __init__(self, probabilities, trajectories):
        from mtp_sumo.predict import Prediction

        self.out = Prediction(None, np.asarray(probabilities, float), np.asarray(trajectories, np.float32), 100)

    def predict(self, history, origins, ego_destination=None):
        return self.out


def _observation(ego_y_m: float, ego_speed_mps: float, other_speed_mps: float = 0.0):
    """The ego on the bundled cross going south -> north at (1.6, ego_y), a car 15 m out on the west arm
    (waiting, or driving east at ``other_speed_mps``)."""
    from mtp_sumo.plan.base import Observation
    from mtp_sumo.state import CAR_LENGTH_M, VehicleState
    from mtp_sumo.trial import DriverParams

    inter = resolve_intersection(None, "C")
    path = inter.movement("south", "north")
    s_front = float(path.project(np.array([1.6, ego_y_m]))) + 0.5 * CAR_LENGTH_M
    ego = VehicleState("ego", 1.6, ego_y_m, np.pi / 2, ego_speed_mps, s_front, "", (0, 2), "mtpnav")
    other = VehicleState("agent0", -15.0, -1.6, 0.0, other_speed_mps, 80.0, "", (3, 1), "driver")
    hist = {"ego": np.tile([1.6, ego_y_m, np.pi / 2, ego_speed_mps], (15, 1)),
            "agent0": np.tile([-15.0, -1.6, 0.0, other_speed_mps], (15, 1))}
    params = DriverParams("normal", 10.0, 2.5, 4.0, 2.0, 0.5, 0.0)
    return Observation(time_s=0.0, step_s=0.1, ego=ego, others=(other,), history=hist,
                       origin_arms={"ego": 0, "agent0": 3}, ego_movement=path, ego_params=params, intersection=inter)


def test_plans_give_the_front_bumpers_arc_length_and_the_centres_positions():
    """What PlannedTrajectory documents: ``s_m`` is the front bumper's arc length along the ego's path,
    ``xy_m`` the footprint centre, so ``position(s_m - CAR_LENGTH_M / 2) == xy_m`` for MTPnav and MPC."""
    from mtp_sumo.plan.mpc import ReactiveMPC
    from mtp_sumo.plan.mtpnav import MTPnav
    from mtp_sumo.state import CAR_LENGTH_M

    obs = _observation(-20.0, 6.0)
    ego_go = _straight(1.6, -20.0, 0.0, 6.0)
    far = np.repeat(np.array([[-60.0, -1.6]]), 25, axis=0)
    for planner in (MTPnav(_ScriptedPredictor([1.0], np.stack([np.stack([ego_go, far])])), accelerate=False),
                    ReactiveMPC()):
        plan = planner.compute_trajectory(obs)
        assert np.allclose(obs.ego_movement.position(plan.s_m - 0.5 * CAR_LENGTH_M), plan.xy_m, atol=1e-6)
        assert plan.s_m[0] > obs.ego.s_m and np.allclose(plan.times_s, 0.1 * np.arange(1, len(plan.s_m) + 1))


def test_mtpnav_brakes_while_it_can_and_is_committed_after():
    """Every mode's ego trajectory runs into the crossing car: 25 m out the planner brakes (a braking
    candidate wins); 2 m from the conflict zone, too fast to stop before it, it has no braking option."""
    from mtp_sumo.plan.mtpnav import MTPnav, commit_s

    crossing = _straight(-8.0, -1.6, 8.0, 0.0)
    for y0, v0, expect_brake in [(-25.0, 8.0, True), (-9.0, 10.0, False)]:
        ego_go = _straight(1.6, y0, 0.0, v0)
        ego_go = ego_go + np.array([0.0, -8.0 - y0 - v0 * 0.1 * 8])  # reaches the crossing lane with the car
        traj = np.stack([np.stack([ego_go, crossing])] * 2)
        planner = MTPnav(_ScriptedPredictor([0.6, 0.4], traj))
        obs = _observation(y0, v0)
        plan = planner.compute_trajectory(obs)
        entry = planner.log[-1]
        assert all(c > 0 for c in entry["cost_collision"][:2])  # every mode collides
        chosen = entry["candidates"][entry["chosen"]]
        if expect_brake:
            assert chosen.startswith("brake")
            assert plan.speed_mps[-1] < plan.speed_mps[0] and plan.s_m[-1] <= commit_s(obs) + 1e-6
        else:
            assert not any(c.startswith("brake") for c in entry["candidates"])


def test_mtpnav_speeds_up_a_slow_mode_on_a_free_road():
    """The only mode creeps at 1 m/s (an ego that slowed is predicted to stay slow) and nobody is in the
    way: the plan is retimed toward the ego's target speed; with a car crossing in the way it is not."""
    from mtp_sumo.plan.mtpnav import MTPnav

    creep = _straight(1.6, -20.0, 0.0, 1.0)
    far = np.repeat(np.array([[-60.0, -1.6]]), 25, axis=0)
    free = MTPnav(_ScriptedPredictor([1.0], np.stack([np.stack([creep, far])])))
    plan = free.compute_trajectory(_observation(-20.0, 1.0))
    assert free.log[-1]["accelerated"] and plan.speed_mps[-1] > 5.0
    # a car crossing just ahead of the creeping ego: going faster would meet it, so the mode is kept
    blocking = _straight(-9.0, -17.5, 6.0, 0.0)
    held = MTPnav(_ScriptedPredictor([1.0], np.stack([np.stack([creep, blocking])])))
    plan = held.compute_trajectory(_observation(-20.0, 1.0))
    assert not held.log[-1]["accelerated"] and plan.speed_mps[-1] < 1.5


def test_a_driver_who_may_not_yield_counts_in_the_collision_term():
    """MTP's only mode has the crossing car wait, but it drives at 8 m/s toward the ego's lane: with the
    non-yielding hypothesis (default weight 0.3) going on costs J_col > 0; with weight 0 it is free."""
    from mtp_sumo.plan.mtpnav import MTPnav

    ego_go = _straight(1.6, -12.0, 0.0, 6.0)  # reaches the west-east lane (y = -1.6) after ~1.7 s
    waiting = np.repeat(np.array([[-15.0, -1.6]]), 25, axis=0)
    traj = np.stack([np.stack([ego_go, waiting])])
    obs = _observation(-12.0, 6.0, other_speed_mps=8.0)
    with_hypothesis = MTPnav(_ScriptedPredictor([1.0], traj))
    with_hypothesis.compute_trajectory(obs)
    assert with_hypothesis.log[-1]["cost_collision"][0] > 0
    only_modes = MTPnav(_ScriptedPredictor([1.0], traj), constant_velocity_weight=0.0)
    only_modes.compute_trajectory(obs)
    assert only_modes.log[-1]["cost_collision"][0] == 0


def test_each_trial_samples_at_its_scenarios_latent_temperature():
    """The model is loaded once per process and shared by the trials; each controller holds its own view of
    it (``Predictor.seeded``) at its scenario's temperature, so that a trial at the default made after one at
    2 samples at the default, and the first keeps its 2 (trials may run side by side)."""
    from mtp_sumo.config import load_scenario
    from mtp_sumo.plan import make_controller

    base = load_scenario(ROOT / "scenarios" / "two_agent_easy.yaml")
    wide = base.model_copy(update={"ego": base.ego.model_copy(
        update={"mtpnav": base.ego.mtpnav.model_copy(update={"latent_temperature": 2.0})})})
    first = make_controller("mtpnav", wide, seed=1)
    assert first.planner.predictor.latent_temperature == 2.0
    second = make_controller("mtpnav", base, seed=1)
    assert second.planner.predictor is not first.planner.predictor
    assert second.planner.predictor.ckpt is first.planner.predictor.ckpt  # one model, one compiled path
    assert second.planner.predictor.latent_temperature == base.ego.mtpnav.latent_temperature
    assert first.planner.predictor.latent_temperature == 2.0


def test_mtpnav_paper_is_the_papers_planner_on_the_scenarios_other_settings():
    """``mtpnav-paper`` runs MTPnav with the four additions off and the model's own latent spread, keeping the
    scenario's weights and samples; ``mtpnav`` keeps the scenario's switches; each has its own label."""
    from mtp_sumo.config import PAPER_MTPNAV, load_scenario
    from mtp_sumo.plan import controller_names, make_controller

    base = load_scenario(ROOT / "scenarios" / "two_agent_easy.yaml")
    heavy = base.model_copy(update={"ego": base.ego.model_copy(
        update={"mtpnav": base.ego.mtpnav.model_copy(update={"w_col": 5000.0})})})
    paper = make_controller("mtpnav-paper", heavy, seed=1)
    ours = make_controller("mtpnav", heavy, seed=1)
    assert paper.name == "mtpnav-paper" and controller_names("mtpnav-paper", heavy) == "mtpnav-paper"
    p, o = paper.planner, ours.planner
    assert (p.collision_against, p.brake_decels, p.accelerate, p.cv_weight) == ("mode", (), False, 0.0)
    assert p.predictor.latent_temperature == 1.0 and p.weights.collision == 5000.0
    assert (o.collision_against, o.brake_decels, o.accelerate, o.cv_weight) == ("all", (1.0, 1.5), True, 0.3)
    assert o.predictor.latent_temperature == 2.5
    assert set(PAPER_MTPNAV) < set(type(heavy.ego.mtpnav).model_fields)


def test_non_yielding_top_speed_comes_from_the_scenario_profiles():
    """MTPnav's non-yielding hypothesis speeds drivers up to the fastest target speed their profiles allow
    (not a literal): 45 km/h with aggressive agents, 40 km/h with only normal ones, a custom profile's own."""
    from mtp_sumo.config import parse_scenario
    from mtp_sumo.plan import fastest_target_speed_mps

    def scenario(profile, profiles=None):
        return parse_scenario({"agents": [{"arm": "west", "destination": "east", "profile": profile}],
                               "profiles": profiles or {}})

    assert fastest_target_speed_mps(scenario(["aggressive", "normal"])) == pytest.approx(45 / 3.6)
    assert fastest_target_speed_mps(scenario("normal")) == pytest.approx(40 / 3.6)
    assert fastest_target_speed_mps(scenario("racer", {"racer": {"target_speed_kmh": [50, 72]}})) == pytest.approx(20.0)


def test_modes_toward_a_missing_arm_are_dropped_on_a_t_junction():
    from mtp_sumo.plan.mtpnav import _without_missing_arms
    from mtp_sumo.predict import Prediction
    from mtp_sumo.topology import Mode

    modes = [Mode((0, 1), (2, 3), (1,)), Mode((0, 1), (3, 3), (1,)), Mode((0, 1), (3, 0), (-1,))]
    pred = Prediction(modes=modes, probabilities=np.array([0.5, 0.3, 0.2]),
                      trajectories=np.arange(3 * 2 * 25 * 2, dtype=float).reshape(3, 2, 25, 2), samples_kept=100)
    out = _without_missing_arms(pred, {0, 1, 3})  # no north arm (slot 2)
    assert out.modes == modes[1:] and np.allclose(out.probabilities, [0.6, 0.4])
    assert np.array_equal(out.trajectories, pred.trajectories[1:])
    assert _without_missing_arms(pred, {0, 1, 2, 3}) is pred  # a four-arm junction: untouched


def test_the_planners_predictor_runs_its_blas_on_one_thread():
    """OpenBLAS starts one thread per core; two planner processes on two cores then fight over them (the
    compiled predictor's gemms go through scipy's OpenBLAS). load_predictor leaves every BLAS pool the
    process has loaded, and torch, on one thread."""
    import torch
    from threadpoolctl import threadpool_info

    from mtp_sumo.plan import load_predictor

    predictor = load_predictor(None, 2, 100)
    assert predictor.backend == "numba"
    blas = [p for p in threadpool_info() if p["user_api"] == "blas"]
    assert blas and all(p["num_threads"] == 1 for p in blas)
    assert torch.get_num_threads() == 1


def test_footprints_collide_gives_the_full_nine_pair_test():
    """MTPnav's collision terms test the nine circle pairs only where two cars' centres are near enough;
    the booleans are those of the full test, also for cars just within and just beyond reach."""
    from mtp_sumo.plan.circles import (CIRCLE_RADIUS_M, circle_centres, circle_collisions,
                                       footprints_collide)
    from mtp_sumo.state import CAR_LENGTH_M

    rng = np.random.default_rng(0)
    a = rng.uniform(-8, 8, (10, 1, 1, 25, 2))
    ha = rng.uniform(-np.pi, np.pi, (10, 1, 1, 25))
    b = rng.uniform(-8, 8, (1, 6, 2, 25, 2))
    hb = rng.uniform(-np.pi, np.pi, (1, 6, 2, 25))
    # b's first car placed end to end with a's cars, at about the largest distance at which they touch
    reach = 2 * CIRCLE_RADIUS_M + 0.3 + 2 * CAR_LENGTH_M / 3
    along = np.stack([np.cos(ha[:, 0, 0]), np.sin(ha[:, 0, 0])], -1)
    b[0, 0, 0] = a[0, 0, 0] + along[0] * (reach + rng.uniform(-0.05, 0.05, (25, 1)))
    hb[0, 0, 0] = ha[0, 0, 0]
    full = circle_collisions(circle_centres(a, ha), circle_centres(b, hb), 0.3)
    fast = footprints_collide(a, ha, b, hb, 0.3)
    assert fast.shape == full.shape == (10, 6, 2, 25)
    assert np.array_equal(fast, full)
    assert full.any() and not full.all()
    assert full[0, 0, 0].any() and not full[0, 0, 0].all()  # some end-to-end cars touch, some do not
    # the planner's compiled loop over candidates x groups (any car of a group) gives the same booleans
    from mtp_sumo.plan.circles import group_hits

    hits = group_hits(a[:, 0, 0], ha[:, 0, 0], b[0], hb[0], 0.3)
    assert hits.shape == (10, 6, 25) and np.array_equal(hits, full.any(axis=2))
    assert not group_hits(a[:, 0, 0], ha[:, 0, 0], b[0, :0], hb[0, :0], 0.3).any()  # no groups: (10, 0, 25)


@pytest.mark.parametrize("scenario_path, trials", [("scenarios/three_agent_hard.yaml", 3),
                                                   ("scenarios/real/drt_t_junction.yaml", 2)])
def test_compiled_non_yielding_hypotheses_match_their_definition(monkeypatch, scenario_path, trials):
    """MTPnav's non-yielding hypotheses (one compiled call over the packed paths) against their numpy and
    Python definition at every planning call of real trials, on the cross and on a real T junction (paths
    from three arms only): the same trajectories and weights, bit for bit; and without modes (weights 1)."""
    import dataclasses

    from mtp_sumo.config import load_scenario
    from mtp_sumo.experiments.run import run_scenario
    import reference
    from mtp_sumo.plan.mtpnav import MTPnav

    compiled, calls = MTPnav._non_yielding, []

    def checked(self, obs, history, origins, pred):
        out = compiled(self, obs, history, origins, pred)
        as_configured = self.yield_cues
        for yield_cues in (False, True):  # braking drivers speeding up, or keeping their speed
            self.yield_cues = yield_cues
            for p in (pred, dataclasses.replace(pred, modes=None)):
                got = compiled(self, obs, history, origins, p)
                want = reference.non_yielding(self, obs, history, origins, p)
                assert got[0].shape == want[0].shape and np.array_equal(got[0], want[0])
                assert np.array_equal(got[1], want[1])
        self.yield_cues = as_configured
        calls.append(len(out[1]))
        return out

    monkeypatch.setattr(MTPnav, "_non_yielding", checked)
    run_scenario(load_scenario(ROOT / scenario_path), "mtpnav", trials, 11, None, progress=False,
                 echo=lambda _line: None)
    assert len(calls) > 100 and max(calls) >= 2 and min(calls) < max(calls)  # agents on one or more paths


def test_torch_backend_never_builds_the_compiled_path_and_decides_as_the_fast_one(monkeypatch, tmp_path):
    """``ego.mtpnav.backend: torch`` plans on eager PyTorch: the compiled path is never built (nor checked).
    Over three trials of three_agent_hard the default ``fast`` backend makes the same decisions: at every
    planning call the same modes, the same probabilities and the same chosen candidate; the same outcomes;
    every vehicle within 1e-3 m (measured: 1.7e-4 m, float32 rounding of the predicted trajectories)."""
    from mtp_sumo.config import PredictorBackend, load_scenario
    from mtp_sumo.experiments.run import run_scenario
    from mtp_sumo.model.fast import FastMTP
    from mtp_sumo.plan import load_predictor

    built, init = [], FastMTP.__init__

    def recording(self, *args, **kwargs):
        built.append(self)
        init(self, *args, **kwargs)

    monkeypatch.setattr(FastMTP, "__init__", recording)
    fast = load_scenario(ROOT / "scenarios" / "three_agent_hard.yaml")
    assert fast.ego.mtpnav.backend is PredictorBackend.fast  # the default
    torch_ = fast.model_copy(update={"ego": fast.ego.model_copy(
        update={"mtpnav": fast.ego.mtpnav.model_copy(update={"backend": PredictorBackend.torch})})})
    out = {}
    for name, scenario in (("torch", torch_), ("fast", fast)):
        out[name] = tmp_path / name
        run_scenario(scenario, "mtpnav", 3, 2020, out[name], progress=False, echo=lambda _line: None)
        if name == "torch":
            assert built == []
            predictor = load_predictor(None, 3, scenario.ego.mtpnav.samples, "torch")  # the run's (cached)
            assert predictor.backend == "torch" and predictor.ckpt.inference == {}
    assert load_predictor(None, 3, fast.ego.mtpnav.samples, "fast").backend == "numba"

    plan_t, plan_f = (pd.read_parquet(out[k] / "planning.parquet") for k in ("torch", "fast"))
    assert len(plan_t) == len(plan_f) > 100
    assert (plan_t["chosen"] == plan_f["chosen"]).all()
    assert [list(k) for k in plan_t["mode_keys"]] == [list(k) for k in plan_f["mode_keys"]]
    for a, b in zip(plan_t["probabilities"], plan_f["probabilities"]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    res_t, res_f = (pd.read_csv(out[k] / "results.csv") for k in ("torch", "fast"))
    pd.testing.assert_frame_equal(res_t, res_f, check_exact=False, atol=1e-3, rtol=0)
    traj_t, traj_f = (pd.read_parquet(out[k] / "trajectories.parquet") for k in ("torch", "fast"))
    pd.testing.assert_frame_equal(traj_t, traj_f, check_exact=False, atol=1e-3, rtol=0)


def test_a_braking_driver_keeps_its_speed_in_the_non_yielding_hypothesis():
    """``braking``: a speed falling faster than 0.5 m/s^2 over the last 0.5 s is braking, a steady or rising one
    (or a slow fall) is not, a one-step history is not; and with ``yield_cues`` the hypothesis of a braking
    driver keeps its speed (it travels speed x time along its path) where without it the driver speeds up."""
    from mtp_sumo.plan.mtpnav import _along_paths, braking

    def history(speeds):
        h = np.zeros((1, len(speeds), 4))
        h[0, :, 3] = speeds
        return h

    assert braking(history(np.linspace(8.0, 6.0, 15)), 0.1)[0]  # -1.4 m/s^2
    assert not braking(history(np.full(15, 8.0)), 0.1)[0]
    assert not braking(history(np.linspace(8.0, 7.7, 15)), 0.1)[0]  # -0.2 m/s^2
    assert not braking(history(np.linspace(6.0, 8.0, 15)), 0.1)[0]
    assert not braking(history([5.0]), 0.1)[0]
    inter = resolve_intersection(None, "C")
    path = inter.movements[(2, 0)]  # north to south, straight
    pos = path.position(path.stop_line_s - 30.0)[None]
    obs = SimpleNamespace(intersection=inter, step_s=0.1)
    kept, _w, _o = _along_paths(obs, pos, np.array([6.0]), [2], np.zeros((1, 4)), False, np.array([0.0]), 12.5, 25)
    sped, _w, _o = _along_paths(obs, pos, np.array([6.0]), [2], np.zeros((1, 4)), False, np.array([2.0]), 12.5, 25)
    straight = int(np.argmin([np.linalg.norm(xy[-1] - path.position(path.stop_line_s - 15.0)) for xy in kept]))
    assert np.linalg.norm(kept[straight, -1] - path.position(path.stop_line_s - 15.0)) < 0.1  # 6 m/s x 2.5 s
    assert np.linalg.norm(sped[straight, -1] - kept[straight, -1]) > 5.0  # + 0.5 x 2 x 2.5^2 = 6.25 m further
