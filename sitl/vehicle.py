"""Rigid-body multirotor dynamics: thrust along body −z, rotor drag, motor lag, fixed step.

The default ``VehicleParams`` are the 3 kg frame the paper's scenarios fly (issue 3): a linear
drag of 0.39 1/s on the air-relative velocity in the rotor plane (ArduCopter SITL's drag at
4.5 m/s), 0.36 1/s along the rotor axis, and a thrust response that starts 5 ms after the command
with a 5 ms time constant. Drag is momentum (linear) plus quadratic per body axis, as ArduPilot's
SITL computes it (``SIM_Motor.cpp`` momentum drag, ``SIM_Frame.cpp`` ``areaCd``); the default has
no quadratic term. ``VehiclePreset.ARDUCOPTER_SITL_PLUS`` is ArduCopter SITL's ``+`` frame with
that law (issue 19: its drag per m/s is 0.24 1/s at 0.3 m/s, not the 0.39 of 4.5 m/s). The
state lives in a float64 array stepped by the numba kernels of ``sitl.plant_kernels`` (which also
run many steps of vehicle, inner loop and wind in one call: ``FlightController.advance``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from companion.errors import ConfigError
from companion.geometry import GRAVITY_M_S2
from sitl import plant_kernels as pk
from sitl.interfaces import TruthState
from sitl.vehicle_presets import (
    ARDUCOPTER_SITL_PLUS_ROTOR_DRAG_1_S,
    ARDUCOPTER_SITL_PLUS_ROTOR_DRAG_QUADRATIC_1_M,
    VehiclePreset,
)

DEFAULT_RATE_HZ = 400.0
MIN_RATE_HZ = 250.0
DEFAULT_DT_S = 1.0 / DEFAULT_RATE_HZ

Float3 = tuple[float, float, float]
Float4 = tuple[float, float, float, float]
ZERO3: Float3 = (0.0, 0.0, 0.0)


def _check_positive(owner: str, name: str, value: float, allow_zero: bool = False) -> None:
    """Raise a ``ConfigError`` naming ``name`` unless ``value`` is finite and positive."""
    ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0)
    if not ok:
        bound = "≥ 0" if allow_zero else "> 0"
        raise ConfigError(owner, name, f"must be finite and {bound}, got {value!r}")


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of the multirotor; defaults: the paper's frame (linear drag, issue 3).

    ``max_thrust_n`` and ``max_torque_frd_nm`` saturate what the motors can deliver; the throttle →
    thrust curve itself belongs to the flight controller (``sitl.flight_controller.ThrustCurve``).
    The inertia is ArduPilot SITL's own estimate for its 3 kg, 0.35 m frame (``m·(d/2)²/4`` about
    x and y, twice that about z). ``max_torque_frd_nm`` is the torque at full actuator demand
    (it scales the autopilots' normalised rate-PID output); its values were fitted, with the
    ArduPilot flavour, to the step responses measured on ArduCopter SITL.
    """

    mass_kg: float = 3.0
    inertia_kg_m2: Float3 = (0.023, 0.023, 0.046)  # diagonal, FRD axes
    rotor_drag_1_s: float = 0.39  # drag acceleration per m/s of air velocity in the rotor plane
    vertical_drag_1_s: float = 0.36  # the same along body z (inflow damping)
    motor_time_constant_s: float = 0.005
    motor_delay_s: float = 0.005  # pure delay before the lag; rounded to whole steps
    max_thrust_n: float = 80.0
    max_torque_frd_nm: Float3 = (11.0, 11.0, 2.2)  # at full actuator demand
    # quadratic drag: k₂·u·|u| (1/m) on top of the linear term, per rotor-plane axis / along body z
    rotor_drag_quadratic_1_m: float = 0.0
    vertical_drag_quadratic_1_m: float = 0.0
    # the battery: thrust per unit throttle falls linearly by this fraction from t = 0 until
    # battery_sag_duration_s, then stays there (the flight controller's throttle → thrust applies it)
    battery_sag_fraction: float = 0.0
    battery_sag_duration_s: float = 600.0

    def __post_init__(self) -> None:
        """Check every field, naming the bad one."""
        owner = type(self).__name__
        _check_positive(owner, "mass_kg", self.mass_kg)
        for name in ("inertia_kg_m2", "max_torque_frd_nm"):
            values = getattr(self, name)
            if len(values) != 3:
                raise ConfigError(owner, name, f"needs 3 values, got {len(values)}")
            for i, v in enumerate(values):
                _check_positive(owner, f"{name}[{i}]", float(v))
        _check_positive(owner, "rotor_drag_1_s", self.rotor_drag_1_s, allow_zero=True)
        _check_positive(owner, "vertical_drag_1_s", self.vertical_drag_1_s, allow_zero=True)
        _check_positive(owner, "rotor_drag_quadratic_1_m", self.rotor_drag_quadratic_1_m, allow_zero=True)
        _check_positive(
            owner, "vertical_drag_quadratic_1_m", self.vertical_drag_quadratic_1_m, allow_zero=True
        )
        _check_positive(owner, "motor_time_constant_s", self.motor_time_constant_s, allow_zero=True)
        _check_positive(owner, "motor_delay_s", self.motor_delay_s, allow_zero=True)
        _check_positive(owner, "max_thrust_n", self.max_thrust_n)
        if not (math.isfinite(self.battery_sag_fraction) and 0.0 <= self.battery_sag_fraction < 1.0):
            raise ConfigError(
                owner, "battery_sag_fraction", f"must be in [0, 1), got {self.battery_sag_fraction!r}"
            )
        _check_positive(owner, "battery_sag_duration_s", self.battery_sag_duration_s)

    def battery_factor(self, t_s: float) -> float:
        """Thrust per unit throttle at ``t_s`` as a fraction of the fresh pack's."""
        sag = self.battery_sag_fraction * min(max(t_s, 0.0) / self.battery_sag_duration_s, 1.0)
        return 1.0 - sag

    @property
    def weight_n(self) -> float:
        """``m·g`` in newtons."""
        return self.mass_kg * GRAVITY_M_S2

    def rotor_drag_m_s2(self, air_speed_m_s: float) -> float:
        """The drag deceleration along one rotor-plane axis at ``air_speed_m_s`` (signed)."""
        u = air_speed_m_s
        return self.rotor_drag_1_s * u + self.rotor_drag_quadratic_1_m * u * abs(u)


