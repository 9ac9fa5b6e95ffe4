"""Typed, validated scenario configuration.

A scenario YAML is parsed into frozen pydantic models; every problem becomes one
:class:`ConfigError` whose message names the field (``agents.1.profile``) and the
problem. Units are in the field names: ``_s`` seconds, ``_m`` metres, ``_mps``
m/s, ``_mps2`` m/s^2, ``_kmh`` km/h.

A "range" field takes either one number or ``[low, high]``; per vehicle a value
is drawn uniformly from it with the trial's seed.
"""

from __future__ import annotations

import re
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Optional, TypeVar, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, Strict, ValidationError, field_validator, model_validator

from mtp_sumo.errors import ConfigError, UserError  # noqa: F401  (ConfigError: its home for callers)
from mtp_sumo.network.geometry import ARM_NAMES
from mtp_sumo.sumo_tools import SUMO_HOME_PREFIX, resolve_in_sumo_home


#: numbers that refuse YAML booleans and strings ("trials: true" is an error, not 1)
Float = Annotated[float, Strict()]
Int = Annotated[int, Strict()]


class _Frozen(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


def _as_range(value: Any) -> tuple[float, float]:
    if isinstance(value, bool):
        raise ValueError("expected a number or [low, high]")
    if isinstance(value, (int, float)):
        return (float(value), float(value))
    if isinstance(value, (list, tuple)) and len(value) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        lo, hi = float(value[0]), float(value[1])
        if lo > hi:
            raise ValueError(f"low {lo:g} is above high {hi:g}")
        return (lo, hi)
    raise ValueError("expected a number or [low, high]")


def range_field(ge: float | None = None, le: float | None = None):
    """A validator turning a number or [lo, hi] into (lo, hi) with bounds ge <= lo, hi <= le."""

    def check(value: Any) -> tuple[float, float]:
        lo, hi = _as_range(value)
        if ge is not None and lo < ge:
            raise ValueError(f"{lo:g} is below the minimum {ge:g}")
        if le is not None and hi > le:
            raise ValueError(f"{hi:g} is above the maximum {le:g}")
        return (lo, hi)

    return check


def _optional(check):
    def inner(value: Any):
        return None if value is None else check(value)

    return inner


_IMPORT_STRING = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")


def _check_controller(value: Any) -> Any:
    """A built-in controller name, or a ``module:Class`` import string of a user's Planner."""
    if isinstance(value, Controller):
        return value.value
    if not isinstance(value, str):
        raise ValueError("expected a controller name or a module:Class import string")
    if value in {c.value for c in Controller} or _IMPORT_STRING.match(value):
        return value
    raise ValueError(f"unknown controller {value!r} (expected one of {', '.join(c.value for c in Controller)}, "
                     "or module:Class naming a mtp_sumo.plan.Planner subclass)")


class Controller(str, Enum):
    autopilot = "autopilot"  #: the ego keeps its SUMO driver model (the paper's homogeneous baseline)
    mpc = "mpc"  #: reactive MPC over the ego's speed profile, others at constant velocity
    mtpnav = "mtpnav"  #: the paper's planner over MTP's predicted modes, with four additions (MTPnavConfig)
    #: MTPnav with the four additions off and the model's own latent spread (:meth:`MTPnavConfig.paper`)
    mtpnav_paper = "mtpnav-paper"


class ControlMode(str, Enum):
    route = "route"  #: speed along the route (setSpeed, speedMode 32)
    kinematic = "kinematic"  #: kinematic bicycle placed with moveToXY


class PredictorBackend(str, Enum):
    fast = "fast"  #: MTP and MTP-fc compiled (numba), if it builds and agrees with torch; else eager PyTorch
    torch = "torch"  #: eager PyTorch always; the compiled path is not built


class DriverRegime(str, Enum):
    coordinated = "coordinated"  #: central priority on conflict-zone time windows (datasets)
    decentralized = "decentralized"  #: each driver yields by its own gap acceptance (evaluation)


class CarFollowingModel(str, Enum):
    """SUMO's car-following models a profile can choose (vType ``carFollowModel``)."""

    EIDM = "EIDM"  #: Extended IDM (Salles et al. 2020): reaction time, drifting errors, drive-off curve, jerk limit
    IDM = "IDM"  #: Intelligent Driver Model (Treiber et al. 2000)
    Krauss = "Krauss"  #: SUMO's default; ``imperfection`` (sigma) is a random slow-down every step


#: extra vType attributes a profile may fix per car-following model (``car_following_params``); they
#: are SUMO's own names (sumo.dlr.de/docs/Definition_of_Vehicles,_Vehicle_Types,_and_Routes.html)
CAR_FOLLOWING_PARAMS: dict[str, frozenset[str]] = {
    "EIDM": frozenset({"treaction", "sigmaerror", "sigmagap", "sigmaleader", "tPersDrive", "tPersEstimate",
                       "jerkmax", "epsilonacc", "taccmax", "Mflatness", "Mbegin", "c_coolness", "delta",
                       "stepping"}),
    "IDM": frozenset({"delta", "stepping"}),
    "Krauss": frozenset(),
}


class DriverProfile(_Frozen):
    """A distribution of driver parameters; each vehicle draws its own values once, when it is created.

    Two layers drive a car. SUMO's car-following model (``car_following_model`` with its vType
    parameters) drives it whenever it has nothing to yield to: launches, braking toward a stop,
    following, start-up delay. The yielding layer (:mod:`mtp_sumo.sim.drivers`) decides who goes first
    at the junction, with the per-driver memory below, and constrains a car only when it must yield:
    a SUMO stop before the line, and a speed cap while it creeps. Where each default range comes from
    is in ``docs/drivers.md``.
    """

    target_speed_kmh: tuple[float, float]
    accel_mps2: tuple[float, float] = (2.0, 3.0)
    decel_mps2: tuple[float, float] = (4.0, 5.0)
    #: SUMO's car-following model and the vType attributes it takes (fixed per profile)
    car_following_model: CarFollowingModel = CarFollowingModel.EIDM
    car_following_params: dict[str, float] = Field(default_factory=dict)
    headway_s: tuple[float, float] = (1.0, 1.5)  #: SUMO ``tau``: the desired time headway
    min_gap_m: tuple[float, float] = (1.5, 2.5)  #: SUMO ``minGap``: the standstill gap to a leader
    imperfection: tuple[float, float] = (0.0, 0.0)  #: SUMO ``sigma`` (Krauss: random slow-down, no memory)
    #: SUMO ``startupDelay``: extra seconds before a stopped car moves off (fixed per profile)
    startup_delay_s: Float = Field(0.5, ge=0.0, le=5.0)
    #: margin (s) by which a driver wants to clear a conflict zone before another car can reach it;
    #: drawn once per driver, it shrinks by ``gap_shrink_per_s`` per second waited, down to ``gap_min_s``
    gap_acceptance_s: tuple[float, float] = (1.5, 2.5)
    gap_shrink_per_s: tuple[float, float] = (0.05, 0.15)
    gap_min_s: tuple[float, float] = (0.3, 0.6)
    #: the driver acts on what it saw this long ago (a delay line over the observed cars)
    reaction_time_s: tuple[float, float] = (0.5, 1.0)
    #: relative error of its estimate of when another car arrives: a slowly drifting (Ornstein-Uhlenbeck)
    #: error with this standard deviation and correlation time
    perception_error: tuple[float, float] = (0.05, 0.15)
    perception_correlation_s: Float = Field(10.0, gt=0.0, le=600.0)
    #: probability that a driver who has begun to yield comes to a full stop before going (others roll
    #: through once the gap opens); drawn once per driver
    full_stop_prob: Float = Field(0.68, ge=0.0, le=1.0)
    #: a waiting driver first stops this far before its stop position, then, after ``creep_after_s`` of
    #: waiting, creeps up to it at no more than ``creep_speed_mps``
    creep_distance_m: tuple[float, float] = (0.0, 2.0)
    creep_after_s: tuple[float, float] = (1.0, 3.0)
    creep_speed_mps: Float = Field(1.0, gt=0.0, le=5.0)
    #: probability that a driver ignores conflicting cars altogether (drawn once per driver: a trait)
    ignore_conflict_prob: Float = Field(0.0, ge=0.0, le=1.0)

    _speed = field_validator("target_speed_kmh", mode="before")(range_field(ge=1.0, le=150.0))
    _accel = field_validator("accel_mps2", mode="before")(range_field(ge=0.1, le=10.0))
    _decel = field_validator("decel_mps2", mode="before")(range_field(ge=0.5, le=12.0))
    _headway = field_validator("headway_s", mode="before")(range_field(ge=0.1, le=5.0))
    _min_gap = field_validator("min_gap_m", mode="before")(range_field(ge=0.0, le=10.0))
    _sigma = field_validator("imperfection", mode="before")(range_field(ge=0.0, le=1.0))
    _gap = field_validator("gap_acceptance_s", mode="before")(range_field(ge=0.0, le=20.0))
    _shrink = field_validator("gap_shrink_per_s", mode="before")(range_field(ge=0.0, le=5.0))
    _gap_min = field_validator("gap_min_s", mode="before")(range_field(ge=0.0, le=20.0))
    _react = field_validator("reaction_time_s", mode="before")(range_field(ge=0.0, le=3.0))
    _perc = field_validator("perception_error", mode="before")(range_field(ge=0.0, le=1.0))
    _creep_d = field_validator("creep_distance_m", mode="before")(range_field(ge=0.0, le=10.0))
    _creep_t = field_validator("creep_after_s", mode="before")(range_field(ge=0.0, le=60.0))

    @property
    def sumo_draws_random(self) -> bool:
        """Whether SUMO draws random numbers for this profile's cars: Krauss's slow-down (``imperfection``),
        or EIDM's own driving and estimation errors (its ``sigmaerror``, ``sigmagap``, ``sigmaleader``,
        SUMO's defaults unless set to 0 here). Then a trial depends on the seed SUMO is given."""
        if self.imperfection[1] > 0.0:
            return True
        if self.car_following_model == CarFollowingModel.EIDM:
            return any(self.car_following_params.get(k, 1.0) != 0.0 for k in _NO_SUMO_NOISE)
        return False

    @model_validator(mode="after")
    def _check_car_following(self) -> "DriverProfile":
        allowed = CAR_FOLLOWING_PARAMS[self.car_following_model.value]
        for key, value in self.car_following_params.items():
            if key not in allowed:
                known = ", ".join(sorted(allowed)) or "none"
                raise ValueError(f"car_following_params.{key}: not a parameter of SUMO's "
                                 f"{self.car_following_model.value} model (known: {known})")
            if isinstance(value, bool) or not isinstance(value, (int, float)) or value < 0:
                raise ValueError(f"car_following_params.{key}: must be a number >= 0")
        return self


#: The paper's three CARLA behaviours as distributions. Target speeds follow the paper (cautious
#: U[10,25], normal U[20,40], aggressive U[30,45] km/h); the sources of the other ranges are in
#: docs/drivers.md. EIDM's own reaction time ``treaction`` and drive-off time ``taccmax`` vary by
#: profile inside the bounds calibrated on drone data (0.2-0.9 s and 0.5-5 s).
#: EIDM's own driving and estimation errors draw from SUMO's random-number generators, whose state
#: depends on what the SUMO instance ran before (its vehicle count picks the generator), so an episode
#: would depend on its worker; the drivers' drifting perception error is drawn in Python from the
#: episode's seed instead (:class:`mtp_sumo.sim.drivers.DecentralizedDrivers`), and SUMO's are off
_NO_SUMO_NOISE = {"sigmaerror": 0.0, "sigmagap": 0.0, "sigmaleader": 0.0}

DEFAULT_PROFILES: dict[str, DriverProfile] = {
    "cautious": DriverProfile(
        target_speed_kmh=(10.0, 25.0), accel_mps2=(1.0, 2.0), decel_mps2=(3.5, 4.5),
        car_following_params={"treaction": 0.8, "taccmax": 1.6, **_NO_SUMO_NOISE}, headway_s=(1.4, 2.0), min_gap_m=(2.0, 3.0),
        startup_delay_s=1.0, gap_acceptance_s=(2.5, 3.5), gap_shrink_per_s=(0.05, 0.1), gap_min_s=(1.5, 2.0),
        reaction_time_s=(0.9, 1.4), perception_error=(0.05, 0.1), full_stop_prob=0.9,
        creep_distance_m=(1.0, 2.5), creep_after_s=(2.0, 4.0), ignore_conflict_prob=0.0),
    "normal": DriverProfile(
        target_speed_kmh=(20.0, 40.0), accel_mps2=(2.0, 3.0), decel_mps2=(4.0, 5.0),
        car_following_params={"treaction": 0.5, "taccmax": 1.2, **_NO_SUMO_NOISE}, headway_s=(1.0, 1.5), min_gap_m=(1.5, 2.5),
        startup_delay_s=0.6, gap_acceptance_s=(1.0, 2.0), gap_shrink_per_s=(0.05, 0.15), gap_min_s=(0.4, 0.8),
        reaction_time_s=(0.7, 1.2), perception_error=(0.05, 0.15), full_stop_prob=0.68,
        creep_distance_m=(0.5, 2.0), creep_after_s=(1.0, 3.0), ignore_conflict_prob=0.6),
    "aggressive": DriverProfile(
        target_speed_kmh=(30.0, 45.0), accel_mps2=(3.0, 4.0), decel_mps2=(4.5, 6.0),
        car_following_params={"treaction": 0.3, "taccmax": 0.8, **_NO_SUMO_NOISE}, headway_s=(0.6, 1.0), min_gap_m=(1.0, 2.0),
        startup_delay_s=0.3, gap_acceptance_s=(0.3, 0.8), gap_shrink_per_s=(0.1, 0.2), gap_min_s=(0.1, 0.3),
        reaction_time_s=(0.5, 0.9), perception_error=(0.1, 0.2), full_stop_prob=0.17,
        creep_distance_m=(0.0, 1.0), creep_after_s=(0.5, 1.5), ignore_conflict_prob=0.9),
}

_PROFILE_NAME = re.compile(r"^[A-Za-z0-9_-]{1,40}$")


def _check_arm(value: str) -> str:
    if value not in ARM_NAMES:
        raise ValueError(f"unknown arm {value!r} (expected one of {', '.join(ARM_NAMES)})")
    return value


class NetworkConfig(_Frozen):
    #: None: the bundled networks/cross.net.xml; relative to the scenario file, or ``$SUMO_HOME/...`` for a
    #: net that ships with SUMO (looked up in eclipse-sumo's folder, then in the SUMO_HOME variable's)
    net_file: Path | None = None
    junction: str = "C"


class ScenarioNetwork(NetworkConfig):
    """A scenario's network: :class:`NetworkConfig` and, for the bundled cross only, its arm length."""

    #: the bundled cross rebuilt with arms of this length (m from the centre to each arm's end;
    #: :func:`mtp_sumo.network.long_arm_net`), so that traffic can enter far enough upstream to queue.
    #: None: the cross as shipped (100 m arms). Only without ``net_file``: a real net has its own lengths
    arm_length_m: Optional[Float] = Field(None, ge=50.0, le=5000.0)

    @model_validator(mode="after")
    def _bundled_only(self) -> "ScenarioNetwork":
        if self.arm_length_m is not None and self.net_file is not None:
            raise ValueError("arm_length_m: only the bundled cross (net_file null) can be rebuilt with other "
                             "arm lengths; a net file has its own")
        return self


class SimulationConfig(_Frozen):
    step_s: Float = Field(0.1, gt=0.0, le=1.0)
    #: a trial's limit (s), counted from the ego's departure (a traffic section's warm-up comes before it)
    time_limit_s: Float = Field(30.0, gt=0.0, le=3600.0)
    seed: Int = Field(0, ge=0, lt=2**31)


class DriversConfig(_Frozen):
    regime: DriverRegime = DriverRegime.decentralized


#: the fields of :class:`MTPnavConfig` that the paper's planner sets: its four additions off (J_col against every
#: mode, braking candidates, retiming toward the target speed, the non-yielding hypothesis) and latent samples at
#: the model's own spread
PAPER_MTPNAV = {"collision_against": "mode", "brake_decels": (), "accelerate": False, "constant_velocity_weight": 0.0,
                "latent_temperature": 1.0}


class MTPnavConfig(_Frozen):
    """MTPnav's cost weights (the paper's 50, 100, 10000, 1) and its predictor."""

    w_sm: Float = Field(50.0, ge=0.0)
    w_ref: Float = Field(100.0, ge=0.0)
    w_col: Float = Field(10000.0, ge=0.0)
    w_p: Float = Field(1.0, ge=0.0)
    samples: Int = Field(100, ge=1, le=10000)  #: latent samples per prediction
    #: "mode": J_col of mode i against the others in mode i (the paper); "all" (default): against every
    #: mode's others, weighted by their probabilities
    collision_against: str = Field("all", pattern="^(mode|all)$")
    #: braking candidates beside the modes' ego trajectories, as multiples of the ego's deceleration;
    #: [] with collision_against "mode" is the paper's planner
    brake_decels: tuple[Float, ...] = Field((1.0, 1.5), max_length=8)
    #: follow the chosen mode's ego trajectory retimed toward the ego's target speed where that adds no
    #: predicted collision (false, [] brake_decels and collision_against "mode": the paper's planner)
    accelerate: bool = True
    #: weight in J_col of the others continuing at constant velocity (drivers who ignore the ego)
    constant_velocity_weight: Float = Field(0.3, ge=0.0, le=1.0)
    #: those drivers speed up at this rate (m/s^2) toward 12 m/s (0: they keep their speed)
    non_yielding_accel_mps2: Float = Field(2.0, ge=0.0, le=10.0)
    #: "on": that hypothesis reads a driver's cues of giving way: one who is braking (speed falling faster
    #: than 0.5 m/s^2) keeps its speed instead of speeding up, one who stands sets off only after 1 s;
    #: "off": every driver speeds up at once; "auto" (default): "on" in a scenario with ``traffic``, else
    #: "off" (the staged scenarios as they always ran)
    yield_cues: str = Field("auto", pattern="^(auto|on|off)$")
    #: the latent samples' standard deviation times this (1: the model's own distribution, as in the
    #: paper's protocol; 2.5, the default, finds the rarer modes that a confident model under-samples)
    latent_temperature: Float = Field(2.5, gt=0.0, le=10.0)
    #: which cars MTP predicts: "all", the ego and every staged agent, one model for that count (the
    #: paper's scenes); "chosen", each step the ego and at most three cars that matter to it
    #: (:func:`mtp_sumo.plan.scene.choose_agents`), on the bundled model for that count, every other car at
    #: constant speed; "auto" (default): "chosen" in a scenario with ``traffic``, else "all"
    agents: str = Field("auto", pattern="^(auto|all|chosen)$")
    checkpoint: Optional[Path] = None  #: None: the bundled MTP model for the scenario's agent count
    #: ``module:Class`` of a user's predictor (the protocol of :class:`mtp_sumo.plan.PredictorProtocol`),
    #: constructed as ``Class(n_agents=n)``, nothing else (``samples`` and ``checkpoint`` are the MTP
    #: model's); the results then call the controller ``mtpnav[Class]``. None: the MTP model (``checkpoint``)
    predictor: Optional[str] = Field(None, pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_][\w.]*$")
    #: what runs the MTP model: "fast" (default): MTP and MTP-fc through their compiled path, which checks
    #: itself against the torch modules when built and falls back to torch (one warning) if it differs;
    #: "torch": eager PyTorch, the compiled path never built (the same decisions, within float32 rounding;
    #: slower planning)
    backend: PredictorBackend = PredictorBackend.fast

    def paper(self) -> "MTPnavConfig":
        """The paper's planner: these weights, samples, agents and predictor, with J_col against each mode's
        own others, no braking candidates, no retiming, no non-yielding hypothesis and the model's own latent
        spread (what the ``mtpnav-paper`` controller runs)."""
        return self.model_copy(update=PAPER_MTPNAV)


class EgoConfig(_Frozen):
    arm: str = "south"
    destination: str = "north"
    start_distance_m: tuple[float, float] = (50.0, 50.0)
    profile: Union[str, tuple[str, ...]] = "normal"
    #: autopilot | mpc | mtpnav, or module:Class of a user's mtp_sumo.plan.Planner subclass
    controller: str = Controller.mpc.value
    #: keyword options a user's planner is constructed with (built-in controllers take none)
    planner_options: dict[str, Any] = Field(default_factory=dict)
    control_mode: ControlMode = ControlMode.route
    takeover_radius_m: Float = Field(25.0, gt=0.0, le=200.0)
    #: the arrival line, this far past the centre on the exit arm: a trial of ``run`` and an episode of the
    #: Gymnasium environment end there (the ego's driver drives it there from hand-back)
    arrival_distance_m: Float = Field(40.0, gt=0.0, le=500.0)
    mtpnav: MTPnavConfig = MTPnavConfig()

    _arm = field_validator("arm", "destination")(_check_arm)
    _start = field_validator("start_distance_m", mode="before")(range_field(ge=1.0, le=1000.0))
    _controller = field_validator("controller", mode="before")(_check_controller)

    @model_validator(mode="after")
    def _distinct(self) -> "EgoConfig":
        if self.arm == self.destination:
            raise ValueError("destination: equals the origin arm")
        if self.arrival_distance_m < self.takeover_radius_m:
            raise ValueError("arrival_distance_m: must be at least takeover_radius_m")
        return self


class AgentConfig(_Frozen):
    """A background vehicle. Its start is either a distance from the centre, or an arrival offset:
    placed so that, driving freely at its drawn target speed, it reaches the centre
    ``arrival_offset_s`` after the ego would (negative: before). Offsets near zero force an
    interaction at the conflict point whatever speeds are drawn."""

    arm: str
    destination: str
    profile: Union[str, tuple[str, ...]] = "normal"  #: one name, or a list drawn from uniformly per trial
    start_distance_m: Optional[tuple[float, float]] = None  #: default 50 m when no arrival offset is given
    arrival_offset_s: Optional[tuple[float, float]] = None
    depart_time_s: tuple[float, float] = (0.0, 0.0)

    _arm = field_validator("arm", "destination")(_check_arm)
    _start = field_validator("start_distance_m", mode="before")(_optional(range_field(ge=1.0, le=1000.0)))
    _offset = field_validator("arrival_offset_s", mode="before")(_optional(range_field(ge=-60.0, le=60.0)))
    _depart = field_validator("depart_time_s", mode="before")(range_field(ge=0.0, le=3600.0))

    @model_validator(mode="after")
    def _distinct(self) -> "AgentConfig":
        if self.arm == self.destination:
            raise ValueError("destination: equals the origin arm")
        if self.start_distance_m is not None and self.arrival_offset_s is not None:
            raise ValueError("arrival_offset_s: give either start_distance_m or arrival_offset_s, not both")
        return self


class Arrivals(str, Enum):
    """How a flow's departure times are drawn (with the trial's seed, never by SUMO's own flow RNG)."""

    poisson = "poisson"  #: exponential gaps at the flow's mean rate (SUMO's ``period="exp(rate)"``)
    uniform = "uniform"  #: evenly spaced at 3600 / veh_per_hour s, the first at a random phase in one period


#: a driver-profile mix: one name, a list drawn from uniformly, or ``{name: weight}`` (weights >= 0, not all 0)
ProfileMix = Union[str, tuple[str, ...], dict[str, Float]]


def _check_mix(value: Any) -> Any:
    if isinstance(value, (list, tuple)) and not value:
        raise ValueError("needs at least one profile")
    if isinstance(value, dict):
        if not value:
            raise ValueError("needs at least one profile")
        for name, weight in value.items():
            if isinstance(weight, bool) or not isinstance(weight, (int, float)) or weight < 0:
                raise ValueError(f"the weight of {name!r} must be a number >= 0")
        if sum(value.values()) <= 0:
            raise ValueError("the weights must not all be 0")
    return value


def mix_names(mix: ProfileMix) -> tuple[str, ...]:
    """The profile names a mix draws from."""
    return (mix,) if isinstance(mix, str) else tuple(mix)


#: The share of flow drivers who do not yield (``TrafficConfig.violator_share``): an assumption, not a
#: measured share (no observational count of drivers who take the way from a car that has it at
#: uncontrolled junctions was found). What bounds it: at stop signs 32% of drivers did not stop even with
#: conflicting traffic (2,000 approaches), but not stopping is mostly rolling into a gap that is there, not
#: taking the way, and with oncoming traffic present one observational study saw 100% legal stops
#: (Evaluating the Effects of Traffic on Driver Stopping and Turn Signal Use at a Stop Sign); on the other
#: hand half of 487 Iowa drivers asked who has the way at an uncontrolled T junction got it wrong
#: (Montgomery 1985, Drivers' perception of right-of-way at uncontrolled T intersections). 5% is one flow
#: car in twenty; SUMO's own equivalent, ``jmIgnoreFoeProb``, defaults to 0.
DEFAULT_VIOLATOR_SHARE = 0.05
#: The share of flow drivers who signal their turns (``TrafficConfig.signal_share``): in a field count of
#: 12,000 turning vehicles 75% signalled (Ponziani 2012, SAE 2012-01-0261), and in naturalistic driving 25%
#: of left and 29% of right turns went unsignalled (Sullivan et al. 2015, Accident Analysis & Prevention 74).
DEFAULT_SIGNAL_SHARE = 0.75


class FlowConfig(_Frozen):
    """Vehicles from one arm to another at a mean rate, over the whole traffic duration."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True, populate_by_name=True)

    from_arm: str = Field(alias="from")
    to_arm: str = Field(alias="to")
    veh_per_hour: Float = Field(ge=0.0, le=10000.0)
    #: the flow's drivers (None: ``traffic.profile``)
    profile: Optional[ProfileMix] = None
    #: None: ``traffic.arrivals``
    arrivals: Optional[Arrivals] = None
    #: where its cars enter, m from the centre along the approach (None: ``traffic.entry_distance_m``)
    entry_distance_m: Optional[Float] = Field(None, gt=0.0, le=5000.0)

    _arm = field_validator("from_arm", "to_arm")(_check_arm)
    _mix = field_validator("profile", mode="before")(_check_mix)

    @model_validator(mode="after")
    def _distinct(self) -> "FlowConfig":
        if self.from_arm == self.to_arm:
            raise ValueError("to: equals the origin arm")
        return self


class TrafficConfig(_Frozen):
    """Background traffic besides the staged agents: flows per movement and/or a SUMO route file.

    Every departure time is drawn with the trial's seed (:mod:`mtp_sumo.demand`), not by SUMO's flow
    RNG, so a trial's traffic is the same whatever worker runs it. SUMO time 0 is the start of the
    traffic; the ego and the staged agents depart ``warmup_s`` later (their own ``depart_time_s`` on top),
    and departures are drawn over ``warmup_s + duration_s``. Each car enters on its movement's own lane
    (the harness forbids lane changes on the arms), ``entry_distance_m`` from the centre; an approach
    lane takes at most 3600 / :data:`mtp_sumo.demand.MIN_INSERTION_HEADWAY_S` veh/h.
    """

    flows: tuple[FlowConfig, ...] = ()
    #: a SUMO route file (relative to the scenario file) whose ``<vehicle>``, ``<trip>`` and ``<flow>``
    #: elements drive the junction's movements; a ``type`` naming a driver profile picks it, others take
    #: ``profile``
    route_file: Optional[Path] = None
    arrivals: Arrivals = Arrivals.poisson
    profile: ProfileMix = "normal"  #: the drivers of flows and route-file cars that name none
    #: the probability that a flow car's driver does not yield, drawn per car (see DEFAULT_VIOLATOR_SHARE)
    violator_share: Float = Field(DEFAULT_VIOLATOR_SHARE, ge=0.0, le=1.0)
    #: the probability that a flow car's driver shows where it goes, drawn per car (see DEFAULT_SIGNAL_SHARE)
    signal_share: Float = Field(DEFAULT_SIGNAL_SHARE, ge=0.0, le=1.0)
    entry_distance_m: Float = Field(200.0, gt=0.0, le=5000.0)
    warmup_s: Float = Field(0.0, ge=0.0, le=3600.0)
    #: None: the scenario's ``simulation.time_limit_s``
    duration_s: Optional[Float] = Field(None, gt=0.0, le=86400.0)

    _mix = field_validator("profile", mode="before")(_check_mix)


class Scenario(_Frozen):
    name: str = "scenario"
    network: ScenarioNetwork = ScenarioNetwork()
    simulation: SimulationConfig = SimulationConfig()
    drivers: DriversConfig = DriversConfig()
    trials: Int = Field(20, ge=1, le=100000)
    ego: EgoConfig = EgoConfig()
    agents: tuple[AgentConfig, ...] = ()
    profiles: dict[str, DriverProfile] = Field(default_factory=dict)  #: merged over DEFAULT_PROFILES
    traffic: Optional[TrafficConfig] = None  #: background flows (None: the staged agents only)

    @model_validator(mode="after")
    def _cross_checks(self) -> "Scenario":
        if len(self.agents) + 1 > len(ARM_NAMES):
            raise ValueError(f"agents: {len(self.agents)} agents plus the ego exceed the junction's "
                             f"{len(ARM_NAMES)} arms")
        used = {self.ego.arm: "ego"}
        for i, agent in enumerate(self.agents):
            if agent.arm in used:
                raise ValueError(f"agents.{i}.arm: arm {agent.arm!r} is already used by {used[agent.arm]}")
            used[agent.arm] = f"agents.{i}"
        for name in self.profiles:
            if not _PROFILE_NAME.match(name):
                raise ValueError(f"profiles: the profile name {name!r} may hold letters, digits, _ and - only")
        known = {**DEFAULT_PROFILES, **self.profiles}
        for where, profile in [("ego", self.ego.profile)] + [(f"agents.{i}", a.profile)
                                                             for i, a in enumerate(self.agents)]:
            for name in (profile,) if isinstance(profile, str) else profile:
                if name not in known:
                    raise ValueError(f"{where}.profile: unknown driver profile {name!r} "
                                     f"(known: {', '.join(sorted(known))})")
        if self.traffic is not None:
            mixes = [("traffic.profile", self.traffic.profile)] + [
                (f"traffic.flows.{i}.profile", f.profile) for i, f in enumerate(self.traffic.flows)
                if f.profile is not None]
            for where, mix in mixes:
                for name in mix_names(mix):
                    if name not in known:
                        raise ValueError(f"{where}: unknown driver profile {name!r} (known: {', '.join(sorted(known))})")
        return self

    @property
    def traffic_duration_s(self) -> float:
        """How long departures are drawn for (s): the warm-up plus the traffic's duration (by default the
        time limit); 0 without traffic."""
        if self.traffic is None:
            return 0.0
        t = self.traffic
        return t.warmup_s + (self.simulation.time_limit_s if t.duration_s is None else t.duration_s)

    def profile(self, name: str) -> DriverProfile:
        return {**DEFAULT_PROFILES, **self.profiles}[name]

    def all_profiles(self) -> dict[str, DriverProfile]:
        """The built-in profiles with the scenario's own merged over them."""
        return {**DEFAULT_PROFILES, **self.profiles}


