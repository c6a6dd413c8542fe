"""SITL scenarios: a YAML file naming the world, vehicle, autopilot, sensors, cameras, start, law.

A scenario states the truth (world, vehicle, autopilot, cameras, wind, faults) and, apart from
it, what the companion is told: a ``CompanionConfig`` (``companion_config``), validated by the
companion's own model. By default the companion is told the truth — a perfectly calibrated
vehicle (``told_by_truth``): the scenario's cameras stamped at exposure, each aperture of the
``controller`` section hosted by the camera whose optical axis is nearest to it at engagement,
the vehicle's true mass and hover throttle unless the ``controller`` section says otherwise, and
the estimator's default drag. A ``companion:`` section changes any of it: a mapping of fields
laid over that default (mappings merged, a list merged item by item when it keeps its length,
anything else replaced), or the path of a whole companion config file (relative to the
scenario's file). Belief and truth may so differ in any field; that difference is what a
robustness test flies.

Every field is validated on load; a bad one gives one ``ConfigError`` naming the file and the
field's dotted path. Unknown fields are refused (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from companion.config import (
    ApertureSpec,
    AutopilotFlavour,
    CompanionConfig,
    LawGains,
    config_from_dict,
    field_path,
    load_config,
    read_yaml,
)
from companion.control.law import LawKind
from companion.errors import ConfigError
from companion.geometry import quat_to_rotation
from companion.optics.camera import Mount, mount_rotation
from sitl.faults import FAULT_KINDS, FaultSpec
from sitl.sensors import AttitudeParams, ImuParams, ImuPreset, VelocityEstimateParams, imu_preset
from sitl.vehicle_presets import VehiclePreset

if TYPE_CHECKING:
    from sitl.flight_controller import FlightControllerParams
    from sitl.vehicle import VehicleParams


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Finite = Annotated[float, Field(allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
# an estimator's attitude error: beyond this it is no estimate any autopilot would fly on
AttitudeErrorDeg = Annotated[float, Field(ge=-30.0, le=30.0, allow_inf_nan=False)]


class AutopilotSpec(_Strict):
    """The emulated autopilot: flavour and the parameters a scenario may vary."""

    flavour: AutopilotFlavour = AutopilotFlavour.ARDUPILOT
    # how far its attitude estimate (ATTITUDE, ATTITUDE_QUATERNION) is off the truth: roll, pitch,
    # yaw of a rotation of the NED frame (real PX4 SIH: see tests/px4_sih.py); none by default
    attitude_error_deg: tuple[AttitudeErrorDeg, AttitudeErrorDeg, AttitudeErrorDeg] = (0.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _attitude_error_is_px4s(self) -> AutopilotSpec:
        # only the emulated PX4 sends its estimate off the truth: the companion's two attitude
        # sources (the stream in lockstep, the MAVLink messages) must not disagree
        if any(self.attitude_error_deg) and self.flavour is not AutopilotFlavour.PX4:
            raise ValueError(
                "attitude_error_deg is emulated for the px4 flavour only (the emulated ArduPilot "
                "reports the true attitude)"
            )
        return self

    true_hover_throttle: float | None = Field(default=None, gt=0.0, lt=1.0)
    # the hover throttle the autopilot believes: its climb-rate loop's (default the flavour's), and the
    # MOT_THST_HOVER / MPC_THR_HOVER it answers (default the true one: learnt, or tuned)
    believed_hover_throttle: float | None = Field(default=None, gt=0.0, lt=1.0)
    angle_boost: bool | None = None
    params: dict[str, float] = Field(default_factory=dict)  # autopilot parameters, e.g. GUID_OPTIONS
    # ArduPilot flavour: ALT_HOLD levels on an attitude estimate off by this tilt (sitl.ardupilot.HoverDrift)
    hover_drift_tilt_deg: float = Field(default=0.0, ge=0.0, lt=5.0)
    # its estimator's horizontal velocity aided by GPS or vision: off (the default: no GPS, as the
    # paper's flights), or on: its velocity estimate (LOCAL_POSITION_NED, ODOMETRY) is the ground
    # velocity plus white noise of velocity_std_m_s per axis, and its estimator status says aided
    velocity_aided: bool = False
    velocity_std_m_s: float = Field(default=0.05, ge=0.0, le=2.0)


class VehicleSpec(_Strict):
    """A named vehicle (``sitl.vehicle_presets.VehiclePreset``) and overrides of its ``VehicleParams``."""

    preset: VehiclePreset = VehiclePreset.PAPER
    mass_kg: float | None = Field(default=None, gt=0.0)
    rotor_drag_1_s: float | None = Field(default=None, ge=0.0)
    rotor_drag_quadratic_1_m: float | None = Field(default=None, ge=0.0)
    vertical_drag_1_s: float | None = Field(default=None, ge=0.0)
    vertical_drag_quadratic_1_m: float | None = Field(default=None, ge=0.0)
    radius_m: float = Field(default=0.25, gt=0.0)  # for collision with the terrain
    # the battery: thrust per unit throttle falls linearly by this fraction over the duration (from
    # t = 0), then stays there; 0 keeps a fresh pack
    battery_sag_fraction: float = Field(default=0.0, ge=0.0, lt=1.0, allow_inf_nan=False)
    battery_sag_duration_s: float = Field(default=600.0, gt=0.0, allow_inf_nan=False)


class ImuSpec(_Strict):
    """The IMU stream the companion gets, as the autopilot sends it: a preset, and fields over it.

    ``quiet_mems`` (the default) is a datasheet MEMS IMU on an airframe that does not vibrate;
    ``px4_sih`` the HIGHRES_IMU of PX4's SIH as measured (vibration whenever the motors turn, and
    the residual PX4's bias correction leaves). Each other field replaces the preset's.
    """

    preset: ImuPreset = ImuPreset.QUIET_MEMS
    accel_offset_frd_m_s2: tuple[Finite, Finite, Finite] | None = None
    gyro_offset_frd_rad_s: tuple[Finite, Finite, Finite] | None = None
    vibration_accel_std_frd_m_s2: tuple[NonNegative, NonNegative, NonNegative] | None = None
    vibration_gyro_std_frd_rad_s: tuple[NonNegative, NonNegative, NonNegative] | None = None
    vibration_exponent: float | None = Field(default=None, ge=0.0, le=4.0, allow_inf_nan=False)


class WindSpec(_Strict):
    """Mean wind and isotropic gusts."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = Field(default=0.0, ge=0.0)
    gust_correlation_time_s: float = Field(default=2.0, gt=0.0)


