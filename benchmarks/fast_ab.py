"""A/B timing of a variant of the compiled predictor (``mtp_sumo/model/fast.py``) against the code in use.

    cp mtp_sumo/model/fast.py /tmp/fast_try.py        # then edit the copy
    python benchmarks/fast_ab.py /tmp/fast_try.py --agents 3 4 --rounds 4

Both versions reconstruct the same calls: the ``FastMTP.reconstruct`` inputs of the prediction benchmark's
synthetic scenes (``prediction_latency.synthetic_scenes``, seed 0), recorded once from the code in use
together with its outputs. Each version runs in a worker process of its own, and the two take turns call by
call: call i on one, then on the other, then call i + 1 on the second first (ABBA), each timed in its worker
on one thread, ``--repeats`` passes over the calls per round, in ``--rounds`` pairs of fresh workers. Why:

* the shared machine has slow spells of seconds to an hour (the same code read 1.6x slower for an hour);
  the two timings of one call are milliseconds apart, so they see the same machine, where versions timed
  one after the other, even in alternating processes a minute each, read 5-30% apart on the same code;
* two copies of ``fast.py`` cannot be timed in one process: every call of the second copy loaded is typed
  in Python, off numba's C dispatch path (about 4 ms a call);
* fresh pairs of processes per round, because one process may run the same code a few percent faster
  than another (where its code and arrays fall in memory).

Prints, per round, each version's mean and p95 reconstruction time (ms) per agent count; then per agent
count the ratio variant / reference of the means and of the p95s (the median over rounds, and the range),
the share of paired calls on which the variant was faster, how many calls it reproduced bit for bit and its
largest difference from the recorded outputs (m). The last line is one JSON object
(``results["4"]["ratio_mean"]``). A variant compiles when its worker first starts (numba caches the machine
code beside the file, under the file's name as module name: name each copy uniquely), which is not timed.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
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
    taken = importlib.util.find_spec(name) if name.isidentifier() else None
    if not name.isidentifier() or (taken is not None and Path(taken.origin or "").resolve() != path):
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


def worker(path: Path, calls_file: Path) -> None:
    """Serve timings of the module at ``path`` on the recorded calls, one line per request on stdin (run in a
    process of its own): ``time N I`` -> the seconds of call I of N agents; ``check`` -> per agent count the
    calls reproduced bit for bit and the largest difference (JSON); ``quit``."""
    from threadpoolctl import threadpool_limits

    from mtp_sumo.model.checkpoint import bundled_mtp, load_checkpoint

    if hasattr(os, "sched_setaffinity"):  # both versions' workers on one CPU, the same for both (see _round)
        os.sched_setaffinity(0, {max(os.sched_getaffinity(0))})
    module = load_fast(path)
    calls = pickle.loads(calls_file.read_bytes())
    models, check = {}, {}
    for n in calls:
        ck = load_checkpoint(bundled_mtp(n))
        models[n] = module.FastMTP(ck.modules["mode"], ck.modules["trajectory"]).warm_up()
    threadpool_limits(1)
    for n, recorded in calls.items():  # also the first pass over every call, untimed
        identical, worst = 0, 0.0
        for past_xy, edge_classes, destinations, scene, expected in recorded:
            got = models[n].reconstruct(past_xy, edge_classes, destinations, scene=scene)
            identical += int(np.array_equal(got, expected))
            worst = max(worst, float(np.abs(got.astype(np.float64) - expected).max()) if got.size else 0.0)
        check[str(n)] = {"identical_calls": identical, "calls": len(recorded), "max_abs_diff_m": worst}
    print("ready", flush=True)
    for line in sys.stdin:
        words = line.split()
        if words[0] == "time":
            n, i = int(words[1]), int(words[2])
            past_xy, edge_classes, destinations, scene, _ = calls[n][i]
            t0 = time.perf_counter()
            models[n].reconstruct(past_xy, edge_classes, destinations, scene=scene)
            print(repr(time.perf_counter() - t0), flush=True)
        elif words[0] == "check":
            print(json.dumps(check), flush=True)
        else:
            return


class _Worker:
    """One version's worker process (:func:`worker`)."""

    def __init__(self, path: Path, calls_file: Path):
        self.path = path
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", str(path), "--calls-file", str(calls_file)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self._expect("ready")

    def _line(self) -> str:
        line = self.proc.stdout.readline()
        if not line:
            self.proc.wait()
            raise SystemExit(f"fast_ab: the worker for {self.path} failed:\n{self.proc.stderr.read().strip()}")
        return line.strip()

    def _expect(self, word: str) -> None:
        line = self._line()
        if line != word:
            raise SystemExit(f"fast_ab: the worker for {self.path} said {line!r}")

    def time(self, n: int, i: int) -> float:
        self.proc.stdin.write(f"time {n} {i}\n")
        self.proc.stdin.flush()
        return float(self._line())

    def check(self) -> dict:
        self.proc.stdin.write("check\n")
        self.proc.stdin.flush()
        return json.loads(self._line())

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.flush()
            self.proc.wait(timeout=60)


