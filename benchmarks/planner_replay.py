"""MTPnav's own work (everything but the predictor) on recorded calls: its time, and a fingerprint of what it
returns, to check that a change to the planner keeps the same bits.

    python benchmarks/planner_replay.py [--scenario scenarios/three_agent_easy.yaml] [--trials 10] [--repeats 5]

Runs ``mtp-sumo run SCENARIO --trials N --copies 1`` in this process and records every
``MTPnav.compute_trajectory`` call: a copy of its observation and the prediction the model gave. Then it
replays the planner alone on them, with a stand-in predictor that answers each call with its recorded
prediction, ``--repeats`` times. It prints the best time per call, and a fingerprint: a hash of every
replayed plan (times, arc lengths, speeds, positions, headings) and of every planning-log entry (modes,
probabilities, candidates, costs, choice). Run it before and after a change (e.g. the code before in a git
worktree): the same fingerprint means the same plans and logs on these calls. The last line is one JSON
object with the figures.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mtp_sumo.plan import mtpnav  # noqa: E402
from mtp_sumo.predict import Predictor  # noqa: E402


class _Recorded:
    """A predictor that answers with one recorded prediction."""

    def __init__(self, n_agents: int, prediction):
        self.n_agents, self.prediction = n_agents, prediction

    def predict(self, history, origins, ego_destination=None):
        return self.prediction


def record_calls(scenario: str, trials: int) -> list[tuple[mtpnav.MTPnav, object]]:
    """(planner with its recorded prediction, observation) per MTPnav call of the run's trials."""
    calls: list[list] = []
    plan, predict = mtpnav.MTPnav.compute_trajectory, Predictor.predict

    def recording_plan(self, obs):
        calls.append([self, copy.deepcopy(obs), None])
        return plan(self, obs)

    def recording_predict(self, *a, **k):
        out = predict(self, *a, **k)
        calls[-1][2] = out
        return out

    from mtp_sumo.cli import main as cli

    mtpnav.MTPnav.compute_trajectory, Predictor.predict = recording_plan, recording_predict
    try:
        with tempfile.TemporaryDirectory() as out:
            rc = cli(["run", scenario, "--trials", str(trials), "--out", out, "--quiet", "--copies", "1"])
    finally:
        mtpnav.MTPnav.compute_trajectory, Predictor.predict = plan, predict
    if rc:
        raise SystemExit(rc)
    replays = []
    for planner, obs, prediction in calls:
        replay = copy.copy(planner)
        replay.log = []
        replay.predictor = _Recorded(planner.predictor.n_agents, prediction)
        replays.append((replay, obs))
    return replays


def replay(calls) -> str:
    """Every recorded call planned again; the fingerprint of the plans and logs."""
    digest = hashlib.sha256()
    for planner, obs in calls:
        plan = planner.compute_trajectory(obs)
        for values in (plan.times_s, plan.s_m, plan.speed_mps, plan.xy_m, plan.heading_rad):
            digest.update(np.ascontiguousarray(values).tobytes())
        digest.update(repr(planner.log[-1]).encode())
    return digest.hexdigest()[:16]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="scenarios/three_agent_easy.yaml")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=5, help="timed replays of every call (the best is reported)")
    args = ap.parse_args(argv)
    calls = record_calls(args.scenario, args.trials)
    fingerprint = replay(calls)  # also the warm-up
    best = np.inf
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        again = replay(calls)
        best = min(best, time.perf_counter() - t0)
        if again != fingerprint:
            raise SystemExit("the planner gave different outputs on the same calls: it is not deterministic")
    figures = {"scenario": args.scenario, "trials": args.trials, "calls": len(calls),
               "own_work_ms": round(1e3 * best / max(len(calls), 1), 3), "fingerprint": fingerprint}
    print(f"{len(calls)} calls: the planner's own work {figures['own_work_ms']:.3f} ms per call (best of "
          f"{args.repeats}), fingerprint {fingerprint}")
    print(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