class CameraSpec(_Strict):
    """One camera on the vehicle: mount, resolution, field of view, rate, timing, noise."""

    name: str = "cam"
    mount: Mount = "down"
    width_px: int = Field(default=160, ge=16, le=4096)
    height_px: int = Field(default=120, ge=16, le=4096)
    hfov_deg: float = Field(default=70.0, gt=1.0, lt=170.0)
    rate_hz: float = Field(default=25.0, gt=0.0, le=500.0)
    latency_s: float = Field(default=0.04, ge=0.0, le=1.0)
    timestamp_jitter_s: float = Field(default=0.001, ge=0.0, le=0.1)
    pixel_noise_std_grey: float = Field(default=2.0, ge=0.0, le=64.0)
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


class InitialState(_Strict):
    """Where the flight starts: engaged at once, at this position, velocity and heading."""

    p_ned_m: tuple[float, float, float]
    v_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_deg: float = 0.0


class ControllerSpec(LawGains):
    """The law flown, its gains, and what the companion believes of the vehicle (``told_by_truth``)."""

    law: LawKind
    apertures: list[ApertureSpec] = Field(min_length=1)
    drag_1_s: float = Field(default=0.0, ge=0.0)
    rate_hz: float = Field(default=25.0, gt=0.0, le=400.0)
    mass_kg: float | None = Field(default=None, gt=0.0)  # default: the vehicle's true mass
    hover_throttle: float | None = Field(default=None, gt=0.0, lt=1.0)  # default: the true one
    tilt_max_deg: float = Field(default=35.0, gt=0.0, lt=90.0)
    flow_noise_max_1_s: float = Field(default=0.0, ge=0.0)  # oracle: bounded noise on each ŵ (Fig 9)
    forward_speed_swing_m_s: float = Field(default=0.0, ge=0.0)  # Fig 9: v* varies by ± this
    forward_speed_period_s: float = Field(default=20.0, gt=0.0)

    @field_validator("apertures")
    @classmethod
    def _one_aperture_for_single_laws(cls, v: list[ApertureSpec], info: Any) -> list[ApertureSpec]:
        law = info.data.get("law")
        if law in (LawKind.KNOWN_NORMAL, LawKind.UNKNOWN_NORMAL) and len(v) != 1:
            raise ValueError(f"law {law.value} takes exactly one aperture, got {len(v)}")
        return v