def preset_params(preset: VehiclePreset) -> VehicleParams:
    """The ``VehicleParams`` of a named vehicle."""
    if preset is VehiclePreset.ARDUCOPTER_SITL_PLUS:
        return replace(
            VehicleParams(),
            rotor_drag_1_s=ARDUCOPTER_SITL_PLUS_ROTOR_DRAG_1_S,
            rotor_drag_quadratic_1_m=ARDUCOPTER_SITL_PLUS_ROTOR_DRAG_QUADRATIC_1_M,
        )
    return VehicleParams()


@dataclass(frozen=True)
class VehicleState:
    """A snapshot of the rigid body and its motors (motor delay line excluded)."""

    t_s: float = 0.0
    p_ned_m: Float3 = ZERO3
    v_ned_m_s: Float3 = ZERO3
    q_body_to_ned: Float4 = (1.0, 0.0, 0.0, 0.0)  # (w, x, y, z)
    omega_frd_rad_s: Float3 = ZERO3
    thrust_n: float = 0.0  # what the motors deliver now
    torque_frd_nm: Float3 = ZERO3

    @staticmethod
    def hovering(
        params: VehicleParams, p_ned_m: Sequence[float] = ZERO3, yaw_rad: float = 0.0
    ) -> VehicleState:
        """Level, at rest, with the motors already delivering the weight."""
        h = 0.5 * yaw_rad
        return VehicleState(
            p_ned_m=(float(p_ned_m[0]), float(p_ned_m[1]), float(p_ned_m[2])),
            q_body_to_ned=(math.cos(h), 0.0, 0.0, math.sin(h)),
            thrust_n=params.weight_n,
        )


