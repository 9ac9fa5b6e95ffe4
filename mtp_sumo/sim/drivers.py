"""The yielding layer over SUMO's car-following (right-of-way is off in SUMO, so who
goes first at the junction is decided here).

Two regimes, both pure Python over :class:`~mtp_sumo.state.VehicleState`:

* :class:`CoordinatedDrivers` (datasets): a central priority that knows every route.
  Each vehicle gets a fixed rank when it first appears (its estimated arrival time at
  the stop line, first come first served); a vehicle that can no longer stop before
  the stop line, or is inside the junction, never yields. Every other vehicle yields
  (stops at its stop line) to each higher-ranked vehicle whose conflict-zone time
  window overlaps its own, unless it can clear the zone a margin before that vehicle
  could arrive. The ranks are a strict order, so nobody waits in a cycle: no deadlock.
* :class:`DecentralizedDrivers` (evaluation): each driver sees the others' positions,
  speeds and lanes, not their destinations; it assumes any movement from another
  car's arm, and goes only if it clears the conflict zone its gap acceptance before
  the other could arrive (were it to accelerate at a nominal rate), or if the other
  clears it before it arrives even at the other's current speed; otherwise it yields. It re-decides every reaction time. With probability
  ``ignore_conflict_prob`` (drawn once per pair) it ignores a car altogether, which is
  what makes aggressive drivers dangerous. Two cars both waiting at their lines
  resolve by waiting time (the longer waiter goes), then by arm index.

A driver yields by commanding the speed that stops its front bumper at the stop
line with its own deceleration; a driver never yields once it cannot stop there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mtp_sumo.network import Intersection
from mtp_sumo.state import CAR_LENGTH_M, VehicleState
from mtp_sumo.trial import DriverParams

STOP_MARGIN_M = 0.5  #: the front bumper stops this far before the stop line
WAITING_SPEED_MPS = 0.5
#: what a decentralized driver assumes another car may do: accelerate at this rate up to this speed
OBSERVED_ACCEL_MPS2 = 2.5
OBSERVED_SPEED_MPS = 11.0
_FAR_S = 1e9


def time_to_travel(distance_m: float, v0_mps: float, v_max_mps: float, accel_mps2: float) -> float:
    """Seconds to cover ``distance_m`` from speed v0, accelerating at ``accel`` up to ``v_max``."""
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


def stopping_speed(distance_m: float, decel_mps2: float, step_s: float) -> float:
    """The speed (m/s) to command now so that braking at ``decel`` stops within ``distance_m``.

    Solves v^2/(2b) + v*dt/2 = d (Euler position update of SUMO).
    """
    if distance_m <= 0.0:
        return 0.0
    half = 0.5 * decel_mps2 * step_s
    return max(0.0, -half + math.sqrt(half * half + 2.0 * decel_mps2 * distance_m))


def braking_distance(speed_mps: float, decel_mps2: float, step_s: float) -> float:
    return speed_mps * speed_mps / (2.0 * decel_mps2) + 0.5 * speed_mps * step_s


@dataclass
class _Window:
    t_in: float
    t_out: float


class _YieldingLayer:
    """Shared bookkeeping: parameters, stop lines, windows, the yield command."""

    def __init__(self, intersection: Intersection, params: dict[str, DriverParams], step_s: float):
        self.intersection = intersection
        self.params = params
        self.step_s = step_s
        self.yielding: dict[str, bool] = {}
        self.waiting_since: dict[str, float] = {}

    def _stop_line(self, state: VehicleState) -> float:
        return self.intersection.movements[state.movement].stop_line_s - STOP_MARGIN_M

    def committed(self, state: VehicleState) -> bool:
        """True once the vehicle is in the junction, or, not already braking for the line, can no
        longer stop before it (a vehicle that is yielding keeps following its stopping profile)."""
        d = self._stop_line(state) - state.s_m
        if d < -STOP_MARGIN_M:
            return True
        if self.yielding.get(state.vehicle_id, False):
            return False
        # committed when even one step of full braking cannot bring it onto the stopping profile
        p = self.params[state.vehicle_id]
        return stopping_speed(d, p.decel_mps2, self.step_s) < state.speed_mps - p.decel_mps2 * self.step_s - 1e-6

    def window(self, state: VehicleState, in_s: float, out_s: float, free: bool = True) -> _Window | None:
        """Time window (s from now) in which the vehicle occupies [in_s, out_s] of its path.

        None once its rear has left the zone. ``free``: assume it accelerates to its own
        target speed; otherwise it keeps its current speed (what an observer can assume).
        """
        rear = state.s_m - CAR_LENGTH_M
        if rear > out_s:
            return None
        if free:
            p = self.params[state.vehicle_id]
            t_in = time_to_travel(in_s - state.s_m, state.speed_mps, p.target_speed_mps, p.accel_mps2)
            t_out = time_to_travel(out_s - rear, state.speed_mps, p.target_speed_mps, p.accel_mps2)
        else:
            v = max(state.speed_mps, 1e-3)
            t_in = max(0.0, in_s - state.s_m) / v
            t_out = (out_s - rear) / v
        return _Window(t_in, t_out)

    def yield_speed(self, state: VehicleState) -> float:
        p = self.params[state.vehicle_id]
        return min(p.target_speed_mps, stopping_speed(self._stop_line(state) - state.s_m, p.decel_mps2, self.step_s))

    def _update_waiting(self, states: dict[str, VehicleState], time_s: float) -> None:
        for vid, st in states.items():
            near_line = -STOP_MARGIN_M <= self._stop_line(st) - st.s_m < 3.0
            if st.speed_mps < WAITING_SPEED_MPS and near_line:
                self.waiting_since.setdefault(vid, time_s)
            else:
                self.waiting_since.pop(vid, None)

    def commands(self, states: dict[str, VehicleState], time_s: float, exclude: set[str] = frozenset()
                 ) -> dict[str, float | None]:
        """Speed command per vehicle (m/s), None = free (SUMO's car-following alone)."""
        self._update_waiting(states, time_s)
        decisions = self.decide(states, time_s, exclude)
        out: dict[str, float | None] = {}
        for vid, st in states.items():
            if vid in exclude:
                continue
            y = decisions.get(vid, False) and not self.committed(st)
            self.yielding[vid] = y
            out[vid] = self.yield_speed(st) if y else None
        return out

    def decide(self, states, time_s, exclude) -> dict[str, bool]:  # pragma: no cover - abstract
        raise NotImplementedError


class CoordinatedDrivers(_YieldingLayer):
    """Central priority on conflict-zone time windows; knows every route (datasets)."""

    margin_s = 1.0

    def __init__(self, intersection: Intersection, params: dict[str, DriverParams], step_s: float):
        super().__init__(intersection, params, step_s)
        self.rank: dict[str, tuple[float, str]] = {}

    def decide(self, states, time_s, exclude):
        for vid, st in states.items():
            if vid not in self.rank:
                p = self.params[vid]
                eta = time_to_travel(self._stop_line(st) - st.s_m, st.speed_mps, p.target_speed_mps, p.accel_mps2)
                self.rank[vid] = (time_s + eta, vid)
        committed = {vid: self.committed(st) for vid, st in states.items()}
        order = sorted(states, key=lambda v: (not committed[v] and v not in exclude, self.rank[v]))
        decisions: dict[str, bool] = {}
        for k, vid in enumerate(order):
            st = states[vid]
            if committed[vid] or vid in exclude:
                decisions[vid] = False
                continue
            decisions[vid] = any(self._conflicts(st, states[other]) for other in order[:k])
        return decisions

    def _conflicts(self, me: VehicleState, other: VehicleState) -> bool:
        zone = self.intersection.conflict(me.movement, other.movement)
        if zone is None:
            return False
        theirs = self.window(other, zone.b_in_s, zone.b_out_s)
        if theirs is None:
            return False
        mine = self.window(me, zone.a_in_s, zone.a_out_s)
        if mine is None:
            return False
        return not (mine.t_out + self.margin_s < theirs.t_in)


class DecentralizedDrivers(_YieldingLayer):
    """Each driver yields by its own gap acceptance, seeing positions and speeds only."""

    def __init__(self, intersection: Intersection, params: dict[str, DriverParams], step_s: float,
                 rng: np.random.Generator):
        super().__init__(intersection, params, step_s)
        # whether driver a ignores car b, drawn once per ordered pair in a fixed (sorted) order, so
        # the draws never depend on the order in which vehicles are reported or evaluated
        ids = sorted(params)
        self.ignores: dict[tuple[str, str], bool] = {
            (a, b): bool(rng.random() < params[a].ignore_conflict_prob) for a in ids for b in ids if a != b}
        self.next_decision_s: dict[str, float] = {}
        self.last: dict[str, bool] = {}
        # possible movements by origin arm, to reason about cars whose destination is unknown
        self.by_origin: dict[int, list[tuple[int, int]]] = {}
        for key in intersection.movements:
            self.by_origin.setdefault(key[0], []).append(key)
        self.exit_lanes = {m.lanes[-1] for m in intersection.movements.values()}
        self.internal_lane_movement = {lane: key for key, m in intersection.movements.items()
                                       for lane in m.lanes[1:-1]}

    def _observed_window(self, other: VehicleState, in_s: float, out_s: float, assume_accelerating: bool
                         ) -> _Window | None:
        """Another car's window as an observer judges it from position and speed alone: soonest if it
        accelerates at a nominal rate up to a nominal speed, latest if it keeps its current speed."""
        rear = other.s_m - CAR_LENGTH_M
        if rear > out_s:
            return None
        if assume_accelerating:
            v_max = max(other.speed_mps, OBSERVED_SPEED_MPS)
            return _Window(time_to_travel(in_s - other.s_m, other.speed_mps, v_max, OBSERVED_ACCEL_MPS2),
                           time_to_travel(out_s - rear, other.speed_mps, v_max, OBSERVED_ACCEL_MPS2))
        v = max(other.speed_mps, 0.5)
        return _Window(max(0.0, in_s - other.s_m) / v, (out_s - rear) / v)

    def _observed_movements(self, other: VehicleState) -> list[tuple[int, int]]:
        """What an observer can infer: the actual movement inside the junction, else any from its arm."""
        if other.lane_id in self.internal_lane_movement:
            return [self.internal_lane_movement[other.lane_id]]
        if other.lane_id in self.exit_lanes:
            return [other.movement]  # its exit lane shows where it went
        return self.by_origin[other.movement[0]]

    def decide(self, states, time_s, exclude):
        decisions: dict[str, bool] = {}
        for vid, st in states.items():
            if vid in exclude:
                continue
            if time_s + 1e-9 < self.next_decision_s.get(vid, -1.0):
                decisions[vid] = self.last.get(vid, False)
                continue
            self.next_decision_s[vid] = time_s + self.params[vid].reaction_time_s
            decision = False
            if not self.committed(st):
                decision = any(self._must_yield(st, other) for oid, other in states.items() if oid != vid)
            self.last[vid] = decision
            decisions[vid] = decision
        return decisions

    def _must_yield(self, me: VehicleState, other: VehicleState) -> bool:
        if self.ignores[(me.vehicle_id, other.vehicle_id)]:
            return False
        p = self.params[me.vehicle_id]
        my_wait = self.waiting_since.get(me.vehicle_id)
        their_wait = self.waiting_since.get(other.vehicle_id)
        for movement in self._observed_movements(other):
            zone = self.intersection.conflict(me.movement, movement)
            if zone is None:
                continue
            if other.s_m - CAR_LENGTH_M > zone.b_out_s:
                continue  # already past that zone
            if their_wait is not None:
                # A car waiting at its line stays there as far as a moving driver is concerned. Two
                # waiting cars: the longer waiter (in 0.5 s steps) goes first, then the lower arm index;
                # a strict order, so four waiting cars never block each other.
                if my_wait is None:
                    continue
                if (math.floor(their_wait / 0.5), other.movement[0]) < (math.floor(my_wait / 0.5), me.movement[0]):
                    return True
                continue
            mine = self.window(me, zone.a_in_s, zone.a_out_s, free=True)
            theirs_soonest = self._observed_window(other, zone.b_in_s, zone.b_out_s, assume_accelerating=True)
            theirs_latest = self._observed_window(other, zone.b_in_s, zone.b_out_s, assume_accelerating=False)
            if mine is None or theirs_soonest is None:
                continue
            if mine.t_out + p.gap_acceptance_s <= theirs_soonest.t_in:
                continue  # I clear it before they could arrive
            if theirs_latest.t_out + 0.5 * p.gap_acceptance_s <= mine.t_in:
                continue  # they clear it before I arrive, even at their current speed
            return True
        return False


def make_drivers(regime: str, intersection: Intersection, params: dict[str, DriverParams], step_s: float,
                 seed: int) -> _YieldingLayer:
    if regime == "coordinated":
        return CoordinatedDrivers(intersection, params, step_s)
    if regime == "decentralized":
        return DecentralizedDrivers(intersection, params, step_s, np.random.default_rng([seed, 1]))
    raise ValueError(f"unknown driver regime {regime!r}")
