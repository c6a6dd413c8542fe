"""The SITL plant's per-step math as numba kernels: inner loop, vehicle, wind, and N steps of all three.

``sitl.flight_controller.FlightController``, ``sitl.vehicle.Vehicle`` and ``sitl.wind.Wind`` keep
their state in flat float64 arrays laid out by the index constants below and call these kernels;
this module holds the only implementation of the physics and of the inner loop. ``advance`` runs
many 400 Hz steps in one call (a step costs about 0.4 µs, a call from Python a few µs), applying
the queued demand when it falls due and stopping at the events its caller handles in Python: a
second demand due, a noise block used up, a controller update, a clearance check (by time or by
the distance flown).

The kernels are compiled with ``cache=True`` (a fresh process compiles them in about 5 s, then
loads them in about 0.3 s) and without ``fastmath``: IEEE arithmetic, operation for operation
as written, so a seeded run gives the same numbers every time (the same as the pure-Python code
these kernels replaced). The random draws stay in Python (the injected ``numpy.random.Generator``
fills the noise blocks); the kernels only read them. Kernels do not check indices: the wrappers
guarantee the blocks are not used up before a call (``advance`` stops before a step would need a
fresh block).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from companion.geometry import GRAVITY_M_S2

F64 = NDArray[np.float64]

# --- vehicle state (VS_N floats): time, position, velocity, attitude, body rate, motor outputs
V_T = 0
V_PN, V_PE, V_PD = 1, 2, 3
V_VN, V_VE, V_VD = 4, 5, 6
V_QW, V_QX, V_QY, V_QZ = 7, 8, 9, 10
V_WX, V_WY, V_WZ = 11, 12, 13
V_THRUST = 14
V_TX, V_TY, V_TZ = 15, 16, 17
V_WIND_N, V_WIND_E, V_WIND_D = 18, 19, 20  # the wind of the last step (for the accelerometer)
V_ON_GROUND = 21  # 1.0 while resting on the floor
V_BUF_I = 22  # next slot of the motor delay line
VS_N = 23

# --- vehicle constants (VP_N floats)
P_DT = 0
P_M = 1
P_IX, P_IY, P_IZ = 2, 3, 4
P_KD, P_KZ = 5, 6
P_MAX_T = 7
P_MAX_TX, P_MAX_TY, P_MAX_TZ = 8, 9, 10
P_A_LAG, P_C_AVG = 11, 12
P_N_DELAY = 13
P_GROUND = 14  # NED down of the floor; NaN: no floor
P_WEIGHT = 15
P_KD2, P_KZ2 = 16, 17  # quadratic drag (1/m), in the rotor plane and along body z
VP_N = 18

# --- wind state (WS_N floats) and constants (WP_N floats)
W_X = 0  # 3 gust components
W_W = 3  # 3 components of the total wind
W_I = 6  # next row of the normal block
WS_N = 7
WP_PHI, WP_A, WP_MEAN = 0, 3, 6
WP_N = 9

# --- inner-loop demand kinds (codes of sitl.interfaces.DemandKind; from 2 on, the vertical loop runs)
K_MOTORS_OFF, K_ATTITUDE_THROTTLE, K_ATTITUDE_CLIMB_RATE, K_LEVEL_HOLD, K_LAND = 0, 1, 2, 3, 4

# --- a demand to the inner loop, as queued (DEMAND_N floats)
D_KIND = 0
D_Q = 1  # 4: the attitude to track (normalised)
D_HAS_Q = 5  # 0.0: keep the attitude demanded before (motors off, or an invalid quaternion)
D_THROTTLE, D_CLIMB_CMD = 6, 7
DEMAND_N = 8

# --- inner-loop state (FS_N floats)
F_KIND = 0
F_QD = 1  # 4: the demanded attitude
F_THROTTLE = 5
F_CLIMB_CMD = 6
F_QT = 7  # 4: the shaped attitude target
F_WT = 11  # 3: its body rates
F_GYRO = 14  # 3: the filtered gyro
F_V_TGT, F_Z_TGT, F_CLIMB_I = 17, 18, 19
F_THROTTLE_OUT = 20
F_NO_DESCENT = 21
F_LANDED = 22
F_NOISE_I = 23  # next sample of the climb-rate noise block
F_AXIS = 24  # 3 × AXIS_STATE_N: the rate PIDs
AX_TGT, AX_ERR, AX_D_F, AX_PREV, AX_INTEG = 0, 1, 2, 3, 4
AXIS_STATE_N = 5
FS_N = F_AXIS + 3 * AXIS_STATE_N

# --- inner-loop constants (FP_N floats)
Q_DT = 0
Q_MAX_TQ = 1  # 3
Q_EXPO, Q_THR_SCALE, Q_HB, Q_TC = 4, 5, 6, 7
Q_ACC = 8  # 3: shaping acceleration limits
Q_KP = 11  # 3: attitude P
Q_SQRT_P = 14  # 1.0: sqrt-controller limited attitude P
Q_RMAX = 15  # 3: rate limits
Q_A_G = 18
Q_BOOST, Q_CLIMB_BOOST = 19, 20
Q_NOISE_STD, Q_CLIMB_ACC, Q_LEASH, Q_CLIMB_KPOS, Q_CLIMB_KP, Q_CLIMB_KI = 21, 22, 23, 24, 25, 26
Q_LAND_DETECT = 27
Q_AXIS = 28  # 3 × AXIS_PARAM_N
AP_P, AP_I, AP_D, AP_FF, AP_IMAX, AP_A_T, AP_A_E, AP_A_D, AP_DM = 0, 1, 2, 3, 4, 5, 6, 7, 8
AXIS_PARAM_N = 9
# the battery's sag: thrust per unit throttle falls by Q_SAG_RATE (fraction/s) from t = 0, to Q_SAG_MAX
Q_SAG_RATE = Q_AXIS + 3 * AXIS_PARAM_N
Q_SAG_MAX = Q_SAG_RATE + 1
FP_N = Q_SAG_MAX + 1


@njit(cache=True)
def _clip(x: float, lo: float, hi: float) -> float:
    """``x`` limited to ``[lo, hi]`` (a NaN passes through)."""
    return lo if x < lo else (hi if x > hi else x)


@njit(cache=True)
def _drag(u: float, k_1_s: float, k_1_m: float) -> float:
    """Drag acceleration along one body axis for air velocity ``u``: momentum ``k·u`` plus
    quadratic ``k₂·u·|u|`` (ArduPilot SITL's ``SIM_Frame``/``SIM_Motor`` law, per body axis)."""
    return k_1_s * u + k_1_m * u * abs(u)


@njit(cache=True)
def vehicle_step(
    s: F64,
    buf: F64,
    p: F64,
    cmd_thrust: float,
    cx: float,
    cy: float,
    cz: float,
    wn: float,
    we: float,
    wd: float,
) -> None:
    """Advance the vehicle state ``s`` by one fixed step of the rigid body and its motors, holding the
    commands and the wind (see ``sitl.vehicle.Vehicle``)."""
    dt = p[P_DT]
    # --- motors: delay line, then the exact first-order lag (mean over the step for the forces)
    t_cmd = cmd_thrust
    if t_cmd < 0.0:
        t_cmd = 0.0
    elif t_cmd > p[P_MAX_T]:
        t_cmd = p[P_MAX_T]
    mx = p[P_MAX_TX]
    cx = _clip(cx, -mx, mx)
    my = p[P_MAX_TY]
    cy = _clip(cy, -my, my)
    mz = p[P_MAX_TZ]
    cz = _clip(cz, -mz, mz)
    n_delay = int(p[P_N_DELAY])
    if n_delay > 0:
        i = int(s[V_BUF_I])
        ut, ux, uy, uz = buf[i, 0], buf[i, 1], buf[i, 2], buf[i, 3]
        buf[i, 0], buf[i, 1], buf[i, 2], buf[i, 3] = t_cmd, cx, cy, cz
        s[V_BUF_I] = i + 1 if i + 1 < n_delay else 0
    else:
        ut, ux, uy, uz = t_cmd, cx, cy, cz
    c = p[P_C_AVG]
    a = p[P_A_LAG]
    t0 = s[V_THRUST]
    thrust = ut + (t0 - ut) * c
    s[V_THRUST] = t0 + a * (ut - t0)
    tx0, ty0, tz0 = s[V_TX], s[V_TY], s[V_TZ]
    tqx = ux + (tx0 - ux) * c
    tqy = uy + (ty0 - uy) * c
    tqz = uz + (tz0 - uz) * c
    s[V_TX] = tx0 + a * (ux - tx0)
    s[V_TY] = ty0 + a * (uy - ty0)
    s[V_TZ] = tz0 + a * (uz - tz0)

    # --- translation: forces at the start-of-step attitude
    qw, qx, qy, qz = s[V_QW], s[V_QX], s[V_QY], s[V_QZ]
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
    s[V_WIND_N], s[V_WIND_E], s[V_WIND_D] = wn, we, wd
    vn, ve, vd = s[V_VN], s[V_VE], s[V_VD]
    an = vn - wn
    ae = ve - we
    ad = vd - wd
    kd, kd2 = p[P_KD], p[P_KD2]
    fx = -_drag(r00 * an + r10 * ae + r20 * ad, kd, kd2)
    fy = -_drag(r01 * an + r11 * ae + r21 * ad, kd, kd2)
    fz = -_drag(r02 * an + r12 * ae + r22 * ad, p[P_KZ], p[P_KZ2]) - thrust / p[P_M]
    acc_n = r00 * fx + r01 * fy + r02 * fz
    acc_e = r10 * fx + r11 * fy + r12 * fz
    acc_d = r20 * fx + r21 * fy + r22 * fz + GRAVITY_M_S2
    hdt2 = 0.5 * dt * dt
    s[V_PN] += vn * dt + acc_n * hdt2
    s[V_PE] += ve * dt + acc_e * hdt2
    s[V_PD] += vd * dt + acc_d * hdt2
    s[V_VN] = vn + acc_n * dt
    s[V_VE] = ve + acc_e * dt
    s[V_VD] = vd + acc_d * dt

    # --- rotation: Euler's equations (midpoint rule), then the exact exponential of the mean rate
    w0x, w0y, w0z = s[V_WX], s[V_WY], s[V_WZ]
    ix, iy, iz = p[P_IX], p[P_IY], p[P_IZ]
    hdt = 0.5 * dt
    hx = w0x + hdt * (tqx - (iz - iy) * w0y * w0z) / ix
    hy = w0y + hdt * (tqy - (ix - iz) * w0z * w0x) / iy
    hz = w0z + hdt * (tqz - (iy - ix) * w0x * w0y) / iz
    w1x = w0x + dt * (tqx - (iz - iy) * hy * hz) / ix
    w1y = w0y + dt * (tqy - (ix - iz) * hz * hx) / iy
    w1z = w0z + dt * (tqz - (iy - ix) * hx * hy) / iz
    s[V_WX], s[V_WY], s[V_WZ] = w1x, w1y, w1z
    ox = 0.5 * (w0x + w1x)
    oy = 0.5 * (w0y + w1y)
    oz = 0.5 * (w0z + w1z)
    rate = math.sqrt(ox * ox + oy * oy + oz * oz)
    half = 0.5 * rate * dt
    if half > 1e-9:
        dw = math.cos(half)
        sn = math.sin(half) / rate
    else:
        dw = 1.0 - 0.5 * half * half
        sn = 0.5 * dt
    dx, dy, dz = ox * sn, oy * sn, oz * sn
    nw = qw * dw - qx * dx - qy * dy - qz * dz
    nx = qw * dx + qx * dw + qy * dz - qz * dy
    ny = qw * dy - qx * dz + qy * dw + qz * dx
    nz = qw * dz + qx * dy - qy * dx + qz * dw
    inv = 1.0 / math.sqrt(nw * nw + nx * nx + ny * ny + nz * nz)
    s[V_QW], s[V_QX], s[V_QY], s[V_QZ] = nw * inv, nx * inv, ny * inv, nz * inv
    s[V_T] += dt

    g = p[P_GROUND]
    if not math.isnan(g):
        if s[V_PD] >= g:
            # rest on the floor: stop there, keep only an upward push (no friction, no bounce)
            s[V_PD] = g
            s[V_VD] = min(s[V_VD], 0.0)
            s[V_VN] = 0.0
            s[V_VE] = 0.0
            qx, qy = s[V_QX], s[V_QY]
            lifting = s[V_THRUST] * (1.0 - 2.0 * (qx * qx + qy * qy)) > p[P_WEIGHT]
            s[V_ON_GROUND] = 0.0 if lifting else 1.0
            if not lifting:
                s[V_WX] = 0.0
                s[V_WY] = 0.0
                s[V_WZ] = 0.0
        else:
            s[V_ON_GROUND] = 0.0


@njit(cache=True)
def specific_force(s: F64, p: F64, out: F64) -> None:
    """What a perfect accelerometer reads in the state ``s`` (body FRD, m/s²), written to ``out``."""
    qw, qx, qy, qz = s[V_QW], s[V_QX], s[V_QY], s[V_QZ]
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    if s[V_ON_GROUND] != 0.0:
        # at rest: the reaction cancels gravity, f = Rᵀ (0, 0, −g)
        out[0] = -GRAVITY_M_S2 * r20
        out[1] = -GRAVITY_M_S2 * r21
        out[2] = -GRAVITY_M_S2 * r22
        return
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    an = s[V_VN] - s[V_WIND_N]
    ae = s[V_VE] - s[V_WIND_E]
    ad = s[V_VD] - s[V_WIND_D]
    kd, kd2 = p[P_KD], p[P_KD2]
    out[0] = -_drag(r00 * an + r10 * ae + r20 * ad, kd, kd2)
    out[1] = -_drag(r01 * an + r11 * ae + r21 * ad, kd, kd2)
    out[2] = -_drag(r02 * an + r12 * ae + r22 * ad, p[P_KZ], p[P_KZ2]) - s[V_THRUST] / p[P_M]


@njit(cache=True)
def _wind_update(s: F64, p: F64, block: F64) -> None:
    """One Gauss–Markov step of the gusts from the next row of ``block`` (see ``sitl.wind.Wind``)."""
    i = int(s[W_I])
    s[W_I] = i + 1
    for k in range(3):
        x = p[WP_PHI + k] * s[W_X + k] + p[WP_A + k] * block[i, k]
        s[W_X + k] = x
        s[W_W + k] = p[WP_MEAN + k] + x


@njit(cache=True)
def wind_step(s: F64, p: F64, block: F64) -> tuple[float, float, float]:
    """Advance the wind state ``s`` by one step; the new wind (NED, m/s)."""
    _wind_update(s, p, block)
    return s[W_W], s[W_W + 1], s[W_W + 2]


@njit(cache=True)
def _rotation_vector(
    aw: float, ax: float, ay: float, az: float, bw: float, bx: float, by: float, bz: float
) -> tuple[float, float, float]:
    """The rotation ``conj(a) ⊗ b`` as a rotation vector in ``a``'s frame, the shorter way round."""
    ew = aw * bw + ax * bx + ay * by + az * bz
    ex = aw * bx - ax * bw - ay * bz + az * by
    ey = aw * by + ax * bz - ay * bw - az * bx
    ez = aw * bz - ax * by + ay * bx - az * bw
    if ew < 0.0:
        ew, ex, ey, ez = -ew, -ex, -ey, -ez
    sn = math.sqrt(ex * ex + ey * ey + ez * ez)
    k = 2.0 * math.atan2(sn, ew) / sn if sn > 1e-12 else 2.0
    return ex * k, ey * k, ez * k


@njit(cache=True)
def _sqrt_controller(error: float, p: float, accel_max: float, dt: float) -> float:
    """ArduPilot's ``sqrt_controller``: linear ``p·error`` near zero, constant deceleration beyond."""
    if accel_max <= 0.0:
        rate = p * error
    else:
        linear = accel_max / (p * p)
        if error > linear:
            rate = math.sqrt(2.0 * accel_max * (error - 0.5 * linear))
        elif error < -linear:
            rate = -math.sqrt(2.0 * accel_max * (-error - 0.5 * linear))
        else:
            rate = p * error
    lim = abs(error) / dt
    return _clip(rate, -lim, lim)


@njit(cache=True)
def _axis_update(s: F64, p: F64, axis: int, target: float, measured: float, dt: float) -> float:
    """One rate-PID step of ``axis``; the normalised actuator demand (unclipped)."""
    a = F_AXIS + axis * AXIS_STATE_N
    b = Q_AXIS + axis * AXIS_PARAM_N
    tgt = s[a + AX_TGT] + p[b + AP_A_T] * (target - s[a + AX_TGT])
    s[a + AX_TGT] = tgt
    err = s[a + AX_ERR] + p[b + AP_A_E] * ((tgt - measured) - s[a + AX_ERR])
    s[a + AX_ERR] = err
    src = -measured if p[b + AP_DM] != 0.0 else err
    s[a + AX_D_F] += p[b + AP_A_D] * ((src - s[a + AX_PREV]) / dt - s[a + AX_D_F])
    s[a + AX_PREV] = src
    integ = s[a + AX_INTEG] + p[b + AP_I] * err * dt
    imax = p[b + AP_IMAX]
    s[a + AX_INTEG] = _clip(integ, -imax, imax)
    return p[b + AP_P] * err + s[a + AX_INTEG] + p[b + AP_D] * s[a + AX_D_F] + p[b + AP_FF] * tgt


@njit(cache=True)
def _shape_axis(s: F64, p: F64, axis: int, error: float, p_tc: float, dt: float) -> None:
    """Input shaping of one axis: the target's body rate toward ``error``, acceleration limited."""
    a = p[Q_ACC + axis]
    desired = _sqrt_controller(error, p_tc, a, dt)
    if a > 0.0:
        w = s[F_WT + axis]
        desired = _clip(desired, w - a * dt, w + a * dt)
    s[F_WT + axis] = desired


@njit(cache=True)
def _axis_torque(s: F64, p: F64, axis: int, error: float, sqrt_limited: bool, dt: float) -> float:
    """Attitude P of one axis (plus the target's feed-forward rate) → rate PID → torque (N·m)."""
    if sqrt_limited:
        # ArduPilot limits the correction's deceleration to half the shaping acceleration
        r_sp = _sqrt_controller(error, p[Q_KP + axis], 0.5 * p[Q_ACC + axis], dt) + s[F_WT + axis]
    else:
        r_sp = p[Q_KP + axis] * error + s[F_WT + axis]
    lim = p[Q_RMAX + axis]
    if lim > 0.0:
        r_sp = _clip(r_sp, -lim, lim)
    u = _axis_update(s, p, axis, r_sp, s[F_GYRO + axis], dt)
    return _clip(u, -1.0, 1.0) * p[Q_MAX_TQ + axis]


@njit(cache=True)
def reset_loops(s: F64, qw: float, qx: float, qy: float, qz: float) -> None:
    """Put the attitude target at ``q`` with zero rates and zero every rate-PID filter and integrator."""
    s[F_QT], s[F_QT + 1], s[F_QT + 2], s[F_QT + 3] = qw, qx, qy, qz
    for i in range(3):
        s[F_WT + i] = 0.0
    for i in range(3 * AXIS_STATE_N):
        s[F_AXIS + i] = 0.0


@njit(cache=True)
def apply_demand(s: F64, p: F64, demand: F64, body: F64) -> None:
    """Make ``demand`` the current one, on the vehicle state ``body`` (bumpless where the autopilots are)."""
    kind = int(demand[D_KIND])
    was = int(s[F_KIND])
    if demand[D_HAS_Q] != 0.0:
        for i in range(4):
            s[F_QD + i] = demand[D_Q + i]
    s[F_THROTTLE] = demand[D_THROTTLE]
    s[F_CLIMB_CMD] = demand[D_CLIMB_CMD]
    if kind >= K_ATTITUDE_CLIMB_RATE and was < K_ATTITUDE_CLIMB_RATE:
        # as ArduPilot's init_z_controller: start from the present throttle and climb rate
        s[F_CLIMB_I] = s[F_THROTTLE_OUT] - p[Q_HB]
        s[F_V_TGT] = -body[V_VD]
        s[F_Z_TGT] = body[V_PD]
        s[F_NO_DESCENT] = 0.0
    if was == K_MOTORS_OFF and kind != K_MOTORS_OFF:
        # arming: the target starts at the present attitude, the loops from rest
        reset_loops(s, body[V_QW], body[V_QX], body[V_QY], body[V_QZ])
        s[F_LANDED] = 0.0
    s[F_KIND] = kind


@njit(cache=True)
def needs_noise(s: F64, p: F64) -> bool:
    """Whether the next inner-loop step draws a climb-rate noise sample (the vertical loop runs)."""
    return p[Q_NOISE_STD] > 0.0 and int(s[F_KIND]) >= K_ATTITUDE_CLIMB_RATE


@njit(cache=True)
def _climb_loop(s: F64, p: F64, noise: F64, pd: float, vd: float, cos_tgt: float, dt: float) -> float:
    """Altitude P → climb-rate PI with believed-hover feed-forward; also runs the land detector."""
    v_meas = -vd
    std = p[Q_NOISE_STD]
    if std > 0.0:
        i = int(s[F_NOISE_I])
        s[F_NOISE_I] = i + 1
        v_meas += std * noise[i]
    cmd = s[F_CLIMB_CMD]
    step = p[Q_CLIMB_ACC] * dt
    dv = _clip(cmd - s[F_V_TGT], -step, step)
    v_tgt = s[F_V_TGT] + dv
    s[F_V_TGT] = v_tgt
    # the altitude target moves with the shaped climb rate, kept within a leash of the vehicle
    z_tgt = s[F_Z_TGT] - v_tgt * dt
    leash = p[Q_LEASH]
    z_tgt = _clip(z_tgt, pd - leash, pd + leash)
    s[F_Z_TGT] = z_tgt
    err = v_tgt + p[Q_CLIMB_KPOS] * (pd - z_tgt) - v_meas
    hb = p[Q_HB]
    scale = hb / GRAVITY_M_S2  # throttle per m/s² as the autopilot believes
    thr = hb + scale * (p[Q_CLIMB_KP] * err + dv / dt) + s[F_CLIMB_I]
    if p[Q_CLIMB_BOOST] != 0.0:
        thr /= cos_tgt
    # integrate unless saturated in the same direction (anti-windup)
    if not ((thr >= 1.0 and err > 0.0) or (thr <= 0.0 and err < 0.0)):
        s[F_CLIMB_I] += scale * p[Q_CLIMB_KI] * err * dt
    if int(s[F_KIND]) == K_LAND:
        if v_meas > 0.5 * cmd:  # not descending at half the asked rate
            s[F_NO_DESCENT] += dt
            if s[F_NO_DESCENT] >= p[Q_LAND_DETECT]:
                s[F_LANDED] = 1.0
                s[F_KIND] = K_MOTORS_OFF
        else:
            s[F_NO_DESCENT] = 0.0
    return thr


@njit(cache=True)
def fc_step(s: F64, p: F64, body: F64, noise: F64) -> tuple[float, float, float, float]:
    """One inner-loop step on the vehicle state ``body``: thrust (N) and body torque (N·m) to hold."""
    dt = p[Q_DT]
    qw, qx, qy, qz = body[V_QW], body[V_QX], body[V_QY], body[V_QZ]
    a_g = p[Q_A_G]
    s[F_GYRO] += a_g * (body[V_WX] - s[F_GYRO])
    s[F_GYRO + 1] += a_g * (body[V_WY] - s[F_GYRO + 1])
    s[F_GYRO + 2] += a_g * (body[V_WZ] - s[F_GYRO + 2])
    kind = int(s[F_KIND])
    if kind == K_MOTORS_OFF:
        reset_loops(s, qw, qx, qy, qz)
        s[F_THROTTLE_OUT] = 0.0
        return 0.0, 0.0, 0.0, 0.0

    # --- input shaping: move the target toward the demand (ArduPilot input_quaternion)
    dw, dx, dy, dz = s[F_QD], s[F_QD + 1], s[F_QD + 2], s[F_QD + 3]
    tw, tx, ty, tz = s[F_QT], s[F_QT + 1], s[F_QT + 2], s[F_QT + 3]
    tc = p[Q_TC]
    if tc > 0.0:
        # error rotation conj(target) ⊗ demand, as a rotation vector in the target frame
        ex, ey, ez = _rotation_vector(tw, tx, ty, tz, dw, dx, dy, dz)
        p_tc = 1.0 / tc
        _shape_axis(s, p, 0, ex, p_tc, dt)
        _shape_axis(s, p, 1, ey, p_tc, dt)
        _shape_axis(s, p, 2, ez, p_tc, dt)
        # integrate the target by its body rates (exact exponential)
        ox, oy, oz = s[F_WT], s[F_WT + 1], s[F_WT + 2]
        rate = math.sqrt(ox * ox + oy * oy + oz * oz)
        half = 0.5 * rate * dt
        if half > 1e-12:
            cw = math.cos(half)
            sr = math.sin(half) / rate
            rx, ry, rz = ox * sr, oy * sr, oz * sr
            tw, tx, ty, tz = (
                tw * cw - tx * rx - ty * ry - tz * rz,
                tw * rx + tx * cw + ty * rz - tz * ry,
                tw * ry - tx * rz + ty * cw + tz * rx,
                tw * rz + tx * ry - ty * rx + tz * cw,
            )
            inv = 1.0 / math.sqrt(tw * tw + tx * tx + ty * ty + tz * tz)
            tw, tx, ty, tz = tw * inv, tx * inv, ty * inv, tz * inv
    else:
        tw, tx, ty, tz = dw, dx, dy, dz
    s[F_QT], s[F_QT + 1], s[F_QT + 2], s[F_QT + 3] = tw, tx, ty, tz

    # --- attitude P: error conj(q) ⊗ target as a body rotation vector, plus feed-forward
    ex, ey, ez = _rotation_vector(qw, qx, qy, qz, tw, tx, ty, tz)
    sqrt_limited = p[Q_SQRT_P] != 0.0 and tc > 0.0
    torque_x = _axis_torque(s, p, 0, ex, sqrt_limited, dt)
    torque_y = _axis_torque(s, p, 1, ey, sqrt_limited, dt)
    torque_z = _axis_torque(s, p, 2, ez, sqrt_limited, dt)

    # --- collective: throttle directly, or the vertical velocity loop
    cos_tgt = 1.0 - 2.0 * (tx * tx + ty * ty)
    cos_tgt = 0.1 if cos_tgt < 0.1 else cos_tgt
    if kind == K_ATTITUDE_THROTTLE:
        thr = s[F_THROTTLE]
        if p[Q_BOOST] != 0.0:
            cos_act = 1.0 - 2.0 * (qx * qx + qy * qy)
            inverted = min(max(10.0 * cos_act, 0.0), 1.0)
            thr = thr * inverted / cos_tgt
    else:
        thr = _climb_loop(s, p, noise, body[V_PD], body[V_VD], cos_tgt, dt)
    thr = 0.0 if thr < 0.0 else (1.0 if thr > 1.0 else thr)
    s[F_THROTTLE_OUT] = thr
    e = p[Q_EXPO]
    thrust = p[Q_THR_SCALE] * ((1.0 - e) * thr + e * thr * thr) * battery_factor(p, body[V_T])
    return thrust, torque_x, torque_y, torque_z


@njit(cache=True)
def battery_factor(p: F64, t_s: float) -> float:
    """The thrust per unit throttle at ``t_s`` as a fraction of the fresh pack's (1 before t = 0)."""
    sag = p[Q_SAG_RATE] * t_s if t_s > 0.0 else 0.0
    return 1.0 - (sag if sag < p[Q_SAG_MAX] else p[Q_SAG_MAX])


@njit(cache=True)
def advance(
    n_steps: int,
    stop_before_s: float,
    stop_after_s: float,
    origin_n: float,
    origin_e: float,
    origin_d: float,
    stop_beyond_m: float,
    demand_due_s: float,
    demand: F64,
    next_due_s: float,
    vs: F64,
    vbuf: F64,
    vp: F64,
    fs: F64,
    fp: F64,
    fc_noise: F64,
    ws: F64,
    wp: F64,
    wind_block: F64,
) -> tuple[int, bool, bool]:
    """Up to ``n_steps`` plant steps (inner loop → wind → vehicle): ``(steps, ended, applied)``.

    The first step is always taken. Before each later one, starting at ``t``, it stops if
    ``t + 1e-9 ≥ stop_before_s``; it applies the queued ``demand`` once ``demand_due_s ≤ t + 1e-9``
    (``applied``), then stops if the demand queued after it is due as well (``next_due_s``) or if
    the step would need a fresh block of inner-loop or wind noise. After a step it stops
    (``ended``) if the step ends at ``t`` with ``t + 1e-12 ≥ stop_after_s``, or with the vehicle
    not within ``stop_beyond_m`` of the origin (as ``beyond``, hence also on a non-finite state).
    """
    applied = False
    for k in range(n_steps):
        if k > 0:
            t = vs[V_T]
            if t + 1e-9 >= stop_before_s:
                return k, False, applied
            if not applied and demand_due_s <= t + 1e-9:
                apply_demand(fs, fp, demand, vs)
                applied = True
            if applied and next_due_s <= t + 1e-9:
                return k, False, applied
            if needs_noise(fs, fp) and fs[F_NOISE_I] >= fc_noise.shape[0]:
                return k, False, applied
            if ws[W_I] >= wind_block.shape[0]:
                return k, False, applied
        thrust, tx, ty, tz = fc_step(fs, fp, vs, fc_noise)
        _wind_update(ws, wp, wind_block)
        vehicle_step(vs, vbuf, vp, thrust, tx, ty, tz, ws[W_W], ws[W_W + 1], ws[W_W + 2])
        if vs[V_T] + 1e-12 >= stop_after_s or beyond(
            vs[V_PN], vs[V_PE], vs[V_PD], origin_n, origin_e, origin_d, stop_beyond_m
        ):
            return k + 1, True, applied
    return n_steps, False, applied


@njit(cache=True)
def beyond(pn: float, pe: float, pd: float, on: float, oe: float, od: float, distance_m: float) -> bool:
    """Whether ``p`` is not within ``distance_m`` of ``o`` (true for a non-finite ``p``)."""
    dn, de, dd = pn - on, pe - oe, pd - od
    return not (dn * dn + de * de + dd * dd < distance_m * distance_m)
