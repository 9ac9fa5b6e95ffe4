"""Measured what-ifs for the harness hot spots: drop-in candidates timed against the code in mtp_sumo.

    python benchmarks/hotspot_prototypes.py [--episodes 30] [--trial 0]

The episode is harness_speed's (the first trial from ``--trial`` on that runs all its steps).
Nothing in mtp_sumo is changed; each candidate lives here, is checked to give the same answer as the
original on the benchmark episode (and, for the box test, on random boxes), and is timed next to it:

1. ``states``: ``SumoSession.states()`` vs. the same conversion with per-vehicle constants cached at
   insertion and a cheap state type (frozen dataclasses cost ~1 µs to construct);
2. ``colliding_pairs``: the numpy separating-axis test vs. the same test in scalar ``math``, with the
   ego's minimum distance computed in the same pair loop (``_min_distance_to_ego`` folded in);
3. ``drivers``: ``DecentralizedDrivers.commands`` vs. a subclass that caches each vehicle's stop line;
4. ``reset``: ``simulation.load`` (re-parses the net every trial) vs. ``simulation.loadState`` of a
   snapshot of the empty network taken once;
5. ``lean loop``: ``run_trial`` vs. a copy of its loop with 1-3, no history when there is no
   controller, and the ego-collision flag kept instead of rescanning all events every step; its
   trajectory must equal ``run_trial``'s row for row;
6. ``circle_collisions``: the MPC's (K, n, M, 3, 3, 2) broadcast vs. a loop over the 9 circle pairs
   on (K, n, M) arrays (same result, far smaller temporaries).
"""

from __future__ import annotations

import argparse
import gc
import itertools
import math
import os
import statistics
import sys
import tempfile
import time
import timeit
from collections import deque
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import traci.constants as tc

sys.path.insert(0, str(Path(__file__).resolve().parent))
from harness_speed import episode_scenario, pick_trial  # noqa: E402

from mtp_sumo import collisions as coll  # noqa: E402
from mtp_sumo.network import resolve_intersection  # noqa: E402
from mtp_sumo.plan import Observation, make_controller  # noqa: E402
from mtp_sumo.plan import circles  # noqa: E402
from mtp_sumo.rollout import HISTORY_STEPS, TrialResult, _CollisionLog, _min_distance_to_ego, run_trial  # noqa: E402
from mtp_sumo.sim.drivers import STOP_MARGIN_M, DecentralizedDrivers, make_drivers  # noqa: E402
from mtp_sumo.sim.session import SumoSession  # noqa: E402
from mtp_sumo.state import CAR_LENGTH_M, CAR_WIDTH_M, VehicleState  # noqa: E402
from mtp_sumo.trial import EGO_ID  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
_POS, _ANG, _SPD, _DIST, _LANE = tc.VAR_POSITION, tc.VAR_ANGLE, tc.VAR_SPEED, tc.VAR_DISTANCE, tc.VAR_LANE_ID
_TWO_PI = 2.0 * math.pi


# ------------------------------------------------------------------------------------------------ 1. states
@dataclass(slots=True)
class FastState:
    """VehicleState's fields as a slots dataclass (not frozen: ~0.2 µs to build instead of ~1.1)."""

    vehicle_id: str
    x_m: float
    y_m: float
    heading_rad: float
    speed_mps: float
    s_m: float
    lane_id: str
    movement: tuple[int, int]
    controlled_by: str

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m])

    @property
    def velocity(self) -> np.ndarray:
        return self.speed_mps * np.array([math.cos(self.heading_rad), math.sin(self.heading_rad)])


class FastStates:
    """states() with each vehicle's constants (start_s, half length, movement) looked up once."""

    def __init__(self, session: SumoSession, cls=FastState):
        self.session = session
        self.cls = cls
        self.consts: dict[str, tuple[float, float, tuple[int, int]]] = {}
        self.get_all = session.sumo.vehicle.getAllSubscriptionResults

    def __call__(self) -> dict:
        out = {}
        consts = self.consts
        controlled = self.session._controlled_by
        cls = self.cls
        cos, sin, pi = math.cos, math.sin, math.pi
        for vid, r in self.get_all().items():
            c = consts.get(vid)
            if c is None:
                spec = self.session._specs.get(vid)
                if spec is None:
                    continue
                c = consts[vid] = (spec.start_s, 0.5 * self.session._length[vid], spec.movement)
            start_s, half, movement = c
            fx, fy = r[_POS]
            heading = (math.radians(90.0 - r[_ANG]) + pi) % _TWO_PI - pi
            out[vid] = cls(vid, fx - half * cos(heading), fy - half * sin(heading), heading, r[_SPD],
                           start_s + r[_DIST], r[_LANE], movement, controlled[vid])
        return out


