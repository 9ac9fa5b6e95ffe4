"""Per-step vehicle state shared by drivers, collision checks, controllers and the recorder."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Vehicle footprint of the bundled vType (m). SUMO's default passenger car is 5 m x 1.8 m.
CAR_LENGTH_M = 5.0
CAR_WIDTH_M = 1.8


@dataclass(frozen=True)
class VehicleState:
    """One vehicle at one step. Position is the footprint centre (not SUMO's front bumper)."""

    vehicle_id: str
    x_m: float
    y_m: float
    heading_rad: float  #: counterclockwise from +x (east)
    speed_mps: float
    s_m: float  #: arc length of the FRONT bumper along the vehicle's movement path
    lane_id: str
    movement: tuple[int, int]  #: (origin arm, destination arm)
    controlled_by: str  #: "driver" or the name of the controller driving it

    @property
    def xy(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m])

    @property
    def velocity(self) -> np.ndarray:
        return self.speed_mps * np.array([np.cos(self.heading_rad), np.sin(self.heading_rad)])


def sumo_angle_to_heading(angle_deg: float) -> float:
    """SUMO's angle (degrees clockwise from north) -> heading (radians counterclockwise from east)."""
    return float(np.radians(90.0 - angle_deg))


def heading_to_sumo_angle(heading_rad: float) -> float:
    return float((90.0 - np.degrees(heading_rad)) % 360.0)
