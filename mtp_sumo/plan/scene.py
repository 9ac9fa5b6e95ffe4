"""Which of the cars around the ego MTPnav predicts with MTP, in a scene of any size.

The bundled MTP models predict a fixed number of agents (two, three or four, the ego included), and
they were trained on staged encounters (one car per arm, the ego on its own arm) and fine-tuned on scenes
cut from traffic (a focal car, its leader, the nearest others). In traffic there can
be dozens of cars; :func:`choose_agents` picks the ones that matter to the ego, at most one per arm:

1. a car counts only if some path it may be on (every movement from its origin arm whose centreline is
   within ``on_path_m`` of it: its destination is not known) has a conflict zone with the ego's path
   (:attr:`mtp_sumo.network.Intersection.conflicts`) that the ego has not passed yet (its rear is not
   beyond the zone) and that the car has not passed either;
2. it must be able to reach that zone within the planning horizon, speeding up from its current speed
   at ``accel_mps2`` toward ``max_speed_mps`` (the arithmetic of the drivers' own estimate,
   :func:`mtp_sumo.sim.kernels.time_to_travel`): its time to the conflict, 0 once it is in the zone;
3. of each arm, only the car with the shortest time to the conflict: the front of a queue, or the car
   already in the junction, which those behind it must wait for;
4. the arms' cars in order of their time to the conflict (ties by id), the first ``max_others``.

Cars from the ego's own arm are never chosen: the models never saw two cars on one arm, and the
junction's conflict zones leave out pairs from the same arm (car-following handles them). MTPnav
gives every car it does not choose, the ego's leader included, a constant-speed prediction along each
path it may be on (:meth:`mtp_sumo.plan.mtpnav.MTPnav`), which enters the collision cost in every mode;
cars behind the ego on its own arm are left to their car-following.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mtp_sumo.network.geometry import ConflictZone
from mtp_sumo.plan.base import Observation
from mtp_sumo.sim.kernels import time_to_travel
from mtp_sumo.state import CAR_LENGTH_M, VehicleState

#: a car within this of a path's centreline (m) is taken to be on that path (SUMO keeps cars on their
#: lanes; the centrelines of an arm's three movements coincide up to the stop line)
ON_PATH_M = 1.5


@dataclass(frozen=True)
class OnPath:
    """A path a car may be on (its destination is not known), as :func:`paths_of_cars` finds it.

    Attributes:
        movement: the path's ``(origin, destination)``.
        front_s: the car's front bumper's arc length on that path (m).
        zone: the path's conflict zone with the ego's path (``a`` the ego's side, ``b`` the car's) where
            neither the ego's rear nor the car's is past it yet; None where the paths do not meet or one
            of the two has cleared it.
    """

    movement: tuple[int, int]
    front_s: float
    zone: ConflictZone | None


def paths_of_cars(obs: Observation, on_path_m: float = ON_PATH_M,
                  by_lane: bool = False) -> dict[str, tuple[VehicleState, list[OnPath]]]:
    """Per car of ``obs.others`` whose origin arm ``obs.origin_arms`` gives and is not the ego's: its state
    and the paths of its arm it may be on (each movement from that arm whose centreline is within
    ``on_path_m`` of its centre), in the intersection's movement order, with the conflict each still holds
    with the ego's path (rule 1 of the module docstring). A car on none of them is absent.

    ``by_lane``: of those, only the paths whose lanes include the car's lane, where any do (a car on a
    junction's internal lane shows its movement from the stop line on, where the centrelines part only a
    few metres later). It needs the intersection's own lane ids in ``VehicleState.lane_id``: a trial in one
    of several network copies side by side reports its copy's (the Gymnasium environment never runs so)."""
    inter = obs.intersection
    ego_key = obs.ego_movement.key
    ego_rear_s = obs.ego.s_m - CAR_LENGTH_M
    by_arm: dict[int, list] = {}
    for car in obs.others:
        origin = obs.origin_arms.get(car.vehicle_id)
        if origin is None or origin == ego_key[0]:
            continue
        by_arm.setdefault(origin, []).append(car)
    out: dict[str, tuple[VehicleState, list[OnPath]]] = {}
    arm_lanes: dict[int, set[str]] = {}  # by_lane: the lanes the movements from each arm drive on
    if by_lane:
        for key, path in inter.movements.items():
            arm_lanes.setdefault(key[0], set()).update(path.lanes)
    for key, path in inter.movements.items():
        cars = by_arm.get(key[0])
        if not cars:
            continue
        zone = inter.conflicts.get((ego_key, key))
        if zone is not None and ego_rear_s > zone.a_out_s:
            zone = None  # the ego is past it
        xy = np.array([(car.x_m, car.y_m) for car in cars])
        s_centre = path.project(xy)
        off_m = np.hypot(*(path.position(s_centre) - xy).T)
        lanes = set(path.lanes) if by_lane else None
        for car, s, off in zip(cars, s_centre.tolist(), off_m.tolist()):
            if off > on_path_m:
                continue  # not on this path
            if lanes is not None and car.lane_id not in lanes and car.lane_id in arm_lanes[key[0]]:
                continue  # its lane is another path's
            front = s + 0.5 * CAR_LENGTH_M
            held = zone if zone is not None and front - CAR_LENGTH_M <= zone.b_out_s else None
            out.setdefault(car.vehicle_id, (car, []))[1].append(OnPath(key, front, held))
    return out