# ------------------------------------------------------------------------------------------------ 2. boxes
_HL, _HW = 0.5 * CAR_LENGTH_M, 0.5 * CAR_WIDTH_M
_REACH2 = coll._REACH_M ** 2


def boxes_overlap_math(ax, ay, ah, bx, by, bh, hl=_HL, hw=_HW) -> bool:
    """Separating-axis test of two equal oriented boxes in scalar math (touching counts as overlap)."""
    ca, sa, cb, sb = math.cos(ah), math.sin(ah), math.cos(bh), math.sin(bh)
    dx, dy = bx - ax, by - ay
    # the four candidate axes: a's length/width directions, b's length/width directions
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = hl * abs(ca * nx + sa * ny) + hw * abs(-sa * nx + ca * ny)
        rb = hl * abs(cb * nx + sb * ny) + hw * abs(-sb * nx + cb * ny)
        if abs(dx * nx + dy * ny) > ra + rb:
            return False
    return True


def pairs_and_ego_distance(states: dict) -> tuple[list[tuple[str, str]], float]:
    """colliding_pairs and _min_distance_to_ego in one loop over the pairs."""
    out = []
    ego_min = math.inf
    items = list(states.values())
    for a, b in itertools.combinations(items, 2):
        dx, dy = a.x_m - b.x_m, a.y_m - b.y_m
        if a.vehicle_id == EGO_ID or b.vehicle_id == EGO_ID:
            d = math.hypot(dx, dy)
            if d < ego_min:
                ego_min = d
        if dx * dx + dy * dy > _REACH2:  # centres farther apart than the two half-diagonals
            continue
        if boxes_overlap_math(a.x_m, a.y_m, a.heading_rad, b.x_m, b.y_m, b.heading_rad):
            out.append((a.vehicle_id, b.vehicle_id) if a.vehicle_id < b.vehicle_id else (b.vehicle_id, a.vehicle_id))
    return out, ego_min


