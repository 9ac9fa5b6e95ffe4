"""The dataset episode's step for K episodes side by side, as one compiled kernel per SUMO step.

Why: in :meth:`mtp_sumo.data.episode.EpisodeRunner.run_batch` on K network copies, SUMO's own step is
about half of an episode's time; the rest was Python, spread over each copy's states, the
decentralized drivers' decisions, the collision checks and the recording, each a few microseconds
per copy and step (``benchmarks/generation.py``). Here that work is one numba kernel over every copy
per SUMO step; Python only reads SUMO's subscription results into arrays, applies the constraints
that changed, and ends episodes (:meth:`~mtp_sumo.data.episode.EpisodeRunner.run_batch`).

What: the same computations, in the same order and the same float64 operations, as

* :meth:`mtp_sumo.sim.session.SumoSession.states` (footprint centre, heading, arc length);
* :meth:`mtp_sumo.data.episode.EpisodeRunner.episode` (recording, the end and the "every agent is past
  its line" tests, the timeout);
* :func:`mtp_sumo.collisions.colliding_pairs` (the first overlapping pair);
* :class:`mtp_sumo.sim.drivers.DecentralizedDrivers` ``.commands`` (delay line, perception error,
  waiting, gap acceptance, full stops, creeping; their :class:`~mtp_sumo.sim.drivers.Constraint`).

Those stay the definitions: an episode run here is byte for byte the episode run by them
(tests/test_copies.py compares every copy's episode with the same episode alone in its own SUMO
instance, which runs the Python path; tests/test_batch.py compares the two batch paths). The
coordinated drivers have no kernel: their batches run the Python path.

Layout: copy ``c``'s agent ``a`` is row ``c * n + a`` of the per-agent arrays; agents in the order of
their ids (a0, a1, ...), which is also the drivers' and the states' order.
"""

from __future__ import annotations

import math
from collections import namedtuple

import numpy as np
from numba import njit

from mtp_sumo.network import Intersection
from mtp_sumo.sim import drivers as D
from mtp_sumo.state import CAR_LENGTH_M, CAR_WIDTH_M

#: the intersection's static tables: per movement index, the yielding stop line (m) and origin arm;
#: ``conflict[m, o]`` = (a_in_s, a_out_s, b_in_s, b_out_s) of ``Intersection.conflict`` (NaN: none);
#: ``by_origin[arm]`` the movements from that arm (-1 padded)
Tables = namedtuple("Tables", "line origin conflict has_conflict by_origin")

# columns of the per-agent parameter array
(P_TARGET, P_ACCEL, P_DECEL, P_REACTION, P_GAP, P_GAP_MIN, P_GAP_SHRINK, P_IGNORES, P_FULL_STOP, P_CREEP_D,
 P_CREEP_AFTER, P_CREEP_V, P_NEAR_LINE, P_OU_DECAY, P_OU_KICK, N_PARAMS) = range(16)
# columns of the per-agent float state (NaN: None)
F_ERROR, F_WAITING, F_STOOD, F_NEXT_DECISION, N_FSTATE = range(5)
# columns of the per-agent flags
B_YIELDING, B_LAST, B_CREEPING, B_ENGAGED, B_FULL_STOPPED, N_FLAGS = range(6)
#: lane codes: >= 0 an internal lane of that movement; these for an exit lane and any other lane
LANE_EXIT, LANE_OTHER = -2, -1
#: per-copy outcome of a step
GOING, DONE, GEOMETRIC_COLLISION, SUMO_COLLISION, TIMEOUT = range(5)

_L = CAR_LENGTH_M
_HL, _HW = 0.5 * CAR_LENGTH_M, 0.5 * CAR_WIDTH_M