class Scenario(_Strict):
    """A whole SITL flight."""

    name: str
    description: str = ""
    duration_s: float = Field(gt=0.0, le=24 * 3600.0)
    seed: int = 0
    settle_after_s: float | None = Field(default=None, ge=0.0)  # RMS error counted after this
    world: dict[str, Any]
    vehicle: VehicleSpec = VehicleSpec()
    autopilot: AutopilotSpec = AutopilotSpec()
    imu: ImuSpec = ImuSpec()
    wind: WindSpec = WindSpec()
    initial: InitialState
    controller: ControllerSpec
    cameras: list[CameraSpec] = Field(default_factory=list)  # none: down and forward, 160×120
    faults: list[FaultSpec] = Field(default_factory=list)  # sitl.faults: what goes wrong, when
    expect: dict[str, float] = Field(default_factory=dict)  # documented targets, checked by tests
    # what the companion is told, when not the truth: fields over told_by_truth, or a config's path
    companion: dict[str, Any] | str | None = None

    @property
    def camera_specs(self) -> list[CameraSpec]:
        """The vehicle's cameras: the scenario's, or down and forward when it names none."""
        return self.cameras or list(DEFAULT_CAMERAS)

    @property
    def settle_time_s(self) -> float:
        """From when the flight counts as settled (default: the last 40 % of it)."""
        return self.settle_after_s if self.settle_after_s is not None else 0.6 * self.duration_s

    @property
    def yaw_rad(self) -> float:
        """The initial heading in radians."""
        return math.radians(self.initial.yaw_deg)


DEFAULT_CAMERAS = (
    CameraSpec(name="down", mount="down"),
    CameraSpec(name="forward", mount="forward"),
)


def host_camera(axis_ned: NDArray[np.float64], mounts: list[Mount], yaw_rad: float) -> int:
    """The camera whose optical axis (at the level attitude of engagement) is nearest to ``axis_ned``."""
    R_level = quat_to_rotation(np.array([math.cos(yaw_rad / 2), 0.0, 0.0, math.sin(yaw_rad / 2)]))
    best, best_cos = 0, -2.0
    for i, mount in enumerate(mounts):
        optical_ned = R_level @ mount_rotation(mount).T[:, 2]
        c = float(optical_ned @ axis_ned)
        if c > best_cos:
            best, best_cos = i, c
    return best


def flight_controller_params(scenario: Scenario) -> FlightControllerParams:
    """The emulated inner loop's parameters for the scenario's flavour and overrides (the truth)."""
    from sitl.flight_controller import FlightControllerParams  # the plant's numba kernels: heavy

    ap = scenario.autopilot
    base = (
        FlightControllerParams.px4()
        if ap.flavour is AutopilotFlavour.PX4
        else FlightControllerParams.ardupilot()
    )
    if ap.true_hover_throttle is not None:
        base = replace(
            base, thrust_curve=replace(base.thrust_curve, true_hover_throttle=ap.true_hover_throttle)
        )
    if ap.believed_hover_throttle is not None:
        base = replace(base, believed_hover_throttle=ap.believed_hover_throttle)
    if ap.angle_boost is not None:
        base = replace(base, angle_boost=ap.angle_boost)
    return base


def imu_params(scenario: Scenario) -> ImuParams:
    """The IMU stream's parameters: the scenario's preset with its overrides (the truth)."""
    spec = scenario.imu
    overrides = {k: v for k, v in spec.model_dump(exclude={"preset"}).items() if v is not None}
    return replace(imu_preset(spec.preset), **overrides)


def attitude_params(scenario: Scenario) -> AttitudeParams:
    """The autopilot's attitude stream: its error from the scenario (the truth)."""
    error = tuple(math.radians(a) for a in scenario.autopilot.attitude_error_deg)
    return AttitudeParams(error_rpy_rad=(error[0], error[1], error[2]))


def velocity_estimate_params(scenario: Scenario) -> VelocityEstimateParams:
    """The autopilot's velocity estimate: aided or not, its noise, whether it reports its sigma (truth)."""
    ap = scenario.autopilot
    return VelocityEstimateParams(
        aided=ap.velocity_aided,
        std_m_s=ap.velocity_std_m_s,
        reports_std=ap.flavour is AutopilotFlavour.PX4,  # ODOMETRY's covariance; ArduPilot sends none
    )


def with_imu(scenario: Scenario, preset: ImuPreset | None) -> Scenario:
    """``scenario`` flown with the IMU of ``preset`` instead of its own (itself for None)."""
    if preset is None:
        return scenario
    return scenario.model_copy(update={"imu": ImuSpec(preset=preset)})


def vehicle_params(scenario: Scenario) -> VehicleParams:
    """The vehicle's parameters with the scenario's overrides (the truth)."""
    from sitl.vehicle import VehicleParams, preset_params  # the plant's numba kernels: heavy

    spec = scenario.vehicle
    overrides = {
        k: v
        for k, v in spec.model_dump().items()
        if v is not None and k in VehicleParams.__dataclass_fields__
    }
    return replace(preset_params(spec.preset), **overrides)


