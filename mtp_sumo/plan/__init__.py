"""Planners, trackers and the controller registry the closed loop draws from.

Built in: ``autopilot`` (no take-over), ``mpc``, ``mtpnav`` and ``mtpnav-paper`` (MTPnav as the paper has
it, without this project's four additions: :meth:`mtp_sumo.config.MTPnavConfig.paper`). Any other controller is a
``module:Class`` import string naming a user's :class:`Planner` subclass (resolved with
``pkgutil.resolve_name``, constructed with the scenario's ``ego.planner_options`` as keyword
arguments, paired with the scenario's tracker). MTPnav runs on the MTP model, or on a user's
predictor (``ego.mtpnav.predictor: module:Class``) that follows :class:`PredictorProtocol`.
"""

from __future__ import annotations

import pkgutil
from functools import lru_cache
from pathlib import Path


from mtp_sumo.errors import ConfigError, UserError

from mtp_sumo.plan.base import (Controller, EgoCommand, Observation, PlannedTrajectory, Planner,
                                PredictorProtocol, Tracker)
from mtp_sumo.plan.costs import CostWeights
from mtp_sumo.plan.mpc import ReactiveMPC
from mtp_sumo.plan.tracker import PurePursuitTracker, SpeedTracker

#: controllers that take over the ego; "autopilot" is absent on purpose: it never takes over
CONTROLLERS = ("autopilot", "mpc", "mtpnav", "mtpnav-paper")
#: the controllers that run MTPnav (on the scenario's ``ego.mtpnav``; ``mtpnav-paper`` on its :meth:`paper` copy)
MTPNAV_CONTROLLERS = ("mtpnav", "mtpnav-paper")


class PluginError(UserError, ValueError):
    """A ``module:Class`` plug-in that cannot be imported, is of the wrong kind, or rejects its options."""


def resolve_plugin(spec: str, base: type | None, what: str):
    """The object a ``module:Class`` string names; PluginError (one line) if it cannot be had."""
    try:
        obj = pkgutil.resolve_name(spec)
    except (ImportError, AttributeError, ValueError) as exc:
        raise PluginError(f"{what} {spec!r} cannot be imported: {type(exc).__name__}: {exc}") from None
    if base is not None and not (isinstance(obj, type) and issubclass(obj, base)):
        raise PluginError(f"{what} {spec!r} is not a subclass of {base.__module__}.{base.__qualname__}")
    return obj


def _construct(cls, what: str, spec: str, **kwargs):
    try:
        return cls(**kwargs)
    except TypeError as exc:
        raise PluginError(f"{what} {spec!r} cannot be constructed with {kwargs or 'no arguments'}: {exc}") from None


def _class_name(spec: str) -> str:
    """``package.module:Outer.Class`` -> ``Class``."""
    return spec.rsplit(":", 1)[-1].rsplit(".", 1)[-1]


def controller_names(name: str, scenario=None) -> str:
    """The label a controller's results carry (results.csv's ``controller`` column, the trajectories'
    ``controlled_by``, the summary line, a benchmark's summary, table and folder names).

    A built-in controller is its name; a user's planner the class name of its import string
    (``examples.custom_planner:GapPlanner`` -> ``GapPlanner``); MTPnav on a user's predictor (the
    ``scenario``'s ``ego.mtpnav.predictor``) ``mtpnav[`` the predictor's class name ``]``
    (``examples.custom_predictor:KeepOrStop`` -> ``mtpnav[KeepOrStop]``), so that it is never taken for
    MTPnav on the MTP model. Without ``scenario`` no predictor is known: pass it wherever there is one.
    """
    if ":" in name:
        return _class_name(name)
    if name in MTPNAV_CONTROLLERS and scenario is not None and scenario.ego.mtpnav.predictor is not None:
        return f"{name}[{_class_name(scenario.ego.mtpnav.predictor)}]"
    return name


def one_thread() -> None:
    """Run this process's numerical libraries on one thread each: torch, and every BLAS and OpenMP
    pool loaded so far (numpy's and scipy's OpenBLAS; the compiled predictor's layers went through
    scipy's until they got kernels of their own). Call it after the libraries are loaded (after :meth:`Predictor.warm_up`), since a pool
    that loads later keeps its default.

    OpenBLAS otherwise starts a thread per core: with two planner processes on two cores, their
    gemms fight over the cores (measured: three-agent prediction p50 18 ms in each of two concurrent
    processes, 7.3 ms with one thread each)."""
    import torch
    from threadpoolctl import threadpool_limits

    torch.set_num_threads(1)
    threadpool_limits(1)  # kept for the rest of the process


@lru_cache(maxsize=4)
def load_predictor(checkpoint: str | None, n_agents: int, samples: int, backend: str = "fast"):
    """The MTP predictor for ``n_agents`` (bundled when ``checkpoint`` is None), loaded once per process.

    ``backend`` (``ego.mtpnav.backend``): ``"fast"`` runs MTP and MTP-fc through their compiled path (which
    falls back to torch by itself if it differs from the torch modules), ``"torch"`` eager PyTorch.

    The planner runs on one CPU thread (:func:`one_thread`): trials run in parallel as processes (one
    SUMO each), and one thread per core in each makes them fight over the cores (measured: planning
    p50 60-90 ms instead of 16 ms beside one other busy process on 2 cores)."""
    from mtp_sumo.model.checkpoint import load_checkpoint
    from mtp_sumo.predict import Predictor

    if backend not in ("fast", "torch"):
        raise ValueError(f"unknown predictor backend {backend!r} (known: fast, torch)")
    fast = backend == "fast"
    if checkpoint is None:
        predictor = Predictor.bundled(n_agents, samples=samples, fast=fast).warm_up()
    else:
        ckpt = load_checkpoint(Path(checkpoint), n_agents=n_agents, kind=("mtp", "mtp-fc", "gru"))
        predictor = Predictor(ckpt, samples=samples, fast=fast).warm_up()
    one_thread()
    return predictor