def movement_tables(intersection: Intersection) -> tuple[dict, Tables, dict[str, int]]:
    """(movement key -> index, :data:`Tables`, original lane id -> lane code)."""
    keys = list(intersection.movements)
    index = {k: i for i, k in enumerate(keys)}
    m = len(keys)
    line = np.array([intersection.movements[k].stop_line_s - D.STOP_MARGIN_M for k in keys])
    origin = np.array([k[0] for k in keys], np.int64)
    conflict = np.full((m, m, 4), np.nan)
    has = np.zeros((m, m), np.bool_)
    for i, a in enumerate(keys):
        for j, b in enumerate(keys):
            zone = intersection.conflict(a, b)
            if zone is not None:
                conflict[i, j] = (zone.a_in_s, zone.a_out_s, zone.b_in_s, zone.b_out_s)
                has[i, j] = True
    arms = int(origin.max()) + 1
    per_arm = [[index[k] for k in keys if k[0] == arm] for arm in range(arms)]
    by_origin = np.full((arms, max(len(p) for p in per_arm)), -1, np.int64)
    for arm, p in enumerate(per_arm):
        by_origin[arm, :len(p)] = p
    lanes: dict[str, int] = {}
    for key, mv in intersection.movements.items():
        for lane in mv.exit_lanes:
            lanes[lane] = LANE_EXIT
    for key, mv in intersection.movements.items():  # as DecentralizedDrivers: an internal lane first
        for lane in mv.junction_lanes:
            lanes[lane] = index[key]
    return index, Tables(line, origin, conflict, has, by_origin), lanes


def driver_params(params, ou: tuple[float, float]) -> np.ndarray:
    """One row of the parameter array (the columns ``P_*``) from a :class:`~mtp_sumo.trial.DriverParams`
    and the driver's Ornstein-Uhlenbeck step (decay, kick) as DecentralizedDrivers computed it."""
    decay, kick = ou
    row = np.empty(N_PARAMS)
    row[:] = (params.target_speed_mps, params.accel_mps2, params.decel_mps2, params.reaction_time_s,
              params.gap_acceptance_s, params.gap_min_s, params.gap_shrink_per_s, float(params.ignores_conflicts),
              float(params.full_stop), params.creep_distance_m, params.creep_after_s, params.creep_speed_mps,
              3.0 + params.creep_distance_m, decay, kick)
    return row


# ------------------------------------------------------------------ the drivers' arithmetic (drivers.py)

@njit(cache=True)
def _time_to_travel(distance_m, v0_mps, v_max_mps, accel_mps2):
    if distance_m <= 0.0:
        return 0.0
    v0 = min(max(v0_mps, 0.0), v_max_mps)
    if accel_mps2 <= 0.0 or v0 >= v_max_mps - 1e-9:
        return distance_m / max(v0, 1e-3)
    t_acc = (v_max_mps - v0) / accel_mps2
    d_acc = 0.5 * (v0 + v_max_mps) * t_acc
    if distance_m <= d_acc:
        return (-v0 + math.sqrt(v0 * v0 + 2.0 * accel_mps2 * distance_m)) / accel_mps2
    return t_acc + (distance_m - d_acc) / v_max_mps


@njit(cache=True)
def _stopping_speed(distance_m, decel_mps2, step_s):
    if distance_m <= 0.0:
        return 0.0
    half = 0.5 * decel_mps2 * step_s
    return max(0.0, -half + math.sqrt(half * half + 2.0 * decel_mps2 * distance_m))


@njit(cache=True)
def _braking_distance(speed_mps, decel_mps2, step_s):
    return speed_mps * speed_mps / (2.0 * decel_mps2) + 0.5 * speed_mps * step_s


@njit(cache=True)
def _committed(r, line, s, v, P, B, step_s):
    d = line - s[r]
    if d < -D.STOP_MARGIN_M:
        return True
    if B[r, B_YIELDING]:
        return False
    decel = P[r, P_DECEL]
    return _stopping_speed(d, decel, step_s) < v[r] - decel * step_s - 1e-6


@njit(cache=True)
def _observed_window(s_o, v_o, in_s, out_s, assume_accelerating, error):
    """DecentralizedDrivers._observed_window: (ok, t_in, t_out)."""
    rear = s_o - _L
    if rear > out_s:
        return False, 0.0, 0.0
    scale = max(0.2, 1.0 + error)
    if assume_accelerating:
        v_max = max(v_o, D.OBSERVED_SPEED_MPS)
        return (True, scale * _time_to_travel(in_s - s_o, v_o, v_max, D.OBSERVED_ACCEL_MPS2),
                scale * _time_to_travel(out_s - rear, v_o, v_max, D.OBSERVED_ACCEL_MPS2))
    vv = max(v_o, 0.5)
    return True, scale * max(0.0, in_s - s_o) / vv, scale * (out_s - rear) / vv


