"""The timing scripts in benchmarks/ run and print their JSON figures (tiny runs: the figures themselves
are measured outside the tests)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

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
    assert figures["blas_threads"] == [1] and figures["threads"] == 1


def test_planning_latency_script_splits_prediction_from_the_rest(capsys):
    from benchmarks import planning_latency
    from mtp_sumo.plan import mtpnav

    before = mtpnav.MTPnav.compute_trajectory
    assert planning_latency.main(["--scenario", str(ROOT / "scenarios/two_agent_hard.yaml"), "--trials", "1"]) == 0
    figures = _last_json(capsys)
    assert figures["calls"] > 10
    assert 0 < figures["predict_p50_ms"] < figures["plan_p50_ms"] and figures["rest_p50_ms"] > 0
    assert mtpnav.MTPnav.compute_trajectory is before  # the timing wrappers are gone again
