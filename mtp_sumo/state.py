"""Per-step vehicle state shared by drivers, collision checks, controllers and the recorder."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

#: Vehicle footprint of the bundled vType (m). SUMO's default passenger car is 5 m x 1.8 m.
CAR_LENGTH_M = 5.0
CAR_WIDTH_M = 1.8


class VehicleState(NamedTuple):
    """One vehicle at one step. Position is the footprint centre (not SUMO's front bumper).

    A NamedTuple: built once per vehicle per step in the hot loop, so it must be cheap.
    """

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
    def velocity(self) -> tuple[float, float]:
        """(vx, vy) in m/s."""
        return (self.speed_mps * math.cos(self.heading_rad), self.speed_mps * math.sin(self.heading_rad))


def sumo_angle_to_heading(angle_deg: float) -> float:
    """SUMO's angle (degrees clockwise from north) -> heading (radians counterclockwise from east, wrapped)."""
    heading = math.radians(90.0 - angle_deg)
    return (heading + math.pi) % (2 * math.pi) - math.pi


def heading_to_sumo_angle(heading_rad: float) -> float:
    return float((90.0 - math.degrees(heading_rad)) % 360.0)