@njit(cache=True)
def _must_yield(r, o, s_o, v_o, lane_o, gap_s, s, v, mov, P, F, tables):
    """DecentralizedDrivers._must_yield of agent row ``r`` (now) toward row ``o`` as seen (s_o, v_o, lane_o)."""
    my_wait = F[r, F_WAITING]
    their_wait = F[o, F_WAITING]
    error = F[r, F_ERROR]
    me = mov[r]
    # _observed_movements: the internal lane's movement, the actual one on an exit lane, else its arm's
    if lane_o >= 0:
        first, count = lane_o, 1
    elif lane_o == LANE_EXIT:
        first, count = mov[o], 1
    else:
        first, count = -1, tables.by_origin.shape[1]
    arm_o = tables.origin[mov[o]]
    for q in range(count):
        movement = first if first >= 0 else tables.by_origin[arm_o, q]
        if movement < 0:
            continue
        if not tables.has_conflict[me, movement]:
            continue
        a_in, a_out, b_in, b_out = (tables.conflict[me, movement, 0], tables.conflict[me, movement, 1],
                                    tables.conflict[me, movement, 2], tables.conflict[me, movement, 3])
        if s_o - _L > b_out:
            continue
        if not np.isnan(their_wait):
            if np.isnan(my_wait):
                continue
            # both wait: the longer waiter (in 0.5 s steps) goes first, then the lower arm index
            tw, mw = math.floor(their_wait / 0.5), math.floor(my_wait / 0.5)
            if tw < mw or (tw == mw and arm_o < tables.origin[me]):
                return True
            continue
        # window(me, a_in, a_out, free=True)
        rear = s[r] - _L
        if rear > a_out:
            continue
        target, accel = P[r, P_TARGET], P[r, P_ACCEL]
        mine_in = _time_to_travel(a_in - s[r], v[r], target, accel)
        mine_out = _time_to_travel(a_out - rear, v[r], target, accel)
        ok, soonest_in, _ = _observed_window(s_o, v_o, b_in, b_out, v_o < D.LAUNCH_SPEED_MPS, error)
        if not ok:
            continue
        _, _, latest_out = _observed_window(s_o, v_o, b_in, b_out, False, error)
        if mine_out + gap_s <= soonest_in:
            continue
        if latest_out + 0.5 * gap_s <= mine_in:
            continue
        return True
    return False


