"""Rigid-body multirotor dynamics: thrust along body −z, linear rotor drag, motor lag, fixed step.

The default ``VehicleParams`` reproduce ArduCopter SITL's ``+`` frame as measured (issue 3): 3 kg,
a linear drag of 0.39 1/s on the air-relative velocity in the rotor plane, 0.36 1/s along the rotor
axis, and a thrust response that starts 5 ms after the command with a 5 ms time constant. The hot
path is plain Python floats and ``math`` (about 2.6 µs a step); numpy only at the API edges.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.errors import ConfigError
from companion.geometry import GRAVITY_M_S2
from sitl.interfaces import TruthState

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
    """Physical parameters of the multirotor; defaults: the measured ArduCopter SITL ``+`` frame.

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
        _check_positive(owner, "motor_time_constant_s", self.motor_time_constant_s, allow_zero=True)
        _check_positive(owner, "motor_delay_s", self.motor_delay_s, allow_zero=True)
        _check_positive(owner, "max_thrust_n", self.max_thrust_n)

    @property
    def weight_n(self) -> float:
        """``m·g`` in newtons."""
        return self.mass_kg * GRAVITY_M_S2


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


class Vehicle:
    """The rigid body integrated at a fixed step ``dt_s`` (default 400 Hz, at least 250 Hz).

    ``step`` takes the commanded collective thrust (N, along body −z), body torque (N·m, FRD) and
    the wind (NED, m/s). The commands pass a pure delay of ``motor_delay_s`` (whole steps) and a
    first-order lag of ``motor_time_constant_s`` (exact for a command held over the step); torque
    shares the lag of the thrust. Attitude uses the exact quaternion exponential of the mean body
    rate over the step. With ``ground_down_m`` set the vehicle rests on a flat floor at that NED
    down coordinate (no bounce, no friction model: it simply stops) — a simplification for landing.

    The floats ``t_s, pn, pe, pd, vn, ve, vd, qw, qx, qy, qz, wx, wy, wz`` are the current state,
    read-only to callers; they are the cheap view the flight controller reads every step.
    """

    __slots__ = (
        "_a_lag",
        "_buf",
        "_buf_i",
        "_c_avg",
        "_dt",
        "_ground",
        "_ix",
        "_iy",
        "_iz",
        "_kd",
        "_kz",
        "_m",
        "_max_t",
        "_max_tx",
        "_max_ty",
        "_max_tz",
        "_n_delay",
        "_wind",
        "on_ground",
        "params",
        "pd",
        "pe",
        "pn",
        "qw",
        "qx",
        "qy",
        "qz",
        "t_s",
        "thrust_n",
        "tx",
        "ty",
        "tz",
        "vd",
        "ve",
        "vn",
        "wx",
        "wy",
        "wz",
    )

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
        self._dt = dt_s
        self._m = p.mass_kg
        self._ix, self._iy, self._iz = (float(v) for v in p.inertia_kg_m2)
        self._kd = p.rotor_drag_1_s
        self._kz = p.vertical_drag_1_s
        self._max_t = p.max_thrust_n
        self._max_tx, self._max_ty, self._max_tz = (float(v) for v in p.max_torque_frd_nm)
        tau = p.motor_time_constant_s
        if tau > 0.0:
            e = math.exp(-dt_s / tau)
            self._a_lag = 1.0 - e
            # mean over the step of x(t) = u + (x0 − u)·exp(−t/τ), as a weight on (x0 − u)
            self._c_avg = tau / dt_s * (1.0 - e)
        else:
            self._a_lag = 1.0
            self._c_avg = 0.0
        self._n_delay = round(p.motor_delay_s / dt_s)
        self._ground = ground_down_m
        self._wind: Float3 = ZERO3
        self.on_ground = False
        self.set_state(VehicleState() if state is None else state)

    @property
    def dt_s(self) -> float:
        """The fixed integration step in seconds."""
        return self._dt

    def set_state(self, state: VehicleState) -> None:
        """Replace the state; the motor delay line is filled with the state's thrust and torque."""
        self.t_s = float(state.t_s)
        self.pn, self.pe, self.pd = (float(v) for v in state.p_ned_m)
        self.vn, self.ve, self.vd = (float(v) for v in state.v_ned_m_s)
        qw, qx, qy, qz = (float(v) for v in state.q_body_to_ned)
        n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        if not (math.isfinite(n) and n > 0.0):
            raise ConfigError(
                "VehicleState", "q_body_to_ned", f"not a valid quaternion: {state.q_body_to_ned}"
            )
        self.qw, self.qx, self.qy, self.qz = qw / n, qx / n, qy / n, qz / n
        self.wx, self.wy, self.wz = (float(v) for v in state.omega_frd_rad_s)
        self.thrust_n = float(state.thrust_n)
        self.tx, self.ty, self.tz = (float(v) for v in state.torque_frd_nm)
        entry = (self.thrust_n, self.tx, self.ty, self.tz)
        self._buf = [entry] * max(self._n_delay, 1)
        self._buf_i = 0
        self.on_ground = False

    def step(self, cmd_thrust_n: float, cmd_torque_frd_nm: Float3, wind_ned_m_s: Float3 = ZERO3) -> None:
        """Advance the state by one fixed step ``dt_s`` holding the commands and the wind."""
        dt = self._dt
        # --- motors: delay line, then the exact first-order lag (mean over the step for the forces)
        t_cmd = cmd_thrust_n
        if t_cmd < 0.0:
            t_cmd = 0.0
        elif t_cmd > self._max_t:
            t_cmd = self._max_t
        cx, cy, cz = cmd_torque_frd_nm
        mx = self._max_tx
        cx = -mx if cx < -mx else (mx if cx > mx else cx)
        my = self._max_ty
        cy = -my if cy < -my else (my if cy > my else cy)
        mz = self._max_tz
        cz = -mz if cz < -mz else (mz if cz > mz else cz)
        if self._n_delay > 0:
            i = self._buf_i
            buf = self._buf
            ut, ux, uy, uz = buf[i]
            buf[i] = (t_cmd, cx, cy, cz)
            self._buf_i = i + 1 if i + 1 < self._n_delay else 0
        else:
            ut, ux, uy, uz = t_cmd, cx, cy, cz
        c = self._c_avg
        a = self._a_lag
        t0 = self.thrust_n
        thrust = ut + (t0 - ut) * c
        self.thrust_n = t0 + a * (ut - t0)
        tx0, ty0, tz0 = self.tx, self.ty, self.tz
        tqx = ux + (tx0 - ux) * c
        tqy = uy + (ty0 - uy) * c
        tqz = uz + (tz0 - uz) * c
        self.tx = tx0 + a * (ux - tx0)
        self.ty = ty0 + a * (uy - ty0)
        self.tz = tz0 + a * (uz - tz0)

        # --- translation: forces at the start-of-step attitude
        qw, qx, qy, qz = self.qw, self.qx, self.qy, self.qz
        xx, yy, zz = qx * qx, qy * qy, qz * qz
        xy, xz, yz = qx * qy, qx * qz, qy * qz
        wx_, wy_, wz_ = qw * qx, qw * qy, qw * qz
        r00 = 1.0 - 2.0 * (yy + zz)
        r01 = 2.0 * (xy - wz_)
        r02 = 2.0 * (xz + wy_)
        r10 = 2.0 * (xy + wz_)
        r11 = 1.0 - 2.0 * (xx + zz)
        r12 = 2.0 * (yz - wx_)
        r20 = 2.0 * (xz - wy_)
        r21 = 2.0 * (yz + wx_)
        r22 = 1.0 - 2.0 * (xx + yy)
        wn, we, wd = wind_ned_m_s
        self._wind = wind_ned_m_s
        an = self.vn - wn
        ae = self.ve - we
        ad = self.vd - wd
        kd = self._kd
        fx = -kd * (r00 * an + r10 * ae + r20 * ad)
        fy = -kd * (r01 * an + r11 * ae + r21 * ad)
        fz = -self._kz * (r02 * an + r12 * ae + r22 * ad) - thrust / self._m
        acc_n = r00 * fx + r01 * fy + r02 * fz
        acc_e = r10 * fx + r11 * fy + r12 * fz
        acc_d = r20 * fx + r21 * fy + r22 * fz + GRAVITY_M_S2
        hdt2 = 0.5 * dt * dt
        self.pn += self.vn * dt + acc_n * hdt2
        self.pe += self.ve * dt + acc_e * hdt2
        self.pd += self.vd * dt + acc_d * hdt2
        self.vn += acc_n * dt
        self.ve += acc_e * dt
        self.vd += acc_d * dt

        # --- rotation: Euler's equations (midpoint rule), then the exact exponential of the mean rate
        w0x, w0y, w0z = self.wx, self.wy, self.wz
        ix, iy, iz = self._ix, self._iy, self._iz
        hdt = 0.5 * dt
        hx = w0x + hdt * (tqx - (iz - iy) * w0y * w0z) / ix
        hy = w0y + hdt * (tqy - (ix - iz) * w0z * w0x) / iy
        hz = w0z + hdt * (tqz - (iy - ix) * w0x * w0y) / iz
        w1x = w0x + dt * (tqx - (iz - iy) * hy * hz) / ix
        w1y = w0y + dt * (tqy - (ix - iz) * hz * hx) / iy
        w1z = w0z + dt * (tqz - (iy - ix) * hx * hy) / iz
        self.wx, self.wy, self.wz = w1x, w1y, w1z
        ox = 0.5 * (w0x + w1x)
        oy = 0.5 * (w0y + w1y)
        oz = 0.5 * (w0z + w1z)
        rate = math.sqrt(ox * ox + oy * oy + oz * oz)
        half = 0.5 * rate * dt
        if half > 1e-9:
            dw = math.cos(half)
            s = math.sin(half) / rate
        else:
            dw = 1.0 - 0.5 * half * half
            s = 0.5 * dt
        dx, dy, dz = ox * s, oy * s, oz * s
        nw = qw * dw - qx * dx - qy * dy - qz * dz
        nx = qw * dx + qx * dw + qy * dz - qz * dy
        ny = qw * dy - qx * dz + qy * dw + qz * dx
        nz = qw * dz + qx * dy - qy * dx + qz * dw
        inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
        self.qw, self.qx, self.qy, self.qz = nw * inv, nx * inv, ny * inv, nz * inv
        self.t_s += dt

        g = self._ground
        if g is not None:
            if self.pd >= g:
                self._touch_ground(g)
            else:
                self.on_ground = False

    def _touch_ground(self, ground_down_m: float) -> None:
        """Rest on the floor: stop there, keep only an upward push (no friction model, no bounce)."""
        self.pd = ground_down_m
        self.vd = min(self.vd, 0.0)
        self.vn = self.ve = 0.0
        lifting = self.thrust_n * (1.0 - 2.0 * (self.qx * self.qx + self.qy * self.qy)) > self.params.weight_n
        self.on_ground = not lifting
        if self.on_ground:
            self.wx = self.wy = self.wz = 0.0

    def specific_force_frd_m_s2(self) -> Float3:
        """What a perfect accelerometer reads now: (thrust + drag [+ floor reaction]) / m, body FRD."""
        qw, qx, qy, qz = self.qw, self.qx, self.qy, self.qz
        r20 = 2.0 * (qx * qz - qw * qy)
        r21 = 2.0 * (qy * qz + qw * qx)
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        if self.on_ground:
            # at rest: the reaction cancels gravity, f = Rᵀ (0, 0, −g)
            return (-GRAVITY_M_S2 * r20, -GRAVITY_M_S2 * r21, -GRAVITY_M_S2 * r22)
        r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
        r01 = 2.0 * (qx * qy - qw * qz)
        r02 = 2.0 * (qx * qz + qw * qy)
        r10 = 2.0 * (qx * qy + qw * qz)
        r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
        r12 = 2.0 * (qy * qz - qw * qx)
        wn, we, wd = self._wind
        an, ae, ad = self.vn - wn, self.ve - we, self.vd - wd
        kd = self._kd
        return (
            -kd * (r00 * an + r10 * ae + r20 * ad),
            -kd * (r01 * an + r11 * ae + r21 * ad),
            -self._kz * (r02 * an + r12 * ae + r22 * ad) - self.thrust_n / self._m,
        )

    def state(self) -> VehicleState:
        """The current state as a frozen snapshot."""
        return VehicleState(
            t_s=self.t_s,
            p_ned_m=(self.pn, self.pe, self.pd),
            v_ned_m_s=(self.vn, self.ve, self.vd),
            q_body_to_ned=(self.qw, self.qx, self.qy, self.qz),
            omega_frd_rad_s=(self.wx, self.wy, self.wz),
            thrust_n=self.thrust_n,
            torque_frd_nm=(self.tx, self.ty, self.tz),
        )

    def truth(self) -> TruthState:
        """The current state as the SITL's ``TruthState`` (numpy arrays, for sensors and the world)."""
        q = np.array([self.qw, self.qx, self.qy, self.qz])
        if q[0] < 0.0:
            q = -q
        return TruthState(
            t_s=self.t_s,
            p_ned_m=np.array([self.pn, self.pe, self.pd]),
            v_ned_m_s=np.array([self.vn, self.ve, self.vd]),
            q_body_to_ned=q,
            omega_frd_rad_s=np.array([self.wx, self.wy, self.wz]),
            specific_force_frd_m_s2=np.array(self.specific_force_frd_m_s2()),
        )
