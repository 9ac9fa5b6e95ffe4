"""The controller interface: a planner (observation -> ego trajectory) and a tracker
(trajectory -> vehicle command), kept apart as in nuPlan. The planner base class
times every call, which is how planning latency is reported.

The closed loop (:mod:`mtp_sumo.rollout`) only knows :class:`Controller`. A new planner plugs in
by subclassing :class:`Planner` and implementing ``compute_trajectory(obs) -> PlannedTrajectory``;
a user's lives in their own module and is named by an import string (``--controller
my_module:MyPlanner``, or the scenario's ``ego.controller``), constructed with the scenario's
``ego.planner_options`` and paired with the scenario's tracker (:func:`mtp_sumo.plan.make_controller`).
:class:`Observation`, :class:`PlannedTrajectory` and :class:`Planner` are the public API: their
fields stay.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mtp_sumo.network import Intersection, Movement
from mtp_sumo.state import VehicleState
from mtp_sumo.trial import DriverParams


@dataclass(frozen=True)
class Observation:
    """What the ego's controller sees at one control step."""

    time_s: float
    step_s: float
    ego: VehicleState
    others: tuple[VehicleState, ...]
    #: per vehicle id, the last steps (oldest first) as an (H, 4) array of x_m, y_m, heading_rad, speed_mps;
    #: every vehicle seen so far (one that has left the network continues at constant velocity)
    history: Mapping[str, np.ndarray]
    origin_arms: Mapping[str, int]  #: every vehicle's origin arm (observable: the lane it came from)
    ego_movement: Movement  #: the ego's path (it knows its own destination)
    ego_params: DriverParams  #: the ego's limits and target speed
    intersection: Intersection


@dataclass(frozen=True)
class PlannedTrajectory:
    """The ego's planned future along its path, one entry per future step (T,)."""

    times_s: np.ndarray  #: from now, first entry = one step ahead
    s_m: np.ndarray  #: arc length of the front bumper along the ego path
    speed_mps: np.ndarray
    xy_m: np.ndarray  #: (T, 2) centre positions
    heading_rad: np.ndarray


@dataclass(frozen=True)
class EgoCommand:
    """What the tracker asks SUMO to do: a speed along the route, or a pose (kinematic mode)."""

    speed_mps: float
    pose: tuple[float, float, float] | None = None  #: (x_m, y_m, heading_rad) of the centre


#: a polyline to draw: (points [(x_m, y_m), ...], RGBA 0-255, line width m)
OverlayLine = tuple[list[tuple[float, float]], tuple[int, int, int, int], float]


class Planner(ABC):
    """Observation -> PlannedTrajectory; records the wall time of every call in ``runtimes_s``."""

    name: str = "planner"

    def __init__(self) -> None:
        self.runtimes_s: list[float] = []

    def plan(self, obs: Observation) -> PlannedTrajectory:
        t0 = time.perf_counter()
        trajectory = self.compute_trajectory(obs)
        self.runtimes_s.append(time.perf_counter() - t0)
        return trajectory

    @abstractmethod
    def compute_trajectory(self, obs: Observation) -> PlannedTrajectory:
        """The planner's work; implement this, call :meth:`plan`."""

    def overlay(self) -> list[OverlayLine]:
        """Polylines showing the last plan (drawn live in sumo-gui); the default is none."""
        return []


class Tracker(ABC):
    """PlannedTrajectory -> EgoCommand."""

    @abstractmethod
    def command(self, trajectory: PlannedTrajectory, obs: Observation) -> EgoCommand: ...

    def reset(self) -> None:
        """Called at take-over."""


class Controller:
    """A planner and a tracker: what drives the ego between take-over and hand-back."""

    def __init__(self, name: str, planner: Planner, tracker: Tracker):
        self.name = name
        self.planner = planner
        self.tracker = tracker

    def reset(self) -> None:
        self.tracker.reset()

    def step(self, obs: Observation) -> EgoCommand:
        return self.tracker.command(self.planner.plan(obs), obs)