@dataclass(frozen=True)
class ChosenAgent:
    """One car :func:`choose_agents` picked.

    Attributes:
        vehicle_id: its id.
        origin: its origin arm (0 south, 1 east, 2 north, 3 west).
        time_to_conflict_s: the time (s) its front needs to reach the first conflict zone with the ego's
            path, over the paths it may be on, speeding up as :func:`choose_agents` assumes; 0 inside a zone.
        movement: the ``(origin, destination)`` of that path (one hypothesis: its destination is not known).
    """

    vehicle_id: str
    origin: int
    time_to_conflict_s: float
    movement: tuple[int, int]


def choose_agents(obs: Observation, max_others: int = 3, horizon_s: float = 2.5, accel_mps2: float = 2.0,
                  max_speed_mps: float = 12.5, on_path_m: float = ON_PATH_M) -> tuple[ChosenAgent, ...]:
    """The cars of ``obs.others`` whose paths conflict with the ego's remaining path and that can reach the
    conflict within ``horizon_s`` (s), at most one per arm, ordered by their time to the conflict, at most
    ``max_others`` of them (the rules in the module docstring). A car whose origin arm ``obs.origin_arms``
    does not give is not chosen.

    Args:
        obs: the ego's observation (positions in the network's coordinates).
        max_others: how many cars at most (3 for the largest bundled model, four agents with the ego).
        horizon_s: the planning horizon (s): MTP's 25 future steps at 0.1 s.
        accel_mps2: how fast a car is assumed to speed up toward ``max_speed_mps`` (m/s^2).
        max_speed_mps: the fastest it is assumed to go (m/s; its own speed if it is faster).
        on_path_m: how far from a path's centreline a car may be and still be on that path (m).
    """
    first: dict[str, tuple[float, tuple[int, int]]] = {}  # per car: its shortest time to a conflict, and where
    for vid, (car, paths) in paths_of_cars(obs, on_path_m).items():
        speed = max(car.speed_mps, 0.0)
        for p in paths:
            if p.zone is None:
                continue
            t = time_to_travel(p.zone.b_in_s - p.front_s, speed, max(max_speed_mps, speed), accel_mps2)
            if t <= horizon_s and t < first.get(vid, (np.inf,))[0]:
                first[vid] = (t, p.movement)
    per_arm: dict[int, ChosenAgent] = {}
    for vid, (t, key) in sorted(first.items(), key=lambda item: (item[1][0], item[0])):
        per_arm.setdefault(key[0], ChosenAgent(vid, key[0], t, key))
    return tuple(sorted(per_arm.values(), key=lambda a: (a.time_to_conflict_s, a.vehicle_id))[:max(max_others, 0)])