def told_by_truth(scenario: Scenario) -> dict[str, Any]:
    """The companion config of a perfectly calibrated vehicle flying ``scenario`` (as a mapping)."""
    # imported here: the core is heavy to import for a scenario
    from companion.pipeline import axis_from_heading

    c = scenario.controller
    specs = scenario.camera_specs
    names = [s.name for s in specs]
    if len(set(names)) != len(names):  # the companion tells its cameras apart by name
        names = [f"{name}{i}" for i, name in enumerate(names)]
    cameras = [
        {
            "name": name,
            "source": f"sitl://lockstep/{i}",
            "width_px": s.width_px,
            "height_px": s.height_px,
            "hfov_deg": s.hfov_deg,
            "distortion": s.distortion,
            "mount": s.mount,
            "latency_s": 0.0,  # the SITL stamps a frame at its exposure: no latency to take off
            "rate_hz": s.rate_hz,
        }
        for i, (name, s) in enumerate(zip(names, specs, strict=True))
    ]
    mounts = [s.mount for s in specs]
    apertures = [
        {
            "camera": names[
                host_camera(axis_from_heading(a.direction, scenario.yaw_rad), mounts, scenario.yaw_rad)
            ],
            "direction": a.direction,
            "theta0_deg": a.theta0_deg,
        }
        for a in c.apertures
    ]
    mass = c.mass_kg if c.mass_kg is not None else vehicle_params(scenario).mass_kg
    hover = c.hover_throttle
    if hover is None:
        hover = flight_controller_params(scenario).thrust_curve.true_hover_throttle
    law = {name: getattr(c, name) for name in LawGains.model_fields} | {"kind": c.law, "drag_1_s": c.drag_1_s}
    return {
        "vehicle": {"mass_kg": mass, "hover_throttle": hover, "tilt_max_deg": c.tilt_max_deg},
        "cameras": cameras,
        "apertures": apertures,
        "law": law,
        "autopilot": {"flavour": scenario.autopilot.flavour, "url": "sitl://lockstep"},
        "engage": {"trigger": "at_start"},
    }


def overlaid(base: Any, over: Any) -> Any:
    """``over`` laid over ``base``: mappings merged, lists of one length item by item, else ``over``."""
    if isinstance(base, dict) and isinstance(over, dict):
        return {k: overlaid(base[k], v) if k in base else v for k, v in over.items()} | {
            k: v for k, v in base.items() if k not in over
        }
    if isinstance(base, list) and isinstance(over, list) and len(base) == len(over):
        return [overlaid(b, o) for b, o in zip(base, over, strict=True)]
    return over


def companion_config(scenario: Scenario, source: str = "<scenario>") -> CompanionConfig:
    """What the companion is told in ``scenario``: its ``companion`` section over the truth, or its file."""
    told = scenario.companion
    if isinstance(told, str):
        cfg = load_config(told)
    else:
        base = told_by_truth(scenario)
        try:
            cfg = config_from_dict(base if told is None else overlaid(base, told), source)
        except ConfigError as exc:
            raise ConfigError(
                source, f"companion.{exc.field}" if exc.field else "companion", exc.problem
            ) from None
    n_truth, n_told = len(scenario.camera_specs), len(cfg.cameras)
    if n_told != n_truth:
        raise ConfigError(
            source,
            "companion.cameras",
            f"the companion must be told of the vehicle's {n_truth} cameras, in its order "
            f"(frames are numbered by them), got {n_told}",
        )
    return cfg


def scenario_from_dict(data: Any, source: str = "<scenario>") -> Scenario:
    """Validate ``data`` as a scenario; the first bad field is named in the ``ConfigError``."""
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"a scenario must be a mapping, got {type(data).__name__}")
    try:
        scenario = Scenario.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = tuple(first["loc"])
        if len(loc) > 2 and loc[0] == "faults" and isinstance(loc[2], str) and loc[2] in FAULT_KINDS:
            loc = loc[:2] + loc[3:]  # the union's tag: faults[0].rate, not faults[0].packet_loss.rate
        raise ConfigError(source, field_path(loc), first["msg"]) from None
    from sitl.world import World

    try:
        World.from_dict(scenario.world)
    except ConfigError as exc:
        raise ConfigError(source, f"world.{exc.field}" if exc.field else "world", exc.problem) from None
    companion_config(scenario, source)  # what the companion is told must be a valid config too
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file (its ``companion`` file, if any, relative to it)."""
    data = read_yaml(path, "scenario")
    if isinstance(data, dict) and isinstance(data.get("companion"), str):
        told = Path(data["companion"])
        data = data | {"companion": str(told if told.is_absolute() else Path(path).parent / told)}
    return scenario_from_dict(data, str(path))
