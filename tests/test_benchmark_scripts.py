"""The timing scripts in benchmarks/ run and print their JSON figures (tiny runs: the figures themselves
are measured outside the tests)."""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_prediction_latency_script_runs_the_compiled_path_on_one_blas_thread(capsys):
    from benchmarks import prediction_latency

    assert prediction_latency.main(["--agents", "2", "--calls", "5", "--warmup", "1", "--reference-calls", "0"]) == 0
    figures = _last_json(capsys)
    r = figures["results"]["2"]
    assert r["backend"] == "numba" and r["calls"] == 5 and 0 < r["p50_ms"] <= r["p95_ms"]
    assert 1 <= r["modes_mean"] <= r["modes_p95"] <= r["modes_max"]
    assert figures["blas_threads"] == [1] and figures["threads"] == 1
    assert figures["cpu"].endswith(platform.machine())  # which machine ran: its model where Linux names it
    assert figures["kernel_lanes"] in (4, 8)  # and which layer kernels it ran


def test_planning_latency_script_splits_prediction_from_the_rest(capsys):
    from benchmarks import planning_latency
    from mtp_sumo.plan import mtpnav

    before = mtpnav.MTPnav.compute_trajectory
    assert planning_latency.main(["--scenario", str(ROOT / "scenarios/two_agent_hard.yaml"), "--trials", "1"]) == 0
    figures = _last_json(capsys)
    assert figures["calls"] > 10
    assert 0 < figures["predict_p50_ms"] < figures["plan_p50_ms"] and figures["rest_p50_ms"] > 0
    assert mtpnav.MTPnav.compute_trajectory is before  # the timing wrappers are gone again


@pytest.mark.slow
def test_generation_script_measures_the_time_inside_sumo_and_restores_libsumo(capsys):
    import libsumo

    from benchmarks import generation

    # what the floor times: libsumo's compiled functions, the step, the reset (loadState) and the getters the
    # session reads with among them
    timed = {name for _, name, _ in generation.sumo_functions()}
    assert {"simulation_step", "simulation_loadState", "vehicle_getSpeed", "vehicle_getPosition", "vehicle_add",
            "vehicletype_copy"} <= timed
    step, speed = libsumo._libsumo.simulation_step, libsumo._libsumo.vehicle_getSpeed
    assert generation.main(["--episodes", "8", "--rounds", "1", "--copies", "4"]) == 0
    figures = _last_json(capsys)
    assert figures["episodes"] == 8 and figures["kept"] + figures["pruned"] + figures["failed"] == 8
    # the floor: some but not all of the generator's time is SUMO's; the ceiling follows from it
    assert 0 < figures["inside_sumo_ms_per_episode"] and 0 < figures["sumo_share"] < 1
    assert figures["python_ms_per_episode"] > 0
    assert figures["ratio_ceiling"] > 0 and figures["grid_episodes"] == 1_296_000
    assert figures["grid_h_2w_floor"] > 0 and figures["grid_h_2w"] > 0
    # the ratios within each round, and their medians
    assert len(figures["ratio_per_round"]) == len(figures["scaling_per_round"]) == 1
    assert figures["scaling_median_of_rounds"] == figures["scaling_per_round"][0] > 0
    assert figures["ratio_median_of_rounds"] == figures["ratio_per_round"][0] > 0
    assert libsumo._libsumo.simulation_step is step and libsumo._libsumo.vehicle_getSpeed is speed


def test_shard_encoding_script_compares_the_store_with_the_defaults_on_generated_rows(capsys):
    from benchmarks import shard_encoding

    assert shard_encoding.main(["--episodes", "12", "--repeats", "1"]) == 0
    figures = _last_json(capsys)
    assert figures["rows"] > 0 and figures["store_bytes"] > 0 and figures["default_bytes"] > 0
    assert figures["write_ratio"] > 0 and figures["read_ratio"] > 0
    # the step-by-step floats compress better split by byte than as overflowing dictionaries
    assert figures["size_ratio"] < 1


def test_copies_scan_script_times_each_number_of_copies(capsys):
    from benchmarks import copies_scan

    assert copies_scan.main(["--episodes", "6", "--copies", "1,3", "--rounds", "1"]) == 0
    figures = _last_json(capsys)
    assert figures["episodes"] == 6 and set(figures["episodes_per_s"]) == {"1", "3"}
    assert all(len(v) == 1 and v[0] > 0 for v in figures["episodes_per_s"].values()) and figures["best"] in (1, 3)