def _format_validation_error(err: ValidationError) -> ConfigError:
    first = err.errors()[0]
    loc = ".".join(str(p) for p in first["loc"])
    msg = first["msg"]
    if first["type"] == "extra_forbidden":
        msg = "unknown key"
    elif first["type"] == "missing":
        msg = "required key is missing"
    msg = msg.removeprefix("Value error, ")
    # Cross-field checks report "field: problem" inside the message; lift the field out.
    if ": " in msg and msg.split(": ", 1)[0].replace(".", "").replace("_", "").isalnum():
        inner, msg = msg.split(": ", 1)
        loc = f"{loc}.{inner}" if loc else inner
    return ConfigError(loc, msg)


M = TypeVar("M", bound=BaseModel)


def read_yaml_mapping(path: Path | str, what: str) -> tuple[Any, Path]:
    """The parsed content of a YAML file (``what`` names it in errors: "scenario file", "dataset config")
    and the file's folder, against which its relative paths resolve. ``path`` may also be the name of a
    shipped config (``three_agent_hard``, ``datasets/three_agent``; :func:`mtp_sumo.resources.shipped_configs`).
    One ConfigError line if the file is missing, not UTF-8 text or not YAML."""
    from mtp_sumo.resources import MissingDataError, resolve_config

    try:
        path = resolve_config(path, what)
    except MissingDataError as exc:
        raise ConfigError("", str(exc)) from None
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        line = path.read_bytes()[:exc.start].count(b"\n") + 1
        raise ConfigError("", f"{path} is not UTF-8 text (byte 0x{exc.object[exc.start]:02x} on line {line}); "
                              "save it as UTF-8") from None
    except OSError as exc:
        raise ConfigError("", f"cannot read {what} {path}: {exc.strerror}") from None
    try:
        return yaml.safe_load(text), path.parent
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark else ""
        raise ConfigError("", f"{path.name} is not valid YAML{where}") from None


