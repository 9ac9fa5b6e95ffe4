"""Planners, trackers and the controller registry the closed loop draws from."""

from __future__ import annotations

from mtp_sumo.plan.base import Controller, EgoCommand, Observation, PlannedTrajectory, Planner, Tracker
from mtp_sumo.plan.mpc import ReactiveMPC
from mtp_sumo.plan.tracker import PurePursuitTracker, SpeedTracker

#: controllers that take over the ego; "autopilot" is absent on purpose: it never takes over
PLANNERS: dict[str, type[Planner]] = {"mpc": ReactiveMPC}


def make_controller(name: str, control_mode: str = "route") -> Controller | None:
    """The controller called ``name``, or None for ``autopilot`` (the ego keeps its driver model)."""
    if name == "autopilot":
        return None
    if name not in PLANNERS:
        raise ValueError(f"unknown controller {name!r} (known: autopilot, {', '.join(PLANNERS)})")
    tracker: Tracker = PurePursuitTracker() if control_mode == "kinematic" else SpeedTracker()
    return Controller(name, PLANNERS[name](), tracker)


__all__ = ["Controller", "EgoCommand", "Observation", "PLANNERS", "PlannedTrajectory", "Planner", "Tracker",
           "make_controller"]