@njit(cache=True)
def _drivers_step(c, n, t, step_s, s, v, lane, mov, P, delay, F, B, seen_s, seen_v, seen_lane, ring, normals,
                  normal_row, tables, stop_out, cap_out):
    """DecentralizedDrivers.commands for copy ``c`` (every agent present, none excluded): agent a's
    constraint into ``stop_out[a]`` / ``cap_out[a]`` (NaN: None)."""
    base = c * n
    # the delay line: this step's states appended
    h = seen_s.shape[1]
    head = (ring[c, 0] + 1) % h
    ring[c, 0] = head
    ring[c, 1] = min(ring[c, 1] + 1, h)
    for a in range(n):
        seen_s[c, head, a] = s[base + a]
        seen_v[c, head, a] = v[base + a]
        seen_lane[c, head, a] = lane[base + a]
    # the perception errors drift (this step's normals, in agent order)
    k = normal_row[c]
    for a in range(n):
        r = base + a
        F[r, F_ERROR] = P[r, P_OU_DECAY] * F[r, F_ERROR] + P[r, P_OU_KICK] * normals[c, k, a]
    normal_row[c] = k + 1
    # _update_waiting
    for a in range(n):
        r = base + a
        d = tables.line[mov[r]] - s[r]
        if v[r] < D.WAITING_SPEED_MPS and -D.STOP_MARGIN_M <= d < P[r, P_NEAR_LINE]:
            if np.isnan(F[r, F_WAITING]):
                F[r, F_WAITING] = t
        else:
            F[r, F_WAITING] = np.nan
    # decide
    decisions = np.zeros(n, np.bool_)
    for a in range(n):
        r = base + a
        if v[r] < D.STANDSTILL_MPS:
            if np.isnan(F[r, F_STOOD]):
                F[r, F_STOOD] = t
            if B[r, B_ENGAGED] and t - F[r, F_STOOD] >= D.FULL_STOP_S - 1e-9:
                B[r, B_FULL_STOPPED] = True
        else:
            F[r, F_STOOD] = np.nan
        if t + 1e-9 < F[r, F_NEXT_DECISION]:
            decisions[a] = B[r, B_LAST]
            continue
        F[r, F_NEXT_DECISION] = t + P[r, P_REACTION]
        decision = False
        if P[r, P_IGNORES] == 0.0 and not _committed(r, tables.line[mov[r]], s, v, P, B, step_s):
            back = min(delay[r], ring[c, 1] - 1)
            slot = (head - back) % h
            since = F[r, F_WAITING]
            waited = 0.0 if np.isnan(since) else t - since
            gap = max(P[r, P_GAP_MIN], P[r, P_GAP] - P[r, P_GAP_SHRINK] * waited)
            for b in range(n):
                if b != a and _must_yield(r, base + b, seen_s[c, slot, b], seen_v[c, slot, b],
                                          seen_lane[c, slot, b], gap, s, v, mov, P, F, tables):
                    decision = True
                    break
            if (not decision and P[r, P_FULL_STOP] != 0.0 and B[r, B_ENGAGED]
                    and not B[r, B_FULL_STOPPED]):
                decision = True
        B[r, B_LAST] = decision
        decisions[a] = decision
    # the constraints
    for a in range(n):
        r = base + a
        line = tables.line[mov[r]]
        y = decisions[a] and not _committed(r, line, s, v, P, B, step_s)
        B[r, B_YIELDING] = y
        if not y:
            B[r, B_ENGAGED] = False
            B[r, B_FULL_STOPPED] = False
            B[r, B_CREEPING] = False
            continue
        d = line - s[r]
        if not B[r, B_ENGAGED]:
            attention = _braking_distance(v[r], 0.5 * P[r, P_DECEL], step_s) + D.ATTENTION_MARGIN_M
            if d > attention:
                continue  # it has decided to yield but drives on until it is near the line
            B[r, B_ENGAGED] = True
        since = F[r, F_WAITING]
        if not B[r, B_CREEPING] and not np.isnan(since) and t - since >= P[r, P_CREEP_AFTER]:
            B[r, B_CREEPING] = True
        if B[r, B_CREEPING]:
            stop_out[a] = line
            cap_out[a] = P[r, P_CREEP_V]
            continue
        short = line - P[r, P_CREEP_D]
        if short - s[r] < _braking_distance(v[r], P[r, P_DECEL], step_s):
            short = line
        stop_out[a] = short


# ------------------------------------------------------------------ collisions (collisions.py)

@njit(cache=True)
def _boxes_overlap(xa, ya, ha, xb, yb, hb):
    ca, sa = math.cos(ha), math.sin(ha)
    cb, sb = math.cos(hb), math.sin(hb)
    dx, dy = xb - xa, yb - ya
    for q in range(4):
        if q == 0:
            ux, uy = ca, sa
        elif q == 1:
            ux, uy = -sa, ca
        elif q == 2:
            ux, uy = cb, sb
        else:
            ux, uy = -sb, cb
        ra = _HL * abs(ux * ca + uy * sa) + _HW * abs(-ux * sa + uy * ca)
        rb = _HL * abs(ux * cb + uy * sb) + _HW * abs(-ux * sb + uy * cb)
        if abs(dx * ux + dy * uy) > ra + rb:
            return False
    return True


# ------------------------------------------------------------------ the step