def _round(versions: dict[str, Path], calls_file: Path, calls: dict[int, int], repeats: int, first: str):
    """Both versions' workers, then every call timed on each in turn (ABBA: who goes first alternates)."""
    workers = {}
    try:
        for v in (first, *[v for v in versions if v != first]):  # started in this round's order
            workers[v] = _Worker(versions[v], calls_file)
        times = {v: {n: [] for n in calls} for v in versions}
        order = list(workers)
        k = 0
        for _ in range(repeats):
            for n, count in calls.items():
                for i in range(count):
                    for v in (order if k % 2 == 0 else order[::-1]):
                        times[v][n].append(workers[v].time(n, i))
                    k += 1
        checks = {v: w.check() for v, w in workers.items()}
    finally:
        for w in workers.values():
            w.close()
    return times, checks


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variant", type=Path, nargs="?", help="a modified copy of mtp_sumo/model/fast.py")
    ap.add_argument("--reference", type=Path, default=IN_USE, help="default: the code in use")
    ap.add_argument("--agents", type=int, nargs="+", default=[3, 4])
    ap.add_argument("--calls", type=int, default=200, help="predictions recorded per agent count")
    ap.add_argument("--rounds", type=int, default=2, help="pairs of fresh worker processes")
    ap.add_argument("--repeats", type=int, default=3, help="timings of every call per version and round")
    ap.add_argument("--worker", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--calls-file", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker is not None:
        worker(args.worker, args.calls_file)
        return 0
    if args.variant is None:
        ap.error("the variant's path is required")
    for path in (args.variant, args.reference):
        if not path.is_file():
            ap.error(f"{path}: no such file")
    if min(args.rounds, args.calls, args.repeats) < 1:
        ap.error("--rounds, --calls and --repeats must be at least 1")
    from mtp_sumo.model.checkpoint import CheckpointError, bundled_mtp

    for n in args.agents:
        try:
            bundled_mtp(n)
        except CheckpointError as exc:
            ap.error(f"--agents {n}: {exc}")
    versions = {"reference": args.reference, "variant": args.variant}
    with tempfile.TemporaryDirectory(prefix="fast_ab_") as tmp:
        calls_file = Path(tmp) / "calls.pkl"
        print(f"recording {args.calls} predictions per agent count with the code in use ...", file=sys.stderr, flush=True)
        recorded = record_calls(args.agents, args.calls)
        calls_file.write_bytes(pickle.dumps(recorded))
        counts = {n: len(c) for n, c in recorded.items()}
        rounds = []
        for r in range(args.rounds):
            print(f"round {r + 1}: starting the two workers (a copy not compiled yet takes about a minute) ...",
                  file=sys.stderr, flush=True)
            times, checks = _round(versions, calls_file, counts, args.repeats, "reference" if r % 2 == 0 else "variant")
            rounds.append((times, checks))
            print(f"round {r + 1}: " + "; ".join(
                f"{n} agents reference mean {1e3 * np.mean(times['reference'][n]):.3f} p95 "
                f"{1e3 * np.percentile(times['reference'][n], 95):.3f}, variant mean "
                f"{1e3 * np.mean(times['variant'][n]):.3f} p95 {1e3 * np.percentile(times['variant'][n], 95):.3f} ms"
                for n in counts), flush=True)
    results = {}
    for n in counts:
        ref = [np.array(t["reference"][n]) for t, _ in rounds]
        var = [np.array(t["variant"][n]) for t, _ in rounds]
        ratio_mean = [v.mean() / r.mean() for v, r in zip(var, ref)]
        ratio_p95 = [np.percentile(v, 95) / np.percentile(r, 95) for v, r in zip(var, ref)]
        # pairs of one call's two timings, adjacent in time: the share of calls the variant was faster on
        faster = float(np.mean(np.concatenate(var) < np.concatenate(ref)))
        check_v, check_r = rounds[-1][1]["variant"][str(n)], rounds[-1][1]["reference"][str(n)]
        results[str(n)] = x = {
            "reference_mean_ms": [round(1e3 * r.mean(), 3) for r in ref],
            "variant_mean_ms": [round(1e3 * v.mean(), 3) for v in var],
            "reference_p95_ms": [round(1e3 * np.percentile(r, 95), 3) for r in ref],
            "variant_p95_ms": [round(1e3 * np.percentile(v, 95), 3) for v in var],
            "ratio_mean": round(float(np.median(ratio_mean)), 3),
            "ratio_mean_range": [round(float(min(ratio_mean)), 3), round(float(max(ratio_mean)), 3)],
            "ratio_p95": round(float(np.median(ratio_p95)), 3),
            "ratio_p95_range": [round(float(min(ratio_p95)), 3), round(float(max(ratio_p95)), 3)],
            "variant_faster_share": round(faster, 3),
            "identical_calls": check_v["identical_calls"], "calls": check_v["calls"],
            "max_abs_diff_m": check_v["max_abs_diff_m"], "reference_identical_calls": check_r["identical_calls"]}
        print(f"{n} agents: variant / reference mean {x['ratio_mean']:.3f} ({x['ratio_mean_range'][0]:.3f}-"
              f"{x['ratio_mean_range'][1]:.3f}), p95 {x['ratio_p95']:.3f} ({x['ratio_p95_range'][0]:.3f}-"
              f"{x['ratio_p95_range'][1]:.3f}); variant faster on {100 * faster:.0f}% of the paired calls; "
              f"bit for bit {x['identical_calls']}/{x['calls']} calls, max |diff| {x['max_abs_diff_m']:.1e} m",
              flush=True)
        if x["reference_identical_calls"] != x["calls"]:
            print(f"  warning: the reference itself reproduced only {x['reference_identical_calls']}/{x['calls']} "
                  "of the recorded outputs (is --reference the code in use?)", flush=True)
    print(json.dumps({"benchmark": "fast_ab", "variant": str(args.variant), "reference": str(args.reference),
                      "rounds": args.rounds, "repeats": args.repeats, "results": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
