"""The yielding layer over SUMO's car-following (right-of-way is off in SUMO, so who
goes first at the junction is decided here).

SUMO's car-following model (a profile's EIDM, IDM or Krauss, with the driver's drawn
parameters) drives every car. The layer only *constrains* a car, with a
:class:`Constraint` that :meth:`~mtp_sumo.sim.session.SumoSession.constrain` applies:

* a SUMO stop at an arc length before the stop line (``vehicle.setStop``; the model brakes
  for it with its own dynamics, and SUMO's ``startupDelay`` acts when it is released);
* a speed cap while the car creeps toward the line (``vehicle.setMaxSpeed``; the model
  still accelerates and brakes under it);
* an imposed speed, only in the coordinated regime (``vehicle.setSpeed``, the paper's
  protocol: its kinematic simulator tracked speeds with PID controllers).

A car with nothing to yield to gets :data:`FREE` and moves exactly as SUMO's model alone
would (tests/test_drivers.py). ``docs/drivers.md`` says which SUMO mechanisms leave the
model in charge and what was measured.

Two regimes, both pure Python over :class:`~mtp_sumo.state.VehicleState`:

* :class:`CoordinatedDrivers` (the paper's data protocol): a central priority that knows
  every route. Each vehicle gets a fixed rank when it first appears (its estimated arrival
  time at the stop line, first come first served); a vehicle that can no longer stop before
  the stop line, or is inside the junction, never yields. Every other vehicle yields to each
  higher-ranked vehicle whose conflict-zone time window overlaps its own, unless it can
  clear the zone a margin before that vehicle could arrive. The ranks are a strict order,
  so nobody waits in a cycle. Every car's speed is tracked by its own PID controller
  (:class:`PIDSpeedTracker`, a controller with state) toward its target speed, or toward
  the speed that stops it at its line while it yields.
* :class:`DecentralizedDrivers` (traffic, and the datasets of the same driver family): each
  driver sees the others' positions, speeds and lanes, not their destinations, and has a
  memory. It acts on what it saw its reaction time ago (a delay line), misjudges when
  another car arrives by a relative error that drifts slowly (an Ornstein-Uhlenbeck process,
  EIDM's estimation-error idea), accepts a margin (its critical gap, drawn once) that shrinks
  the longer it waits at the line, and is, or is not, a driver who ignores conflicting cars
  altogether (a trait drawn once per driver). It goes only if it clears the conflict zone
  its margin before the other could arrive (were it to accelerate at a nominal rate), or if
  the other clears it before it arrives even at its current speed; otherwise it yields. It
  re-decides every reaction time. A yielding driver stops ``creep_distance_m`` short of its
  stop position, creeps up to it after ``creep_after_s`` of waiting, and, if it has the
  full-stop trait, comes to a standstill before it goes again; others roll through when the
  gap opens while they are still braking. Two cars both waiting at their lines resolve by
  waiting time (the longer waiter goes), then by arm index.

A driver never yields once it cannot stop before its line, and never stops inside the junction.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from mtp_sumo.network import Intersection
from mtp_sumo.state import CAR_LENGTH_M, VehicleState
from mtp_sumo.trial import DriverParams

STOP_MARGIN_M = 0.5  #: the front bumper stops this far before the stop line
WAITING_SPEED_MPS = 0.5
STANDSTILL_MPS = 0.5  #: below this a car has come to a (full) stop
FULL_STOP_S = 0.5  #: a full-stop driver stands at least this long before it goes
#: a decentralized driver engages the junction (issues its stop) once it is within the distance it
#: needs to brake at half its deceleration, plus this (m); before that it drives freely
ATTENTION_MARGIN_M = 10.0
#: what a decentralized driver assumes another car may do: accelerate at this rate up to this speed
OBSERVED_ACCEL_MPS2 = 2.5
OBSERVED_SPEED_MPS = 11.0
_FAR_S = 1e9
#: steps of perception-error normals drawn at once (an episode of 30 s at 0.1 s steps takes five blocks)
NORMALS_BLOCK = 64
#: a decentralized driver extrapolates a moving car at its current speed (misjudging one that speeds up,
#: a common cause of crashes at uncontrolled junctions), but expects a car slower than this to move off
LAUNCH_SPEED_MPS = 3.0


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


@dataclass(frozen=True)
class Constraint:
    """What the yielding layer asks of one car's SUMO model (all None: :data:`FREE`).

    ``stop_s``: hold the front bumper at this arc length along the car's path (a SUMO stop on its
    approach lane); ``max_speed_mps``: a speed cap; ``speed_mps``: an imposed speed (coordinated only).
    """

    stop_s: float | None = None
    max_speed_mps: float | None = None
    speed_mps: float | None = None


FREE = Constraint()


class PIDSpeedTracker:
    """Speed tracking with state (the paper's kinematic simulator tracked speeds with PID controllers).

    ``command(v, v_wanted)`` returns the next speed (m/s): the acceleration
    ``kp e + ki integral(e) + kd de/dt`` of the error ``e = v_wanted - v``, clipped to the car's
    acceleration and deceleration, the integral clipped to +-``integral_limit`` (anti-windup).
    """

    def __init__(self, accel_mps2: float, decel_mps2: float, step_s: float, kp: float = 1.0, ki: float = 0.1,
                 kd: float = 0.05, integral_limit: float = 2.0):
        self.accel, self.decel, self.dt = accel_mps2, decel_mps2, step_s
        self.kp, self.ki, self.kd, self.limit = kp, ki, kd, integral_limit
        self.integral = 0.0
        self.last_error: float | None = None

    def command(self, speed_mps: float, wanted_mps: float) -> float:
        error = wanted_mps - speed_mps
        self.integral = min(max(self.integral + error * self.dt, -self.limit), self.limit)
        derivative = 0.0 if self.last_error is None else (error - self.last_error) / self.dt
        self.last_error = error
        accel = self.kp * error + self.ki * self.integral + self.kd * derivative
        accel = min(max(accel, -self.decel), self.accel)
        return max(0.0, speed_mps + accel * self.dt)


@dataclass
class _Window:
    t_in: float
    t_out: float


class _YieldingLayer:
    """Shared bookkeeping: parameters, stop lines, windows, waiting times."""

    def __init__(self, intersection: Intersection, params: dict[str, DriverParams], step_s: float):
        self.intersection = intersection
        self.params = params
        self.step_s = step_s
        self.yielding: dict[str, bool] = {}
        self.waiting_since: dict[str, float] = {}
        #: per movement, the arc length at which a yielding front bumper stops
        self._lines = {key: m.stop_line_s - STOP_MARGIN_M for key, m in intersection.movements.items()}

    def _stop_line(self, state: VehicleState) -> float:
        return self._lines[state.movement]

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

    def _near_line_m(self, vehicle_id: str) -> float:
        return 3.0

    def _update_waiting(self, states: dict[str, VehicleState], time_s: float) -> None:
        lines, waiting = self._lines, self.waiting_since
        for vid, st in states.items():
            if (st.speed_mps < WAITING_SPEED_MPS  # the line test (and its lookup) only for slow cars
                    and -STOP_MARGIN_M <= lines[st.movement] - st.s_m < self._near_line_m(vid)):
                waiting.setdefault(vid, time_s)
            else:
                waiting.pop(vid, None)

    def commands(self, states: dict[str, VehicleState], time_s: float, exclude: set[str] = frozenset()
                 ) -> dict[str, Constraint]:
        """The constraint per vehicle (:data:`FREE`: SUMO's car-following alone)."""
        self._update_waiting(states, time_s)
        decisions = self.decide(states, time_s, exclude)
        out: dict[str, Constraint] = {}
        for vid, st in states.items():
            if vid in exclude:
                continue
            y = decisions.get(vid, False) and not self.committed(st)
            self.yielding[vid] = y
            out[vid] = self.constraint(st, y, time_s)
        return out

    def constraint(self, state: VehicleState, yielding: bool, time_s: float) -> Constraint:
        raise NotImplementedError  # pragma: no cover - abstract

    def decide(self, states, time_s, exclude) -> dict[str, bool]:  # pragma: no cover - abstract
        raise NotImplementedError


class CoordinatedDrivers(_YieldingLayer):
    """Central priority on conflict-zone time windows; knows every route; PID speed tracking (the
    paper's data protocol)."""

    margin_s = 1.0

    def __init__(self, intersection: Intersection, params: dict[str, DriverParams], step_s: float):
        super().__init__(intersection, params, step_s)
        self.rank: dict[str, tuple[float, str]] = {}
        self.trackers = {vid: PIDSpeedTracker(p.accel_mps2, p.decel_mps2, step_s) for vid, p in params.items()}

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

    def constraint(self, state: VehicleState, yielding: bool, time_s: float) -> Constraint:
        p = self.params[state.vehicle_id]
        stop = self.yield_speed(state)
        speed = self.trackers[state.vehicle_id].command(state.speed_mps, stop if yielding else p.target_speed_mps)
        return Constraint(speed_mps=min(speed, stop) if yielding else speed)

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
    """Each driver yields by its own gap acceptance, seeing positions and speeds only, with memory:
    a reaction delay, a drifting perception error, a critical gap that shrinks while it waits, the
    full-stop and ignore traits, and creeping at the line (see the module docstring)."""

    def __init__(self, intersection: Intersection, params: dict[str, DriverParams], step_s: float,
                 rng: np.random.Generator):
        super().__init__(intersection, params, step_s)
        self.ids = sorted(params)  # a fixed order for the random draws
        self.rng = rng
        self.error = {vid: float(params[vid].perception_error * rng.standard_normal()) for vid in self.ids}
        self._normals: list[list[float]] = []  #: the perception errors' next normals, one row per step
        # per driver, the Ornstein-Uhlenbeck step: error' = decay * error + kick * N(0, 1)
        self._ou: dict[str, tuple[float, float]] = {}
        for vid in self.ids:
            p = params[vid]
            decay = math.exp(-step_s / p.perception_correlation_s)
            self._ou[vid] = (decay, p.perception_error * math.sqrt(1.0 - decay * decay))
        self.delay_steps = {vid: int(round(params[vid].reaction_time_s / step_s)) for vid in self.ids}
        self.seen: deque[dict[str, VehicleState]] = deque(maxlen=max(self.delay_steps.values(), default=0) + 1)
        self.next_decision_s: dict[str, float] = {}
        self.last: dict[str, bool] = {}
        self.creeping: set[str] = set()
        self.stood_since: dict[str, float] = {}
        self.engaged: set[str] = set()  #: drivers whose stop has been issued (they have begun to yield)
        self.full_stopped: set[str] = set()  #: engaged drivers that have stood FULL_STOP_S since
        # possible movements by origin arm, to reason about cars whose destination is unknown
        self.by_origin: dict[int, list[tuple[int, int]]] = {}
        for key in intersection.movements:
            self.by_origin.setdefault(key[0], []).append(key)
        self.exit_lanes = {lane for m in intersection.movements.values() for lane in m.exit_lanes}
        self.internal_lane_movement = {lane: key for key, m in intersection.movements.items()
                                       for lane in m.junction_lanes}

    # ------------------------------------------------------------------ memory
    def _near_line_m(self, vehicle_id: str) -> float:
        return 3.0 + self.params[vehicle_id].creep_distance_m

    def _drift(self) -> None:
        """One step of every driver's Ornstein-Uhlenbeck perception error (drawn in a fixed order)."""
        error, ou = self.error, self._ou
        for vid, z in zip(self.ids, self._next_normals()):
            decay, kick = ou[vid]
            error[vid] = decay * error[vid] + kick * z

    def _next_normals(self) -> list[float]:
        """This step's len(ids) standard normals. They are drawn NORMALS_BLOCK steps at a time: numpy
        draws an array element by element in order, so the stream is the same as one draw per driver
        per step (the generator is this layer's own)."""
        if not self._normals:
            self._normals = self.normals_block().tolist()[::-1]  # popped from the end
        return self._normals.pop()

    def perception_step(self, vehicle_id: str) -> tuple[float, float]:
        """The driver's Ornstein-Uhlenbeck step (decay, kick): error' = decay * error + kick * N(0, 1)."""
        return self._ou[vehicle_id]

    def normals_block(self) -> np.ndarray:
        """The next NORMALS_BLOCK steps' normals ``(steps, len(ids))``, columns in the order of ``ids``
        (also what :mod:`mtp_sumo.data.batch` draws its normals with)."""
        return self.rng.standard_normal((NORMALS_BLOCK, len(self.ids)))

    def observed(self, vehicle_id: str) -> dict[str, VehicleState]:
        """What the driver sees: the others as they were its reaction time ago (cars that had not
        appeared then are not seen)."""
        k = min(self.delay_steps[vehicle_id], len(self.seen) - 1)
        return self.seen[-1 - k]

    def gap_s(self, vehicle_id: str, time_s: float) -> float:
        """The driver's accepted margin now: its critical gap, shrunk by the time it has waited."""
        p = self.params[vehicle_id]
        since = self.waiting_since.get(vehicle_id)
        waited = 0.0 if since is None else time_s - since
        return max(p.gap_min_s, p.gap_acceptance_s - p.gap_shrink_per_s * waited)

    # ------------------------------------------------------------------ decisions
    def commands(self, states, time_s, exclude=frozenset()):
        self.seen.append(states)
        self._drift()
        return super().commands(states, time_s, exclude)

    def decide(self, states, time_s, exclude):
        decisions: dict[str, bool] = {}
        for vid, st in states.items():
            if vid in exclude:
                continue
            p = self.params[vid]
            if st.speed_mps < STANDSTILL_MPS:
                since = self.stood_since.setdefault(vid, time_s)
                if vid in self.engaged and time_s - since >= FULL_STOP_S - 1e-9:
                    self.full_stopped.add(vid)
            else:
                self.stood_since.pop(vid, None)
            if time_s + 1e-9 < self.next_decision_s.get(vid, -1.0):
                decisions[vid] = self.last.get(vid, False)
                continue
            self.next_decision_s[vid] = time_s + p.reaction_time_s
            decision = False
            if not p.ignores_conflicts and not self.committed(st):
                seen = self.observed(vid)
                gap = self.gap_s(vid, time_s)
                decision = any(self._must_yield(st, other, gap) for oid, other in seen.items()
                               if oid != vid and oid in states)
                if not decision and p.full_stop and vid in self.engaged and vid not in self.full_stopped:
                    # a full-stop driver who has begun to yield stands still a moment before it goes
                    decision = True
            self.last[vid] = decision
            decisions[vid] = decision
        return decisions

    def constraint(self, state: VehicleState, yielding: bool, time_s: float) -> Constraint:
        vid = state.vehicle_id
        p = self.params[vid]
        if not yielding:
            self.engaged.discard(vid)
            self.full_stopped.discard(vid)
            self.creeping.discard(vid)
            return FREE
        line = self._stop_line(state)
        d = line - state.s_m
        if vid not in self.engaged:
            attention = braking_distance(state.speed_mps, 0.5 * p.decel_mps2, self.step_s) + ATTENTION_MARGIN_M
            if d > attention:
                return FREE  # it has decided to yield but drives on until it is near the line
            self.engaged.add(vid)
        since = self.waiting_since.get(vid)
        if vid not in self.creeping and since is not None and time_s - since >= p.creep_after_s:
            self.creeping.add(vid)
        if vid in self.creeping:
            return Constraint(stop_s=line, max_speed_mps=p.creep_speed_mps)
        # the first stop, short of the line by the driver's creep distance (never behind the car)
        short = line - p.creep_distance_m
        if short - state.s_m < braking_distance(state.speed_mps, p.decel_mps2, self.step_s):
            short = line
        return Constraint(stop_s=short)

    def _observed_window(self, other: VehicleState, in_s: float, out_s: float, assume_accelerating: bool,
                         error: float) -> _Window | None:
        """Another car's window as an observer judges it from position and speed alone: soonest if it
        accelerates at a nominal rate up to a nominal speed, latest if it keeps its current speed; the
        observer's times are off by its relative perception error."""
        rear = other.s_m - CAR_LENGTH_M
        if rear > out_s:
            return None
        scale = max(0.2, 1.0 + error)
        if assume_accelerating:
            v_max = max(other.speed_mps, OBSERVED_SPEED_MPS)
            return _Window(scale * time_to_travel(in_s - other.s_m, other.speed_mps, v_max, OBSERVED_ACCEL_MPS2),
                           scale * time_to_travel(out_s - rear, other.speed_mps, v_max, OBSERVED_ACCEL_MPS2))
        v = max(other.speed_mps, 0.5)
        return _Window(scale * max(0.0, in_s - other.s_m) / v, scale * (out_s - rear) / v)

    def _observed_movements(self, other: VehicleState) -> list[tuple[int, int]]:
        """What an observer can infer: the actual movement inside the junction, else any from its arm."""
        if other.lane_id in self.internal_lane_movement:
            return [self.internal_lane_movement[other.lane_id]]
        if other.lane_id in self.exit_lanes:
            return [other.movement]  # its exit lane shows where it went
        return self.by_origin[other.movement[0]]

    def _must_yield(self, me: VehicleState, other: VehicleState, gap_s: float) -> bool:
        my_wait = self.waiting_since.get(me.vehicle_id)
        their_wait = self.waiting_since.get(other.vehicle_id)
        error = self.error[me.vehicle_id]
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
            theirs_soonest = self._observed_window(other, zone.b_in_s, zone.b_out_s,
                                                   other.speed_mps < LAUNCH_SPEED_MPS, error)
            theirs_latest = self._observed_window(other, zone.b_in_s, zone.b_out_s, False, error)
            if mine is None or theirs_soonest is None:
                continue
            if mine.t_out + gap_s <= theirs_soonest.t_in:
                continue  # I clear it before they could arrive
            if theirs_latest.t_out + 0.5 * gap_s <= mine.t_in:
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