def test_env_speed_script_times_the_environment_on_the_same_episodes(capsys):
    from benchmarks import env_speed

    assert env_speed.main(["--steps", "80", "--rounds", "2"]) == 0
    figures = _last_json(capsys)
    assert figures["steps_per_s"] > 0 and figures["episodes_ended"] >= 1


def test_harness_speed_script_times_every_variant_and_the_side_by_side_phase(capsys):
    from benchmarks import harness_speed

    assert harness_speed.main(["--episodes", "2", "--warmup", "0", "--copies", "3", "--blocks", "2"]) == 0
    figures = _last_json(capsys)
    assert figures["steps"] == 300 and figures["side_by_side_copies"] == 3 and figures["side_by_side_blocks"] == 2
    for key in ("bare_ms_per_episode", "harness_autopilot_ms_per_episode",
                "harness_mpc_ms_per_episode", "side_by_side_autopilot_ms_per_episode", "bare_between_ms_per_episode"):
        assert figures[key] > 0, key
    assert figures["ratio_side_by_side_autopilot"] > 0 and figures["replay_max_speed_diff_mps"] == 0
    assert figures["ratio_side_by_side_autopilot_vs_bare_between"] > 0


def test_trial_copies_script_times_each_number_of_trials_side_by_side(capsys):
    from benchmarks import trial_copies

    assert trial_copies.main(["--trials", "4", "--copies", "1,2", "--rounds", "1"]) == 0
    figures = _last_json(capsys)
    assert set(figures["ms_per_trial"]) == {"1", "2"} and figures["best"] in (1, 2)
    assert all(len(v) == 1 and v[0] > 0 for v in figures["ms_per_trial"].values())


def test_planner_replay_script_fingerprints_the_planner_on_recorded_calls(capsys):
    from benchmarks import planner_replay
    from mtp_sumo.plan import mtpnav
    from mtp_sumo.predict import Predictor

    before = mtpnav.MTPnav.compute_trajectory, Predictor.predict
    args = ["--scenario", str(ROOT / "scenarios/two_agent_hard.yaml"), "--trials", "1", "--repeats", "1"]
    assert planner_replay.main(args) == 0
    first = _last_json(capsys)
    assert first["calls"] > 10 and first["own_work_ms"] > 0 and len(first["fingerprint"]) == 16
    assert (mtpnav.MTPnav.compute_trajectory, Predictor.predict) == before  # the recording wrappers are gone
    assert planner_replay.main(args) == 0
    assert _last_json(capsys)["fingerprint"] == first["fingerprint"]  # the same calls, the same plans


def test_layer_kernels_script_checks_each_way_and_prints_the_speedups(capsys):
    from benchmarks import layer_kernels

    assert layer_kernels.main(["--quick"]) == 0
    figures = _last_json(capsys)
    assert len(figures["shapes"]) == len(layer_kernels.QUICK)
    assert all(row["kernels_us"] > 0 and row["openblas_us"] > 0 and row["loop_us"] > 0 for row in figures["shapes"])
    assert figures["speedup_vs_openblas"] > 0 and figures["speedup_vs_loop"] > 0