def validate_mapping(model: type[M], data: Any, what: str, base_dir: Path | None = None) -> M:
    """``model.model_validate(data)`` with errors as one ConfigError naming the field; a relative
    ``network.net_file`` resolves against ``base_dir``."""
    if not isinstance(data, dict):
        raise ConfigError("", f"a {what} must be a YAML mapping")
    try:
        config = model.model_validate(data)
    except ValidationError as err:
        raise _format_validation_error(err) from None
    net = config.network.net_file
    if net is not None and net.parts and net.parts[0] == SUMO_HOME_PREFIX:  # a net that ships with SUMO
        try:
            found = Path(resolve_in_sumo_home(net.parts[1:]))
        except FileNotFoundError as exc:
            raise ConfigError("network.net_file", str(exc)) from None
        config = config.model_copy(update={"network": config.network.model_copy(update={"net_file": found})})
    elif net is not None and not net.is_absolute() and base_dir is not None:
        config = config.model_copy(update={"network": config.network.model_copy(
            update={"net_file": (base_dir / net).resolve()})})
    return config


def parse_scenario(data: Any, base_dir: Path | None = None) -> Scenario:
    """Validate a scenario mapping; relative network and route-file paths resolve against ``base_dir``."""
    scenario = validate_mapping(Scenario, data, "scenario", base_dir)
    traffic = scenario.traffic
    if traffic is not None and traffic.route_file is not None and not traffic.route_file.is_absolute() \
            and base_dir is not None:
        traffic = traffic.model_copy(update={"route_file": (base_dir / traffic.route_file).resolve()})
        scenario = scenario.model_copy(update={"traffic": traffic})
    return scenario