@njit(cache=True)
def batch_step(live, pos, asd, lane, t, step_s, n_steps, sumo_hit, start_s, half, end_s, free_s, mov, P, delay, F,
               B, seen_s, seen_v, seen_lane, ring, normals, normal_row, drive, tables, reach_m, traj, times, steps,
               s_out, status, pair, stop_out, cap_out, refused, changed, need_normals, ended):
    """One SUMO step of every live copy ``live[q]``: its n agents' SUMO values in rows ``q * n + a`` of
    ``pos`` (front bumper x, y) and ``asd`` (angle (deg), speed, distance driven), their lane codes in
    ``lane``.

    Per copy: ``status[c]`` = SUMO_COLLISION where ``sumo_hit[c]`` (nothing else is done); otherwise the
    states, recorded in ``traj[c, steps[c]]`` and ``times``, then GEOMETRIC_COLLISION (the pair in
    ``pair[c]``), DONE, or, after the drivers ran (while ``drive[c]``, which turns off once every agent
    is past its line), TIMEOUT at the last step or GOING. Rows whose constraint the caller must pass to
    SUMO (changed, or ``refused`` by SUMO last time) are listed in ``changed``; the constraints are in
    ``stop_out`` / ``cap_out`` (NaN: None). ``need_normals`` lists the copies whose drivers need a new block
    of normals for their next step, ``ended`` those whose status is not GOING. Returns the three lists'
    lengths."""
    n = start_s.shape[0] // traj.shape[0]
    two_pi = 2.0 * math.pi
    v = np.empty(start_s.shape[0])  # this step's speeds and lane codes, by agent row
    lanes = np.empty(start_s.shape[0], np.int64)
    new_stop = np.empty(n)
    new_cap = np.empty(n)
    n_changed = n_need = n_ended = 0
    for q in range(live.shape[0]):
        c = live[q]
        base = c * n
        if sumo_hit[c]:
            status[c] = SUMO_COLLISION
            ended[n_ended] = c
            n_ended += 1
            continue
        status[c] = GOING
        k = steps[c]
        done = True
        free = True
        for a in range(n):
            r = base + a
            src = q * n + a
            heading = ((90.0 - asd[src, 0]) * (math.pi / 180.0) + math.pi) % two_pi - math.pi
            x = pos[src, 0] - half[r] * math.cos(heading)
            y = pos[src, 1] - half[r] * math.sin(heading)
            s_m = start_s[r] + asd[src, 2]
            traj[c, k, a, 0] = x
            traj[c, k, a, 1] = y
            traj[c, k, a, 2] = heading
            traj[c, k, a, 3] = asd[src, 1]
            s_out[r] = s_m
            if s_m < end_s[r]:
                done = False
            if s_m <= free_s[r]:
                free = False
        times[c, k] = t
        steps[c] = k + 1
        # colliding_pairs: the first pair, in the order of itertools.combinations
        hit = False
        for a in range(n):
            for b in range(a + 1, n):
                xa, ya, xb, yb = traj[c, k, a, 0], traj[c, k, a, 1], traj[c, k, b, 0], traj[c, k, b, 1]
                if abs(xa - xb) > reach_m or abs(ya - yb) > reach_m:
                    continue
                if _boxes_overlap(xa, ya, traj[c, k, a, 2], xb, yb, traj[c, k, b, 2]):
                    pair[c, 0], pair[c, 1] = a, b
                    hit = True
                    break
            if hit:
                break
        if hit:
            status[c] = GEOMETRIC_COLLISION
        elif done:
            status[c] = DONE
        if status[c] != GOING:
            ended[n_ended] = c
            n_ended += 1
            continue
        if drive[c]:
            for a in range(n):
                v[base + a] = traj[c, k, a, 3]
                lanes[base + a] = lane[q * n + a]
                new_stop[a] = np.nan
                new_cap[a] = np.nan
            _drivers_step(c, n, t, step_s, s_out, v, lanes, mov, P, delay, F, B, seen_s, seen_v, seen_lane, ring,
                          normals, normal_row, tables, new_stop, new_cap)
            for a in range(n):  # what SumoSession.constrain would not find unchanged
                r = base + a
                same_stop = new_stop[a] == stop_out[r] or (np.isnan(new_stop[a]) and np.isnan(stop_out[r]))
                same_cap = new_cap[a] == cap_out[r] or (np.isnan(new_cap[a]) and np.isnan(cap_out[r]))
                if refused[r] or not (same_stop and same_cap):
                    changed[n_changed] = r
                    n_changed += 1
                stop_out[r] = new_stop[a]
                cap_out[r] = new_cap[a]
            if free:
                drive[c] = False
            if drive[c] and normal_row[c] == normals.shape[1]:
                need_normals[n_need] = c
                n_need += 1
        if k + 1 == n_steps:
            status[c] = TIMEOUT
            ended[n_ended] = c
            n_ended += 1
    return n_changed, n_need, n_ended
