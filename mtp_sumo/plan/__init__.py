"""Planners, trackers and the controller registry the closed loop draws from."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from mtp_sumo.plan.base import Controller, EgoCommand, Observation, PlannedTrajectory, Planner, Tracker
from mtp_sumo.plan.costs import CostWeights
from mtp_sumo.plan.mpc import ReactiveMPC
from mtp_sumo.plan.tracker import PurePursuitTracker, SpeedTracker

#: controllers that take over the ego; "autopilot" is absent on purpose: it never takes over
CONTROLLERS = ("autopilot", "mpc", "mtpnav")


@lru_cache(maxsize=4)
def load_predictor(checkpoint: str | None, n_agents: int, samples: int):
    """The MTP predictor for ``n_agents`` (bundled when ``checkpoint`` is None), loaded once per process.

    The planner runs on one CPU thread: trials run in parallel as processes (one SUMO each), and
    torch's default of one thread per core makes them fight over the cores (measured: planning p50
    60-90 ms instead of 16 ms beside one other busy process on 2 cores)."""
    import torch

    from mtp_sumo.model.checkpoint import load_checkpoint
    from mtp_sumo.predict import Predictor

    torch.set_num_threads(1)
    if checkpoint is None:
        return Predictor.bundled(n_agents, samples=samples).warm_up()
    ckpt = load_checkpoint(Path(checkpoint), n_agents=n_agents, kind=("mtp", "mtp-fc", "gru"))
    return Predictor(ckpt, samples=samples).warm_up()


def fastest_target_speed_mps(scenario) -> float:
    """The highest target speed (m/s) any of the scenario's agents can draw from its profiles."""
    names = [n for a in scenario.agents for n in ((a.profile,) if isinstance(a.profile, str) else a.profile)]
    if not names:
        return 12.5
    return max(scenario.profile(n).target_speed_kmh[1] for n in names) / 3.6


def make_controller(name: str, scenario, seed: int = 0) -> Controller | None:
    """The controller called ``name`` for a trial of ``scenario`` (None for ``autopilot``: the ego
    keeps its driver model). ``seed`` seeds anything random in the planner (MTP's latent samples)."""
    if name == "autopilot":
        return None
    tracker: Tracker = PurePursuitTracker() if scenario.ego.control_mode.value == "kinematic" else SpeedTracker()
    if name == "mpc":
        return Controller(name, ReactiveMPC(), tracker)
    if name == "mtpnav":
        from mtp_sumo.plan.mtpnav import MTPnav

        cfg = scenario.ego.mtpnav
        n_agents = len(scenario.agents) + 1
        predictor = load_predictor(str(cfg.checkpoint) if cfg.checkpoint else None, n_agents, cfg.samples)
        if predictor.n_agents != n_agents:
            from mtp_sumo.model.checkpoint import CheckpointError

            raise CheckpointError(f"the MTP model predicts {predictor.n_agents} agents, the scenario has {n_agents}")
        predictor.generator.manual_seed(int(seed))
        predictor.latent_temperature = cfg.latent_temperature  # the predictor is shared; set per trial
        weights = CostWeights(smooth=cfg.w_sm, reference=cfg.w_ref, collision=cfg.w_col, probability=cfg.w_p)
        return Controller(name, MTPnav(predictor, weights, collision_against=cfg.collision_against,
                                         brake_decels=cfg.brake_decels, accelerate=cfg.accelerate,
                                         constant_velocity_weight=cfg.constant_velocity_weight,
                                         non_yielding_accel_mps2=cfg.non_yielding_accel_mps2,
                                         non_yielding_max_speed_mps=fastest_target_speed_mps(scenario)), tracker)
    raise ValueError(f"unknown controller {name!r} (known: {', '.join(CONTROLLERS)})")


__all__ = ["CONTROLLERS", "Controller", "EgoCommand", "Observation", "PlannedTrajectory", "Planner", "Tracker",
           "fastest_target_speed_mps", "load_predictor", "make_controller"]
