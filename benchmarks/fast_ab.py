"""A/B timing of a variant of the compiled predictor (``mtp_sumo/model/fast.py``) against the code in use.

    cp mtp_sumo/model/fast.py /tmp/fast_try.py        # then edit the copy
    python benchmarks/fast_ab.py /tmp/fast_try.py --agents 3 4 --rounds 4

Both versions reconstruct the same calls: the ``FastMTP.reconstruct`` inputs of the prediction benchmark's
synthetic scenes (``prediction_latency.synthetic_scenes``, seed 0), recorded once from the code in use
together with its outputs. Each round runs the two versions in two fresh processes one after the other
(the order swapped every round), each timing every call ``--repeats`` times on one thread. Why not in one
process, or one version after the other:

* the shared machine has slow spells of seconds to an hour (the same code measured 1.6x slower for an
  hour); versions timed in adjacent processes, round by round, see the same machine, and the ratio per
  round cancels most of it;
* two copies of ``fast.py`` cannot be timed in one process: every call of the second copy loaded is typed
  in Python, off numba's C dispatch path (about 4 ms a call).

Prints, per round, each version's mean and p95 reconstruction time (ms) per agent count; then per agent
count the ratio variant / reference of the means and of the p95s (the median over rounds, and the range),
how many calls the variant reproduced bit for bit, and its largest difference from the recorded outputs (m).
The last line is one JSON object (``results["4"]["ratio_mean"]``). A variant compiles on its first
round (numba caches the machine code beside the file), which is not timed.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import pickle
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
IN_USE = ROOT / "mtp_sumo" / "model" / "fast.py"


def load_fast(path: Path):
    """The module at ``path``: the package's own when it is ``mtp_sumo/model/fast.py``, else the file imported
    under its own name (numba's cache beside it records that name, so it must stay the same)."""
    path = path.resolve()
    if path == IN_USE.resolve():
        return importlib.import_module("mtp_sumo.model.fast")
    name = path.stem
    if not name.isidentifier() or (importlib.util.find_spec(name) is not None
                                   and Path(importlib.util.find_spec(name).origin or "").resolve() != path):
        raise SystemExit(f"{path}: its name {name!r} is not a module name of its own; rename the copy")
    sys.path.insert(0, str(path.parent))
    module = importlib.import_module(name)
    if not hasattr(module, "FastMTP"):
        raise SystemExit(f"{path}: no FastMTP class (a variant is a modified copy of {IN_USE})")
    return module


def record_calls(agents: list[int], count: int) -> dict[int, list[tuple]]:
    """Per agent count, the reconstruct() inputs and outputs of ``count`` predictions of the code in use."""
    from benchmarks.prediction_latency import synthetic_scenes
    from mtp_sumo.model import fast
    from mtp_sumo.predict import Predictor

    calls: dict[int, list[tuple]] = {}
    original = fast.FastMTP.reconstruct
    for n in agents:
        predictor = Predictor.bundled(n).warm_up()
        got: list[tuple] = []

        def recording(self, past_xy, edge_classes, destinations, future=None, scene=None, _got=got):
            out = original(self, past_xy, edge_classes, destinations, future, scene)
            _got.append((np.array(past_xy), np.array(edge_classes), np.array(destinations),
                         None if scene is None else np.array(scene), np.array(out)))
            return out

        fast.FastMTP.reconstruct = recording
        try:
            for history, origins, ego in synthetic_scenes(n, count, 0):
                predictor.predict(history, origins, ego_destination=ego)
        finally:
            fast.FastMTP.reconstruct = original
        calls[n] = got
    return calls


def worker(path: Path, calls_file: Path, repeats: int) -> dict:
    """Time the module at ``path`` on the recorded calls (run in a process of its own)."""
    from threadpoolctl import threadpool_limits

    from mtp_sumo.model.checkpoint import bundled_mtp, load_checkpoint

    module = load_fast(path)
    calls = pickle.loads(calls_file.read_bytes())
    out = {}
    for n, recorded in calls.items():
        ck = load_checkpoint(bundled_mtp(n))
        model = module.FastMTP(ck.modules["mode"], ck.modules["trajectory"]).warm_up()
        threadpool_limits(1)
        times, identical, worst = [], 0, 0.0
        for rep in range(repeats):
            for past_xy, edge_classes, destinations, scene, expected in recorded:
                t0 = time.perf_counter()
                got = model.reconstruct(past_xy, edge_classes, destinations, scene=scene)
                times.append(time.perf_counter() - t0)
                if rep == 0:
                    identical += int(np.array_equal(got, expected))
                    worst = max(worst, float(np.abs(got.astype(np.float64) - expected).max()) if got.size else 0.0)
        t = np.array(times) * 1e3
        out[str(n)] = {"mean_ms": float(t.mean()), "p95_ms": float(np.percentile(t, 95)),
                       "identical_calls": identical, "calls": len(recorded), "max_abs_diff_m": worst}
    return out


def _run_worker(path: Path, calls_file: Path, repeats: int) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--worker", str(path), "--calls-file", str(calls_file),
                           "--repeats", str(repeats)], check=False, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"fast_ab: the worker for {path} failed:\n{proc.stderr.strip()}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variant", type=Path, nargs="?", help="a modified copy of mtp_sumo/model/fast.py")
    ap.add_argument("--reference", type=Path, default=IN_USE, help="default: the code in use")
    ap.add_argument("--agents", type=int, nargs="+", default=[3, 4])
    ap.add_argument("--calls", type=int, default=200, help="predictions recorded per agent count")
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=3, help="timings of every call per process")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--calls-file", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        print(json.dumps(worker(args.worker, args.calls_file, args.repeats)))
        return 0
    if args.variant is None:
        ap.error("the variant's path is required")
    for path in (args.variant, args.reference):
        if not path.is_file():
            ap.error(f"{path}: no such file")
    if min(args.rounds, args.calls, args.repeats) < 1:
        ap.error("--rounds, --calls and --repeats must be at least 1")
    versions = {"reference": args.reference, "variant": args.variant}
    with tempfile.TemporaryDirectory(prefix="fast_ab_") as tmp:
        calls_file = Path(tmp) / "calls.pkl"
        calls_file.write_bytes(pickle.dumps(record_calls(args.agents, args.calls)))
        rounds: list[dict[str, dict]] = []
        for r in range(args.rounds):
            order = ["reference", "variant"] if r % 2 == 0 else ["variant", "reference"]
            got = {v: _run_worker(versions[v], calls_file, args.repeats) for v in order}
            rounds.append(got)
            print(f"round {r + 1}: " + " | ".join(
                f"{v} " + ", ".join(f"{n} agents mean {got[v][str(n)]['mean_ms']:.3f} p95 {got[v][str(n)]['p95_ms']:.3f}"
                                    for n in args.agents) for v in order) + " ms", flush=True)
    results = {}
    for n in map(str, args.agents):
        ref = [g["reference"][n] for g in rounds]
        var = [g["variant"][n] for g in rounds]
        ratio_mean = [v["mean_ms"] / r["mean_ms"] for v, r in zip(var, ref)]
        ratio_p95 = [v["p95_ms"] / r["p95_ms"] for v, r in zip(var, ref)]
        last = var[-1]
        results[n] = {"reference_mean_ms": [round(r["mean_ms"], 3) for r in ref],
                      "variant_mean_ms": [round(v["mean_ms"], 3) for v in var],
                      "reference_p95_ms": [round(r["p95_ms"], 3) for r in ref],
                      "variant_p95_ms": [round(v["p95_ms"], 3) for v in var],
                      "ratio_mean": round(float(np.median(ratio_mean)), 3),
                      "ratio_mean_range": [round(min(ratio_mean), 3), round(max(ratio_mean), 3)],
                      "ratio_p95": round(float(np.median(ratio_p95)), 3),
                      "ratio_p95_range": [round(min(ratio_p95), 3), round(max(ratio_p95), 3)],
                      "identical_calls": last["identical_calls"], "calls": last["calls"],
                      "max_abs_diff_m": last["max_abs_diff_m"],
                      "reference_identical_calls": ref[-1]["identical_calls"]}
        x = results[n]
        print(f"{n} agents: variant / reference mean {x['ratio_mean']:.3f} ({x['ratio_mean_range'][0]:.3f}-"
              f"{x['ratio_mean_range'][1]:.3f}), p95 {x['ratio_p95']:.3f} ({x['ratio_p95_range'][0]:.3f}-"
              f"{x['ratio_p95_range'][1]:.3f}); bit for bit {x['identical_calls']}/{x['calls']} calls, "
              f"max |diff| {x['max_abs_diff_m']:.1e} m", flush=True)
        if x["reference_identical_calls"] != x["calls"]:
            print(f"  warning: the reference itself reproduced only {x['reference_identical_calls']}/{x['calls']} "
                  "of the recorded outputs (is --reference the code in use?)", flush=True)
    print(json.dumps({"benchmark": "fast_ab", "variant": str(args.variant), "reference": str(args.reference),
                      "rounds": args.rounds, "repeats": args.repeats, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