@pytest.mark.slow
def test_fast_ab_script_alternates_processes_and_checks_the_bits(capsys, tmp_path):
    import pytest

    from benchmarks import fast_ab

    in_use = ROOT / "mtp_sumo/model/fast.py"  # the code in use against itself: the same bits, a ratio near 1
    assert fast_ab.main([str(in_use), "--agents", "2", "--calls", "4", "--rounds", "2", "--repeats", "2"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("round 1: 2 agents") and out[1].startswith("round 2: 2 agents")
    r = json.loads(out[-1])["results"]["2"]
    assert r["identical_calls"] == r["calls"] == r["reference_identical_calls"] == 4 and r["max_abs_diff_m"] == 0.0
    assert len(r["reference_mean_ms"]) == len(r["variant_mean_ms"]) == 2 and r["ratio_mean"] > 0
    assert 0 <= r["variant_faster_share"] <= 1
    with pytest.raises(SystemExit):
        fast_ab.main([str(tmp_path / "missing.py")])
    assert "no such file" in capsys.readouterr().err


def test_reset_costs_script_times_the_resets_and_finds_sumo_depends_on_the_start_time(capsys):
    """The second part is why every trial restores the t = 0 snapshot: with SUMO 1.28 the first
    four_agent_hard trial's cars move differently (in the last bits, from step 83 on) when they start
    0.7 s later, so a reset that carried on at a later time would make a trial depend on those before it."""
    from benchmarks import reset_costs

    assert reset_costs.main(["--repeats", "2", "--trials", "1", "--offsets", "7", "--steps", "100"]) == 0
    figures = _last_json(capsys)
    assert set(figures["reset_ms"]) == {"load", "snapshot", "state", "state_no_rng", "state_minimal"}
    assert all(ms > 0 for ms in figures["reset_ms"].values())
    assert figures["compared_runs"] == 1 and figures["differing_runs"] == 1
    assert figures["first_difference"] == {"trial": 0, "offset_steps": 7, "step": 83}
    assert 0 < figures["max_speed_diff_mps"] < 1e-9


def test_flow_generation_script_times_generate_and_bare_sumo_on_the_same_flows(capsys):
    from benchmarks import flow_generation

    assert flow_generation.main(["--rates", "600", "1200", "--episodes", "1", "--rounds", "1", "--duration-s", "20",
                                 "--warmup-s", "10"]) == 0
    figures = _last_json(capsys)
    assert figures["benchmark"] == "flow_generation" and [r["rate_vph"] for r in figures["runs"]] == [600, 1200]
    for run in figures["runs"]:
        assert run["kept"] == 1 and run["failed"] == 0 and run["episode_s"] == 30
        assert run["generator_vehicle_steps"] > 0 and run["bare_vehicle_steps"] > 0
        assert run["ratio"] == pytest.approx(run["generator_vehicle_steps_per_s"] / run["bare_vehicle_steps_per_s"],
                                             rel=1e-3)
        assert run["ratio_cpu"] > 0 and len(run["ratio_per_round"]) == 1
    heavy, light = figures["runs"][1], figures["runs"][0]
    assert heavy["bare_vehicle_steps"] > light["bare_vehicle_steps"]  # twice the flow, more cars
    assert figures["min_ratio"] == min(r["ratio"] for r in figures["runs"])


def test_ppo_learnability_script_scores_ppo_full_throttle_and_the_gap_planner_on_the_same_seeds(capsys):
    from benchmarks import ppo_learnability

    assert ppo_learnability.main(["--steps", "128", "--envs", "1", "--eval-seeds", "2",
                                  "--collision-weight", "3"]) == 0
    figures = _last_json(capsys)
    assert figures["steps"] >= 128 and figures["eval_seeds"] == [10_000, 10_001]
    assert figures["reward_weights"]["collision"] == 3
    assert set(figures["policies"]) == {"ppo", "full_throttle", "gap_planner"}
    for score in figures["policies"].values():
        assert score["episodes"] == 2
        assert score["collision_rate"] + score["arrival_rate"] + score["timeout_rate"] == 1


def test_flow_realism_script_runs_the_heavy_flow_at_both_shares_and_pools_the_gaps(capsys, tmp_path):
    from benchmarks import flow_realism

    assert flow_realism.main(["--minutes", "0.5", "--seeds", "1", "--gap-seeds", "1", "--workers", "2",
                              "--out", str(tmp_path)]) == 0
    figures = _last_json(capsys)
    assert [r["share"] for r in figures["heavy"]] == [0.0, 0.05]
    for run in figures["heavy"]:
        assert run["sumo_error"] == "" and run["cars"] > 0 and run["crossing_last_5_min"] > 0
        assert run["collisions_per_1000"] >= 0 and set(run["turns"]) == {"right", "straight", "left"}
    assert figures["heavy_pooled"]["0"]["vehicles_reaching_line"] > 0
    assert set(figures["gaps"]["turns"]) == {"right", "straight", "left"} and figures["gaps"]["seeds"] == [1]
    assert (tmp_path / "cross_heavy-share0-seed1" / "trajectories.parquet").is_file()
