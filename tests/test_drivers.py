"""The Python yielding layer on real libsumo: a yielder stops at its stop line, never inside the junction.

The placement: the ego drives south->north and agent0 west->east, both 50 m from the centre at the
same fixed 30 km/h, so their free-flow arrivals at the shared conflict point coincide. Without any
yielding they collide (see test_rollout.py); with yielding one of them must wait at its line.
"""

import numpy as np
import pytest

from mtp_sumo.sim.drivers import (STOP_MARGIN_M, CoordinatedDrivers, DecentralizedDrivers, braking_distance,
                                  stopping_speed)
from mtp_sumo.state import VehicleState
from mtp_sumo.trial import DriverParams

REGIMES = ["coordinated", "decentralized"]
STANDSTILL_MPS = 0.5


def _s_of_rows(frame, spec, intersection, traj_tools):
    """Per row of ``frame``: the front bumper's arc length along that vehicle's movement path."""
    s = np.empty(len(frame))
    for vehicle in spec.vehicles:
        rows = (frame["vehicle_id"] == vehicle.vehicle_id).to_numpy()
        movement = intersection.movements[vehicle.movement]
        s[rows] = traj_tools.arc_length_on(movement, traj_tools.front_bumper(frame[rows]))
    return s


@pytest.mark.parametrize("regime", REGIMES)
def test_yielder_stops_before_stop_line_for_crossing_car(regime, crossing_scenario, run_one_trial, intersection,
                                                         traj_tools):
    """With coinciding arrivals one car comes to a standstill just before its stop line, nobody collides."""
    spec, result, frame = run_one_trial(crossing_scenario(regime=regime))

    assert result.collisions == [], f"collisions: {result.collisions}"
    assert not result.collided
    assert result.arrived, "the ego must cross after the conflict is resolved (no deadlock)"

    s = _s_of_rows(frame, spec, intersection, traj_tools)
    stopped = frame["speed_mps"].to_numpy() < STANDSTILL_MPS
    assert stopped.any(), "neither car came to a standstill although their arrivals coincide"
    stop_line = {v.vehicle_id: intersection.movements[v.movement].stop_line_s for v in spec.vehicles}
    for (_, row), s_row in zip(frame[stopped].iterrows(), s[stopped]):
        line = stop_line[row["vehicle_id"]]
        assert line - 3.0 <= s_row <= line + 0.05, (
            f"{row['vehicle_id']} stopped at s={s_row:.2f} m, its stop line is at {line:.2f} m")


FOUR_WAY = (("west", "east"), ("north", "south"), ("east", "west"))


@pytest.mark.parametrize("regime", REGIMES)
@pytest.mark.parametrize("agents", [(("west", "east"),), FOUR_WAY], ids=["two_cars", "four_cars"])
def test_yielder_never_stops_inside_junction(regime, agents, crossing_scenario, run_one_trial, intersection,
                                             traj_tools):
    """No vehicle is ever at a standstill between its stop line and the start of its exit lane."""
    spec, result, frame = run_one_trial(crossing_scenario(regime=regime, agents=agents))

    s = _s_of_rows(frame, spec, intersection, traj_tools)
    stopped = frame["speed_mps"].to_numpy() < STANDSTILL_MPS
    movement_of = {v.vehicle_id: intersection.movements[v.movement] for v in spec.vehicles}
    for (_, row), s_row in zip(frame[stopped].iterrows(), s[stopped]):
        movement = movement_of[row["vehicle_id"]]
        assert not movement.stop_line_s + 0.05 < s_row < movement.exit_s, (
            f"{row['vehicle_id']} stands still inside the junction at s={s_row:.2f} m "
            f"(junction {movement.stop_line_s:.1f}-{movement.exit_s:.1f} m) at t={row['time_s']:.1f} s")


@pytest.mark.parametrize("regime", REGIMES)
def test_four_way_coinciding_arrivals_resolve_without_collision(regime, crossing_scenario, run_one_trial):
    """Four cars (one per arm, straight, same arrival time, nobody ignoring) sort themselves out: no collision."""
    _, result, _ = run_one_trial(crossing_scenario(regime=regime, agents=FOUR_WAY))

    assert result.collisions == [], f"collisions: {result.collisions}"
    assert result.arrived, "the ego must get through (no deadlock)"


# ---------------------------------------------------------------- the yielding layer, pure Python

def _params(decel=4.4, target=30 / 3.6):
    return DriverParams(profile="fixed", target_speed_mps=target, accel_mps2=2.5, decel_mps2=decel,
                        gap_acceptance_s=1.5, reaction_time_s=0.8, ignore_conflict_prob=0.0)


def _state(vid, movement, s_m, speed, lane):
    return VehicleState(vehicle_id=vid, x_m=0.0, y_m=0.0, heading_rad=0.0, speed_mps=speed, s_m=s_m,
                        lane_id=lane, movement=movement, controlled_by="driver")


def test_coordinated_pair_with_coinciding_arrival_exactly_one_yields(intersection):
    """Far from the junction, of two cars with the same arrival time exactly one is told to yield."""
    params = {"ego": _params(), "agent0": _params()}
    layer = CoordinatedDrivers(intersection, params, 0.1)
    states = {"ego": _state("ego", (0, 2), 50.0, 30 / 3.6, "S2C_0"),
              "agent0": _state("agent0", (3, 1), 50.0, 30 / 3.6, "W2C_0")}
    layer.commands(states, 0.1)
    assert sorted(layer.yielding.values()) == [False, True]


def test_car_that_can_still_stop_at_its_line_is_not_committed(intersection):
    """A car at cruise speed that needs only half a step of braking to stop at its line may still yield.

    The yield command ``stopping_speed(d)`` is reachable in one step whenever
    ``v - stopping_speed(d) <= decel * step``; such a car is not committed.
    """
    step, p = 0.1, _params()
    v = p.target_speed_mps
    line = intersection.movements[(0, 2)].stop_line_s - STOP_MARGIN_M
    # distance d to the line at which stopping_speed(d) = v - 0.5 * decel * step (solve the quadratic)
    v_cmd = v - 0.5 * p.decel_mps2 * step
    d = braking_distance(v_cmd, p.decel_mps2, step)
    assert stopping_speed(d, p.decel_mps2, step) == pytest.approx(v_cmd)
    layer = CoordinatedDrivers(intersection, {"ego": p}, step)
    assert not layer.committed(_state("ego", (0, 2), line - d, v, "S2C_0"))


def test_car_stopped_at_its_yield_point_counts_as_waiting(intersection):
    """A car at rest where yield_speed stops it (SUMO overshoots by millimetres) is registered as waiting."""
    p = _params()
    layer = DecentralizedDrivers(intersection, {"ego": p}, 0.1, np.random.default_rng(0))
    line = intersection.movements[(0, 2)].stop_line_s - STOP_MARGIN_M
    layer.commands({"ego": _state("ego", (0, 2), line + 0.005, 0.0, "S2C_0")}, 5.0)
    assert "ego" in layer.waiting_since
