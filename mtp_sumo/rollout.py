"""The closed loop of one trial, top to bottom in :func:`run_trial`.

    reset SUMO -> insert vehicles -> every step:
        SUMO step -> read states -> record -> check collisions (SUMO + own boxes)
        -> stop on ego collision / arrival -> take over or hand back the ego
        -> driver yielding commands -> controller command for the ego

A trial ends when the ego arrives (its front bumper ``arrival_distance_m`` past the
centre on its exit arm), when it collides, or at the time limit. A collision, or no
arrival, counts as the time limit (30 s, as in the paper).
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from mtp_sumo.collisions import colliding_pairs
from mtp_sumo.config import Scenario
from mtp_sumo.network import Intersection
from mtp_sumo.plan import Controller, Observation, make_controller
from mtp_sumo.sim.drivers import make_drivers
from mtp_sumo.sim.session import SumoSession
from mtp_sumo.state import VehicleState
from mtp_sumo.trial import EGO_ID, TrialSpec

HISTORY_STEPS = 15  #: steps of history handed to controllers (MTP's h_p)
_EGO_ONLY: frozenset[str] = frozenset({EGO_ID})
_NOBODY: frozenset[str] = frozenset()


@dataclass(frozen=True)
class CollisionEvent:
    time_s: float
    a: str
    b: str
    source: str  #: "sumo" or "geometric"

    @property
    def involves_ego(self) -> bool:
        return EGO_ID in (self.a, self.b)


@dataclass
class TrialResult:
    trial: int
    seed: int
    controller: str
    collided: bool = False
    collided_sumo: bool = False
    collided_geometric: bool = False
    arrived: bool = False
    time_to_destination_s: float = math.nan
    min_distance_m: float = math.inf
    takeover_time_s: float = math.nan
    handback_time_s: float = math.nan
    background_collisions: int = 0
    error: str = ""
    collisions: list[CollisionEvent] = field(default_factory=list)
    #: recorded rows: (time_s, vehicle_id, x_m, y_m, heading_rad, speed_mps, controlled_by)
    trajectory: list[tuple] = field(default_factory=list)
    planning_runtimes_s: list[float] = field(default_factory=list)
    #: the planner's per-call decisions (MTPnav: modes, probabilities, cost terms, chosen mode)
    planning_log: list[dict] = field(default_factory=list)


class _CollisionLog:
    """Keeps the first report of each (pair, source)."""

    def __init__(self) -> None:
        self.seen: set[tuple[str, str, str]] = set()
        self.events: list[CollisionEvent] = []
        self.ego_hit = False

    def add(self, time_s: float, a: str, b: str, source: str) -> CollisionEvent | None:
        a, b = sorted((a, b))
        if (a, b, source) in self.seen:
            return None
        self.seen.add((a, b, source))
        event = CollisionEvent(time_s, a, b, source)
        self.events.append(event)
        self.ego_hit = self.ego_hit or event.involves_ego
        return event


class StageTimes:
    """Wall time (ns) that :func:`run_trial`'s loop spends in each of its stages, summed over steps
    (``benchmarks/profile_harness.py``). ``lap(stage)`` charges the time since the last lap to ``stage``;
    ``setup`` is the time from the object's creation to the first step. When ``run_trial`` gets none,
    each lap is a no-op call (harness_speed.py: no difference beyond its run-to-run noise)."""

    STAGES = ("sumo_step", "states", "history", "record", "collisions_sumo", "collisions_geometric",
              "min_distance", "ego_checks", "drivers", "constraints", "observation", "controller")

    def __init__(self) -> None:
        self.ns: dict[str, int] = {}
        self._last = time.perf_counter_ns()

    def lap(self, stage: str) -> None:
        now = time.perf_counter_ns()
        self.ns[stage] = self.ns.get(stage, 0) + now - self._last
        self._last = now


def _no_lap(stage: str) -> None:
    return None


def _min_distance_to_ego(states: dict[str, VehicleState]) -> float:
    ego = states.get(EGO_ID)
    if ego is None or len(states) < 2:
        return math.inf
    return min(math.hypot(s.x_m - ego.x_m, s.y_m - ego.y_m) for vid, s in states.items() if vid != EGO_ID)


def run_trial(session: SumoSession, scenario: Scenario, intersection: Intersection, spec: TrialSpec,
              controller_name: str, record: bool = True, on_step=None,
              stage_times: StageTimes | None = None) -> TrialResult:
    """Run one trial in ``session`` and return its result (trajectory rows if ``record``).

    ``on_step(session, states, controller)`` is called after each control step (sumo-gui overlays).
    ``stage_times``, if given, accumulates the loop's time per stage (profiling).
    """
    step_s = scenario.simulation.step_s
    result = TrialResult(trial=spec.trial, seed=spec.seed, controller=controller_name)
    controller: Controller | None = make_controller(controller_name, scenario, seed=spec.seed)

    ego_spec = spec.ego
    ego_path = intersection.movements[ego_spec.movement]
    takeover_s = ego_path.s_at_distance_before_centre(scenario.ego.takeover_radius_m)
    handback_s = ego_path.s_at_distance_after_centre(scenario.ego.takeover_radius_m)
    arrival_s = ego_path.s_at_distance_after_centre(scenario.ego.arrival_distance_m)
    params = {v.vehicle_id: v.params for v in spec.vehicles}
    origin_arms = {v.vehicle_id: v.movement[0] for v in spec.vehicles}

    session.use_profiles(scenario.all_profiles())
    session.reset(spec.seed)
    for vehicle in spec.vehicles:
        session.add_vehicle(vehicle)
    drivers = make_drivers(scenario.drivers.regime.value, intersection, params, step_s, spec.seed)
    collisions = _CollisionLog()
    history: dict[str, deque] = {}
    phase = "approach"  # -> "controlled" -> "handed_back"

    n_steps = int(round(scenario.simulation.time_limit_s / step_s))
    lap = _no_lap if stage_times is None else stage_times.lap
    lap("setup")
    for _ in range(n_steps):
        session.step()
        t = session.time_s
        lap("sumo_step")
        states = session.states()
        lap("states")
        if controller is not None:  # only controllers read the history
            for vid, st in states.items():
                h = history.get(vid)
                if h is None:
                    h = history[vid] = deque(maxlen=HISTORY_STEPS)
                h.append((st.x_m, st.y_m, st.heading_rad, st.speed_mps))
            for vid, h in history.items():  # a car that left the network drives on at constant velocity
                if vid not in states:
                    x, y, heading, v = h[-1]
                    h.append((x + v * step_s * math.cos(heading), y + v * step_s * math.sin(heading), heading, v))
        lap("history")
        if record:
            result.trajectory.extend((t, vid, st.x_m, st.y_m, st.heading_rad, st.speed_mps, st.controlled_by)
                                     for vid, st in states.items())
        lap("record")

        # collisions: SUMO's junction/lane checks and our own boxes, both recorded
        for c in session.collisions():
            collisions.add(t, c.collider, c.victim, "sumo")
        lap("collisions_sumo")
        for a, b in colliding_pairs(states):
            collisions.add(t, a, b, "geometric")
        lap("collisions_geometric")
        result.min_distance_m = min(result.min_distance_m, _min_distance_to_ego(states))
        lap("min_distance")
        if collisions.ego_hit:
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

        # the ego: take over inside the radius, hand back once across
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
        lap("ego_checks")

        # background drivers (and the ego while it is not controlled)
        exclude = _EGO_ONLY if phase == "controlled" else _NOBODY
        constraints = drivers.commands(states, t, exclude)
        lap("drivers")
        for vid, constraint in constraints.items():
            session.constrain(vid, constraint)
        lap("constraints")

        if phase == "controlled":
            obs = Observation(
                time_s=t, step_s=step_s, ego=ego, others=tuple(s for v, s in states.items() if v != EGO_ID),
                history={vid: np.asarray(h) for vid, h in history.items()},
                origin_arms=origin_arms, ego_movement=ego_path, ego_params=ego_spec.params,
                intersection=intersection)
            lap("observation")
            command = controller.step(obs)
            if command.pose is not None:
                session.move_to(EGO_ID, *command.pose, speed_mps=command.speed_mps)
            else:
                session.set_speed(EGO_ID, command.speed_mps)
            lap("controller")
        if on_step is not None:
            on_step(session, states, controller)

    if not result.arrived:
        result.time_to_destination_s = scenario.simulation.time_limit_s
    if result.collided:
        result.time_to_destination_s = scenario.simulation.time_limit_s
    result.collisions = collisions.events
    result.background_collisions = len({(e.a, e.b) for e in collisions.events if not e.involves_ego})
    if controller is not None:
        result.planning_runtimes_s = list(controller.planner.runtimes_s)
        log = getattr(controller.planner, "log", [])
        result.planning_log = [{**entry, "runtime_ms": 1e3 * rt} for entry, rt in
                               zip(log, controller.planner.runtimes_s)]
    return result
