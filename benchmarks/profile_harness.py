"""Where the harness spends its time per step: cProfile, unprofiled section timings, leaf costs.

    python benchmarks/profile_harness.py [--episodes 300] [--mpc-episodes 30] [--top 25] [--trial 0]

Uses the same episode as ``harness_speed.py`` (four_agent_hard, 4 vehicles, 300 steps of 0.1 s, the
ego's arrival check off). Prints four parts:

1. **cProfile** of ``run_trial`` over ``--episodes`` autopilot and ``--mpc-episodes`` MPC episodes:
   the top functions by own time, with calls per step, µs per call and µs per step (profiler overhead
   inflates cheap, frequently called Python functions, so use part 2 for absolute figures);
2. **sections**: a copy of ``run_trial``'s loop (``rollout.run_trial`` as of this writing) with a
   ``perf_counter_ns`` around each stage, no profiler: µs per step of each stage;
3. **SUMO ladder**: bare ``simulationStep`` -> ``SumoSession.step`` (vehicle subscriptions) ->
   ``+ states()``, µs per step, to split SUMO-side subscription cost from Python-side conversion;
4. **leaf costs**: ``timeit`` of the per-vehicle / per-pair functions on states recorded from the episode.

The episode is the first trial from ``--trial`` on that runs all its steps (see ``harness_speed.pick_trial``).
The section copy must follow ``mtp_sumo/rollout.py``: the script stops unless the copy's trajectory equals
``run_trial``'s, and prints its total next to ``run_trial``'s.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import math
import pstats
import statistics
import sys
import time
import timeit
from collections import deque
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness_speed import episode_scenario, pick_trial  # noqa: E402

from mtp_sumo import collisions as coll  # noqa: E402
from mtp_sumo.network import resolve_intersection  # noqa: E402
from mtp_sumo.plan import Observation, make_controller  # noqa: E402
from mtp_sumo.rollout import HISTORY_STEPS, TrialResult, _CollisionLog, _min_distance_to_ego, run_trial  # noqa: E402
from mtp_sumo.sim.drivers import make_drivers  # noqa: E402
from mtp_sumo.sim.session import SumoSession  # noqa: E402
from mtp_sumo.state import VehicleState  # noqa: E402
from mtp_sumo.trial import EGO_ID  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SECTIONS = ["sumo_step", "states", "history", "record", "collisions_sumo", "collisions_geometric",
            "min_distance", "ego_checks", "drivers", "set_speed", "observation", "controller", "loop_other"]


# ------------------------------------------------------------------------------------------------ 1. cProfile
def profile(session, scenario, intersection, spec, controller: str, episodes: int, top: int, n_steps: int):
    pr = cProfile.Profile()
    gc.collect()
    pr.enable()
    for _ in range(episodes):
        run_trial(session, scenario, intersection, spec, controller)
    pr.disable()
    stats = pstats.Stats(pr)
    steps = episodes * n_steps
    rows = []
    for (file, line, func), (cc, nc, tt, ct, _callers) in stats.stats.items():
        short = _short(file, line, func)
        rows.append((tt, ct, nc, short))
    total = sum(r[0] for r in rows)
    rows.sort(reverse=True)
    print(f"\n== 1. cProfile: {controller}, {episodes} episodes x {n_steps} steps, "
          f"{total * 1e6 / steps:.1f} us/step under the profiler ==")
    print(f"{'function':62s} {'calls/step':>10s} {'own us/call':>11s} {'cum us/call':>11s} "
          f"{'own us/step':>11s} {'cum us/step':>11s}")
    for tt, ct, nc, short in rows[:top]:
        print(f"{short[:62]:62s} {nc / steps:10.2f} {tt * 1e6 / nc:11.2f} {ct * 1e6 / nc:11.2f} "
              f"{tt * 1e6 / steps:11.2f} {ct * 1e6 / steps:11.2f}")


def _short(file: str, line: int, func: str) -> str:
    if file == "~":
        return func
    p = Path(file)
    parts = p.parts
    if "mtp_sumo" in parts:
        rel = "/".join(parts[parts.index("mtp_sumo"):])
    elif "site-packages" in parts:
        rel = "/".join(parts[parts.index("site-packages") + 1:])
    else:
        rel = p.name
    return f"{rel}:{line}({func})"


# ------------------------------------------------------------------------------------------------ 2. sections
def sectioned_trial(session, scenario, intersection, spec, controller_name: str, acc: dict[str, int],
                    record: bool = True, keep_states: list | None = None) -> TrialResult:
    """rollout.run_trial with a clock around each stage (keep in step with mtp_sumo/rollout.py)."""
    clock = time.perf_counter_ns
    step_s = scenario.simulation.step_s
    result = TrialResult(trial=spec.trial, seed=spec.seed, controller=controller_name)
    controller = make_controller(controller_name, scenario)
    ego_spec = spec.ego
    ego_path = intersection.movements[ego_spec.movement]
    takeover_s = ego_path.s_at_distance_before_centre(scenario.ego.takeover_radius_m)
    handback_s = ego_path.s_at_distance_after_centre(scenario.ego.takeover_radius_m)
    arrival_s = ego_path.s_at_distance_after_centre(scenario.ego.arrival_distance_m)
    params = {v.vehicle_id: v.params for v in spec.vehicles}
    t_setup = clock()
    session.reset(spec.seed)
    for vehicle in spec.vehicles:
        session.add_vehicle(vehicle)
    drivers = make_drivers(scenario.drivers.regime.value, intersection, params, step_s, spec.seed)
    acc["setup"] = acc.get("setup", 0) + clock() - t_setup
    collisions = _CollisionLog()
    history: dict[str, deque] = {}
    phase = "approach"
    n_steps = int(round(scenario.simulation.time_limit_s / step_s))
    t_loop = clock()
    for _ in range(n_steps):
        c0 = clock()
        session.step()
        t = session.time_s
        c1 = clock()
        states = session.states()
        c2 = clock()
        for vid, st in states.items():
            history.setdefault(vid, deque(maxlen=HISTORY_STEPS)).append(
                (st.x_m, st.y_m, st.heading_rad, st.speed_mps))
        c3 = clock()
        if record:
            result.trajectory.extend((t, vid, st.x_m, st.y_m, st.heading_rad, st.speed_mps, st.controlled_by)
                                     for vid, st in states.items())
        c4 = clock()
        for c in session.collisions():
            collisions.add(t, c.collider, c.victim, "sumo")
        c5 = clock()
        for a, b in coll.colliding_pairs(states):
            collisions.add(t, a, b, "geometric")
        c6 = clock()
        result.min_distance_m = min(result.min_distance_m, _min_distance_to_ego(states))
        c7 = clock()
        ego_hits = [e for e in collisions.events if e.involves_ego]
        if ego_hits:
            result.collided = True
            break
        ego = states.get(EGO_ID)
        if ego is not None and ego.s_m >= arrival_s:
            result.arrived = True
            break
        if controller is not None and ego is not None:
            if phase == "approach" and ego.s_m >= takeover_s:
                session.take_over(EGO_ID, controller.name)
                controller.reset()
                phase = "controlled"
            elif phase == "controlled" and ego.s_m >= handback_s:
                session.hand_back(EGO_ID)
                phase = "handed_back"
        exclude = {EGO_ID} if phase == "controlled" else set()
        c8 = clock()
        commands = drivers.commands(states, t, exclude)
        c9 = clock()
        for vid, speed in commands.items():
            session.set_speed(vid, speed)
        c10 = clock()
        c11 = c12 = c10
        if phase == "controlled":
            obs = Observation(
                time_s=t, step_s=step_s, ego=ego, others=tuple(s for v, s in states.items() if v != EGO_ID),
                history={vid: np.asarray(h) for vid, h in history.items() if vid in states},
                ego_movement=ego_path, ego_params=ego_spec.params, intersection=intersection)
            c11 = clock()
            command = controller.step(obs)
            if command.pose is not None:
                session.move_to(EGO_ID, *command.pose, speed_mps=command.speed_mps)
            else:
                session.set_speed(EGO_ID, command.speed_mps)
            c12 = clock()
        if keep_states is not None:
            keep_states.append((t, states, set(exclude)))
        for name, d in (("sumo_step", c1 - c0), ("states", c2 - c1), ("history", c3 - c2), ("record", c4 - c3),
                        ("collisions_sumo", c5 - c4), ("collisions_geometric", c6 - c5),
                        ("min_distance", c7 - c6), ("ego_checks", c8 - c7), ("drivers", c9 - c8),
                        ("set_speed", c10 - c9), ("observation", c11 - c10), ("controller", c12 - c11)):
            acc[name] = acc.get(name, 0) + d
    acc["loop"] = acc.get("loop", 0) + clock() - t_loop
    if controller is not None:
        acc["planner"] = acc.get("planner", 0) + int(sum(controller.planner.runtimes_s) * 1e9)
    return result


def clock_overhead_ns() -> float:
    clock = time.perf_counter_ns
    n = 200000
    t0 = clock()
    for _ in range(n):
        clock()
    return (clock() - t0) / n


def sections(session, scenario, intersection, spec, controller: str, episodes: int, n_steps: int) -> None:
    per_episode: list[dict[str, int]] = []
    ref: list[float] = []
    sectioned_trial(session, scenario, intersection, spec, controller, {})  # warm-up
    for _ in range(episodes):
        gc.collect()
        acc: dict[str, int] = {}
        r = sectioned_trial(session, scenario, intersection, spec, controller, acc)
        assert not (r.collided or r.arrived), "the section copy ended early: it no longer matches run_trial"
        acc["loop_other"] = acc["loop"] - sum(acc[s] for s in SECTIONS if s in acc)
        per_episode.append(acc)
        gc.collect()
        t0 = time.perf_counter_ns()
        run_trial(session, scenario, intersection, spec, controller)
        ref.append((time.perf_counter_ns() - t0) / 1e6)
    med = {k: statistics.median(a[k] for a in per_episode) for k in per_episode[0]}
    overhead = clock_overhead_ns()
    print(f"\n== 2. sections: {controller}, {episodes} episodes, no profiler, median per episode (clock overhead "
          f"{overhead:.0f} ns per reading, 13 readings per step, not subtracted) ==")
    print(f"{'section':24s} {'us/step':>9s} {'share':>7s}")
    loop_us = med["loop"] / 1e3 / n_steps
    for s in SECTIONS:
        if s in med:
            us = med[s] / 1e3 / n_steps
            print(f"{s:24s} {us:9.2f} {100 * us / loop_us:6.1f}%")
    print(f"{'loop total':24s} {loop_us:9.2f}")
    if "planner" in med:
        print(f"{'  of which planner':24s} {med['planner'] / 1e3 / n_steps:9.2f}")
    print(f"{'setup (reset+insert)':24s} {med['setup'] / 1e6:9.3f} ms/episode")
    print(f"episode: section copy {(med['setup'] + med['loop']) / 1e6:.2f} ms, "
          f"run_trial {statistics.median(ref):.2f} ms (medians)")


# ------------------------------------------------------------------------------------------------ 3. ladder
def ladder(session, spec, n_steps: int, episodes: int) -> dict[str, float]:
    """µs/step: bare step; SumoSession.step (with vehicle subscriptions); + states(); + getAll only."""

    def run(kind: str) -> float:
        session.reset(spec.seed)
        for v in spec.vehicles:
            session.add_vehicle(v)
        gc.collect()
        t0 = time.perf_counter_ns()
        if kind == "bare":
            step = session.sumo.simulationStep
            for _ in range(n_steps):
                step()
        elif kind == "bare+subscribed":
            # vehicle subscriptions, results never read: SUMO-side cost of the subscriptions only
            import traci.constants as tc
            from mtp_sumo.sim import session as sess
            step = session.sumo.simulationStep
            sub = session.sumo.vehicle.subscribe
            res = session.sumo.simulation.getSubscriptionResults
            for _ in range(n_steps):
                step()
                for vid in res().get(tc.VAR_DEPARTED_VEHICLES_IDS, ()):
                    sub(vid, sess._SUBSCRIBED)
        elif kind == "session.step":
            for _ in range(n_steps):
                session.step()
        elif kind == "session.step+getAll":
            get_all = session.sumo.vehicle.getAllSubscriptionResults
            for _ in range(n_steps):
                session.step()
                get_all()
        elif kind == "session.step+states":
            for _ in range(n_steps):
                session.step()
                session.states()
        return (time.perf_counter_ns() - t0) / 1e3 / n_steps

    kinds = ["bare", "bare+subscribed", "session.step", "session.step+getAll", "session.step+states"]
    out = {k: [] for k in kinds}
    for rep in range(episodes):
        for k in kinds[rep % len(kinds):] + kinds[:rep % len(kinds)]:
            out[k].append(run(k))
    med = {k: statistics.median(v) for k, v in out.items()}
    print(f"\n== 3. SUMO ladder: {episodes} episodes each, µs per step (median; vehicles do not yield here) ==")
    prev = None
    for k in kinds:
        extra = "" if prev is None else f"   (+{med[k] - med[prev]:.2f})"
        print(f"{k:24s} {med[k]:8.2f}{extra}")
        prev = k
    return med


# ------------------------------------------------------------------------------------------------ 4. leaves
def leaves(session, scenario, intersection, spec, recorded) -> None:
    print("\n== 4. leaf costs (timeit on states recorded from the episode) ==")
    def near_pairs(s) -> int:
        vs = list(s.values())
        return sum(1 for i, p in enumerate(vs) for q in vs[i + 1:]
                   if abs(p.x_m - q.x_m) <= coll._REACH_M and abs(p.y_m - q.y_m) <= coll._REACH_M)

    steps_4 = [(t, s, ex) for t, s, ex in recorded if len(s) == 4]
    far_4 = [(t, s, ex) for t, s, ex in steps_4 if near_pairs(s) == 0] or steps_4
    t4, s4, _ = far_4[len(far_4) // 2]
    near_4 = [s for _, s, _ in steps_4 if near_pairs(s) == 1]
    vehicles = list(s4.values())
    a, b = vehicles[0], vehicles[1]
    n_pairs_near = sum(near_pairs(s) for _, s, _ in recorded)

    def us(fn, number=20000) -> float:
        fn()
        return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6

    rows = []
    rows.append(("VehicleState(...) constructor (frozen dataclass)", us(lambda: VehicleState(
        a.vehicle_id, a.x_m, a.y_m, a.heading_rad, a.speed_mps, a.s_m, a.lane_id, a.movement, a.controlled_by)),
        "4 per step"))
    session.reset(spec.seed)
    for v in spec.vehicles:
        session.add_vehicle(v)
    session.step()
    session.step()
    rows.append(("SumoSession.states() with 4 vehicles", us(session.states), "1 per step"))
    rows.append(("libsumo vehicle.getAllSubscriptionResults() (4 veh)",
                 us(session.sumo.vehicle.getAllSubscriptionResults), "1 per step"))
    rows.append(("libsumo simulation.getTime()", us(session.sumo.simulation.getTime), "1 per step"))
    rows.append(("colliding_pairs(4 vehicles, no pair within reach)", us(lambda: coll.colliding_pairs(s4)),
                 "1 per step"))
    if near_4:
        s_near = near_4[len(near_4) // 2]
        rows.append(("colliding_pairs(4 vehicles, 1 pair within reach)", us(lambda: coll.colliding_pairs(s_near)),
                     f"{len(near_4)} of {len(recorded)} steps"))
    rows.append(("box_corners(x, y, h) (numpy)", us(lambda: coll.box_corners(a.x_m, a.y_m, a.heading_rad)),
                 "2 per near pair"))
    ca, cb = coll.box_corners(a.x_m, a.y_m, a.heading_rad), coll.box_corners(a.x_m + 1.0, a.y_m, a.heading_rad)
    rows.append(("boxes_overlap(a, b) overlapping (numpy SAT)", us(lambda: coll.boxes_overlap(ca, cb)),
                 f"1 per near pair ({n_pairs_near} near pairs in {len(recorded)} steps)"))
    rows.append(("_min_distance_to_ego(4 vehicles)", us(lambda: _min_distance_to_ego(s4)), "1 per step"))

    # drivers: replay the recorded sequence on fresh drivers, per step
    params = {v.vehicle_id: v.params for v in spec.vehicles}

    def replay():
        d = make_drivers(scenario.drivers.regime.value, intersection, params, scenario.simulation.step_s, spec.seed)
        for t, s, ex in recorded:
            d.commands(s, t, ex)

    n = len(recorded)
    rows.append(("drivers.commands() mean over the episode", us(replay, number=20) / n, "1 per step"))
    d = make_drivers(scenario.drivers.regime.value, intersection, params, scenario.simulation.step_s, spec.seed)
    st = a
    rows.append(("  _update_waiting(4 vehicles)", us(lambda: d._update_waiting(s4, t4)), "1 per step"))
    rows.append(("  committed(state)", us(lambda: d.committed(st)), "~4-8 per step"))
    rows.append(("  yield_speed(state)", us(lambda: d.yield_speed(st)), "per vehicle not free"))
    zone = next(iter(intersection.conflicts.values()))
    rows.append(("  window(state, in, out)", us(lambda: d.window(st, zone.a_in_s, zone.a_out_s)),
                 "2 per conflicting pair decision"))
    rows.append(("  _must_yield(me, other)", us(lambda: d._must_yield(a, b)), "per pair on a decision step"))
    rows.append(("  Intersection.conflict(a, b)", us(lambda: intersection.conflict(a.movement, b.movement)),
                 "per pair x movement"))

    hist = deque([(1.0, 2.0, 3.0, 4.0)] * HISTORY_STEPS, maxlen=HISTORY_STEPS)
    rows.append(("np.asarray(deque of 15 4-tuples) (Observation.history)", us(lambda: np.asarray(hist)),
                 "4 per controlled step"))
    rows.append(("history deque append of a 4-tuple", us(lambda: hist.append((a.x_m, a.y_m, a.heading_rad,
                                                                               a.speed_mps))), "4 per step"))
    traj: list = []
    rows.append(("trajectory.extend(4 rows) (record=True)", us(lambda: traj.extend(
        (t4, vid, s.x_m, s.y_m, s.heading_rad, s.speed_mps, s.controlled_by) for vid, s in s4.items())),
        "1 per step"))
    traj.clear()
    rows.append(("VehicleState.velocity (numpy, MPC obs)", us(lambda: a.velocity), "3 per controlled step"))
    rows.append(("math.hypot pair distance", us(lambda: math.hypot(a.x_m - b.x_m, a.y_m - b.y_m)), "-"))
    print(f"{'function':58s} {'us/call':>8s}  calls")
    for name, cost, calls in rows:
        print(f"{name:58s} {cost:8.3f}  {calls}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "four_agent_hard.yaml"))
    ap.add_argument("--trial", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=300, help="autopilot episodes under cProfile (default 300)")
    ap.add_argument("--mpc-episodes", type=int, default=30, help="mpc episodes under cProfile (default 30)")
    ap.add_argument("--section-episodes", type=int, default=50, help="episodes for sections/ladder (default 50)")
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args(argv)

    scenario = episode_scenario(Path(args.scenario))
    intersection = resolve_intersection(scenario.network.net_file, scenario.network.junction)
    n_steps = int(round(scenario.simulation.time_limit_s / scenario.simulation.step_s))
    session = SumoSession(intersection, scenario.simulation.step_s)
    try:
        spec, _ = pick_trial(session, scenario, intersection, args.trial, n_steps)
        for c in ("autopilot", "mpc"):  # the section copy must still match run_trial
            ref = run_trial(session, scenario, intersection, spec, c)
            copy = sectioned_trial(session, scenario, intersection, spec, c, {})
            if ref.trajectory != copy.trajectory:
                raise SystemExit(f"the section copy's {c} trajectory differs from run_trial's: "
                                 "update sectioned_trial to follow mtp_sumo/rollout.py")
        print(f"episode: {Path(args.scenario).name} trial {spec.trial} (seed {spec.seed}), {len(spec.vehicles)} "
              f"vehicles, {n_steps} steps")
        if args.episodes:
            profile(session, scenario, intersection, spec, "autopilot", args.episodes, args.top, n_steps)
        if args.mpc_episodes:
            profile(session, scenario, intersection, spec, "mpc", args.mpc_episodes, args.top, n_steps)
        sections(session, scenario, intersection, spec, "autopilot", args.section_episodes, n_steps)
        sections(session, scenario, intersection, spec, "mpc", max(5, args.section_episodes // 5), n_steps)
        ladder(session, spec, n_steps, args.section_episodes)
        recorded: list = []
        sectioned_trial(session, scenario, intersection, spec, "autopilot", {}, keep_states=recorded)
        leaves(session, scenario, intersection, spec, recorded)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
