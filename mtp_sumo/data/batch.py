"""The dataset episode's step for K episodes side by side, and a navigation trial's step, each as one
compiled kernel per SUMO step (:func:`batch_step`, :func:`trial_step`).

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

Layout: copy ``c``'s agent ``a`` is row ``c * n + a`` of the per-agent arrays, agents in the order of
the episode's vehicles (a0, a1, ...: the states' order; each copy's block of normals is reordered to it
from the drivers' sorted ids).

A trial (:class:`mtp_sumo.rollout.ClosedLoop`, its Python side ``rollout._CompiledTrial``) is one copy
whose cars may be absent (not yet departed, or gone) and whose ego is left to its controller while it
is taken over: :func:`trial_step` runs the same drivers (``_drivers_step`` skips absent and excluded
cars, and a driver sees only the cars it saw then that are still there), plus the controllers'
history, every colliding pair, the car nearest the ego and the take-over test (tests/test_trial_kernel.py
compares it with ``ClosedLoop``'s Python path bit for bit).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mtp_sumo.network import Intersection
from mtp_sumo.sim import drivers as D
from mtp_sumo.state import CAR_LENGTH_M, CAR_WIDTH_M

# The kernel's state is a few packed arrays (numba's call costs about 0.1 us per array argument and more
# for a tuple; a step of all copies is one call). Per agent row: floats ``A`` and integers ``B``; per copy:
# integers ``C``; the columns are these constants.
(A_START, A_HALF, A_END, A_FREE,  # fixed: start arc length, half length, end and free arc lengths (m)
 P_TARGET, P_ACCEL, P_DECEL, P_REACTION, P_GAP, P_GAP_MIN, P_GAP_SHRINK, P_IGNORES, P_FULL_STOP, P_CREEP_D,
 P_CREEP_AFTER, P_CREEP_V, P_NEAR_LINE, P_OU_DECAY, P_OU_KICK,  # the driver's parameters
 F_ERROR, F_WAITING, F_STOOD, F_NEXT_DECISION,  # the driver's float state (NaN: None)
 A_STOP, A_CAP,  # the constraint asked for (NaN: None)
 A_S, A_V,  # this step's arc length and speed
 N_A) = range(28)
P_FIRST, P_LAST = P_TARGET, P_OU_KICK + 1
(B_MOV, B_DELAY, B_REFUSED, B_LANE,  # movement index, reaction delay (steps), SUMO refused the stop, lane code
 B_YIELDING, B_LAST, B_CREEPING, B_ENGAGED, B_FULL_STOPPED,  # the driver's flags (0 / 1)
 B_PRESENT, B_EXCLUDED,  # in the network this step; not driven by the drivers this step (a controlled ego)
 B_HISTORY,  # a trial's: steps of history held (trial_step)
 N_B) = range(13)
(C_NORMAL_ROW, C_DRIVE, C_STEPS, C_STATUS, C_PAIR_A, C_PAIR_B, C_HEAD, C_COUNT, C_SUMO_HIT,
 C_PHASE, C_EGO, C_TAKES_OVER,  # a trial's (trial_step): the ego's phase, its row, whether it is taken over
 N_C) = range(13)
#: rows of the kernel's output lists: constraints to pass on (agent rows), copies needing normals, ended copies
L_CHANGED, L_NORMALS, L_ENDED = range(3)
#: lane codes: >= 0 an internal lane of that movement; these for an exit lane and any other lane
LANE_EXIT, LANE_OTHER = -2, -1
#: per-copy outcome of a step (a trial's: GOING, EGO_HIT or ARRIVED)
GOING, DONE, GEOMETRIC_COLLISION, SUMO_COLLISION, TIMEOUT, EGO_HIT, ARRIVED = range(7)
#: a trial's ego phases (ClosedLoop.phase)
APPROACH, CONTROLLED, HANDED_BACK = range(3)
#: a trial's constants (trial_step's ``P``): the step (s), the collision test's reach (m), the ego's arc
#: lengths (m) of take-over, hand-back and arrival (NaN: never)
T_STEP, T_REACH, T_TAKEOVER, T_HANDBACK, T_ARRIVAL = range(5)
#: columns of trial_step's ``vals`` (one row per car): SUMO's front bumper x, y (m), angle (deg), speed
#: (m/s), distance driven (m), and the lane code (LANE_ABSENT: not in the network this step)
V_X, V_Y, V_ANGLE, V_SPEED, V_DIST, V_LANE = range(6)
LANE_ABSENT = -3

# numba freezes the constants a kernel reads into its cached machine code, and its cache only watches
# this file: so the drivers' and the footprint's constants are written out here, and checked against
# theirs on import (a change there must be made here too, which recompiles the kernels).
_STOP_MARGIN_M, _WAITING_SPEED_MPS, _STANDSTILL_MPS, _FULL_STOP_S = 0.5, 0.5, 0.5, 0.5
_ATTENTION_MARGIN_M, _OBSERVED_ACCEL_MPS2, _OBSERVED_SPEED_MPS, _LAUNCH_SPEED_MPS = 10.0, 2.5, 11.0, 3.0
_L, _W = 5.0, 1.8
if ((_STOP_MARGIN_M, _WAITING_SPEED_MPS, _STANDSTILL_MPS, _FULL_STOP_S, _ATTENTION_MARGIN_M, _OBSERVED_ACCEL_MPS2,
     _OBSERVED_SPEED_MPS, _LAUNCH_SPEED_MPS, _L, _W)
        != (D.STOP_MARGIN_M, D.WAITING_SPEED_MPS, D.STANDSTILL_MPS, D.FULL_STOP_S, D.ATTENTION_MARGIN_M,
            D.OBSERVED_ACCEL_MPS2, D.OBSERVED_SPEED_MPS, D.LAUNCH_SPEED_MPS, CAR_LENGTH_M, CAR_WIDTH_M)):
    raise ImportError("mtp_sumo.data.batch: its copies of the drivers' constants (mtp_sumo.sim.drivers, "
                      "mtp_sumo.state) are out of date; update them")
_HL, _HW = 0.5 * _L, 0.5 * _W


def movement_tables(intersection: Intersection) -> tuple[dict, tuple[np.ndarray, np.ndarray, np.ndarray],
                                                          dict[str, int]]:
    """(movement key -> index, the kernel's tables, original lane id -> lane code). The tables:
    ``moves (M, 2)`` each movement's yielding stop line (m) and origin arm; ``conflict (M, M, 4)`` the
    (a_in_s, a_out_s, b_in_s, b_out_s) of ``Intersection.conflict`` (NaN: no zone); ``by_origin`` the
    movements from each arm (-1 padded)."""
    keys = list(intersection.movements)
    index = {k: i for i, k in enumerate(keys)}
    m = len(keys)
    moves = np.array([(intersection.movements[k].stop_line_s - _STOP_MARGIN_M, float(k[0])) for k in keys])
    conflict = np.full((m, m, 4), np.nan)
    for i, a in enumerate(keys):
        for j, b in enumerate(keys):
            zone = intersection.conflict(a, b)
            if zone is not None:
                conflict[i, j] = (zone.a_in_s, zone.a_out_s, zone.b_in_s, zone.b_out_s)
    arms = max(k[0] for k in keys) + 1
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
    return index, (moves, conflict, by_origin), lanes


def driver_params(params, ou: tuple[float, float]) -> np.ndarray:
    """The parameter columns (``P_FIRST:P_LAST`` of ``A``) from a :class:`~mtp_sumo.trial.DriverParams`
    and the driver's Ornstein-Uhlenbeck step (decay, kick) as DecentralizedDrivers computed it."""
    decay, kick = ou
    return np.array([params.target_speed_mps, params.accel_mps2, params.decel_mps2, params.reaction_time_s,
                     params.gap_acceptance_s, params.gap_min_s, params.gap_shrink_per_s,
                     float(params.ignores_conflicts), float(params.full_stop), params.creep_distance_m,
                     params.creep_after_s, params.creep_speed_mps, 3.0 + params.creep_distance_m, decay, kick])


def new_state(rows: int, copies: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernels' ``A`` (floats), ``B`` (integers) per agent row and ``C`` per copy, before any step:
    no constraint asked for, every agent present, the drivers on, the delay line empty."""
    A = np.zeros((rows, N_A))
    A[:, A_STOP:A_CAP + 1] = np.nan
    B = np.zeros((rows, N_B), np.int64)
    B[:, B_PRESENT] = 1
    C = np.zeros((copies, N_C), np.int64)
    C[:, C_DRIVE] = 1
    C[:, C_HEAD] = -1
    return A, B, C


def delay_line(B: np.ndarray, copies: int, n: int) -> np.ndarray:
    """The drivers' delay line ``(copies, longest delay + 1, n, 4)``: arc length, speed, lane code, present."""
    return np.zeros((copies, int(B[:, B_DELAY].max(initial=0)) + 1, n, 4))


def pass_on(session, vehicle_id: str, A: np.ndarray, B: np.ndarray, r: int) -> None:
    """Row r's constraint as the kernel asked for it (``A_STOP`` / ``A_CAP``, NaN: None) to SUMO's models
    (``session.constrain``); ``B_REFUSED`` when SUMO refused the stop, so that it is asked again next step."""
    stop_s, cap_mps = A[r, A_STOP], A[r, A_CAP]
    stop_s = None if stop_s != stop_s else float(stop_s)
    cap_mps = None if cap_mps != cap_mps else float(cap_mps)
    want = D.FREE if stop_s is None and cap_mps is None else D.Constraint(stop_s=stop_s, max_speed_mps=cap_mps)
    session.constrain(vehicle_id, want)
    B[r, B_REFUSED] = session.applied(vehicle_id) is not want


def driver_rows(A: np.ndarray, B: np.ndarray, first_row: int, vehicles, layer: "D.DecentralizedDrivers",
                index: dict) -> list[int]:
    """The drivers' parameters and initial state of ``vehicles`` (their DecentralizedDrivers ``layer``;
    ``index``: movement key -> index) into rows ``first_row, first_row + 1, ...`` of ``A`` / ``B``. Returns
    the columns of ``layer``'s normals in the vehicles' order."""
    for a, v in enumerate(vehicles):
        r = first_row + a
        A[r, P_FIRST:P_LAST] = driver_params(v.params, layer.perception_step(v.vehicle_id))
        A[r, F_ERROR:F_NEXT_DECISION + 1] = (layer.error[v.vehicle_id], np.nan, np.nan, -1.0)
        B[r, B_MOV] = index[v.movement]
        B[r, B_DELAY] = layer.delay_steps[v.vehicle_id]
    return [layer.ids.index(v.vehicle_id) for v in vehicles]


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
def _committed(r, line, A, B, step_s):
    """_YieldingLayer.committed of agent row r."""
    d = line - A[r, A_S]
    if d < -_STOP_MARGIN_M:
        return True
    if B[r, B_YIELDING]:
        return False
    decel = A[r, P_DECEL]
    return _stopping_speed(d, decel, step_s) < A[r, A_V] - decel * step_s - 1e-6


@njit(cache=True)
def _observed_window(s_o, v_o, in_s, out_s, assume_accelerating, error):
    """DecentralizedDrivers._observed_window: (ok, t_in, t_out)."""
    rear = s_o - _L
    if rear > out_s:
        return False, 0.0, 0.0
    scale = max(0.2, 1.0 + error)
    if assume_accelerating:
        v_max = max(v_o, _OBSERVED_SPEED_MPS)
        return (True, scale * _time_to_travel(in_s - s_o, v_o, v_max, _OBSERVED_ACCEL_MPS2),
                scale * _time_to_travel(out_s - rear, v_o, v_max, _OBSERVED_ACCEL_MPS2))
    vv = max(v_o, 0.5)
    return True, scale * max(0.0, in_s - s_o) / vv, scale * (out_s - rear) / vv


@njit(cache=True)
def _must_yield(r, o, s_o, v_o, lane_o, gap_s, A, B, moves, conflict, by_origin):
    """DecentralizedDrivers._must_yield of agent row ``r`` (now) toward row ``o`` as seen (s_o, v_o, lane_o)."""
    my_wait = A[r, F_WAITING]
    their_wait = A[o, F_WAITING]
    error = A[r, F_ERROR]
    me = B[r, B_MOV]
    arm_me, arm_o = moves[me, 1], moves[B[o, B_MOV], 1]
    # _observed_movements: the internal lane's movement, the actual one on an exit lane, else its arm's
    if lane_o >= 0:
        first, count = lane_o, 1
    elif lane_o == LANE_EXIT:
        first, count = B[o, B_MOV], 1
    else:
        first, count = -1, by_origin.shape[1]
    for q in range(count):
        movement = first if first >= 0 else by_origin[int(arm_o), q]
        if movement < 0:
            continue
        a_in, a_out, b_in, b_out = (conflict[me, movement, 0], conflict[me, movement, 1],
                                    conflict[me, movement, 2], conflict[me, movement, 3])
        if np.isnan(a_in):
            continue  # no conflict zone
        if s_o - _L > b_out:
            continue
        if not np.isnan(their_wait):
            if np.isnan(my_wait):
                continue
            # both wait: the longer waiter (in 0.5 s steps) goes first, then the lower arm index
            tw, mw = math.floor(their_wait / 0.5), math.floor(my_wait / 0.5)
            if tw < mw or (tw == mw and arm_o < arm_me):
                return True
            continue
        # window(me, a_in, a_out, free=True)
        s, v = A[r, A_S], A[r, A_V]
        rear = s - _L
        if rear > a_out:
            continue
        target, accel = A[r, P_TARGET], A[r, P_ACCEL]
        mine_in = _time_to_travel(a_in - s, v, target, accel)
        mine_out = _time_to_travel(a_out - rear, v, target, accel)
        ok, soonest_in, _ = _observed_window(s_o, v_o, b_in, b_out, v_o < _LAUNCH_SPEED_MPS, error)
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
def _drivers_step(c, n, t, step_s, A, B, C, seen, normals, moves, conflict, by_origin, stop, cap):
    """DecentralizedDrivers.commands for copy ``c`` (this step's arc lengths, speeds, lane codes and
    presence in ``A`` / ``B``; ``B_EXCLUDED``: the ``exclude`` set): agent a's constraint into ``stop[a]`` /
    ``cap[a]`` (NaN: None; left as it is for an agent absent or excluded)."""
    base = c * n
    # the delay line: this step's states appended
    h = seen.shape[1]
    head = (C[c, C_HEAD] + 1) % h
    C[c, C_HEAD] = head
    C[c, C_COUNT] = min(C[c, C_COUNT] + 1, h)
    for a in range(n):
        r = base + a
        seen[c, head, a, 0] = A[r, A_S]
        seen[c, head, a, 1] = A[r, A_V]
        seen[c, head, a, 2] = B[r, B_LANE]
        seen[c, head, a, 3] = B[r, B_PRESENT]
    # the perception errors drift (this step's normals, in agent order)
    k = C[c, C_NORMAL_ROW]
    for a in range(n):
        r = base + a
        A[r, F_ERROR] = A[r, P_OU_DECAY] * A[r, F_ERROR] + A[r, P_OU_KICK] * normals[c, k, a]
    C[c, C_NORMAL_ROW] = k + 1
    # _update_waiting (of the cars present)
    for a in range(n):
        r = base + a
        if not B[r, B_PRESENT]:
            continue
        d = moves[B[r, B_MOV], 0] - A[r, A_S]
        if A[r, A_V] < _WAITING_SPEED_MPS and -_STOP_MARGIN_M <= d < A[r, P_NEAR_LINE]:
            if np.isnan(A[r, F_WAITING]):
                A[r, F_WAITING] = t
        else:
            A[r, F_WAITING] = np.nan
    # decide (the cars present and not excluded)
    for a in range(n):
        r = base + a
        if not B[r, B_PRESENT] or B[r, B_EXCLUDED]:
            continue
        if A[r, A_V] < _STANDSTILL_MPS:
            if np.isnan(A[r, F_STOOD]):
                A[r, F_STOOD] = t
            if B[r, B_ENGAGED] and t - A[r, F_STOOD] >= _FULL_STOP_S - 1e-9:
                B[r, B_FULL_STOPPED] = 1
        else:
            A[r, F_STOOD] = np.nan
        if t + 1e-9 < A[r, F_NEXT_DECISION]:
            continue  # keeps its last decision
        A[r, F_NEXT_DECISION] = t + A[r, P_REACTION]
        decision = False
        if A[r, P_IGNORES] == 0.0 and not _committed(r, moves[B[r, B_MOV], 0], A, B, step_s):
            back = min(B[r, B_DELAY], C[c, C_COUNT] - 1)
            slot = (head - back) % h
            since = A[r, F_WAITING]
            waited = 0.0 if np.isnan(since) else t - since
            gap = max(A[r, P_GAP_MIN], A[r, P_GAP] - A[r, P_GAP_SHRINK] * waited)
            for b in range(n):  # the others it saw then that are still here
                if b == a or seen[c, slot, b, 3] == 0.0 or not B[base + b, B_PRESENT]:
                    continue
                if _must_yield(r, base + b, seen[c, slot, b, 0], seen[c, slot, b, 1], int(seen[c, slot, b, 2]), gap,
                               A, B, moves, conflict, by_origin):
                    decision = True
                    break
            if not decision and A[r, P_FULL_STOP] != 0.0 and B[r, B_ENGAGED] and not B[r, B_FULL_STOPPED]:
                decision = True
        B[r, B_LAST] = decision
    # the constraints (the cars present and not excluded)
    for a in range(n):
        r = base + a
        if not B[r, B_PRESENT] or B[r, B_EXCLUDED]:
            continue
        line = moves[B[r, B_MOV], 0]
        y = B[r, B_LAST] != 0 and not _committed(r, line, A, B, step_s)
        B[r, B_YIELDING] = y
        if not y:
            B[r, B_ENGAGED] = 0
            B[r, B_FULL_STOPPED] = 0
            B[r, B_CREEPING] = 0
            continue
        d = line - A[r, A_S]
        if not B[r, B_ENGAGED]:
            attention = _braking_distance(A[r, A_V], 0.5 * A[r, P_DECEL], step_s) + _ATTENTION_MARGIN_M
            if d > attention:
                continue  # it has decided to yield but drives on until it is near the line
            B[r, B_ENGAGED] = 1
        since = A[r, F_WAITING]
        if not B[r, B_CREEPING] and not np.isnan(since) and t - since >= A[r, P_CREEP_AFTER]:
            B[r, B_CREEPING] = 1
        if B[r, B_CREEPING]:
            stop[a] = line
            cap[a] = A[r, P_CREEP_V]
            continue
        short = line - A[r, P_CREEP_D]
        if short - A[r, A_S] < _braking_distance(A[r, A_V], A[r, P_DECEL], step_s):
            short = line
        stop[a] = short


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
def batch_step(live, pos, asd, lane, t, step_s, n_steps, reach_m, A, B, C, lists, seen, normals, traj, times,
               moves, conflict, by_origin):
    """One SUMO step of every live copy ``live[q]``: its n agents' SUMO values in rows ``q * n + a`` of
    ``pos`` (front bumper x, y) and ``asd`` (angle (deg), speed, distance driven), their lane codes in
    ``lane``.

    Per copy: status SUMO_COLLISION where ``C[c, C_SUMO_HIT]`` (nothing else is done); otherwise the
    states, recorded in ``traj[c, steps]`` and ``times``, then GEOMETRIC_COLLISION (the pair in
    ``C_PAIR_A/B``), DONE, or, after the drivers ran (while ``C_DRIVE``, which turns off once every agent
    is past its line), TIMEOUT at the last step or GOING. Lists, in ``lists``: the agent rows whose
    constraint (``A_STOP`` / ``A_CAP``, NaN: None) the caller must pass to SUMO (changed, or refused by
    SUMO last time), the copies whose drivers need a new block of normals for their next step, and the
    copies that ended. Returns the three lists' lengths."""
    n = A.shape[0] // traj.shape[0]
    two_pi = 2.0 * math.pi
    stop = np.empty(n)
    cap = np.empty(n)
    n_changed = n_need = n_ended = 0
    for q in range(live.shape[0]):
        c = live[q]
        base = c * n
        if C[c, C_SUMO_HIT]:
            C[c, C_STATUS] = SUMO_COLLISION
            lists[L_ENDED, n_ended] = c
            n_ended += 1
            continue
        C[c, C_STATUS] = GOING
        k = C[c, C_STEPS]
        done = True
        free = True
        for a in range(n):
            r = base + a
            src = q * n + a
            heading = ((90.0 - asd[src, 0]) * (math.pi / 180.0) + math.pi) % two_pi - math.pi
            s_m = A[r, A_START] + asd[src, 2]
            traj[c, k, a, 0] = pos[src, 0] - A[r, A_HALF] * math.cos(heading)
            traj[c, k, a, 1] = pos[src, 1] - A[r, A_HALF] * math.sin(heading)
            traj[c, k, a, 2] = heading
            traj[c, k, a, 3] = asd[src, 1]
            A[r, A_S] = s_m
            A[r, A_V] = asd[src, 1]
            B[r, B_LANE] = lane[src]
            if s_m < A[r, A_END]:
                done = False
            if s_m <= A[r, A_FREE]:
                free = False
        times[c, k] = t
        C[c, C_STEPS] = k + 1
        # colliding_pairs: the first pair, in the order of itertools.combinations
        hit = False
        for a in range(n):
            for b in range(a + 1, n):
                xa, ya, xb, yb = traj[c, k, a, 0], traj[c, k, a, 1], traj[c, k, b, 0], traj[c, k, b, 1]
                if abs(xa - xb) > reach_m or abs(ya - yb) > reach_m:
                    continue
                if _boxes_overlap(xa, ya, traj[c, k, a, 2], xb, yb, traj[c, k, b, 2]):
                    C[c, C_PAIR_A], C[c, C_PAIR_B] = a, b
                    hit = True
                    break
            if hit:
                break
        if hit:
            C[c, C_STATUS] = GEOMETRIC_COLLISION
        elif done:
            C[c, C_STATUS] = DONE
        if C[c, C_STATUS] != GOING:
            lists[L_ENDED, n_ended] = c
            n_ended += 1
            continue
        if C[c, C_DRIVE]:
            stop[:] = np.nan
            cap[:] = np.nan
            _drivers_step(c, n, t, step_s, A, B, C, seen, normals, moves, conflict, by_origin, stop, cap)
            for a in range(n):  # what SumoSession.constrain would not find unchanged
                r = base + a
                old_stop, old_cap = A[r, A_STOP], A[r, A_CAP]
                same_stop = stop[a] == old_stop or (np.isnan(stop[a]) and np.isnan(old_stop))
                same_cap = cap[a] == old_cap or (np.isnan(cap[a]) and np.isnan(old_cap))
                if B[r, B_REFUSED] or not (same_stop and same_cap):
                    lists[L_CHANGED, n_changed] = r
                    n_changed += 1
                A[r, A_STOP] = stop[a]
                A[r, A_CAP] = cap[a]
            if free:
                C[c, C_DRIVE] = 0
            if C[c, C_DRIVE] and C[c, C_NORMAL_ROW] == normals.shape[1]:
                lists[L_NORMALS, n_need] = c
                n_need += 1
        if k + 1 == n_steps:
            C[c, C_STATUS] = TIMEOUT
            lists[L_ENDED, n_ended] = c
            n_ended += 1
    return n_changed, n_need, n_ended


# ------------------------------------------------------------------ a navigation trial's step (rollout.py)

@njit(cache=True)
def trial_step(vals, t, sumo_ego_hit, P, A, B, C, seen, normals, traj, hist, out, moves, conflict, by_origin):
    """One SUMO step of a navigation trial (:meth:`mtp_sumo.rollout.ClosedLoop.advance`; one copy, ``C[0]``):
    car a's SUMO values in row a of ``vals`` (columns ``V_*``; the ego is row ``C_EGO``).

    In the order of ``advance``: the present cars' states into ``traj[steps]`` (x, y, heading, speed) and
    ``A_S`` / ``A_V`` / ``B_LANE`` / ``B_PRESENT``; their history (while ``C_TAKES_OVER``: ``hist (n, 2H, 4)``, a
    ring of the last H steps written twice, at rows ``steps % H`` and ``steps % H + H``, so that the last H
    are rows ``steps % H + 1 ... steps % H + H``; a car that has left drives on at constant velocity); the
    overlapping pairs (``out[0:2, :pairs]``, in the order of itertools.combinations); the offset (dx, dy)
    of the present car nearest the ego (NaN: none; the caller takes its math.hypot, as
    ``_min_distance_to_ego``: numba's hypot rounds differently). Then the outcome: EGO_HIT
    (``sumo_ego_hit`` or a pair with the ego), ARRIVED (the ego at ``P[T_ARRIVAL]``), or GOING: the ego's
    phase (``C_PHASE``; ``phase_changed`` when it changed this step: the caller takes over or hands
    back) and the drivers, the ego excluded while controlled. The constraints the caller must pass on
    to SUMO (changed, or refused last time) are the car rows ``out[2, :changed]``; ``need_normals``: the
    drivers need a new block of normals for their next step.

    Returns (outcome, pairs, changed, dx, dy, phase_changed, need_normals)."""
    n = A.shape[0]
    k = C[0, C_STEPS]
    ego = C[0, C_EGO]
    step_s = P[T_STEP]
    two_pi = 2.0 * math.pi
    for a in range(n):
        code = int(vals[a, V_LANE])
        present = code != LANE_ABSENT
        B[a, B_PRESENT] = present
        if not present:
            continue
        heading = ((90.0 - vals[a, V_ANGLE]) * (math.pi / 180.0) + math.pi) % two_pi - math.pi
        traj[k, a, 0] = vals[a, V_X] - A[a, A_HALF] * math.cos(heading)
        traj[k, a, 1] = vals[a, V_Y] - A[a, A_HALF] * math.sin(heading)
        traj[k, a, 2] = heading
        traj[k, a, 3] = vals[a, V_SPEED]
        A[a, A_S] = A[a, A_START] + vals[a, V_DIST]
        A[a, A_V] = vals[a, V_SPEED]
        B[a, B_LANE] = code
    C[0, C_STEPS] = k + 1
    if C[0, C_TAKES_OVER]:  # ClosedLoop's history: appended for every car seen so far
        h = hist.shape[1] // 2  # each entry is written twice, at slot and slot + h: the last h are contiguous
        slot, last = k % h, (k - 1) % h
        for a in range(n):
            if B[a, B_PRESENT]:
                x, y, heading, v = traj[k, a, 0], traj[k, a, 1], traj[k, a, 2], traj[k, a, 3]
            elif B[a, B_HISTORY] > 0:
                x0, y0, heading, v = hist[a, last, 0], hist[a, last, 1], hist[a, last, 2], hist[a, last, 3]
                x = x0 + v * step_s * math.cos(heading)
                y = y0 + v * step_s * math.sin(heading)
            else:
                continue
            for q in (slot, slot + h):
                hist[a, q, 0], hist[a, q, 1], hist[a, q, 2], hist[a, q, 3] = x, y, heading, v
            B[a, B_HISTORY] += 1
    # colliding_pairs: every overlapping pair of present cars
    reach_m = P[T_REACH]
    n_pairs = 0
    hit = sumo_ego_hit
    for a in range(n):
        if not B[a, B_PRESENT]:
            continue
        for b in range(a + 1, n):
            if not B[b, B_PRESENT]:
                continue
            xa, ya, xb, yb = traj[k, a, 0], traj[k, a, 1], traj[k, b, 0], traj[k, b, 1]
            if abs(xa - xb) > reach_m or abs(ya - yb) > reach_m:
                continue
            if _boxes_overlap(xa, ya, traj[k, a, 2], xb, yb, traj[k, b, 2]):
                out[0, n_pairs], out[1, n_pairs] = a, b
                n_pairs += 1
                if a == ego or b == ego:
                    hit = True
    # the present car nearest the ego
    dx_best, dy_best, best = np.nan, np.nan, np.inf
    if B[ego, B_PRESENT]:
        for a in range(n):
            if a != ego and B[a, B_PRESENT]:
                dx, dy = traj[k, a, 0] - traj[k, ego, 0], traj[k, a, 1] - traj[k, ego, 1]
                d2 = dx * dx + dy * dy
                if d2 < best:
                    dx_best, dy_best, best = dx, dy, d2
    if hit:
        return EGO_HIT, n_pairs, 0, dx_best, dy_best, False, False
    s_ego = A[ego, A_S]
    if B[ego, B_PRESENT] and s_ego >= P[T_ARRIVAL]:
        return ARRIVED, n_pairs, 0, dx_best, dy_best, False, False
    changed_phase = False
    if C[0, C_TAKES_OVER] and B[ego, B_PRESENT]:
        phase = C[0, C_PHASE]
        if phase == APPROACH and s_ego >= P[T_TAKEOVER]:
            C[0, C_PHASE], changed_phase = CONTROLLED, True
            A[ego, A_STOP] = np.nan  # take-over lifts the driver's constraint (the caller constrains it FREE)
            A[ego, A_CAP] = np.nan
            B[ego, B_REFUSED] = 0
        elif phase == CONTROLLED and s_ego >= P[T_HANDBACK]:
            C[0, C_PHASE], changed_phase = HANDED_BACK, True
    B[ego, B_EXCLUDED] = C[0, C_PHASE] == CONTROLLED
    stop = np.empty(n)
    cap = np.empty(n)
    for a in range(n):
        stop[a] = np.nan
        cap[a] = np.nan
    _drivers_step(0, n, t, step_s, A, B, C, seen, normals, moves, conflict, by_origin, stop, cap)
    n_changed = 0
    for a in range(n):  # what SumoSession.constrain would not find unchanged, of the cars driven
        if not B[a, B_PRESENT] or B[a, B_EXCLUDED]:
            continue
        old_stop, old_cap = A[a, A_STOP], A[a, A_CAP]
        same_stop = stop[a] == old_stop or (np.isnan(stop[a]) and np.isnan(old_stop))
        same_cap = cap[a] == old_cap or (np.isnan(cap[a]) and np.isnan(old_cap))
        if B[a, B_REFUSED] or not (same_stop and same_cap):
            out[2, n_changed] = a
            n_changed += 1
        A[a, A_STOP] = stop[a]
        A[a, A_CAP] = cap[a]
    return GOING, n_pairs, n_changed, dx_best, dy_best, changed_phase, C[0, C_NORMAL_ROW] == normals.shape[1]
