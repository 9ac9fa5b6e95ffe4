"""Generator throughput against the number of episodes side by side (``mtp-sumo generate --copies``).

    python benchmarks/copies_scan.py [--dataset scenarios/datasets/three_agent.yaml] [--episodes 960]
                                     [--copies 8,12,16,24] [--rounds 2]

One worker, in this process: :func:`mtp_sumo.data.generate.run_chunk` on the first ``--episodes`` ids of
the dataset's 200,000-episode selection, for each ``--copies`` value in turn, ``--rounds`` times (SUMO
started and the kernels loaded before each timing). Prints episodes/s per value and round; the last line
is one JSON object. The default of ``--copies`` (``DEFAULT_COPIES``) was chosen with it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mtp_sumo.data.config import load_dataset_config  # noqa: E402
from mtp_sumo.data.generate import ChunkTask, run_chunk, warm_worker  # noqa: E402
from mtp_sumo.data.grid import select_ids  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="scenarios/datasets/three_agent.yaml")
    parser.add_argument("--episodes", type=int, default=960)
    parser.add_argument("--copies", default="8,12,16,24", help="comma-separated values")
    parser.add_argument("--rounds", type=int, default=2)
    args = parser.parse_args(argv)
    config = load_dataset_config(args.dataset)
    ids = tuple(int(i) for i in select_ids(config, 200_000)[:args.episodes])
    values = [int(v) for v in args.copies.split(",")]
    rates: dict[int, list[float]] = {k: [] for k in values}
    for rnd in range(args.rounds):
        for k in values:
            warm_worker((config, k))
            run_chunk(ChunkTask(config, 0, 0, ids[:k], copies=k))  # SUMO up, kernels loaded
            t = time.perf_counter()
            run_chunk(ChunkTask(config, 0, 0, ids, copies=k))
            rate = len(ids) / (time.perf_counter() - t)
            rates[k].append(rate)
            print(f"round {rnd} copies {k:3d}  {rate:6.1f} episodes/s", flush=True)
    print(json.dumps({"benchmark": "copies_scan", "dataset": Path(args.dataset).name, "episodes": len(ids),
                      "episodes_per_s": {str(k): [round(r, 1) for r in v] for k, v in rates.items()},
                      "best": max(values, key=lambda k: max(rates[k]))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
