"""Throughput of the Gymnasium environment (``mtp_sumo/Intersection-v0``): environment steps per second.

    python benchmarks/env_speed.py [--scenario scenarios/three_agent_hard.yaml] [--steps 3000] [--rounds 2]

A fixed policy (a constant action of 0.2, a gentle acceleration) steps the environment ``--steps``
times, resetting whenever an episode ends (a reset runs the trial up to the ego's take-over, so its
SUMO steps are part of the figure). Two variants, alternating over ``--rounds`` (best round each):

* ``compiled``: the environment as shipped (``ClosedLoop``'s compiled step, ``trial_session``'s session);
* ``python``: ``compiled=False``, the closed loop's Python path on the same session: the reference.

Both see the same episodes (the same seeds and actions; the script checks that the summed rewards and
the number of episodes agree). Prints a line per variant and, as its last line, one JSON object with
``steps_per_s`` per variant and ``speedup`` (compiled / python).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import mtp_sumo.env  # noqa: E402,F401  (registers the environment)

ROOT = Path(__file__).resolve().parents[1]
ACTION = 0.2


def run(scenario: str, compiled: bool, steps: int, seed: int) -> tuple[float, int, float]:
    """(environment steps per second, episodes ended, summed reward) of ``steps`` steps after a reset."""
    env = gym.make("mtp_sumo/Intersection-v0", scenario=scenario, compiled=compiled)
    try:
        env.reset(seed=seed)
        action = np.array([ACTION], np.float32)
        ended, total = 0, 0.0
        t0 = time.perf_counter()
        for _ in range(steps):
            _obs, reward, terminated, truncated, _info = env.step(action)
            total += reward
            if terminated or truncated:
                ended += 1
                env.reset()
        return steps / (time.perf_counter() - t0), ended, total
    finally:
        env.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "three_agent_hard.yaml"))
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    load_start = os.getloadavg()[0]
    for compiled in (True, False):  # warm-up: the kernels' cache, the network, the models
        run(args.scenario, compiled, min(args.steps, 100), args.seed)
    best = {"compiled": 0.0, "python": 0.0}
    outcome = {}
    for _ in range(args.rounds):
        for name in best:
            rate, ended, total = run(args.scenario, name == "compiled", args.steps, args.seed)
            best[name] = max(best[name], rate)
            outcome[name] = (ended, round(total, 9))
    if outcome["compiled"] != outcome["python"]:
        raise SystemExit(f"the two variants saw different episodes: {outcome}")
    for name, rate in best.items():
        print(f"{name:9s} {rate:8.0f} environment steps/s  ({outcome[name][0]} episodes ended in {args.steps} steps)")
    speedup = best["compiled"] / best["python"]
    print(f"speedup   {speedup:8.2f}")
    print(json.dumps({"benchmark": "env_speed", "scenario": Path(args.scenario).name, "steps": args.steps,
                      "rounds": args.rounds, "steps_per_s": {k: round(v, 1) for k, v in best.items()},
                      "episodes_ended": outcome["compiled"][0], "speedup": round(speedup, 3),
                      "load_average": [round(load_start, 2), round(os.getloadavg()[0], 2)]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