def fastest_target_speed_mps(scenario) -> float:
    """The highest target speed (m/s) any of the scenario's agents, or cars of its flows, can draw from their
    profiles (12.5 where there are none)."""
    from mtp_sumo.config import mix_names

    names = [n for a in scenario.agents for n in ((a.profile,) if isinstance(a.profile, str) else a.profile)]
    if scenario.traffic is not None:
        names += [n for mix in [scenario.traffic.profile] + [f.profile for f in scenario.traffic.flows if f.profile]
                  for n in mix_names(mix)]
    if not names:
        return 12.5
    return max(scenario.profile(n).target_speed_kmh[1] for n in names) / 3.6


#: the most cars MTPnav chooses to predict in traffic: the largest bundled MTP model's (four agents) less the ego
MAX_CHOSEN = 3


def mtpnav_chooses(scenario) -> bool:
    """Whether MTPnav chooses, each step, which cars of ``scenario`` it predicts (``ego.mtpnav.agents``
    ``chosen``, or ``auto`` with traffic) rather than predicting the ego and every staged agent."""
    agents = scenario.ego.mtpnav.agents
    return agents == "chosen" or (agents == "auto" and scenario.traffic is not None)


def make_controller(name: str, scenario, seed: int = 0) -> Controller | None:
    """The controller called ``name`` for a trial of ``scenario`` (None for ``autopilot``: the ego
    keeps its driver model). ``seed`` seeds anything random in the planner (MTP's latent samples)."""
    if name == "autopilot":
        return None
    tracker: Tracker = PurePursuitTracker() if scenario.ego.control_mode.value == "kinematic" else SpeedTracker()
    if ":" in name:  # a user's planner
        cls = resolve_plugin(name, Planner, "controller")
        planner = _construct(cls, "controller", name, **scenario.ego.planner_options)
        return Controller(controller_names(name, scenario), planner, tracker)
    if name == "mpc":
        return Controller(name, ReactiveMPC(), tracker)
    if name in MTPNAV_CONTROLLERS:
        from mtp_sumo.plan.mtpnav import MTPnav

        cfg = scenario.ego.mtpnav if name == "mtpnav" else scenario.ego.mtpnav.paper()
        chosen = mtpnav_chooses(scenario)

        def predictor_for(n_agents: int) -> PredictorProtocol:
            """The trial's predictor for ``n_agents`` (the ego included)."""
            if cfg.predictor is not None:
                cls = resolve_plugin(cfg.predictor, None, "ego.mtpnav.predictor")
                predictor = _construct(cls, "ego.mtpnav.predictor", cfg.predictor, n_agents=n_agents)
                if not isinstance(predictor, PredictorProtocol):
                    raise PluginError(f"ego.mtpnav.predictor {cfg.predictor!r} lacks n_agents or predict() "
                                      "(see mtp_sumo.plan.PredictorProtocol)")
            else:
                predictor = load_predictor(str(cfg.checkpoint) if cfg.checkpoint else None, n_agents, cfg.samples,
                                           cfg.backend.value)
            if predictor.n_agents != n_agents:
                from mtp_sumo.model.checkpoint import CheckpointError

                what = "a scene of" if chosen else "the scenario has"
                raise CheckpointError(f"the predictor predicts {predictor.n_agents} agents, {what} {n_agents}")
            if hasattr(predictor, "seeded"):  # the MTP predictor (shared): this trial's latent samples, its temperature
                predictor = predictor.seeded(seed, cfg.latent_temperature)
            return predictor

        if chosen and cfg.checkpoint is not None:
            raise ConfigError("ego.mtpnav.checkpoint", "a checkpoint predicts a fixed number of agents, and with "
                              "ego.mtpnav.agents 'chosen' (the default with traffic) MTPnav predicts 2 to "
                              f"{MAX_CHOSEN + 1} on the bundled models: leave it unset")
        if not chosen and scenario.traffic is not None:
            raise ConfigError("ego.mtpnav.agents", "'all' predicts the ego and the staged agents only, and a "
                              "scenario with traffic has more cars: use 'chosen' or 'auto'")
        weights = CostWeights(smooth=cfg.w_sm, reference=cfg.w_ref, collision=cfg.w_col, probability=cfg.w_p)
        planner = MTPnav(None if chosen else predictor_for(len(scenario.agents) + 1), weights,
                         collision_against=cfg.collision_against, brake_decels=cfg.brake_decels,
                         accelerate=cfg.accelerate, constant_velocity_weight=cfg.constant_velocity_weight,
                         non_yielding_accel_mps2=cfg.non_yielding_accel_mps2,
                         non_yielding_max_speed_mps=fastest_target_speed_mps(scenario),
                         yield_cues=(cfg.yield_cues == "on"
                                         or (cfg.yield_cues == "auto" and scenario.traffic is not None)),
                         predictor_for=predictor_for if chosen else None, max_others=MAX_CHOSEN)
        return Controller(controller_names(name, scenario), planner, tracker)
    raise ValueError(f"unknown controller {name!r} (known: {', '.join(CONTROLLERS)})")


__all__ = ["CONTROLLERS", "MTPNAV_CONTROLLERS", "Controller", "EgoCommand", "Observation", "PlannedTrajectory", "Planner", "PluginError",
           "PredictorProtocol", "Tracker", "controller_names", "resolve_plugin",
           "MAX_CHOSEN", "fastest_target_speed_mps", "load_predictor", "make_controller", "mtpnav_chooses",
           "one_thread"]
