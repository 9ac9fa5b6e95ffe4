"""What a trial's reset costs in SUMO, and why every trial starts from the t = 0 snapshot.

    python benchmarks/reset_costs.py [--scenario scenarios/four_agent_hard.yaml] [--repeats 40]
                                     [--trials 20] [--offsets 7 3001] [--steps 300]

Two parts, on one SUMO instance of the scenario's network (libsumo):

1. **Reset costs**, median ms of ``--repeats`` each, the variants in turns: ``load`` (``SumoSession.reset``:
   SUMO reloaded with the seed, what one episode of plain SUMO does), ``snapshot`` (``SnapshotSession.reset``:
   the t = 0 state restored, what trials do), and ``simulation.loadState`` alone on that snapshot as SUMO
   writes it (``state``), without its random-number states (``state_no_rng``) and without its routes too
   (``state_minimal``): how much of the restore is the state's content and how much SUMO's fixed cost.
2. **Start-time dependence**: ``--trials`` trials of the scenario driven by SUMO alone (no controller, no
   Python drivers), once from t = 0 and once after k empty steps for each k in ``--offsets``; each step's
   positions, speeds and angles compared bit for bit. A trial whose motion differs would come out
   differently if a reset carried on at a later time instead of restoring t = 0.

The last line is one JSON object: ``reset_ms`` per variant, ``differing_runs`` of ``compared_runs``,
``max_speed_diff_mps`` and ``first_difference`` (trial, offset, step) of the first that differs.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mtp_sumo.config import load_scenario  # noqa: E402
from mtp_sumo.network import resolve_intersection  # noqa: E402
from mtp_sumo.sim.session import SnapshotSession, SumoSession  # noqa: E402
from mtp_sumo.trial import sample_trial  # noqa: E402


def reset_costs(session: SnapshotSession, seed: int, repeats: int) -> dict[str, float]:
    """Median ms per reset variant, the variants interleaved (one of each per round)."""
    session.reset(seed)  # takes the snapshot
    snapshot = Path(session._snapshot)
    text = snapshot.read_text()
    no_rng = re.sub(r"\s*<rng(?:Lane|State)\b[^>]*/>", "", text)
    no_rng = re.sub(r"\s*<rngState\b[^>]*>\s*</rngState>", "", no_rng)
    minimal = re.sub(r"\s*<route\b[^>]*/>", "", no_rng)
    files = {"state": snapshot, "state_no_rng": snapshot.with_name("t0.no_rng.xml"),
             "state_minimal": snapshot.with_name("t0.minimal.xml")}
    files["state_no_rng"].write_text(no_rng)
    files["state_minimal"].write_text(minimal)
    load_state = session.sumo.simulation.loadState
    variants = {
        "load": lambda: SumoSession.reset(session, seed),
        "snapshot": lambda: session.reset(seed),
        **{name: (lambda p=str(path): load_state(p)) for name, path in files.items()},
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, fn in variants.items():
            t0 = time.perf_counter()
            fn()
            times[name].append((time.perf_counter() - t0) * 1e3)
    session.abandon()  # the minimal state left SUMO without routes: start afresh for what follows
    return {name: statistics.median(ts) for name, ts in times.items()}


def bare_motion(session: SnapshotSession, spec, offset_steps: int, n_steps: int) -> list[tuple]:
    """Per step, every car's (step, id, x, y, speed, angle) with SUMO alone driving, the cars inserted
    after ``offset_steps`` empty steps from the t = 0 snapshot (their departure times shifted as much)."""
    session.reset(spec.seed)
    sim, veh = session.sumo.simulation, session.sumo.vehicle
    for _ in range(offset_steps):
        sim.step()
    start_s = sim.getTime()
    session.time_s = start_s
    for vehicle in spec.vehicles:
        if vehicle.depart_time_s > 1e-9:
            vehicle = vehicle.model_copy(update={"depart_time_s": vehicle.depart_time_s + start_s})
        session.add_vehicle(vehicle)
    rows = []
    for k in range(n_steps):
        sim.step()
        for vid in veh.getIDList():
            x, y = veh.getPosition(vid)
            rows.append((k, vid, x, y, veh.getSpeed(vid), veh.getAngle(vid)))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios/four_agent_hard.yaml")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--offsets", type=int, nargs="+", default=[7, 3001], help="empty steps before the cars")
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.trials < 0 or args.steps < 1 or any(k < 1 for k in args.offsets):
        ap.error("--repeats and --steps must be >= 1, --trials >= 0, every offset >= 1")

    scenario = load_scenario(args.scenario)
    intersection = resolve_intersection(scenario.network.net_file, scenario.network.junction)
    session = SnapshotSession(intersection, scenario.simulation.step_s, profiles=scenario.all_profiles())
    try:
        costs = reset_costs(session, sample_trial(scenario, intersection, 0).seed, args.repeats)
        print("== 1. reset costs, median ms ==")
        for name, ms in costs.items():
            print(f"{name:15s} {ms:7.3f}")

        print(f"== 2. start-time dependence: {args.trials} trials x offsets {args.offsets} ==")
        differing, max_dv, first = 0, 0.0, None
        profiles: set[str] = set()
        for i in range(args.trials):
            spec = sample_trial(scenario, intersection, i)
            profiles |= {v.params.profile for v in spec.vehicles}
            base = bare_motion(session, spec, 0, args.steps)
            for k in args.offsets:
                other = bare_motion(session, spec, k, args.steps)
                if other == base:
                    continue
                differing += 1
                pairs = list(zip(base, other))
                step = next((a[0] for a, b in pairs if a != b), min(len(base), len(other)))
                dv = max((abs(a[4] - b[4]) for a, b in pairs if a[:2] == b[:2]), default=float("inf"))
                max_dv = max(max_dv, dv)
                first = first or {"trial": i, "offset_steps": k, "step": step}
                print(f"trial {i:3d}, cars inserted after {k} steps: differs from step {step} on "
                      f"(largest speed difference {dv:.3g} m/s)")
    finally:
        session.close()
    compared = args.trials * len(args.offsets)
    print(f"{differing} of {compared} runs differ (profiles {sorted(profiles)})")
    print(json.dumps({
        "benchmark": "reset_costs", "scenario": args.scenario.name, "repeats": args.repeats,
        "reset_ms": {name: round(ms, 4) for name, ms in costs.items()},
        "trials": args.trials, "offsets_steps": args.offsets, "steps": args.steps,
        "compared_runs": compared, "differing_runs": differing, "max_speed_diff_mps": max_dv,
        "first_difference": first, "profiles": sorted(profiles),
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