class _StateView:
    """A read-only float attribute backed by one slot of an owner's ``_s`` state array."""

    __slots__ = ("index",)

    def __init__(self, index: int) -> None:
        self.index = index

    def __get__(self, obj: Vehicle | None, owner: type | None = None) -> float:
        if obj is None:
            raise AttributeError("a state view is read on an instance")
        return obj._s.item(self.index)


class Vehicle:
    """The rigid body integrated at a fixed step ``dt_s`` (default 400 Hz, at least 250 Hz).

    ``step`` takes the commanded collective thrust (N, along body −z), body torque (N·m, FRD) and
    the wind (NED, m/s). The commands pass a pure delay of ``motor_delay_s`` (whole steps) and a
    first-order lag of ``motor_time_constant_s`` (exact for a command held over the step); torque
    shares the lag of the thrust. Attitude uses the exact quaternion exponential of the mean body
    rate over the step. With ``ground_down_m`` set the vehicle rests on a flat floor at that NED
    down coordinate (no bounce, no friction model: it simply stops) — a simplification for landing.

    The floats ``t_s, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, wx, wy, wz, thrust_n, tx, ty, tz``
    are the current state, read-only views of the state array the kernels step.
    """

    __slots__ = ("_buf", "_p", "_s", "params")

    t_s = _StateView(pk.V_T)
    pn = _StateView(pk.V_PN)
    pe = _StateView(pk.V_PE)
    pd = _StateView(pk.V_PD)
    vn = _StateView(pk.V_VN)
    ve = _StateView(pk.V_VE)
    vd = _StateView(pk.V_VD)
    qw = _StateView(pk.V_QW)
    qx = _StateView(pk.V_QX)
    qy = _StateView(pk.V_QY)
    qz = _StateView(pk.V_QZ)
    wx = _StateView(pk.V_WX)
    wy = _StateView(pk.V_WY)
    wz = _StateView(pk.V_WZ)
    thrust_n = _StateView(pk.V_THRUST)
    tx = _StateView(pk.V_TX)
    ty = _StateView(pk.V_TY)
    tz = _StateView(pk.V_TZ)

    def __init__(
        self,
        params: VehicleParams | None = None,
        state: VehicleState | None = None,
        dt_s: float = DEFAULT_DT_S,
        ground_down_m: float | None = None,
    ) -> None:
        self.params = VehicleParams() if params is None else params
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= 1.0 / MIN_RATE_HZ + 1e-12):
            raise ConfigError("Vehicle", "dt_s", f"must be in (0, {1.0 / MIN_RATE_HZ}] s, got {dt_s!r}")
        p = self.params
        c = np.zeros(pk.VP_N)
        c[pk.P_DT] = dt_s
        c[pk.P_M] = p.mass_kg
        c[pk.P_IX : pk.P_IZ + 1] = p.inertia_kg_m2
        c[pk.P_KD] = p.rotor_drag_1_s
        c[pk.P_KZ] = p.vertical_drag_1_s
        c[pk.P_KD2] = p.rotor_drag_quadratic_1_m
        c[pk.P_KZ2] = p.vertical_drag_quadratic_1_m
        c[pk.P_MAX_T] = p.max_thrust_n
        c[pk.P_MAX_TX : pk.P_MAX_TZ + 1] = p.max_torque_frd_nm
        tau = p.motor_time_constant_s
        if tau > 0.0:
            e = math.exp(-dt_s / tau)
            c[pk.P_A_LAG] = 1.0 - e
            # mean over the step of x(t) = u + (x0 − u)·exp(−t/τ), as a weight on (x0 − u)
            c[pk.P_C_AVG] = tau / dt_s * (1.0 - e)
        else:
            c[pk.P_A_LAG] = 1.0
            c[pk.P_C_AVG] = 0.0
        c[pk.P_N_DELAY] = round(p.motor_delay_s / dt_s)
        c[pk.P_GROUND] = math.nan if ground_down_m is None else float(ground_down_m)
        c[pk.P_WEIGHT] = p.weight_n
        self._p = c
        self._s = np.zeros(pk.VS_N)
        self._buf = np.zeros((max(int(c[pk.P_N_DELAY]), 1), 4))
        self.set_state(VehicleState() if state is None else state)

    @property
    def dt_s(self) -> float:
        """The fixed integration step in seconds."""
        return self._p.item(pk.P_DT)

    @property
    def on_ground(self) -> bool:
        """Whether the vehicle rests on the floor (only with ``ground_down_m`` set)."""
        return self._s.item(pk.V_ON_GROUND) != 0.0

    def set_state(self, state: VehicleState) -> None:
        """Replace the state; the motor delay line is filled with the state's thrust and torque."""
        qw, qx, qy, qz = (float(v) for v in state.q_body_to_ned)
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (math.isfinite(n) and n > 0.0):
            raise ConfigError(
                "VehicleState", "q_body_to_ned", f"not a valid quaternion: {state.q_body_to_ned}"
            )
        s = self._s
        s[pk.V_T] = state.t_s
        s[pk.V_PN : pk.V_PD + 1] = state.p_ned_m
        s[pk.V_VN : pk.V_VD + 1] = state.v_ned_m_s
        s[pk.V_QW : pk.V_QZ + 1] = (qw / n, qx / n, qy / n, qz / n)
        s[pk.V_WX : pk.V_WZ + 1] = state.omega_frd_rad_s
        s[pk.V_THRUST] = state.thrust_n
        s[pk.V_TX : pk.V_TZ + 1] = state.torque_frd_nm
        self._buf[:] = s[pk.V_THRUST : pk.V_TZ + 1]
        s[pk.V_BUF_I] = 0.0
        s[pk.V_ON_GROUND] = 0.0

    def step(self, cmd_thrust_n: float, cmd_torque_frd_nm: Float3, wind_ned_m_s: Float3 = ZERO3) -> None:
        """Advance the state by one fixed step ``dt_s`` holding the commands and the wind."""
        cx, cy, cz = cmd_torque_frd_nm
        wn, we, wd = wind_ned_m_s
        pk.vehicle_step(
            self._s,
            self._buf,
            self._p,
            float(cmd_thrust_n),
            float(cx),
            float(cy),
            float(cz),
            float(wn),
            float(we),
            float(wd),
        )

    def specific_force_frd_m_s2(self) -> Float3:
        """What a perfect accelerometer reads now: (thrust + drag [+ floor reaction]) / m, body FRD."""
        f = np.empty(3)
        pk.specific_force(self._s, self._p, f)
        fx, fy, fz = f.tolist()
        return (fx, fy, fz)

    def state(self) -> VehicleState:
        """The current state as a frozen snapshot."""
        s = self._s.tolist()
        return VehicleState(
            t_s=s[pk.V_T],
            p_ned_m=(s[pk.V_PN], s[pk.V_PE], s[pk.V_PD]),
            v_ned_m_s=(s[pk.V_VN], s[pk.V_VE], s[pk.V_VD]),
            q_body_to_ned=(s[pk.V_QW], s[pk.V_QX], s[pk.V_QY], s[pk.V_QZ]),
            omega_frd_rad_s=(s[pk.V_WX], s[pk.V_WY], s[pk.V_WZ]),
            thrust_n=s[pk.V_THRUST],
            torque_frd_nm=(s[pk.V_TX], s[pk.V_TY], s[pk.V_TZ]),
        )

    def truth(self) -> TruthState:
        """The current state as the SITL's ``TruthState`` (numpy arrays, for sensors and the world)."""
        s = self._s.copy()  # the arrays below are views of this private copy
        q = s[pk.V_QW : pk.V_QZ + 1]
        if q[0] < 0.0:
            q = -q
        f = np.empty(3)
        pk.specific_force(s, self._p, f)
        return TruthState(
            t_s=s.item(pk.V_T),
            p_ned_m=s[pk.V_PN : pk.V_PD + 1],
            v_ned_m_s=s[pk.V_VN : pk.V_VD + 1],
            q_body_to_ned=q,
            omega_frd_rad_s=s[pk.V_WX : pk.V_WZ + 1],
            specific_force_frd_m_s2=f,
        )
