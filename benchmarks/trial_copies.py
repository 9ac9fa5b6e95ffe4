"""Trials side by side: ms per trial of ``mtp-sumo run``'s loop with K trials at once, for several K.

    python benchmarks/trial_copies.py [--scenario scenarios/four_agent_hard.yaml] [--controller autopilot]
                                      [--trials 96] [--copies 1,4,8,12,16,24] [--rounds 2]

Each round times ``run_scenario(scenario, controller, trials, seed 2020, out_dir=None, copies=K)`` for every K
(order as given; the network copies file is built and SUMO started in an untimed warm-up call first). The
trials end as in ``mtp-sumo run`` (the ego's arrival on). Prints one line per K and round and, last, one JSON
object: ``ms_per_trial`` (K -> one value per round) and ``best`` (the K with the lowest median).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mtp_sumo.config import load_scenario  # noqa: E402
from mtp_sumo.experiments.run import run_scenario  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "four_agent_hard.yaml"))
    ap.add_argument("--controller", default="autopilot")
    ap.add_argument("--trials", type=int, default=96)
    ap.add_argument("--copies", default="1,4,8,12,16,24", help="comma-separated K values")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    scenario = load_scenario(args.scenario)
    ks = [int(k) for k in args.copies.split(",")]
    quiet = dict(progress=False, echo=lambda _line: None)
    times: dict[int, list[float]] = {k: [] for k in ks}
    for rnd in range(args.rounds):
        for k in ks:
            run_scenario(scenario, args.controller, min(args.trials, k), 1, None, copies=k, **quiet)  # warm-up
            t0 = time.perf_counter()
            run_scenario(scenario, args.controller, args.trials, 2020, None, copies=k, **quiet)
            ms = 1e3 * (time.perf_counter() - t0) / args.trials
            times[k].append(round(ms, 3))
            print(f"{scenario.name} {args.controller} round {rnd} K={k:3d}: {ms:7.2f} ms/trial", flush=True)
    best = min(ks, key=lambda k: statistics.median(times[k]))
    print(json.dumps({"scenario": scenario.name, "controller": args.controller, "trials": args.trials,
                      "ms_per_trial": {str(k): v for k, v in times.items()}, "best": best}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