# ------------------------------------------------------------------------------------------------ 3. drivers
class CachedStopLineDrivers(DecentralizedDrivers):
    """DecentralizedDrivers with the stop line looked up once per movement (no other change)."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self._line = {key: m.stop_line_s - STOP_MARGIN_M for key, m in self.intersection.movements.items()}

    def _stop_line(self, state) -> float:
        return self._line[state.movement]


# ------------------------------------------------------------------------------------------------ 5. lean loop
_NO_EXCLUDE: frozenset = frozenset()
_EXCLUDE_EGO = frozenset({EGO_ID})


def lean_trial(session, scenario, intersection, spec, controller_name, record=True, snapshot: str | None = None,
               drivers_cls=None) -> TrialResult:
    """run_trial with the candidate changes; same outcome and trajectory."""
    step_s = scenario.simulation.step_s
    result = TrialResult(trial=spec.trial, seed=spec.seed, controller=controller_name)
    controller = make_controller(controller_name, scenario.ego.control_mode.value)
    ego_spec = spec.ego
    ego_path = intersection.movements[ego_spec.movement]
    takeover_s = ego_path.s_at_distance_before_centre(scenario.ego.takeover_radius_m)
    handback_s = ego_path.s_at_distance_after_centre(scenario.ego.takeover_radius_m)
    arrival_s = ego_path.s_at_distance_after_centre(scenario.ego.arrival_distance_m)
    params = {v.vehicle_id: v.params for v in spec.vehicles}
    if snapshot is None:
        session.reset(spec.seed)
    else:
        fast_reset(session, snapshot)
    for vehicle in spec.vehicles:
        session.add_vehicle(vehicle)
    if drivers_cls is None:
        drivers = make_drivers(scenario.drivers.regime.value, intersection, params, step_s, spec.seed)
    else:
        drivers = drivers_cls(intersection, params, step_s, np.random.default_rng([spec.seed, 1]))
    collisions = _CollisionLog()
    history: dict[str, deque] = {}
    keep_history = controller is not None
    phase = "approach"
    states_of = FastStates(session)
    traj = result.trajectory
    set_speed = session.set_speed
    ego_hit = False
    n_steps = int(round(scenario.simulation.time_limit_s / step_s))
    for _ in range(n_steps):
        session.step()
        t = session.time_s
        states = states_of()
        if keep_history:
            for vid, st in states.items():
                h = history.get(vid)
                if h is None:
                    h = history[vid] = deque(maxlen=HISTORY_STEPS)
                h.append((st.x_m, st.y_m, st.heading_rad, st.speed_mps))
        if record:
            traj.extend((t, vid, st.x_m, st.y_m, st.heading_rad, st.speed_mps, st.controlled_by)
                        for vid, st in states.items())
        for c in session.collisions():
            e = collisions.add(t, c.collider, c.victim, "sumo")
            ego_hit = ego_hit or (e is not None and e.involves_ego)
        pairs, ego_min = pairs_and_ego_distance(states)
        for a, b in pairs:
            e = collisions.add(t, a, b, "geometric")
            ego_hit = ego_hit or (e is not None and e.involves_ego)
        if ego_min < result.min_distance_m:
            result.min_distance_m = ego_min
        if ego_hit:
            ego_hits = [e for e in collisions.events if e.involves_ego]
            result.collided = True
            result.collided_sumo = any(e.source == "sumo" for e in ego_hits)
            result.collided_geometric = any(e.source == "geometric" for e in ego_hits)
            break
        ego = states.get(EGO_ID)
        if ego is not None and ego.s_m >= arrival_s:
            result.arrived = True
            result.time_to_destination_s = t - ego_spec.depart_time_s
            break
        if controller is not None and ego is not None:
            if phase == "approach" and ego.s_m >= takeover_s:
                session.take_over(EGO_ID, controller.name)
                controller.reset()
                result.takeover_time_s = t
                phase = "controlled"
            elif phase == "controlled" and ego.s_m >= handback_s:
                session.hand_back(EGO_ID)
                result.handback_time_s = t
                phase = "handed_back"
        for vid, speed in drivers.commands(states, t, _EXCLUDE_EGO if phase == "controlled" else _NO_EXCLUDE).items():
            set_speed(vid, speed)
        if phase == "controlled":
            obs = Observation(
                time_s=t, step_s=step_s, ego=ego, others=tuple(s for v, s in states.items() if v != EGO_ID),
                history={vid: np.asarray(h) for vid, h in history.items() if vid in states},
                ego_movement=ego_path, ego_params=ego_spec.params, intersection=intersection)
            command = controller.step(obs)
            if command.pose is not None:
                session.move_to(EGO_ID, *command.pose, speed_mps=command.speed_mps)
            else:
                set_speed(EGO_ID, command.speed_mps)
    if not result.arrived or result.collided:
        result.time_to_destination_s = scenario.simulation.time_limit_s
    result.collisions = collisions.events
    result.background_collisions = len({(e.a, e.b) for e in collisions.events if not e.involves_ego})
    if controller is not None:
        result.planning_runtimes_s = list(controller.planner.runtimes_s)
    return result


# ------------------------------------------------------------------------------------------------ 4. reset
def make_snapshot(session: SumoSession, seed: int) -> str:
    """Load once, add the routes (SumoSession.reset does), save the empty network at t=0."""
    session.reset(seed)
    path = os.path.join(tempfile.mkdtemp(prefix="mtp_bench_"), "empty.state.xml")
    session.sumo.simulation.saveState(path)
    return path


def fast_reset(session: SumoSession, snapshot: str) -> None:
    """What SumoSession.reset does, with loadState instead of load (routes come with the snapshot).

    Caveat: SUMO's RNG is not re-seeded by loadState (save with --save-state.rng to restore it); the
    bundled vType has sigma=0, speedDev=0, impatience=0, so nothing here draws from it.
    """
    session.sumo.simulation.loadState(snapshot)
    session.sumo.simulation.subscribe([tc.VAR_DEPARTED_VEHICLES_IDS, tc.VAR_COLLIDING_VEHICLES_NUMBER])
    session._specs.clear()
    session._length.clear()
    session._controlled_by.clear()
    session._speed_cmd.clear()
    session.time_s = 0.0


# ------------------------------------------------------------------------------------------------ 6. circles
def circle_collisions_pairwise(a: np.ndarray, b: np.ndarray, margin_m: float = 0.0) -> np.ndarray:
    """circles.circle_collisions without the (..., 3, 3, 2) temporary: one (...) test per circle pair."""
    limit2 = (2.0 * circles.CIRCLE_RADIUS_M + margin_m) ** 2
    hit = None
    for i in range(3):
        ax, ay = a[..., i, 0], a[..., i, 1]
        for j in range(3):
            dx = ax - b[..., j, 0]
            dy = ay - b[..., j, 1]
            h = dx * dx + dy * dy < limit2
            hit = h if hit is None else (hit | h)
    return hit


# ------------------------------------------------------------------------------------------------ helpers
def us(fn, number: int) -> float:
    fn()
    return min(timeit.repeat(fn, number=number, repeat=5)) / number * 1e6


def median_ms(fn, reps: int) -> float:
    """Median CPU time of this thread (SUMO runs on it), ms."""
    out = []
    for _ in range(reps):
        gc.collect()
        t0 = time.thread_time_ns()
        fn()
        out.append((time.thread_time_ns() - t0) / 1e6)
    return statistics.median(out)


def recorded_states(session, scenario, intersection, spec):
    rows = []
    run_trial(session, scenario, intersection, spec, "autopilot",
              on_step=lambda _s, states, _c: rows.append((session.time_s, states)))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "four_agent_hard.yaml"))
    ap.add_argument("--trial", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=30)
    args = ap.parse_args(argv)
    scenario = episode_scenario(Path(args.scenario))
    intersection = resolve_intersection(scenario.network.net_file, scenario.network.junction)
    step_s = scenario.simulation.step_s
    n_steps = int(round(scenario.simulation.time_limit_s / step_s))
    session = SumoSession(intersection, step_s)
    try:
        spec, _ = pick_trial(session, scenario, intersection, args.trial, n_steps)
        rec = recorded_states(session, scenario, intersection, spec)
        n = len(rec)
        print(f"episode: trial {spec.trial} (seed {spec.seed}), {n} steps recorded\n")
        print(f"{'candidate':60s} {'orig us':>9s} {'new us':>9s} {'saved us/step':>13s}")

        # 1. states
        session.reset(spec.seed)
        for v in spec.vehicles:
            session.add_vehicle(v)
        session.step()
        session.step()
        fast = FastStates(session)
        fast_vs = FastStates(session, VehicleState)
        a, b, c = session.states(), fast(), fast_vs()
        assert all(a[k] == c[k] for k in a) and all(
            [getattr(a[k], f) for f in VehicleState.__dataclass_fields__] ==
            [getattr(b[k], f) for f in VehicleState.__dataclass_fields__] for k in a)
        t_orig = us(session.states, 20000)
        t_vs = us(fast_vs, 20000)
        t_fast = us(fast, 20000)
        print(f"{'1a states(): cached constants, positional, VehicleState':60s} {t_orig:9.2f} {t_vs:9.2f} "
              f"{t_orig - t_vs:13.2f}")
        print(f"{'1b states(): cached constants + slots state type':60s} {t_orig:9.2f} {t_fast:9.2f} "
              f"{t_orig - t_fast:13.2f}")

        # 2. boxes (+ min distance): equality on the episode and on random near boxes
        for _, st in rec:
            pairs, dmin = pairs_and_ego_distance(st)
            assert sorted(pairs) == sorted(coll.colliding_pairs(st))
            ref = _min_distance_to_ego(st)
            assert (dmin == ref) or (math.isinf(ref) and math.isinf(dmin)) or abs(dmin - ref) < 1e-12
        rng = np.random.default_rng(0)
        mismatches = 0
        for _ in range(20000):
            ax, ay, bx, by = rng.uniform(-4, 4, 4)
            ah, bh = rng.uniform(-math.pi, math.pi, 2)
            ref = coll.boxes_overlap(coll.box_corners(ax, ay, ah), coll.box_corners(bx, by, bh))
            mismatches += ref != boxes_overlap_math(ax, ay, ah, bx, by, bh)
        t_orig = us(lambda: [(coll.colliding_pairs(st), _min_distance_to_ego(st)) for _, st in rec], 20) / n
        t_new = us(lambda: [pairs_and_ego_distance(st) for _, st in rec], 20) / n
        print(f"{'2  colliding_pairs + _min_distance_to_ego, scalar SAT':60s} {t_orig:9.2f} {t_new:9.2f} "
              f"{t_orig - t_new:13.2f}   (random boxes: {mismatches} / 20000 differ)")
        ov = [(coll.box_corners(0, 0, 0.3), coll.box_corners(1.0, 0.5, 1.2))]
        t_o = us(lambda: coll.boxes_overlap(*ov[0]) and None, 20000) + 2 * us(lambda: coll.box_corners(0, 0, 0.3), 20000)
        t_n = us(lambda: boxes_overlap_math(0, 0, 0.3, 1.0, 0.5, 1.2), 20000)
        print(f"{'   per near pair: box_corners x2 + boxes_overlap vs scalar':60s} {t_o:9.2f} {t_n:9.2f}")

        # 3. drivers
        params = {v.vehicle_id: v.params for v in spec.vehicles}

        def replay(cls):
            d = cls(intersection, params, step_s, np.random.default_rng([spec.seed, 1]))
            return [d.commands(st, t) for t, st in rec]

        assert replay(DecentralizedDrivers) == replay(CachedStopLineDrivers)
        t_orig = us(lambda: replay(DecentralizedDrivers), 20) / n
        t_new = us(lambda: replay(CachedStopLineDrivers), 20) / n
        print(f"{'3  drivers.commands(): stop line cached per movement':60s} {t_orig:9.2f} {t_new:9.2f} "
              f"{t_orig - t_new:13.2f}")

        # 4. reset
        snap = make_snapshot(session, spec.seed)
        t_load = median_ms(lambda: session.reset(spec.seed), 20) * 1e3
        t_state = median_ms(lambda: fast_reset(session, snap), 20) * 1e3
        print(f"{'4  reset: simulation.load vs loadState(empty snapshot)':60s} {t_load:9.0f} {t_state:9.0f} "
              f"{(t_load - t_state) / n_steps:13.2f}   (per episode: {(t_load - t_state) / 1e3:.2f} ms)")

        # 5. lean loop: same trajectory, then timed alternately
        for ctrl in ("autopilot", "mpc"):
            r0 = run_trial(session, scenario, intersection, spec, ctrl)
            r1 = lean_trial(session, scenario, intersection, spec, ctrl)
            r2 = lean_trial(session, scenario, intersection, spec, ctrl, snapshot=snap,
                            drivers_cls=CachedStopLineDrivers)
            assert r0.trajectory == r1.trajectory == r2.trajectory, f"lean loop differs from run_trial ({ctrl})"
            assert r0.collisions == r1.collisions == r2.collisions and r0.min_distance_m == r1.min_distance_m
        variants = {
            "run_trial": lambda: run_trial(session, scenario, intersection, spec, "autopilot"),
            "lean": lambda: lean_trial(session, scenario, intersection, spec, "autopilot"),
            "lean+loadState": lambda: lean_trial(session, scenario, intersection, spec, "autopilot", snapshot=snap,
                                                 drivers_cls=CachedStopLineDrivers),
            "bare": lambda: _bare(session, spec, n_steps),
            "bare+loadState": lambda: _bare(session, spec, n_steps, snap),
            "setup": lambda: _bare(session, spec, 0),
            "setup+loadState": lambda: _bare(session, spec, 0, snap),
        }
        times = {k: [] for k in variants}
        for rnd in range(args.episodes):
            keys = list(variants)
            for k in keys[rnd % len(keys):] + keys[:rnd % len(keys)]:
                gc.collect()
                t0 = time.thread_time_ns()
                variants[k]()
                times[k].append((time.thread_time_ns() - t0) / 1e6)
        med = {k: statistics.median(v) for k, v in times.items()}
        print(f"\n5  whole autopilot episode, {args.episodes} episodes each (median CPU ms; same trajectory as run_trial):")
        print(f"   {'':18s} {'episode':>8s}    {'us/step':>7s}          {'x bare':>6s}   {'loop us/step':>12s} "
              f"{'loop x bare':>11s}")
        for k in ("run_trial", "lean", "lean+loadState", "bare", "bare+loadState"):
            v = med[k]
            state = "loadState" in k
            ref, setup = (med["bare+loadState"], med["setup+loadState"]) if state else (med["bare"], med["setup"])
            loop = (v - setup) * 1e3 / n_steps
            loop_ref = (ref - setup) * 1e3 / n_steps
            print(f"   {k:18s} {v:8.2f} ms {v * 1e3 / n_steps:7.1f} us/step  {v / ref:6.2f}   {loop:12.1f} "
                  f"{loop / loop_ref:11.2f}")
        print(f"   (setup = reset + insert: {med['setup']:.2f} ms with load, {med['setup+loadState']:.2f} ms "
              f"with loadState)")

        # 6. circles (MPC)
        k_, n_, m_ = 121, 30, 3
        ego_c = circles.circle_centres(rng.uniform(-20, 20, (k_, n_, 2)), rng.uniform(-3, 3, (k_, n_)))
        oth_c = circles.circle_centres(rng.uniform(-20, 20, (n_, m_, 2)), rng.uniform(-3, 3, (n_, m_)))
        ref = circles.circle_collisions(ego_c[:, :, None], oth_c[None], 0.5)
        new = circle_collisions_pairwise(ego_c[:, :, None], oth_c[None], 0.5)
        assert np.array_equal(ref, new)
        t_o = us(lambda: circles.circle_collisions(ego_c[:, :, None], oth_c[None], 0.5), 50)
        t_n = us(lambda: circle_collisions_pairwise(ego_c[:, :, None], oth_c[None], 0.5), 50)
        print(f"\n{'6  MPC circle_collisions (121 x 30 x 3): 9 pairwise tests':60s} {t_o:9.0f} {t_n:9.0f}   "
              f"(per MPC call)")

        # 7. the MPC episode with circle_collisions swapped in-process (no file changed)
        import mtp_sumo.plan.mpc as mpc_mod

        def mpc_episode(step_times: list | None = None):
            if step_times is None:
                return run_trial(session, scenario, intersection, spec, "mpc")
            orig_step = session.step

            def timed_step():
                t0 = time.perf_counter_ns()
                orig_step()
                step_times.append(time.perf_counter_ns() - t0)

            session.step = timed_step
            try:
                return run_trial(session, scenario, intersection, spec, "mpc")
            finally:
                del session.step

        original = mpc_mod.circle_collisions
        ref_traj = mpc_episode().trajectory
        mpc_mod.circle_collisions = circle_collisions_pairwise
        try:
            assert mpc_episode().trajectory == ref_traj, "pairwise circle test changes the MPC trajectory"
        finally:
            mpc_mod.circle_collisions = original
        out = {}
        for name, fn in (("original", original), ("pairwise", circle_collisions_pairwise)):
            mpc_mod.circle_collisions = fn
            try:
                steps: list[int] = []
                ep = median_ms(lambda: mpc_episode(steps), max(3, args.episodes // 6))
                plan = sum(mpc_episode().planning_runtimes_s) * 1e3
                out[name] = (ep, plan, statistics.mean(steps) / 1e3)
            finally:
                mpc_mod.circle_collisions = original
        print(f"\n7  MPC episode with circle_collisions swapped (same trajectory): median CPU ms / planner ms / "
              f"mean SumoSession.step us")
        for name, (ep, plan, st) in out.items():
            print(f"   {name:10s} episode {ep:8.1f} ms   planner {plan:8.1f} ms   sumo step {st:7.1f} us")
    finally:
        session.close()
    return 0


def _bare(session, spec, n_steps, snapshot=None):
    if snapshot is None:
        session.reset(spec.seed)
    else:
        fast_reset(session, snapshot)
    for v in spec.vehicles:
        session.add_vehicle(v)
    step = session.sumo.simulationStep
    for _ in range(n_steps):
        step()


if __name__ == "__main__":
    sys.exit(main())
