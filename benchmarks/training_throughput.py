"""Training throughput (windows/s) of MTP and the baselines, on one CPU thread by default.

One step = what ``mtp-sumo train`` does per batch: losses of every module (MTP: trajectory
reconstruction with student forcing + the mode predictor), backward, gradient clip 1.0, Adam.
Windows are synthetic random walks in the intersection frame (the cost does not depend on the
values) unless ``--data`` points at a dataset, whose training windows are then gathered per step
as in training.

    python benchmarks/training_throughput.py                       # mtp, mtp-fc, gru, mfp x 2/3/4 agents
    python benchmarks/training_throughput.py --models mtp --agents 3 --steps 20

The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mtp_sumo.model import build_modules  # noqa: E402
from mtp_sumo.model.mtp import ModelConfig  # noqa: E402
from mtp_sumo.train import module_losses  # noqa: E402


def synthetic_batch(n: int, b: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
    start = rng.uniform(-50, 50, size=(b, n, 1, 2))
    steps = rng.normal(0.0, 0.4, size=(b, n, 40, 2)).cumsum(2)
    xy = (start + steps).astype(np.float32)
    heading = rng.uniform(-np.pi, np.pi, size=(b, n, 40)).astype(np.float32)
    return {"xy": torch.from_numpy(xy), "heading": torch.from_numpy(heading),
            "edge_classes": torch.from_numpy(rng.integers(0, 2, size=(b, n * (n - 1)))),
            "destinations": torch.from_numpy(rng.integers(0, 4, size=(b, n)))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["mtp", "mtp-fc", "gru", "mfp"])
    ap.add_argument("--agents", type=int, nargs="+", default=[2, 3, 4])
    ap.add_argument("--batch-size", type=int, default=200)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--data", type=Path, help="gather real training windows from this dataset")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    windows = None
    if args.data:
        from mtp_sumo.data.windows import load_splits
        from mtp_sumo.train import to_tensors

        episodes, splits = load_splits(args.data)
        windows = splits["train"]
        args.agents = [episodes.n_agents]
    results: dict[str, dict[str, float]] = {}
    for kind in args.models:
        for n in args.agents:
            cfg = ModelConfig(kind=kind, n_agents=n, pos_scale=35.0, disp_scale=0.4)
            modules = build_modules(cfg)
            optims = {k: torch.optim.Adam(m.parameters(), lr=1e-3) for k, m in modules.items()}
            elapsed, done = 0.0, 0
            for step in range(args.warmup + args.steps):
                t0 = time.perf_counter()
                if windows is not None:
                    batch = to_tensors(windows.batch(np.sort(rng.choice(len(windows), args.batch_size, replace=False))))
                else:
                    batch = synthetic_batch(n, args.batch_size, rng)
                losses, _ = module_losses(modules, kind, batch)
                for o in optims.values():
                    o.zero_grad(set_to_none=True)
                sum(losses.values()).backward()
                for k, m in modules.items():
                    torch.nn.utils.clip_grad_norm_(m.parameters(), 1.0)
                    optims[k].step()
                dt = time.perf_counter() - t0
                if step >= args.warmup:
                    elapsed += dt
                    done += args.batch_size
            wps = done / elapsed
            params = sum(p.numel() for m in modules.values() for p in m.parameters())
            results.setdefault(kind, {})[str(n)] = round(wps, 1)
            print(f"{kind:7s} {n} agents: {wps:8.1f} windows/s  ({elapsed / args.steps * 1e3:.0f} ms per batch of "
                  f"{args.batch_size}, {params} parameters)", flush=True)
    print(json.dumps({"benchmark": "training_throughput", "threads": args.threads, "batch_size": args.batch_size,
                      "steps": args.steps, "windows": str(args.data) if args.data else "synthetic",
                      "torch": torch.__version__, "windows_per_s": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