def scenario_intersection(scenario: Scenario):
    """The :class:`~mtp_sumo.network.Intersection` a scenario runs on."""
    from mtp_sumo.network import resolve_intersection

    net = scenario.network
    return resolve_intersection(net.net_file, net.junction, net.arm_length_m)


def load_scenario(path: Path | str) -> Scenario:
    """Read and validate a scenario YAML file, including that its network and junction exist."""
    data, base_dir = read_yaml_mapping(path, "scenario file")
    scenario = parse_scenario(data, base_dir=base_dir)
    check_network(scenario)
    return scenario


def check_network(scenario: Scenario) -> None:
    """Raise ConfigError if the scenario's network file or junction does not exist or lacks a movement."""
    from mtp_sumo.network.geometry import GeometryError, MissingArmError, arm_index

    net = scenario.network.net_file
    if net is not None and not Path(net).is_file():
        raise ConfigError("network.net_file", f"file not found: {net}")
    try:
        intersection = scenario_intersection(scenario)
    except GeometryError as exc:
        field = "network.junction" if "junction" in str(exc) else "network.net_file"
        raise ConfigError(field, str(exc)) from None
    except ValueError as exc:  # NetworkError
        raise ConfigError("network.net_file", str(exc)) from None
    vehicles = [("ego", scenario.ego.arm, scenario.ego.destination, scenario.ego.start_distance_m)] + [
        (f"agents.{i}", a.arm, a.destination, a.start_distance_m) for i, a in enumerate(scenario.agents)]
    for where, arm, dest, start in vehicles:
        try:
            movement = intersection.movement(arm, dest)
            if start is not None:
                movement.s_at_distance_before_centre(start[1])
        except MissingArmError as exc:  # a T junction lacks the arm named
            field = f"{where}.arm" if exc.slot == arm_index(arm) else f"{where}.destination"
            raise ConfigError(field, str(exc)) from None
        except GeometryError as exc:
            field = f"{where}.destination" if "no movement" in str(exc) else f"{where}.start_distance_m"
            raise ConfigError(field, str(exc)) from None
    try:
        ego_move = intersection.movement(scenario.ego.arm, scenario.ego.destination)
        ego_move.s_at_distance_after_centre(scenario.ego.arrival_distance_m)
    except GeometryError as exc:
        raise ConfigError("ego.arrival_distance_m", str(exc)) from None
    if scenario.traffic is not None:
        from mtp_sumo.demand import check_traffic

        check_traffic(scenario, intersection)
