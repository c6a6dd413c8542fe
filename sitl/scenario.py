"""SITL scenarios: a YAML file naming the world, vehicle, autopilot, sensors, cameras, start, law.

Every field is validated on load; a bad one gives one ``ConfigError`` naming the file and the
field's dotted path. Unknown fields are refused (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import enum
import math
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from companion.config import field_path, read_yaml
from companion.control.law import LawKind
from companion.errors import ConfigError
from sitl.faults import FAULT_KINDS, FaultSpec


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class AutopilotFlavour(enum.Enum):
    """Which autopilot the SITL emulates."""

    PX4 = "px4"
    ARDUPILOT = "ardupilot"


class AutopilotSpec(_Strict):
    """The emulated autopilot: flavour and the parameters a scenario may vary."""

    flavour: AutopilotFlavour = AutopilotFlavour.ARDUPILOT
    true_hover_throttle: float | None = Field(default=None, gt=0.0, lt=1.0)
    believed_hover_throttle: float | None = Field(default=None, gt=0.0, lt=1.0)
    angle_boost: bool | None = None
    params: dict[str, float] = Field(default_factory=dict)  # autopilot parameters, e.g. GUID_OPTIONS


class VehicleSpec(_Strict):
    """Overrides of ``sitl.vehicle.VehicleParams`` (defaults: the measured ArduCopter frame)."""

    mass_kg: float | None = Field(default=None, gt=0.0)
    rotor_drag_1_s: float | None = Field(default=None, ge=0.0)
    vertical_drag_1_s: float | None = Field(default=None, ge=0.0)
    radius_m: float = Field(default=0.25, gt=0.0)  # for collision with the terrain


class WindSpec(_Strict):
    """Mean wind and isotropic gusts."""

    mean_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std_m_s: float = Field(default=0.0, ge=0.0)
    gust_correlation_time_s: float = Field(default=2.0, gt=0.0)


class CameraSpec(_Strict):
    """One camera on the vehicle: mount, resolution, field of view, rate, timing, noise."""

    name: str = "cam"
    mount: Literal["down", "forward", "right", "left", "forward_down"] = "down"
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


class ApertureSpec(_Strict):
    """One observation cap: a direction (``down``, ``forward`` or an NED vector) and half-angle."""

    direction: Literal["down", "forward", "up", "left", "right"] | tuple[float, float, float]
    theta0_deg: float = Field(default=20.0, gt=0.0, lt=90.0)


class ControllerSpec(_Strict):
    """The law flown, its gains, and what the companion believes of the vehicle."""

    law: LawKind
    apertures: list[ApertureSpec] = Field(min_length=1)
    v_star_m_s: float = Field(gt=0.0)
    d_star_m: float = Field(gt=0.0)
    k_p: float = Field(gt=0.0)
    k_d: float = Field(gt=0.0)
    k_v: float = Field(gt=0.0)
    k_d2: float = Field(default=0.0, ge=0.0)
    k_z_1_s: float = Field(default=1.0, gt=0.0)
    k_vi: float = Field(default=0.0, ge=0.0)
    vi_max_n: float = Field(default=5.0, ge=0.0)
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
    wind: WindSpec = WindSpec()
    initial: InitialState
    controller: ControllerSpec
    cameras: list[CameraSpec] = Field(default_factory=list)  # none: down and forward, 160×120
    faults: list[FaultSpec] = Field(default_factory=list)  # sitl.faults: what goes wrong, when
    expect: dict[str, float] = Field(default_factory=dict)  # documented targets, checked by tests

    @property
    def settle_time_s(self) -> float:
        """From when the flight counts as settled (default: the last 40 % of it)."""
        return self.settle_after_s if self.settle_after_s is not None else 0.6 * self.duration_s

    @property
    def yaw_rad(self) -> float:
        """The initial heading in radians."""
        return math.radians(self.initial.yaw_deg)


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
    return scenario


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file."""
    return scenario_from_dict(read_yaml(path, "scenario"), str(path))
