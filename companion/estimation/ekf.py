"""Error-state EKF on filterpy: attitude, gyro bias, NED velocity, height, baro and accel biases.

Nominal state ``(q, b_g, v, p_d, b_baro, b_a)``: attitude (body → NED), gyro bias (FRD), NED
velocity, down position of the NED origin frame, barometer altitude bias, accelerometer bias (FRD).
Error state (14; 16 with the horizontal wind ``w``, ``estimate_wind``, see "Observability"):
``δx = (δθ, δb_g, δv, δp_d, δb_baro, δb_a[, δw])`` with the multiplicative, body-frame
attitude error ``R_true = R · exp(δθ×)``; after every correction the error is injected into the
nominal state and reset to zero (Solà 2017, "Quaternion kinematics for the error-state Kalman
filter", §6–7). ``filterpy.kalman.ExtendedKalmanFilter`` holds the error state ``x`` (zero between
corrections) and its covariance ``P``; the algebra is written out here, not left to filterpy's
``predict``/``update`` (whose temporaries, copies and general inverse cost several times the
filter itself at 200 Hz): ``P ← F P Fᵀ + Q`` with ``F`` filled in place (identity but for 34
entries), symmetrised; the update ``K = P Hᵀ S⁻¹`` (``S⁻¹`` in closed form for the one- and
two-row baro and drag updates), in the Joseph form ``(I − KH) P (I − KH)ᵀ + K R Kᵀ``, with the
reset ``P ← G P Gᵀ`` folded into it. The nominal state is kept as floats. The equivalence test
(``tests/companion/estimation/test_ekf_equivalence.py``) holds all of it to the plain dense form.

Process model, at IMU rate (the rotor-drag model of the paper's experiments, §7; Leishman, Macdonald,
Beard & McLain 2014, "Quadrotors and accelerometers"):

    Ṙ = R (ω_m − b_g)×,   v̇ = R a_b + g e3,   a_b = (D(V_x), D(V_y), f_z − b_az),   V = Rᵀ (v − w),
    ṗ_d = v_d,   ḃ_g, ḃ_a, ḃ_baro, ẇ: random walks   (w = 0 without the wind state),

with the rotor-plane drag per body axis ``D(V) = −k V − (ρ / 2B) V |V|``: the rotors' momentum drag
(linear, ``k``) and the body's bluff drag (quadratic, ballistic coefficient ``B`` = mass / (C_d A),
ArduPilot's ``EK3_DRAG_BCOEF``; ``ρ`` the air density from the barometer, ISA temperature). ``B``
off (0, the default) leaves the linear model of the paper's experiments.

The accelerometer's body z axis is the collective-thrust input: ``f_z = −T/m − k_z V_z`` with the
thrust unknown, so ``f_z − b_az`` is integrated as measured (``T/m`` is reported as
``thrust_accel_m_s2``, using the vertical drag ``k_z``). Its x and y axes are *not* integrated:
they are the drag measurement ``f_xy = D(V_xy) + b_a,xy``, which makes the body-frame horizontal
velocity observable without GPS, and the roll/pitch (and their gyro biases) observable through
the velocity dynamics ``v̇_xy ≈ g·tilt + D(v_xy)``.

Observability, what the filter cannot know by itself (see the tests for the figures):
- yaw and the gyro's z bias: no heading reference; ``update_at_rest`` (gyro reads its bias) or the
  autopilot's attitude fix them; otherwise yaw drifts with the residual z bias;
- the accelerometer's x/y bias, in flight too (an autopilot's bias-corrected stream keeps residual
  offsets, PX4's 0.1–0.3 m/s², and a start in the air has no rest to learn them at). The drag reads
  ``f = −k V + b``: the bias is observable against a velocity known otherwise, and only then. Here
  that is (1) the velocity dynamics with the tilt known absolutely — the autopilot's attitude fused
  (``fuse_autopilot_attitude``, as the companion always runs): ``v̇ = g·tilt − k v`` gives the
  velocity the drag is read against, and the bias follows within a few of the drag's time constants
  ``1/k``; or (2) a known velocity: at rest (``update_at_rest``), the autopilot's
  (``fuse_autopilot_velocity``), the one the filter was started with (its sigma
  ``initial_velocity_std_m_s``). Without either, the combination (tilt ``ε``, bias ``g ε``,
  velocity ``g ε/k``) reads the same in the drag and in the dynamics: it is unobservable, and the
  filter's sigmas on it stay what its priors allow (a bias ``b`` left unknown biases the velocity by
  ``b/k``: 0.27 m/s² → 0.69 m/s). What case (1) cannot remove: an error ``e`` of the autopilot's
  own tilt is taken as a bias ``g e``, and the velocity is off by ``g e/k`` (PX4's 0.8° of roll →
  0.35 m/s); only a velocity reference of the companion's own — the flow ``w = v/d`` with the
  height over a known floor, not fused here — would separate it. A bias that changes in flight is
  followed as fast as ``accel_bias_xy_random_walk_m_s3_rt_hz`` lets it: the time constant is
  ``σ_b²/q²``, with ``σ_b ≈ k σ_v`` what the drag leaves of it (≈ 5 s with SIH's noise);
- baro bias against height: separated only by the initial height (the first baro sample is
  aligned to it); the bias then drifts as the random walk allows;
- wind: the drag measures the *air-relative* velocity ``Rᵀ(v − w)``. Without the wind state
  (``estimate_wind`` off, the default) the filter's ``v`` is that air velocity, and a law flown on
  it in a steady wind misses its distance by ``(v* − w_along)/v*``. With it, ``w`` (NED x, y, a
  random walk; no vertical wind) is a state, ``v`` is over the ground, and what observes ``w`` is
  whatever fixes the ground velocity: the autopilot's (``fuse_autopilot_velocity``), or without GPS
  the average flows (``update_flow``). An aperture's flow is ``v/d`` with ``d`` unknown: its
  *direction* is the ground velocity's, ``E v = 0`` for the two directions ``E`` across it, whatever
  ``d``. A known ground velocity fixes the wind at once through the drag: a start at rest
  (``update_at_rest``: v = 0) reads the wind in the first flight samples' drag (landed, the
  wind is decoupled: the ground holds the vehicle; samples that still read no drag after the rest
  pin it to calm, and the gate recovery of the drag reopens it). From there the flows keep it.
  With the vertical velocity known from the barometer, the flows fix the ground velocity
  when, and only when, the flow has a component along the vertical that the noise does not drown:
  - across the track (the wind component normal to the ground velocity): by the horizontal
    direction of the flow (``σ ≈ d σ_w`` per flow), fused only while the speed along the track is
    known (``flow_track_max_along_std_m_s``): otherwise its update drives that speed, to second
    order, away without bound (a bearing-only filter's range drift);
  - along the track: only through the flow's elevation, ``v_along = v_d · w_along / w_d``, i.e.
    with vertical motion; per flow ``σ ≈ d σ_w |v_along| / |v_d|``: at ``d`` = 1.5 m, ``σ_w`` =
    0.02 1/s, 0.3 m/s forward, a climb of 0.1 m/s gives 0.09 m/s a flow; fused only while the
    flow's vertical part and the estimated climb rate are beyond ``flow_elevation_sigmas`` of
    their noise (level, the elevation is a ratio of two noises). In a steady level cruise over a
    flat floor there is none: the along-track wind's sigma then grows as its random walk says and
    the estimate stays where the last excitation left it (nothing diverges: the drag still fixes
    the air velocity; ``test_ekf_wind``). The excitation is the law's own
    transients (engagement, a step, a gust's height error) or a deliberate one,
    ``companion.pipeline.HeightExcitation`` (the set-point distance ``d* (1 + a sin 2πt/T)``);
  - the surface: the flow is parallel to ``v`` only when the aperture is centred on the surface's
    normal (eq 10): a downward aperture over a flat floor. Over a surface tilted by ``α̃`` against
    the aperture's axis (a ramp under a downward aperture, a wall beside it: eq 12)
    ``ŵ = R̂t Λ⁻¹ Λ̂ R̂tᵀ v/d`` is not along ``v``: its elevation is off by an angle of the order of
    ``α̃``, which the along-track speed is read from, so the along-track wind is biased there by a
    good part of the speed (the cross-track part of a downward aperture over a ramp along the
    track is not turned). Not handled: every full-view flow is fused (``companion.pipeline``);
  - a flow against the estimate (``û·w ≤ 0``) is refused: a wind estimate wrong by more than the
    speed along the track is not corrected by the flows alone (the start at rest, or within
    ``initial_wind_std_m_s`` of a calm start, keeps it from there).

The IMU's noise: measured from its samples (``companion.estimation.imu_noise``: per axis, the
spread about the mean at rest, of the second differences in flight, averaged over
``imu_noise_time_constant_s``), or taken as configured (``imu_noise``). Measured, each axis's
variance per sample, bounded below by the configured density's (a quiet IMU is filtered as it was)
and above by ``max_*_noise_std``, becomes the drag and at-rest updates' ``R`` (plus the drag's model
error) and the gyro's and the accelerometer z's process noise (``σ² dt``): with an airframe's
vibration (PX4 SIH armed: 0.5 / 1.7 / 1.4 m/s² per sample, a hundred times the datasheet) the drag
update passes its gate as a consistent filter's does, instead of being rejected 19 times in 20.

Robustness: every input is checked (shape, finiteness, sensor range, timestamps, and for the IMU a
jump from the previous sample that the airframe cannot make); a bad sample is rejected and counted
and leaves the state untouched; innovations beyond a χ² gate are rejected too. After
``gate_override_count`` consecutive rejections of one channel the filter takes it that its own state
is wrong, not the sensor: it widens the sigma of the states that channel observes most directly
(velocity for the drag, height for the baro, ...) toward what the innovation asks, but never beyond
a ceiling of its own (``recovery_*_std``), and if the innovation is still beyond one sigma, fuses
the sample as if its noise were what the innovation says (``R' = R + (c − 1) S'``, ``c = d²/m``:
``S'' = c S'``), and keeps doing so for each sample of that channel until one passes the gate again,
so the filter cannot lock itself out. A forced re-fusion thus moves no state by more than ``√m`` of
its widened sigma (``|δx_i| ≤ σ_i √(yᵀ S''⁻¹ y)``): a sensor noisier than the filter believes
cannot throw the state anywhere (a widening without a ceiling, on the drag, which does not observe
the vertical velocity, once sent v_D to −133 m/s with a sigma of 755 m/s in 40 ms).

Plausibility: finite is not enough. ``implausibility(state, config)`` says when an estimate cannot
be the vehicle's — faster than ``max_speed_m_s``, or a velocity or tilt sigma above its ceiling (a
covariance that blew up) — and the core never flies such an estimate (``companion.pipeline``).

Time is only ever taken from the samples; nothing here reads a clock or draws random numbers, so
the same inputs give the same outputs.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, fields

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from numpy.typing import ArrayLike, NDArray
from scipy.special import gammainccinv

from companion.atmosphere import (
    ISA_SEA_LEVEL_PRESSURE_PA,
    ISA_SEA_LEVEL_TEMPERATURE_K,
    isa_altitude_m,
    isa_density_kg_m3,
    isa_pressure_pa,
)
from companion.errors import ConfigError
from companion.estimation.imu_noise import ImuNoise, ImuNoiseEstimator
from companion.estimation.state_history import (
    Float4,
    StateHistory,
    quat_conj,
    quat_exp,
    quat_log,
    quat_mul,
    quat_mul_exp,
    quat_to_matrix,
    quat_unit,
)
from companion.geometry import GRAVITY_M_S2, Float3, Mat3, Quat, Vec3, euler_to_quat, float3
from companion.measurements import BaroSample, ImuSample

N_ERR = 14  # without the wind state; with it (``estimate_wind``) two more, WIND
TH, BG, VEL, PD, BB, BA = slice(0, 3), slice(3, 6), slice(6, 9), 9, 10, slice(11, 14)
WIND = slice(14, 16)
N_ERR_WIND = 16
_TIME_EPS_S = 1e-9
_MAX_SPEED_M_S = 100.0  # an autopilot velocity beyond this is out of range
_MAX_FLOW_1_S = 50.0  # an average flow beyond this is out of range (the tracker's own bound is lower)
# the distance a flow direction's noise is scaled with (|v|/|w|), bounded: at hover |v| says nothing
_FLOW_MIN_DISTANCE_M = 0.3
_FLOW_MAX_DISTANCE_M = 50.0
_BARO_PA_PER_M = 12.0  # |dp/dh| at sea level (ISA), for the default noise figures below
_EYE3 = np.eye(3)
# the measured IMU noise refreshes R and Q at each of the first samples once it rests on a few (until
# then R is the ceiling's), then every so many
_NOISE_MIN_SAMPLES = 8
_NOISE_WARM_UP = 32
_NOISE_REFRESH = 16
_NAN3: Float3 = (math.nan, math.nan, math.nan)
Float2 = tuple[float, float]
Float9 = tuple[float, float, float, float, float, float, float, float, float]


def _flat_indices(entries: list[tuple[int, int]], columns: int = N_ERR) -> NDArray[np.intp]:
    """Row-major flat indices of ``(row, column)`` entries of a matrix of ``columns`` columns."""
    return np.array([r * columns + c for r, c in entries], dtype=np.intp)


# the entries of F the IMU step writes, in the order _propagate lists them: F[θ,θ], F[θ,b_g], then
# per velocity row F[v,θ], F[v,v], F[v,b_az]; last F[p_d,v_d]
_F_ENTRIES = (
    [(i, j) for i in range(3) for j in range(3)]
    + [(0, 3), (1, 4), (2, 5)]
    + [(6 + i, j) for i in range(3) for j in (0, 1, 2, 6, 7, 8, 13)]
    + [(PD, 8)]
)
_F_IDX = _flat_indices(_F_ENTRIES)
# the entries of the aided prediction's F (``Ekf.set_velocity_aided``), in the order
# ``_propagate_aided`` lists them: F[θ,θ], F[θ,b_g], per velocity row F[v,θ] and F[v,b_a]; F[p_d,v_d]
# (with the wind state too: the accelerometer integrated, the velocity does not depend on the wind)
_F_AIDED_ENTRIES = (
    [(i, j) for i in range(3) for j in range(3)]
    + [(0, 3), (1, 4), (2, 5)]
    + [(6 + i, j) for i in range(3) for j in (0, 1, 2, 11, 12, 13)]
    + [(PD, 8)]
)
_F_AIDED_IDX = _flat_indices(_F_AIDED_ENTRIES)
_QVEL_ENTRIES = [(6 + i, 6 + j) for i in range(3) for j in range(3)]
_QVEL_IDX = _flat_indices(_QVEL_ENTRIES)  # Q[v,v]
_G_ENTRIES = [(0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1)]
_G_IDX = _flat_indices(_G_ENTRIES)  # G[θ,θ] off the diagonal
# in the channels' [H | I] (N_ERR + rows columns): the drag's H[:, θ] and H[:, v]; at rest H[6:9, θ]
_HACCEL_ENTRIES = [(0, 1), (0, 2), (0, 6), (0, 7), (0, 8), (1, 0), (1, 2), (1, 6), (1, 7), (1, 8)]
_HACCEL_IDX = _flat_indices(_HACCEL_ENTRIES, N_ERR + 2)
_HREST_ENTRIES = [(6, 1), (6, 2), (7, 0), (7, 2), (8, 0), (8, 1)]
_HREST_IDX = _flat_indices(_HREST_ENTRIES, N_ERR + 9)
# the same with the wind state (N_ERR_WIND columns), and the wind's own entries: F[v,w] (velocity
# rows, wind columns) and the drag's H[:, w]
_F_IDX_W = _flat_indices(_F_ENTRIES + [(6 + i, 14 + j) for i in range(3) for j in range(2)], N_ERR_WIND)
_QVEL_IDX_W = _flat_indices(_QVEL_ENTRIES, N_ERR_WIND)
_G_IDX_W = _flat_indices(_G_ENTRIES, N_ERR_WIND)
_HACCEL_IDX_W = _flat_indices([*_HACCEL_ENTRIES, (0, 14), (0, 15), (1, 14), (1, 15)], N_ERR_WIND + 2)
_HREST_IDX_W = _flat_indices(_HREST_ENTRIES, N_ERR_WIND + 9)
_F_AIDED_IDX_W = _flat_indices(_F_AIDED_ENTRIES, N_ERR_WIND)


class _Fusion:
    """One channel's preallocated update matrices (``m`` rows, noise ``R``), constant parts set here.

    ``Hx = [H | I]`` (the channel writes its ``H`` entries into it), ``M = diag(P, R)`` (``P``
    copied in at each update) and ``E = [I | 0]``: ``Hx M Hxᵀ = H P Hᵀ + R = S``,
    ``M Hxᵀ = [P Hᵀ; R]``, and with ``W = G (E − K Hx) = [G (I − KH) | −GK]``,
    ``W M Wᵀ = G [(I − KH) P (I − KH)ᵀ + K R Kᵀ] Gᵀ``: the Joseph form and the reset in two products.
    """

    __slots__ = ("E", "Hx", "Hx_flat", "M", "m")

    def __init__(self, R: NDArray[np.float64], n_err: int = N_ERR) -> None:
        m = R.shape[0]
        n = n_err + m
        self.m = m
        self.Hx = np.zeros((m, n))
        self.Hx[:, n_err:] = np.eye(m)
        self.Hx_flat = self.Hx.reshape(-1)  # a view: Hx is contiguous
        self.M = np.zeros((n, n))
        self.M[n_err:, n_err:] = R
        self.E = np.eye(n_err, n)


def _rot(q: Float4) -> Float9:
    """``quat_to_matrix(q)`` as nine floats, row by row."""
    w, x, y, z = q
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    return (
        1.0 - 2.0 * (yy + zz),
        2.0 * (xy - wz),
        2.0 * (xz + wy),
        2.0 * (xy + wz),
        1.0 - 2.0 * (xx + zz),
        2.0 * (yz - wx),
        2.0 * (xz - wy),
        2.0 * (yz + wx),
        1.0 - 2.0 * (xx + yy),
    )


class ImuNoiseMode(enum.Enum):
    """Where the filter's IMU noise comes from."""

    ESTIMATED = "estimated"  # measured from the samples (``imu_noise``), the configured figures its floor
    FIXED = "fixed"  # the configured densities, as given


def attitude_from_gravity(accel_frd_m_s2: ArrayLike, yaw_rad: float = 0.0) -> Quat:
    """The attitude at rest from the accelerometer (``f = −g Rᵀ e3``: roll, pitch) and a given yaw."""
    f = np.asarray(accel_frd_m_s2, dtype=np.float64).reshape(3)
    roll = math.atan2(-float(f[1]), -float(f[2]))
    pitch = math.atan2(float(f[0]), math.hypot(float(f[1]), float(f[2])))
    return euler_to_quat(roll, pitch, yaw_rad)


@dataclass(frozen=True)
class EkfConfig:
    """Noise, model and robustness parameters; defaults match ``sitl.sensors`` (ICM-42688-P, MS5611).

    Densities follow the IEEE 952 conventions of ``sitl.sensors``. The baro figures are the
    MS5611's in metres at sea level (12 Pa/m): 1.2 Pa → 0.10 m white noise; its thermal drift
    (4 Pa steady-state std, 300 s correlation) becomes a random walk of the same short-term growth,
    ``√(2σ²/τ)`` (no mean reversion, so a wrong QNH does not decay away).
    """

    imu_rate_hz: float = 200.0  # nominal, for the per-sample noise of the accelerometer updates
    gyro_noise_density_rad_s_rt_hz: float = 4.9e-5
    gyro_bias_random_walk_rad_s2_rt_hz: float = 2.0e-5
    accel_noise_density_m_s2_rt_hz: float = 6.9e-4
    accel_bias_random_walk_m_s3_rt_hz: float = 3.0e-4  # z; x and y below
    # the x/y accelerometer bias as an autopilot's bias-corrected stream has it (PX4's HIGHRES_IMU:
    # residual offsets of 0.1–0.3 m/s² remain, and move as the autopilot's own estimate moves):
    # the prior is PX4 EKF2's switch-on bias (EKF2_ABIAS_INIT, every axis: initial_accel_bias_std_m_s2
    # below), the walk the most EKF2 lets its own estimate move (EKF2_ACC_B_NOISE's upper limit), so
    # that a residual that changes in flight is followed within seconds (τ = σ_b²/q², with σ_b ≈ k σ_v
    # what the drag leaves of it: ~5 s), at the cost of a velocity sigma a few percent larger
    accel_bias_xy_random_walk_m_s3_rt_hz: float = 1.0e-2
    # the IMU's noise as the filter uses it: measured from the samples (the default) or the densities
    # above as given. Measured, each axis's figure is bounded below by the densities above (no sensor
    # is quieter than its datasheet; with today's quiet IMU the filter is as it was) and above by the
    # ceilings below: beyond them it is not noise but a broken sensor, which the gate must still see
    # (an airframe's vibration is a few m/s² per sample: PX4's SIH 1.7 m/s² at most, its y axis)
    imu_noise: ImuNoiseMode = ImuNoiseMode.ESTIMATED
    imu_noise_time_constant_s: float = 1.0  # the averaging of the measured noise (it changes slowly)
    max_accel_noise_std_m_s2: float = 6.0  # per sample
    max_gyro_noise_std_rad_s: float = 0.5  # per sample
    # rotor drag: f_xy = −k V_xy, and −k_z V_z along body z (1/s); SITL vehicle: 0.39, 0.36
    rotor_drag_1_s: float = 0.39
    vertical_drag_1_s: float = 0.36
    # bluff-body drag −(ρ/2B) V|V| on body x and y: the ballistic coefficient B = m/(C_d A) (kg/m²,
    # ArduPilot's EK3_DRAG_BCOEF_X/Y); 0: none (the linear model alone)
    drag_ballistic_coef_kg_m2: float = 0.0
    drag_model_std_m_s2: float = 0.02  # per-sample model error of f_xy (vibration, drag misfit)
    horizontal_accel_noise_m_s2_rt_hz: float = 0.05  # unmodelled horizontal forces (gusts)
    # barometer: altitude = ISA(pressure) − origin_altitude_m = −p_d + b_baro
    baro_noise_std_m: float = 1.2 / _BARO_PA_PER_M
    baro_bias_random_walk_m_rt_s: float = 4.0 / _BARO_PA_PER_M * math.sqrt(2.0 / 300.0)
    baro_align_on_first_sample: bool = True  # the first baro sample sets b_baro (height as given)
    sea_level_pressure_pa: float = ISA_SEA_LEVEL_PRESSURE_PA
    sea_level_temperature_k: float = ISA_SEA_LEVEL_TEMPERATURE_K
    origin_altitude_m: float = 0.0
    baro_min_pressure_pa: float = 30_000.0  # ≈ 9 km
    baro_max_pressure_pa: float = 110_000.0
    # at rest (landed, disarmed): v = 0, gyro = b_g, f = −g Rᵀ e3 + b_a
    at_rest_velocity_std_m_s: float = 0.005
    # the autopilot's own estimates (ATTITUDE_QUATERNION, LOCAL_POSITION_NED), off by default
    fuse_autopilot_attitude: bool = False
    autopilot_tilt_std_rad: float = math.radians(0.5)
    autopilot_yaw_std_rad: float = math.radians(2.0)
    fuse_autopilot_velocity: bool = False
    autopilot_velocity_std_m_s: float = 0.1
    # initial uncertainty (the initial state is given to the constructor)
    initial_tilt_std_rad: float = math.radians(2.0)
    initial_yaw_std_rad: float = math.radians(0.1)  # the initial heading defines the NED frame
    initial_gyro_bias_std_rad_s: float = 5.0e-3
    initial_velocity_std_m_s: float = 0.05
    initial_down_std_m: float = 0.01
    initial_accel_bias_std_m_s2: float = 0.2  # PX4 EKF2_ABIAS_INIT (the SITL's IMU: 0.05)
    initial_baro_bias_std_m: float = 0.5  # used when baro_align_on_first_sample is off
    # robustness
    gyro_limit_rad_s: float = math.radians(2000.0)
    accel_limit_m_s2: float = 16.0 * GRAVITY_M_S2
    max_imu_gap_s: float = 0.25  # a longer step between IMU samples is a time jump
    # what the vehicle may have done unseen across such a gap (a dropout, a jump), up to 1 s of it:
    # the re-anchored state's uncertainty grows by these over the gap (see _time_anomaly)
    gap_accel_std_m_s2: float = 2.0
    gap_rate_std_rad_s: float = 0.1
    # a jump between consecutive samples beyond these is a glitch (this airframe: ≈ 2.4 rad/s and
    # ≈ 1 g per 5 ms at most); after 3 in a row the new level is believed
    gyro_max_step_rad_s: float = 10.0
    accel_max_step_m_s2: float = 60.0
    max_measurement_delay_s: float = 0.5  # baro/autopilot samples older (or newer) than this
    gate_sigma: float = 5.0  # χ² gate with the tail probability of a one-dimensional gate_sigma
    gate_override_count: int = 100  # consecutive gated samples of one channel before recovering
    # the most a recovery widens a state's sigma to (it never narrows one): within the plausibility
    # ceilings below, and large enough that a real offset is caught up within a few samples
    recovery_velocity_std_m_s: float = 1.0
    recovery_down_std_m: float = 2.0
    recovery_attitude_std_rad: float = math.radians(5.0)
    recovery_gyro_bias_std_rad_s: float = 0.02
    # plausibility (``implausibility``): an estimate beyond these is not the vehicle's, finite as it
    # may be, and is never flown. The speed: above anything the law asks (v* is at most 20 m/s, the
    # shipped scenarios fly 0.3-0.5 m/s) and above what the shipped airframe sustains (level at its
    # 35° tilt limit against its 0.39 1/s drag: g tan 35° / 0.39 ≈ 17.6 m/s), yet far below what a
    # diverging filter reaches within a step or two. The velocity sigma: the largest a healthy filter
    # carries is the re-anchoring after an IMU gap (gap_accel_std_m_s2 over at most 1 s: 2 m/s); the
    # tilt's the same gap's gap_rate_std_rad_s over 1 s (≈ 6°) over its 2° start. Yaw is left out:
    # without a heading reference its sigma grows by design (see "Observability").
    max_speed_m_s: float = 20.0
    max_velocity_std_m_s: float = 5.0
    max_tilt_std_rad: float = math.radians(10.0)
    # state history (for exposure instants, derotation, prediction to the setpoint's time)
    history_capacity: int = 512
    history_max_prediction_s: float = 0.5
    # wind: the horizontal wind (NED x, y) as a random-walk state, the drag then reading the air
    # velocity Rᵀ(v − w) and v being over the ground; observed through ``update_flow`` (the ground
    # velocity lies along an aperture's average flow, see "Observability"). Off: no wind state, and
    # the filter is the 14-state one, v the air-relative velocity in a wind
    estimate_wind: bool = False
    initial_wind_std_m_s: float = 3.0  # a calm start in a breeze of up to ~2σ
    # slow: the along-track wind is observed only now and then (with vertical motion), and in between
    # a wide walk lets the track's direction alone drive it (see update_flow); gusts are followed
    # late (the sitl's σ 0.5 m/s over 2 s would ask ≈ 0.3 m/s/√s)
    wind_random_walk_m_s2_rt_hz: float = 0.05
    # the average flow's noise per axis (1/s), and the direction model's error (m/s at the vehicle's
    # speed): the flow across the ground velocity reads 0 within √(σ_w² + (σ_model/d)²)
    flow_noise_std_1_s: float = 0.02
    flow_direction_model_std_m_s: float = 0.05
    min_flow_1_s: float = 0.1  # a flow below this (5 of its noise) has no direction worth fusing
    min_flow_speed_m_s: float = 0.1  # an estimated ground speed below this has no direction either
    # the flow's elevation (the speed along the track) is fused only while its vertical part and the
    # estimated vertical velocity are beyond this many of their sigmas (a ratio error under 1/k)
    flow_elevation_sigmas: float = 3.0
    # the track's direction alone (level) is fused only while the speed along it is known to this
    flow_track_max_along_std_m_s: float = 0.15
    recovery_wind_std_m_s: float = 3.0

    def __post_init__(self) -> None:
        """Check every numeric field, naming the bad one."""
        owner = type(self).__name__
        positive = {
            "imu_rate_hz",
            "baro_noise_std_m",
            "at_rest_velocity_std_m_s",
            "autopilot_tilt_std_rad",
            "autopilot_yaw_std_rad",
            "autopilot_velocity_std_m_s",
            "initial_tilt_std_rad",
            "initial_yaw_std_rad",
            "initial_gyro_bias_std_rad_s",
            "initial_velocity_std_m_s",
            "initial_down_std_m",
            "initial_accel_bias_std_m_s2",
            "initial_baro_bias_std_m",
            "sea_level_pressure_pa",
            "sea_level_temperature_k",
            "baro_min_pressure_pa",
            "gyro_limit_rad_s",
            "accel_limit_m_s2",
            "max_imu_gap_s",
            "gap_accel_std_m_s2",
            "gap_rate_std_rad_s",
            "gyro_max_step_rad_s",
            "accel_max_step_m_s2",
            "max_measurement_delay_s",
            "gate_sigma",
            "rotor_drag_1_s",
            "max_speed_m_s",
            "max_velocity_std_m_s",
            "max_tilt_std_rad",
            "recovery_velocity_std_m_s",
            "recovery_down_std_m",
            "recovery_attitude_std_rad",
            "recovery_gyro_bias_std_rad_s",
            "imu_noise_time_constant_s",
            "max_accel_noise_std_m_s2",
            "max_gyro_noise_std_rad_s",
            "initial_wind_std_m_s",
            "flow_noise_std_1_s",
            "min_flow_1_s",
            "min_flow_speed_m_s",
            "flow_elevation_sigmas",
            "flow_track_max_along_std_m_s",
            "recovery_wind_std_m_s",
        }
        if not isinstance(self.imu_noise, ImuNoiseMode):
            raise ConfigError(owner, "imu_noise", f"must be an ImuNoiseMode, got {self.imu_noise!r}")
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool | ImuNoiseMode):
                continue
            if f.name in ("gate_override_count", "history_capacity"):
                if not (isinstance(value, int) and value >= 2):
                    raise ConfigError(owner, f.name, f"must be an integer >= 2, got {value!r}")
                continue
            if not (isinstance(value, float | int) and math.isfinite(value)):
                raise ConfigError(owner, f.name, f"must be a finite number, got {value!r}")
            if f.name == "origin_altitude_m":
                continue
            if f.name in positive and value <= 0.0:
                raise ConfigError(owner, f.name, f"must be > 0, got {value!r}")
            if value < 0.0:
                raise ConfigError(owner, f.name, f"must be >= 0, got {value!r}")
        if self.baro_max_pressure_pa <= self.baro_min_pressure_pa:
            raise ConfigError(owner, "baro_max_pressure_pa", "must be above baro_min_pressure_pa")
        if 0.0 < self.drag_ballistic_coef_kg_m2 < 1.0:
            # as ArduPilot's EK3_DRAG_BCOEF: below 1 kg/m² no airframe flies (a typo, not a body)
            raise ConfigError(
                owner,
                "drag_ballistic_coef_kg_m2",
                f"must be 0 (no quadratic drag) or at least 1 kg/m², got {self.drag_ballistic_coef_kg_m2!r}",
            )


class Outcome(enum.Enum):
    """What became of one input."""

    ACCEPTED = "accepted"
    MALFORMED = "malformed"  # wrong shape or type
    NON_FINITE = "non_finite"  # NaN or ±inf anywhere, timestamp included
    OUT_OF_RANGE = "out_of_range"  # beyond the sensor's range, or an impossible jump from the last
    BAD_TIME = "bad_time"  # not after the filter's time, too old, or a jump not yet confirmed
    GATED = "gated"  # innovation beyond the χ² gate
    NUMERICAL = "numerical"  # the update would have produced a non-finite state (state kept)
    DISABLED = "disabled"  # this fusion is off in the config
    TIME_RESET = "time_reset"  # an IMU time jump confirmed by a second sample: time re-anchored


class Channel(enum.Enum):
    """The inputs the filter counts separately."""

    IMU = "imu"  # the prediction
    ACCEL = "accel"  # the drag measurement
    AT_REST = "at_rest"
    BARO = "baro"
    AUTOPILOT_ATTITUDE = "autopilot_attitude"
    AUTOPILOT_VELOCITY = "autopilot_velocity"
    FLOW = "flow"  # an aperture's flow direction (the wind's observation)


@dataclass(frozen=True)
class ChannelCounts:
    """How many inputs of one channel ended each way."""

    accepted: int = 0
    malformed: int = 0
    non_finite: int = 0
    out_of_range: int = 0
    bad_time: int = 0
    gated: int = 0
    numerical: int = 0
    disabled: int = 0
    time_reset: int = 0

    @property
    def rejected(self) -> int:
        """Every input not used (disabled ones excluded)."""
        return (
            self.malformed + self.non_finite + self.out_of_range + self.bad_time + self.gated + self.numerical
        )


@dataclass(frozen=True)
class EkfCounters:
    """Per-channel counts, plus the gate overrides (gated samples fused in a lock-out recovery)."""

    imu: ChannelCounts
    accel: ChannelCounts
    at_rest: ChannelCounts
    baro: ChannelCounts
    autopilot_attitude: ChannelCounts
    autopilot_velocity: ChannelCounts
    gate_overrides: int
    flow: ChannelCounts = ChannelCounts()

    @property
    def rejected(self) -> int:
        """Inputs rejected over all channels."""
        return sum(
            c.rejected
            for c in (
                self.imu,
                self.accel,
                self.at_rest,
                self.baro,
                self.autopilot_attitude,
                self.autopilot_velocity,
                self.flow,
            )
        )


@dataclass(frozen=True)
class EkfState:
    """The estimate at ``t_s`` with one-sigma uncertainties (attitude error in body axes)."""

    t_s: float
    q_body_to_ned: Quat
    omega_frd_rad_s: Vec3  # the last bias-corrected body rate
    gyro_bias_frd_rad_s: Vec3
    v_ned_m_s: Vec3
    down_m: float
    baro_bias_m: float
    accel_bias_frd_m_s2: Vec3
    thrust_accel_m_s2: float  # T/m from the last accelerometer z sample and the vertical drag
    attitude_std_rad: Vec3
    gyro_bias_std_rad_s: Vec3
    v_std_ned_m_s: Vec3
    down_std_m: float
    accel_bias_std_frd_m_s2: Vec3
    baro_bias_std_m: float
    covariance: NDArray[np.float64] = field(repr=False)  # the 14×14 (16×16 with wind) error covariance
    # the IMU's white noise per sample as the filter uses it (measured and bounded, or as configured)
    accel_noise_std_frd_m_s2: Vec3 = field(default_factory=lambda: np.full(3, math.nan))
    gyro_noise_std_frd_rad_s: Vec3 = field(default_factory=lambda: np.full(3, math.nan))
    # the horizontal wind (NED x, y: the air's velocity over the ground) and its sigma; nan without
    # the wind state
    wind_ned_m_s: tuple[float, float] = (math.nan, math.nan)
    wind_std_ned_m_s: tuple[float, float] = (math.nan, math.nan)

    @property
    def altitude_m(self) -> float:
        """Height above the NED origin (``−p_d``)."""
        return -self.down_m

    @property
    def R_body_to_ned(self) -> Mat3:
        """The attitude as a rotation matrix."""
        w, x, y, z = (float(c) for c in self.q_body_to_ned)
        return quat_to_matrix((w, x, y, z))


class Implausibility(enum.Enum):
    """Why an estimate, finite or not, cannot be the vehicle's (``implausibility``)."""

    NON_FINITE = "non_finite"  # NaN or ±inf in the attitude, velocity or their covariance
    SPEED = "speed"  # faster than EkfConfig.max_speed_m_s
    VELOCITY_STD = "velocity_std"  # a velocity sigma above EkfConfig.max_velocity_std_m_s
    TILT_STD = "tilt_std"  # a roll or pitch sigma above EkfConfig.max_tilt_std_rad


@dataclass(frozen=True)
class Implausible:
    """An estimate not to fly on: why, and the figures that say so."""

    why: Implausibility
    detail: str


def implausibility(state: EkfState, config: EkfConfig) -> Implausible | None:
    """What makes ``state`` impossible for the airframe (the first found), or None if it is plausible.

    Every comparison is written so that NaN fails it: a non-finite value is never plausible.
    """
    values = (*state.q_body_to_ned.tolist(), *state.v_ned_m_s.tolist())
    sd_v = state.v_std_ned_m_s.tolist()
    sd_tilt = state.attitude_std_rad.tolist()[:2]
    if not all(math.isfinite(x) for x in (*values, *sd_v, *sd_tilt)):
        return Implausible(Implausibility.NON_FINITE, "non-finite attitude, velocity or covariance")
    speed = math.sqrt(sum(x * x for x in state.v_ned_m_s.tolist()))
    if not speed <= config.max_speed_m_s:
        return Implausible(
            Implausibility.SPEED, f"speed {speed:.1f} m/s above the airframe's {config.max_speed_m_s:g} m/s"
        )
    if not max(sd_v) <= config.max_velocity_std_m_s:
        return Implausible(
            Implausibility.VELOCITY_STD,
            f"velocity sigma {max(sd_v):.2f} m/s above {config.max_velocity_std_m_s:g} m/s",
        )
    if not max(sd_tilt) <= config.max_tilt_std_rad:
        tilt_deg, ceiling_deg = math.degrees(max(sd_tilt)), math.degrees(config.max_tilt_std_rad)
        return Implausible(Implausibility.TILT_STD, f"tilt sigma {tilt_deg:.1f}° above {ceiling_deg:.1f}°")
    return None


# the states whose variance a channel's gate recovery widens: what it observes most directly
_RECOVERY_STATES: dict[Channel, list[int]] = {
    # the drag reads v − w: a wind the filter was sure of and is not (a take-off from rest, where the
    # first samples read no drag: the ground still held the vehicle) is reopened with the velocity
    Channel.ACCEL: [6, 7, 8, 14, 15],
    Channel.AT_REST: [6, 7, 8, 3, 4, 5],
    Channel.BARO: [PD],
    Channel.AUTOPILOT_ATTITUDE: [0, 1, 2],
    Channel.AUTOPILOT_VELOCITY: [6, 7, 8],
    Channel.FLOW: [6, 7, 8, 14, 15],
}


def _chi2_threshold(dof: int, gate_sigma: float) -> float:
    """The χ² quantile of ``dof`` degrees of freedom at the two-sided tail of a ``gate_sigma`` gate."""
    p = math.erfc(gate_sigma / math.sqrt(2.0))
    return float(2.0 * gammainccinv(0.5 * dof, p))


class Ekf:
    """The error-state EKF (model in the module docstring); one verb per input, time from the samples.

    ``predict(imu)`` then ``update_accel(imu)`` (in flight) or ``update_at_rest(imu)`` (landed) for
    each IMU sample, or ``step_imu(imu, at_rest)`` for both; ``update_baro``,
    ``update_autopilot_attitude`` and ``update_autopilot_velocity`` whenever such a sample arrives
    (they may be up to ``max_measurement_delay_s`` old: they are compared with the state history at
    their own instant). Every method returns an ``Outcome`` and never raises on a bad sample.
    """

    def __init__(
        self,
        config: EkfConfig,
        t0_s: float,
        q0_body_to_ned: ArrayLike,
        v0_ned_m_s: ArrayLike = (0.0, 0.0, 0.0),
        down0_m: float = 0.0,
        gyro_bias0_frd_rad_s: ArrayLike = (0.0, 0.0, 0.0),
    ) -> None:
        c = config
        self.config = c
        try:
            q0 = np.asarray(q0_body_to_ned, dtype=np.float64).reshape(4)
            v0 = np.asarray(v0_ned_m_s, dtype=np.float64).reshape(3)
            bg0 = np.asarray(gyro_bias0_frd_rad_s, dtype=np.float64).reshape(3)
        except (TypeError, ValueError) as exc:
            raise ConfigError("Ekf", "initial state", f"needs a 4-quaternion and 3-vectors: {exc}") from exc
        values = [t0_s, down0_m, *q0.tolist(), *v0.tolist(), *bg0.tolist()]
        if not all(math.isfinite(x) for x in values) or float(q0 @ q0) == 0.0:
            raise ConfigError("Ekf", "initial state", f"must be finite with a non-zero quaternion: {values}")
        self._t = float(t0_s)
        # the nominal state, as floats (numpy costs more than the arithmetic on 3-vectors)
        self._q: Float4 = quat_unit((float(q0[0]), float(q0[1]), float(q0[2]), float(q0[3])))
        self._bg = float3(bg0)
        self._v = float3(v0)
        self._pd = float(down0_m)
        self._bb = 0.0
        self._ba: Float3 = (0.0, 0.0, 0.0)
        self._omega: Float3 = (0.0, 0.0, 0.0)
        self._fz = -GRAVITY_M_S2
        self._k = float(c.rotor_drag_1_s)
        # the quadratic drag's ρ/2B: the ISA's ρ at the origin until the barometer measures it
        self._kq = 0.0
        if c.drag_ballistic_coef_kg_m2 > 0.0:
            self._set_air_pressure(
                isa_pressure_pa(c.origin_altitude_m, c.sea_level_pressure_pa, c.sea_level_temperature_k)
            )
        self._baro_aligned = not c.baro_align_on_first_sample
        self._jump_t: float | None = None
        self._last_gyro: Float3 | None = None
        self._last_accel: Float3 = (0.0, 0.0, 0.0)
        self._glitch_run = 0

        # filterpy holds the error state x (zero between corrections: injected and reset) and P
        n = N_ERR_WIND if c.estimate_wind else N_ERR
        self._n = n
        self._wind = c.estimate_wind
        self._w: Float2 = (0.0, 0.0)
        self._resting = False  # the sample being predicted is one at rest (landed)
        if self._wind:
            self._f_idx, self._qvel_idx, self._g_idx = _F_IDX_W, _QVEL_IDX_W, _G_IDX_W
            self._haccel_idx, self._hrest_idx = _HACCEL_IDX_W, _HREST_IDX_W
        else:
            self._f_idx, self._qvel_idx, self._g_idx = _F_IDX, _QVEL_IDX, _G_IDX
            self._haccel_idx, self._hrest_idx = _HACCEL_IDX, _HREST_IDX
        kf = ExtendedKalmanFilter(dim_x=n, dim_z=1)
        kf.x = np.zeros(n)
        p0 = np.zeros(n)
        p0[0:2] = c.initial_tilt_std_rad**2
        p0[2] = c.initial_yaw_std_rad**2
        p0[BG] = c.initial_gyro_bias_std_rad_s**2
        p0[VEL] = c.initial_velocity_std_m_s**2
        p0[PD] = c.initial_down_std_m**2
        p0[BB] = c.initial_baro_bias_std_m**2 if self._baro_aligned else 0.0
        p0[BA] = c.initial_accel_bias_std_m_s2**2
        if self._wind:
            p0[WIND] = c.initial_wind_std_m_s**2
        kf.P = np.diag(p0)
        self._kf = kf

        # the process noise per second: diagonal, and the velocity's in body axes (rotated each step)
        q_diag = np.zeros(n)
        q_diag[TH] = c.gyro_noise_density_rad_s_rt_hz**2
        q_diag[BG] = c.gyro_bias_random_walk_rad_s2_rt_hz**2
        q_diag[BB] = c.baro_bias_random_walk_m_rt_s**2
        q_diag[BA] = (
            c.accel_bias_xy_random_walk_m_s3_rt_hz**2,
            c.accel_bias_xy_random_walk_m_s3_rt_hz**2,
            c.accel_bias_random_walk_m_s3_rt_hz**2,
        )
        if self._wind:
            q_diag[WIND] = c.wind_random_walk_m_s2_rt_hz**2
        self._q_rate = np.diag(q_diag)
        self._q_vel_body = (
            c.horizontal_accel_noise_m_s2_rt_hz**2,
            c.horizontal_accel_noise_m_s2_rt_hz**2,
            c.accel_noise_density_m_s2_rt_hz**2,
        )
        sigma_f2 = c.accel_noise_density_m_s2_rt_hz**2 * c.imu_rate_hz
        sigma_g2 = c.gyro_noise_density_rad_s_rt_hz**2 * c.imu_rate_hz
        # each channel's update matrices: H's constant entries here, the others at each update
        self._accel = _Fusion(np.eye(2) * (sigma_f2 + c.drag_model_std_m_s2**2), n)
        self._accel.Hx[0, 11] = self._accel.Hx[1, 12] = 1.0
        self._rest = _Fusion(
            np.diag(
                [c.at_rest_velocity_std_m_s**2] * 3
                + [sigma_g2] * 3
                + [sigma_f2 + c.drag_model_std_m_s2**2] * 3
            ),
            n,
        )
        self._rest.Hx[0:3, VEL] = _EYE3
        self._rest.Hx[3:6, BG] = _EYE3
        self._rest.Hx[6:9, BA] = _EYE3
        self._baro = _Fusion(np.array([[c.baro_noise_std_m**2]]), n)
        self._baro.Hx[0, PD] = -1.0
        self._baro.Hx[0, BB] = 1.0
        self._att = _Fusion(np.diag([c.autopilot_tilt_std_rad**2] * 2 + [c.autopilot_yaw_std_rad**2]), n)
        self._vel = _Fusion(np.eye(3) * c.autopilot_velocity_std_m_s**2, n)
        # the flow's direction, with its elevation and without (R set at each update)
        self._flow = _Fusion(np.eye(2), n)
        self._flow_track = _Fusion(np.eye(1), n)
        self._vel.Hx[:, VEL] = _EYE3
        # the IMU's noise per sample as the filter uses it; the configured figures are the floor
        self._accel_var_floor = sigma_f2
        self._gyro_var_floor = sigma_g2
        self._accel_var: Float3 = (sigma_f2, sigma_f2, sigma_f2)
        self._gyro_var: Float3 = (sigma_g2, sigma_g2, sigma_g2)
        estimated = c.imu_noise is ImuNoiseMode.ESTIMATED
        self._noise = ImuNoiseEstimator(c.imu_noise_time_constant_s) if estimated else None
        self._noise_samples = 0
        if estimated:
            # until the noise is measured the sensor may be as noisy as the ceilings allow: an update
            # is then weighed as one (a sample of SIH's vibration taken at the datasheet's noise
            # would set the bias to it, and be sure of it)
            a_hi, g_hi = c.max_accel_noise_std_m_s2**2, c.max_gyro_noise_std_rad_s**2
            self._use_noise((a_hi, a_hi, a_hi), (g_hi, g_hi, g_hi), 0.0)
        self._gate = {m: _chi2_threshold(m, c.gate_sigma) for m in (1, 2, 3, 9)}
        self._recovery_std = recovery_std_ceilings(c)
        self._recovery_states = {ch: [i for i in states if i < n] for ch, states in _RECOVERY_STATES.items()}
        # keyed by the enums' (string) values: an Enum's own hash is a Python call, on the hot path
        self._gated_run = {ch._value_: 0 for ch in Channel}
        self._counts = {ch._value_: {o._value_: 0 for o in Outcome} for ch in Channel}
        self._gate_overrides = 0

        # the transition (identity but for _F_IDX), the process noise, the reset Jacobian (identity
        # but for _G_IDX), preallocated; *_flat: their flat views, for writing the entries by index
        self._F = np.eye(n)
        self._F_flat = self._F.reshape(-1)
        self._Q = np.zeros((n, n))
        self._Q_flat = self._Q.reshape(-1)
        self._Q_dt = math.nan  # the dt of the diagonal now in _Q
        self._G = np.eye(n)
        self._G_flat = self._G.reshape(-1)

        # the aided prediction (``set_velocity_aided``): off until a velocity reference is fused
        self._velocity_aided = False
        self._F_aided = np.eye(n)
        self._F_aided_flat = self._F_aided.reshape(-1)
        self._f_aided_idx = _F_AIDED_IDX_W if c.estimate_wind else _F_AIDED_IDX
        qa = c.accel_noise_density_m_s2_rt_hz**2
        self._q_vel_body_aided: Float3 = (qa, qa, qa)

        self.history = StateHistory(
            capacity=c.history_capacity,
            max_extrapolation_s=2.0 / c.imu_rate_hz,
            max_prediction_s=c.history_max_prediction_s,
            max_gap_s=c.max_imu_gap_s,
        )
        self.history._record(self._t, self._q, (0.0, 0.0, 0.0), self._v, self._pd)

    @classmethod
    def seeded_in_flight(
        cls,
        config: EkfConfig,
        t0_s: float,
        q0_body_to_ned: ArrayLike,
        v0_ned_m_s: ArrayLike,
        down0_m: float = 0.0,
        velocity_std_m_s: float | None = None,
    ) -> Ekf:
        """A filter started in the air from the autopilot's attitude and velocity.

        In flight there is no rest to start from: zero velocity is wrong by the vehicle's speed,
        and the drag only pulls it in over seconds (``1/k``, while the law flies it), a levelled
        attitude is wrong by the tilt that speed takes. The autopilot's own estimate is the best
        start there is; its sigmas are those the config trusts the autopilot's numbers with
        (``autopilot_tilt_std_rad``, ``autopilot_yaw_std_rad``, ``autopilot_velocity_std_m_s``).
        ``velocity_std_m_s`` replaces the velocity's where the autopilot sent none (``v0`` a guess).
        An initialisation only: fusing the autopilot's velocity after stays as configured.
        """
        ekf = cls(config, t0_s, q0_body_to_ned, v0_ned_m_s, down0_m)
        P = ekf._kf.P
        # a tilt fused only loosely (its heading alone, ``autopilot_tilt_std_rad`` of tens of degrees)
        # is still a start as good as a start on the ground: no wider than ``initial_tilt_std_rad``
        tilt_std = min(config.autopilot_tilt_std_rad, config.initial_tilt_std_rad)
        for i, std in enumerate((tilt_std, tilt_std, config.autopilot_yaw_std_rad)):
            P[i, i] = std**2
        v_std = config.autopilot_velocity_std_m_s if velocity_std_m_s is None else velocity_std_m_s
        for i in range(VEL.start, VEL.stop):
            P[i, i] = v_std**2
        return ekf

    # --- outputs -----------------------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        """The filter's time: that of the last IMU sample predicted."""
        return self._t

    def thrust_accel_and_tilt(self) -> tuple[float, float]:
        """``T/m`` from the last accelerometer z sample (as ``EkfState.thrust_accel_m_s2``) and the
        cosine of the tilt, without the snapshot's copies (for an estimator fed at IMU rate)."""
        r = _rot(self._q)
        v0, v1, v2 = self._v
        V_z = r[2] * v0 + r[5] * v1 + r[8] * v2
        return -(self._fz - self._ba[2]) - self.config.vertical_drag_1_s * V_z, r[8]

    def state(self) -> EkfState:
        """A snapshot of the estimate."""
        P = np.array(self._kf.P, dtype=np.float64)
        sd = np.sqrt(np.maximum(np.diag(P), 0.0))
        r = _rot(self._q)
        v0, v1, v2 = self._v
        w0, w1 = self._w
        V_z = r[2] * (v0 - w0) + r[5] * (v1 - w1) + r[8] * v2  # the air's: the drag's
        wind = (w0, w1) if self._wind else (math.nan, math.nan)
        wind_sd = (float(sd[14]), float(sd[15])) if self._wind else (math.nan, math.nan)
        return EkfState(
            t_s=self._t,
            q_body_to_ned=np.array(self._q),
            omega_frd_rad_s=np.array(self._omega),
            gyro_bias_frd_rad_s=np.array(self._bg),
            v_ned_m_s=np.array(self._v),
            down_m=self._pd,
            baro_bias_m=self._bb,
            accel_bias_frd_m_s2=np.array(self._ba),
            thrust_accel_m_s2=-(self._fz - self._ba[2]) - self.config.vertical_drag_1_s * V_z,
            attitude_std_rad=sd[TH].copy(),
            gyro_bias_std_rad_s=sd[BG].copy(),
            v_std_ned_m_s=sd[VEL].copy(),
            down_std_m=float(sd[PD]),
            accel_bias_std_frd_m_s2=sd[BA].copy(),
            baro_bias_std_m=float(sd[BB]),
            covariance=P,
            accel_noise_std_frd_m_s2=np.sqrt(self._accel_var),
            gyro_noise_std_frd_rad_s=np.sqrt(self._gyro_var),
            wind_ned_m_s=wind,
            wind_std_ned_m_s=wind_sd,
        )

    @property
    def imu_noise(self) -> ImuNoise | None:
        """The IMU noise measured so far, as measured (None when the config fixes it)."""
        return None if self._noise is None else self._noise.estimate()

    @property
    def counters(self) -> EkfCounters:
        """What became of every input so far."""

        def counts(ch: Channel) -> ChannelCounts:
            return ChannelCounts(**self._counts[ch.value])

        return EkfCounters(
            imu=counts(Channel.IMU),
            accel=counts(Channel.ACCEL),
            at_rest=counts(Channel.AT_REST),
            baro=counts(Channel.BARO),
            autopilot_attitude=counts(Channel.AUTOPILOT_ATTITUDE),
            autopilot_velocity=counts(Channel.AUTOPILOT_VELOCITY),
            gate_overrides=self._gate_overrides,
            flow=counts(Channel.FLOW),
        )

    # --- IMU: prediction and the accelerometer updates ---------------------------------------------

    def step_imu(self, imu: ImuSample, at_rest: bool = False) -> Outcome:
        """``predict(imu)`` then ``update_at_rest`` or ``update_accel``: the prediction's outcome.

        The same as calling the three methods, but the sample is checked once: a sample ``predict``
        accepted passes ``update_*``'s checks (the same checks, and the filter's time is its own).
        """
        outcome, gyro, accel = self._predict(imu, at_rest)
        if outcome is Outcome.ACCEPTED:
            if at_rest:
                self._update_at_rest(gyro, accel)
            elif not self._velocity_aided:  # aided, the accelerometer's x/y is the prediction's input
                self._update_accel(accel)
        return outcome

    def predict(self, imu: ImuSample) -> Outcome:
        """Propagate to ``imu.t_s`` with its gyro (attitude) and accel z (thrust) held since the last one."""
        return self._predict(imu)[0]

    def update_accel(self, imu: ImuSample) -> Outcome:
        """Rotor drag: ``f_xy = D((Rᵀ v)_xy) + b_a,xy`` with the sample just predicted."""
        checked = self._just_predicted(Channel.ACCEL, imu)
        return checked if isinstance(checked, Outcome) else self._update_accel(checked[1])

    def update_at_rest(self, imu: ImuSample) -> Outcome:
        """Landed: ``v = 0``, gyro ``= b_g``, accel ``= −g Rᵀ e3 + b_a``, with the sample just predicted."""
        checked = self._just_predicted(Channel.AT_REST, imu)
        return checked if isinstance(checked, Outcome) else self._update_at_rest(*checked)

    def _just_predicted(self, ch: Channel, imu: ImuSample) -> Outcome | tuple[Float3, Float3]:
        """The sample's gyro and accel when it is valid and the one just predicted, else the refusal
        (counted for ``ch``)."""
        outcome, gyro, accel, t = self._check_imu(imu)
        if outcome is not Outcome.ACCEPTED:
            return self._count(ch, outcome)
        if abs(t - self._t) > _TIME_EPS_S:
            return self._count(ch, Outcome.BAD_TIME)
        return gyro, accel

    # --- the other sensors -------------------------------------------------------------------------

    def update_baro(self, baro: BaroSample) -> Outcome:
        """``ISA altitude(p) − origin = −p_d(t_baro) + b_baro``, ``p_d(t_baro) ≈ p_d − v_d (t − t_baro)``."""
        ch = Channel.BARO
        c = self.config
        try:
            t_b = float(baro.t_s)
            pressure = float(baro.pressure_pa)
        except (TypeError, ValueError, AttributeError):
            return self._count(ch, Outcome.MALFORMED)
        if not (math.isfinite(t_b) and math.isfinite(pressure)):
            return self._count(ch, Outcome.NON_FINITE)
        if not (c.baro_min_pressure_pa <= pressure <= c.baro_max_pressure_pa):
            return self._count(ch, Outcome.OUT_OF_RANGE)
        lag = self._t - t_b
        if abs(lag) > c.max_measurement_delay_s:
            return self._count(ch, Outcome.BAD_TIME)
        self._set_air_pressure(pressure)  # the drag's air density, whatever the height update makes of it
        z = isa_altitude_m(pressure, c.sea_level_pressure_pa, c.sea_level_temperature_k) - c.origin_altitude_m
        vd = self._v[2]
        if not self._baro_aligned:
            # b_baro = z + p_d(t_baro): a measurement of b_baro alone, given the height as initialised
            self._bb = z + self._pd - vd * lag
            P = self._kf.P
            J = np.zeros(self._n)
            J[PD] = 1.0
            J[VEL.start + 2] = -lag
            row = J @ P
            P[BB, :] = row
            P[:, BB] = row
            P[BB, BB] = float(row @ J) + c.baro_noise_std_m**2
            self._baro_aligned = True
            return self._count(ch, Outcome.ACCEPTED)
        self._baro.Hx[0, VEL.start + 2] = lag
        return self._fuse(ch, (z - (-(self._pd - vd * lag) + self._bb),), self._baro)

    def update_autopilot_attitude(self, t_s: float, q_body_to_ned: ArrayLike) -> Outcome:
        """The autopilot's attitude at ``t_s``: ``log(R̂(t)ᵀ R_ap) = R_rel δθ`` (body axes at ``t_s``)."""
        ch = Channel.AUTOPILOT_ATTITUDE
        checked = self._delayed(ch, self.config.fuse_autopilot_attitude, t_s, q_body_to_ned, 4, 0.25, 4.0)
        if isinstance(checked, Outcome):
            return checked
        qa, past = checked
        q_meas = quat_unit((float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])))
        q_past: Float4 = self._q
        R_rel = _EYE3
        if past != self._t:
            qh = self.history.attitude_at(past)
            q_past = (float(qh[0]), float(qh[1]), float(qh[2]), float(qh[3]))
            R_rel = self.history.rotation_between(past, self._t)
        self._att.Hx[:, TH] = R_rel
        return self._fuse(ch, quat_log(quat_mul(quat_conj(q_past), q_meas)), self._att)

    def update_autopilot_velocity(
        self, t_s: float, v_ned_m_s: ArrayLike, std_m_s: float | None = None
    ) -> Outcome:
        """The autopilot's NED velocity at ``t_s`` against the history's velocity at that instant
        (``std_m_s``: its sigma per axis, if the autopilot said it; else ``autopilot_velocity_std_m_s``)."""
        ch = Channel.AUTOPILOT_VELOCITY
        checked = self._delayed(
            ch, self.config.fuse_autopilot_velocity, t_s, v_ned_m_s, 3, 0.0, _MAX_SPEED_M_S**2
        )
        if isinstance(checked, Outcome):
            return checked
        sd = self.config.autopilot_velocity_std_m_s if std_m_s is None else float(std_m_s)
        if not (math.isfinite(sd) and sd > 0.0):
            return self._count(ch, Outcome.MALFORMED)
        M = self._vel.M
        n = self._n
        M[n, n] = M[n + 1, n + 1] = M[n + 2, n + 2] = sd * sd
        v_meas, past = checked
        v_past = self._v if past == self._t else float3(self.history.state_at(past).v_ned_m_s)
        m0, m1, m2 = v_meas.tolist()
        return self._fuse(ch, (m0 - v_past[0], m1 - v_past[1], m2 - v_past[2]), self._vel)

    def update_flow(self, t_s: float, w_ned_1_s: ArrayLike) -> Outcome:
        """An aperture's average flow ``w = v/d`` at ``t_s``: the ground velocity lies along it.

        The distance is unknown, the direction is not: across the estimated ground velocity
        (``û = v̂/|v̂|``; ``e_h`` horizontal across it, ``e_v = û × e_h`` in its vertical plane) the
        flow is zero: ``e·w = e·v/d + n``, ``n`` the flow's own noise (``flow_noise_std_1_s``), so
        ``y = e·w`` and ``H = eᵀ/d̂`` (``d̂ = |v̂|/(û·w)``). The noise is in the measurement, not in
        ``H``: written the other way, ``E(w) v = 0``, the noise of the flow's direction would sit in
        ``H`` and bias the speed toward zero (errors in variables). ``e_h`` (the track's direction)
        is fused always; ``e_v`` (the speed along the track, through the flow's elevation) only while
        the flow's vertical part and the estimated vertical velocity are both beyond
        ``flow_elevation_sigmas`` of their noise: level, the elevation is a ratio of two noises, and
        fused it drives the speed along the track away without bound. Refused as out of range: a
        flow under ``min_flow_1_s`` (hover: no direction), a ground speed estimated under
        ``min_flow_speed_m_s`` (no ``û``), a flow against the estimate (``û·w ≤ 0``). Fused only
        with the wind state (else disabled).
        """
        ch = Channel.FLOW
        c = self.config
        checked = self._delayed(ch, c.estimate_wind, t_s, w_ned_1_s, 3, c.min_flow_1_s**2, _MAX_FLOW_1_S**2)
        if isinstance(checked, Outcome):
            return checked
        w, past = checked
        v_past = np.array(self._v if past == self._t else self.history.state_at(past).v_ned_m_s)
        speed = float(np.sqrt(v_past @ v_past))
        if not speed >= c.min_flow_speed_m_s:
            return self._count(ch, Outcome.OUT_OF_RANGE)
        u_hat = v_past / speed
        along = float(u_hat @ w)
        if not along > 0.0:
            return self._count(ch, Outcome.OUT_OF_RANGE)
        distance = min(max(speed / along, _FLOW_MIN_DISTANCE_M), _FLOW_MAX_DISTANCE_M)
        e_h = np.array([-u_hat[1], u_hat[0], 0.0])
        norm_h = float(np.sqrt(e_h @ e_h))
        if norm_h < 0.1:  # a climb almost straight up or down: any two directions across it
            e_h, e_v = _across(u_hat)
        else:
            e_h /= norm_h
            e_v = np.cross(u_hat, e_h)
        k = c.flow_elevation_sigmas
        P_v = self._kf.P[VEL, VEL]
        sd_vd = math.sqrt(max(float(P_v[2, 2]), 0.0))
        elevation = abs(float(w[2])) >= k * c.flow_noise_std_1_s and abs(float(v_past[2])) >= k * sd_vd
        var = c.flow_noise_std_1_s**2 + (c.flow_direction_model_std_m_s / distance) ** 2
        n = self._n
        if elevation:
            u = self._flow
            u.Hx[0, VEL] = e_h / distance
            u.Hx[1, VEL] = e_v / distance
            u.M[n, n] = u.M[n + 1, n + 1] = var
            return self._fuse(ch, (float(e_h @ w), float(e_v @ w)), u)
        # the track's direction alone only while the speed along it is known: its update moves v across
        # the track, and to second order along it, by as much as the speed along it is unsure (a
        # bearing-only filter's range drift): with the along-track sigma wide it drives it away
        u_h = np.array([u_hat[0], u_hat[1], 0.0])
        if not float(u_h @ P_v @ u_h) <= (c.flow_track_max_along_std_m_s * norm_h) ** 2:
            return self._count(ch, Outcome.OUT_OF_RANGE)
        u = self._flow_track
        u.Hx[0, VEL] = e_h / distance
        u.M[n, n] = var
        return self._fuse(ch, (float(e_h @ w),), u)

    # --- internals ---------------------------------------------------------------------------------

    def _count(self, ch: Channel, outcome: Outcome) -> Outcome:
        """Count ``outcome`` for ``ch`` and return it."""
        self._counts[ch._value_][outcome._value_] += 1
        return outcome

    def _check_imu(self, imu: ImuSample) -> tuple[Outcome, Float3, Float3, float]:
        """Shape, finiteness and range of one IMU sample (gyro and accel returned as floats)."""
        empty = _NAN3
        try:
            t = float(imu.t_s)
            g = np.asarray(imu.gyro_frd_rad_s, dtype=np.float64)
            a = np.asarray(imu.accel_frd_m_s2, dtype=np.float64)
        except (TypeError, ValueError, AttributeError):
            return Outcome.MALFORMED, empty, empty, math.nan
        if g.shape != (3,) or a.shape != (3,):
            return Outcome.MALFORMED, empty, empty, math.nan
        g0, g1, g2 = g.tolist()
        a0, a1, a2 = a.tolist()
        isf = math.isfinite
        if not (isf(t) and isf(g0) and isf(g1) and isf(g2) and isf(a0) and isf(a1) and isf(a2)):
            return Outcome.NON_FINITE, empty, empty, t
        lg = self.config.gyro_limit_rad_s
        la = self.config.accel_limit_m_s2
        if max(g0, g1, g2) > lg or min(g0, g1, g2) < -lg or max(a0, a1, a2) > la or min(a0, a1, a2) < -la:
            return Outcome.OUT_OF_RANGE, empty, empty, t
        return Outcome.ACCEPTED, (g0, g1, g2), (a0, a1, a2), t

    def _delayed(
        self, ch: Channel, enabled: bool, t_s: float, x: ArrayLike, n: int, low: float, high: float
    ) -> Outcome | tuple[NDArray[np.float64], float]:
        """A delayed ``n``-vector measurement of ``t_s``, checked in turn: its fusion on, its type, shape
        and finiteness, its squared norm in ``[low, high]``, its instant in reach (``_past``). The
        vector and that instant, or the refusal (counted for ``ch``)."""
        if not enabled:
            return self._count(ch, Outcome.DISABLED)
        try:
            t = float(t_s)
            v = np.asarray(x, dtype=np.float64)
        except (TypeError, ValueError):
            return self._count(ch, Outcome.MALFORMED)
        if v.shape != (n,):
            return self._count(ch, Outcome.MALFORMED)
        if not (math.isfinite(t) and bool(np.isfinite(v).all())):
            return self._count(ch, Outcome.NON_FINITE)
        if not low <= float(v @ v) <= high:
            return self._count(ch, Outcome.OUT_OF_RANGE)
        past = self._past(t)
        if past is None:
            return self._count(ch, Outcome.BAD_TIME)
        return v, past

    def _past(self, t: float) -> float | None:
        """The instant to compare a delayed measurement with: ``t`` itself, now, or None (too old/new)."""
        if abs(t - self._t) > self.config.max_measurement_delay_s:
            return None
        if t >= self._t:
            return self._t  # a little ahead of the IMU: take it as now
        return t if self.history.covers(t) else None

    def _is_glitch(self, gyro: Float3, accel: Float3, dt: float) -> bool:
        """A jump from the last accepted sample too large for the airframe (three in a row pass)."""
        last_g = self._last_gyro
        if last_g is None or dt > 3.0 / self.config.imu_rate_hz:
            self._glitch_run = 0
            return False
        c = self.config
        last_a = self._last_accel
        jump_g = max(abs(gyro[0] - last_g[0]), abs(gyro[1] - last_g[1]), abs(gyro[2] - last_g[2]))
        jump_a = max(abs(accel[0] - last_a[0]), abs(accel[1] - last_a[1]), abs(accel[2] - last_a[2]))
        if (jump_g > c.gyro_max_step_rad_s or jump_a > c.accel_max_step_m_s2) and self._glitch_run < 2:
            self._glitch_run += 1
            return True
        self._glitch_run = 0
        return False

    def _time_anomaly(self, t: float) -> Outcome:
        """An IMU sample not in (t, t + max gap]: rejected, unless it confirms a previous jump."""
        jump = self._jump_t
        gap = self.config.max_imu_gap_s
        if jump is not None and 0.0 < t - jump <= gap:
            # two samples agree on the new time base: re-anchor there, with the uncertainty of the
            # time unseen (up to 1 s): the process noise over it and what the vehicle may have done,
            # or the filter would fly on the velocity it had before the gap, sure of it (a climb
            # begun in a 0.5 s dropout: 0.47 m/s off at σ 0.01, for seconds)
            c = self.config
            unseen = min(max(t - self._t, gap), 1.0)
            P = self._kf.P + self._process_noise(_rot(self._q), unseen)
            dv = c.gap_accel_std_m_s2 * unseen
            dd = abs(self._v[2]) * unseen + 0.5 * c.gap_accel_std_m_s2 * unseen * unseen
            dth = c.gap_rate_std_rad_s * unseen
            P[VEL, VEL] += dv * dv * _EYE3
            P[TH, TH] += dth * dth * _EYE3
            P[PD, PD] += dd * dd
            self._kf.P = P
            self._jump_t = None
            self._last_gyro = None
            self._t = t
            self.history.clear()
            self.history._record(t, self._q, self._omega, self._v, self._pd)
            return Outcome.TIME_RESET
        self._jump_t = t
        return Outcome.BAD_TIME

    def _process_noise(self, r: Float9, dt: float, q_vel_body: Float3 | None = None) -> NDArray[np.float64]:
        """``Q`` over ``dt`` (in ``self._Q``): white gyro noise, bias walks, velocity noise in body axes.

        The velocity block is ``R diag(q_vel_body dt) Rᵀ`` (``r``: ``R`` row by row; ``q_vel_body``
        None: the drag model's).
        """
        Q = self._Q
        if dt != self._Q_dt:  # the diagonal (the velocity block is overwritten below)
            np.multiply(self._q_rate, dt, out=Q)
            self._Q_dt = dt
        qx, qy, qz = self._q_vel_body if q_vel_body is None else q_vel_body
        qx, qy, qz = qx * dt, qy * dt, qz * dt
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        q01 = r00 * qx * r10 + r01 * qy * r11 + r02 * qz * r12
        q02 = r00 * qx * r20 + r01 * qy * r21 + r02 * qz * r22
        q12 = r10 * qx * r20 + r11 * qy * r21 + r12 * qz * r22
        self._Q_flat[self._qvel_idx] = (
            r00 * qx * r00 + r01 * qy * r01 + r02 * qz * r02,
            q01,
            q02,
            q01,
            r10 * qx * r10 + r11 * qy * r11 + r12 * qz * r12,
            q12,
            q02,
            q12,
            r20 * qx * r20 + r21 * qy * r21 + r22 * qz * r22,
        )
        return Q

    def _predict(self, imu: ImuSample, at_rest: bool = False) -> tuple[Outcome, Float3, Float3]:
        """``predict``, also returning the checked gyro and accel for the update that follows
        (``at_rest``: the vehicle is landed, for the noise measurement)."""
        outcome, gyro, accel, t = self._check_imu(imu)
        if outcome is not Outcome.ACCEPTED:
            return self._count(Channel.IMU, outcome), gyro, accel
        dt = t - self._t
        if not (0.0 < dt <= self.config.max_imu_gap_s):
            return self._count(Channel.IMU, self._time_anomaly(t)), gyro, accel
        if self._is_glitch(gyro, accel, dt):
            return self._count(Channel.IMU, Outcome.OUT_OF_RANGE), gyro, accel
        self._jump_t = None
        self._last_gyro = gyro
        self._last_accel = accel
        if self._noise is not None:
            self._measure_noise(gyro, accel, dt, at_rest)
        self._resting = at_rest
        self._propagate(gyro, accel, dt)
        self._t = t
        self.history._record(t, self._q, self._omega, self._v, self._pd)
        return self._count(Channel.IMU, Outcome.ACCEPTED), gyro, accel

    def _measure_noise(self, gyro: Float3, accel: Float3, dt: float, at_rest: bool) -> None:
        """One sample into the noise measurement, and ``R``, ``Q`` refreshed from it: at each of the
        first samples (the first figure is there within a few), then every ``_NOISE_REFRESH`` samples
        (the figure changes slowly; refreshing costs more than measuring)."""
        noise = self._noise
        assert noise is not None
        noise.add(gyro, accel, dt, at_rest)
        self._noise_samples += 1
        n = self._noise_samples
        if n <= _NOISE_WARM_UP or n % _NOISE_REFRESH == 0:
            est = noise.estimate()
            if est.samples >= _NOISE_MIN_SAMPLES:
                self._follow_noise(est)

    def _follow_noise(self, est: ImuNoise) -> None:
        """The filter's IMU noise from the measured: each axis's variance per sample within [the
        configured figure, the ceiling]."""
        c = self.config
        a_lo, a_hi = self._accel_var_floor, c.max_accel_noise_std_m_s2**2
        g_lo, g_hi = self._gyro_var_floor, c.max_gyro_noise_std_rad_s**2
        va = tuple(min(max(s * s, a_lo), a_hi) for s in est.accel_std_frd_m_s2)
        vg = tuple(min(max(s * s, g_lo), g_hi) for s in est.gyro_std_frd_rad_s)
        self._use_noise(va, vg, est.sample_interval_s)  # type: ignore[arg-type]

    def _use_noise(self, va: Float3, vg: Float3, dt: float) -> None:
        """``R`` of the drag and at-rest updates and the IMU's process noise from per-sample
        variances ``va``, ``vg`` at the sample interval ``dt``: the densities of ``Q`` are ``σ √dt``,
        never below the configured ones."""
        c = self.config
        va0, va1, va2 = va
        vg0, vg1, vg2 = vg
        self._accel_var = (va0, va1, va2)
        self._gyro_var = (vg0, vg1, vg2)
        dm2 = c.drag_model_std_m_s2**2
        n = self._n
        Ma = self._accel.M
        Ma[n, n] = va0 + dm2
        Ma[n + 1, n + 1] = va1 + dm2
        Mr = self._rest.M
        for i, (g2, a2) in enumerate(((vg0, va0), (vg1, va1), (vg2, va2))):
            Mr[n + 3 + i, n + 3 + i] = g2
            Mr[n + 6 + i, n + 6 + i] = a2 + dm2
        qg = c.gyro_noise_density_rad_s_rt_hz**2
        for i, g2 in enumerate((vg0, vg1, vg2)):
            self._q_rate[i, i] = max(qg, g2 * dt)
        qh = c.horizontal_accel_noise_m_s2_rt_hz**2
        self._q_vel_body = (qh, qh, max(c.accel_noise_density_m_s2_rt_hz**2, va2 * dt))
        qa = c.accel_noise_density_m_s2_rt_hz**2
        self._q_vel_body_aided = (max(qa, va0 * dt), max(qa, va1 * dt), max(qa, va2 * dt))
        self._Q_dt = math.nan  # the diagonal of Q is rebuilt at the next step

    def _integrate(self, r: Float9, a_b: Float3, omega: Float3, dt: float) -> Float9:
        """The nominal state over ``dt``: height and velocity by the body acceleration ``a_b`` (plus
        gravity) at the attitude ``r`` (row by row), the attitude by ``omega``; the rotation it turned."""
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        a0, a1, a2 = a_b
        v0, v1, v2 = self._v
        acc_z = r20 * a0 + r21 * a1 + r22 * a2 + GRAVITY_M_S2
        self._pd += v2 * dt + 0.5 * acc_z * dt * dt
        self._v = (
            v0 + (r00 * a0 + r01 * a1 + r02 * a2) * dt,
            v1 + (r10 * a0 + r11 * a1 + r12 * a2) * dt,
            v2 + acc_z * dt,
        )
        wx, wy, wz = omega
        e = quat_exp(wx * dt, wy * dt, wz * dt)
        self._q = quat_unit(quat_mul(self._q, e))
        return _rot(e)

    def _propagate(self, gyro: Float3, accel: Float3, dt: float) -> None:
        """Nominal state and covariance over ``dt`` (first order; the attitude block exact).

        The nominal state in floats; ``P ← F P Fᵀ + Q``, then symmetrised, with ``F`` the identity
        but for its 34 entries ``_F_IDX`` (the attitude, velocity and height rows), written here:

            F[θ,θ] = exp(ω dt)ᵀ,  F[θ,b_g] = −dt I,  F[v,θ] = −dt (R a_b× + k R_xy V×),
            F[v,v] = I − k dt R_xy Rᵀ,  F[v,b_az] = −dt R e3,  F[p_d,v_d] = dt,

        ``R_xy``: ``R`` with its third column zeroed (the drag acts on body x and y only). With the
        quadratic drag the linear ``k`` of each body axis becomes its slope ``−∂D/∂V = k + 2 (ρ/2B) |V|``
        in ``F[v,θ]`` and ``F[v,v]`` (``k R_xy`` → ``R diag(k_x, k_y, 0)``); its part beyond ``k`` is
        added last, so that without it (``B`` off) every entry is computed exactly as the linear model's.
        """
        if self._velocity_aided:
            self._propagate_aided(gyro, accel, dt)
            return
        k = self._k
        kq = self._kq
        bg = self._bg
        wx, wy, wz = gyro[0] - bg[0], gyro[1] - bg[1], gyro[2] - bg[2]
        self._omega = (wx, wy, wz)
        fz = accel[2]
        self._fz = fz
        r = _rot(self._q)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        v0, v1, v2 = self._v
        # (0, 0) without the wind state: x − 0.0 is x, to the bit; landed, the ground holds the vehicle
        # and the rotors are still: the wind pushes nothing, and its state is left as it was
        w0, w1 = (0.0, 0.0) if self._resting else self._w
        u0, u1 = v0 - w0, v1 - w1  # the air velocity
        V0 = r00 * u0 + r10 * u1 + r20 * v2
        V1 = r01 * u0 + r11 * u1 + r21 * v2
        V2 = r02 * u0 + r12 * u1 + r22 * v2
        a0, a1, a2 = -k * V0 - kq * V0 * abs(V0), -k * V1 - kq * V1 * abs(V1), fz - self._ba[2]  # a_b
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = self._integrate(r, (a0, a1, a2), (wx, wy, wz), dt)
        kdt = k * dt
        # the quadratic drag's extra slope per body axis (0 without it), and the axes' slopes
        q0, q1 = 2.0 * kq * abs(V0), 2.0 * kq * abs(V1)
        k0, k1 = k + q0, k + q1
        q0dt, q1dt = q0 * dt, q1 * dt
        k0V1, k0V2, k1V0, k1V2 = k0 * V1, k0 * V2, k1 * V0, k1 * V2
        # row i of F[v,θ]: −dt (R_i × a_b + (R_i0 k_x, R_i1 k_y, 0) × V), the latter
        # (R_i1 k_y V2, −R_i0 k_x V2, R_i0 k_x V1 − R_i1 k_y V0); of F[v,v]: I − dt R diag(k_x, k_y, 0) Rᵀ
        entries: tuple[float, ...] = (
            e00, e10, e20, e01, e11, e21, e02, e12, e22,
            -dt, -dt, -dt,
            -dt * (r01 * a2 - r02 * a1 + r01 * k1V2),
            -dt * (r02 * a0 - r00 * a2 - r00 * k0V2),
            -dt * (r00 * a1 - r01 * a0 + (r00 * k0V1 - r01 * k1V0)),
            1.0 - (kdt * (r00 * r00 + r01 * r01) + (q0dt * r00 * r00 + q1dt * r01 * r01)),
            -(kdt * (r00 * r10 + r01 * r11) + (q0dt * r00 * r10 + q1dt * r01 * r11)),
            -(kdt * (r00 * r20 + r01 * r21) + (q0dt * r00 * r20 + q1dt * r01 * r21)),
            -dt * r02,
            -dt * (r11 * a2 - r12 * a1 + r11 * k1V2),
            -dt * (r12 * a0 - r10 * a2 - r10 * k0V2),
            -dt * (r10 * a1 - r11 * a0 + (r10 * k0V1 - r11 * k1V0)),
            -(kdt * (r10 * r00 + r11 * r01) + (q0dt * r10 * r00 + q1dt * r11 * r01)),
            1.0 - (kdt * (r10 * r10 + r11 * r11) + (q0dt * r10 * r10 + q1dt * r11 * r11)),
            -(kdt * (r10 * r20 + r11 * r21) + (q0dt * r10 * r20 + q1dt * r11 * r21)),
            -dt * r12,
            -dt * (r21 * a2 - r22 * a1 + r21 * k1V2),
            -dt * (r22 * a0 - r20 * a2 - r20 * k0V2),
            -dt * (r20 * a1 - r21 * a0 + (r20 * k0V1 - r21 * k1V0)),
            -(kdt * (r20 * r00 + r21 * r01) + (q0dt * r20 * r00 + q1dt * r21 * r01)),
            -(kdt * (r20 * r10 + r21 * r11) + (q0dt * r20 * r10 + q1dt * r21 * r11)),
            1.0 - (kdt * (r20 * r20 + r21 * r21) + (q0dt * r20 * r20 + q1dt * r21 * r21)),
            -dt * r22,
            dt,
        )  # fmt: skip
        if self._wind and self._resting:
            entries += (0.0,) * 6
        elif self._wind:
            # the drag reads v − w: F[v,w] = −(F[v,v] − I) over the wind's (x, y) columns
            entries += (
                1.0 - entries[15], -entries[16],
                -entries[22], 1.0 - entries[23],
                -entries[29], -entries[30],
            )  # fmt: skip
        self._F_flat[self._f_idx] = entries
        F = self._F
        kf = self._kf
        P = np.dot(np.dot(F, kf.P), F.T)
        P += self._process_noise(r, dt)
        P = P + P.T
        P *= 0.5
        kf.P = P

    def set_velocity_aided(self, aided: bool) -> None:
        """Predict with the accelerometer's x/y (an aided INS) while a velocity reference is fused.

        The drag model reads the *air*-relative velocity: against a ground-relative reference (the
        autopilot's GPS- or vision-aided velocity) it is off by the wind, in the prediction
        (``−k v`` for ``−k (v − w)``) and in the drag update alike, and the two fight. While aided
        the measured specific force is integrated instead (``v̇ = R (f − b_a) + g e3``), the drag
        update is not made, and the reference alone observes the velocity and the x/y bias; off,
        the drag model is back at the next sample. The shell turns it on only while the reference
        is fresh: integrated with nothing to pull it in, the accelerometer's error walks away.
        """
        self._velocity_aided = bool(aided)

    @property
    def velocity_aided(self) -> bool:
        """Whether the prediction integrates the accelerometer's x/y (``set_velocity_aided``)."""
        return self._velocity_aided

    def _propagate_aided(self, gyro: Float3, accel: Float3, dt: float) -> None:
        """``_propagate`` with the accelerometer integrated on every axis: ``a_b = f − b_a``.

        ``F`` is the identity but for ``F[θ,θ] = exp(ω dt)ᵀ``, ``F[θ,b_g] = −dt I``,
        ``F[v,θ] = −dt R a_b×``, ``F[v,b_a] = −dt R``, ``F[p_d,v_d] = dt``.
        """
        bg = self._bg
        wx, wy, wz = gyro[0] - bg[0], gyro[1] - bg[1], gyro[2] - bg[2]
        self._omega = (wx, wy, wz)
        self._fz = accel[2]
        r = _rot(self._q)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = r
        ba = self._ba
        a0, a1, a2 = accel[0] - ba[0], accel[1] - ba[1], accel[2] - ba[2]
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = self._integrate(r, (a0, a1, a2), (wx, wy, wz), dt)
        self._F_aided_flat[self._f_aided_idx] = (
            e00, e10, e20, e01, e11, e21, e02, e12, e22,
            -dt, -dt, -dt,
            -dt * (r01 * a2 - r02 * a1), -dt * (r02 * a0 - r00 * a2), -dt * (r00 * a1 - r01 * a0),
            -dt * r00, -dt * r01, -dt * r02,
            -dt * (r11 * a2 - r12 * a1), -dt * (r12 * a0 - r10 * a2), -dt * (r10 * a1 - r11 * a0),
            -dt * r10, -dt * r11, -dt * r12,
            -dt * (r21 * a2 - r22 * a1), -dt * (r22 * a0 - r20 * a2), -dt * (r20 * a1 - r21 * a0),
            -dt * r20, -dt * r21, -dt * r22,
            dt,
        )  # fmt: skip
        F = self._F_aided
        kf = self._kf
        P = np.dot(np.dot(F, kf.P), F.T)
        P += self._process_noise(r, dt, self._q_vel_body_aided)
        P = P + P.T
        P *= 0.5
        kf.P = P

    def drag_prediction(self) -> tuple[Float2, NDArray[np.float64]]:
        """The drag measurement the state predicts, ``f_xy = D(V_xy) + b_a,xy``, and its Jacobian
        ``∂f_xy/∂δx`` (2 × 14) in the error state: what ``update_accel`` fuses a sample against."""
        f, entries = self._drag_model()
        n = self._n
        H = np.zeros((2, n + 2))
        H.reshape(-1)[self._haccel_idx] = entries
        H[0, 11] = H[1, 12] = 1.0
        return f, H[:, :n]

    def _drag_model(self) -> tuple[Float2, tuple[float, ...]]:
        """``D(V_xy) + b_a,xy`` and the entries ``_HACCEL_IDX`` of its Jacobian: with the slope
        ``k_i = −∂D/∂V_i = k + 2 (ρ/2B) |V_i|`` of each axis, ``H[:, θ] = −diag(k_i) (V×)[:2]``,
        ``H[:, v] = −diag(k_i) Rᵀ[:2]``, ``H[:, b_a,xy] = I``."""
        k, kq = self._k, self._kq
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = _rot(self._q)
        v0, v1, v2 = self._v
        w0, w1 = self._w
        u0, u1 = v0 - w0, v1 - w1  # the air velocity (the ground's without the wind state)
        V0 = r00 * u0 + r10 * u1 + r20 * v2
        V1 = r01 * u0 + r11 * u1 + r21 * v2
        V2 = r02 * u0 + r12 * u1 + r22 * v2
        ba = self._ba
        f = (-k * V0 - kq * V0 * abs(V0) + ba[0], -k * V1 - kq * V1 * abs(V1) + ba[1])
        k0, k1 = k + 2.0 * kq * abs(V0), k + 2.0 * kq * abs(V1)
        entries: tuple[float, ...] = (
            k0 * V2,
            -k0 * V1,
            -k0 * r00,
            -k0 * r10,
            -k0 * r20,
            -k1 * V2,
            k1 * V0,
            -k1 * r01,
            -k1 * r11,
            -k1 * r21,
        )
        if self._wind:  # H[:, w] = −H[:, v_xy]
            entries += (k0 * r00, k0 * r10, k1 * r01, k1 * r11)
        return f, entries

    def _update_accel(self, accel: Float3) -> Outcome:
        """The drag update on a checked sample of the instant just predicted."""
        f, entries = self._drag_model()
        y = (accel[0] - f[0], accel[1] - f[1])
        u = self._accel
        u.Hx_flat[self._haccel_idx] = entries
        return self._fuse(Channel.ACCEL, y, u)

    def _set_air_pressure(self, pressure_pa: float) -> None:
        """The quadratic drag's ``ρ/2B`` at this static pressure (ISA temperature), if it has one."""
        c = self.config
        if c.drag_ballistic_coef_kg_m2 > 0.0:
            rho = isa_density_kg_m3(pressure_pa, c.sea_level_pressure_pa, c.sea_level_temperature_k)
            self._kq = 0.5 * rho / c.drag_ballistic_coef_kg_m2

    def _update_at_rest(self, gyro: Float3, accel: Float3) -> Outcome:
        """The at-rest update on a checked sample of the instant just predicted."""
        r = _rot(self._q)
        d0, d1, d2 = r[6], r[7], r[8]  # Rᵀ e3: down in body axes
        v0, v1, v2 = self._v
        bg = self._bg
        ba = self._ba
        g = GRAVITY_M_S2
        y = (
            -v0,
            -v1,
            -v2,
            gyro[0] - bg[0],
            gyro[1] - bg[1],
            gyro[2] - bg[2],
            accel[0] - (-g * d0 + ba[0]),
            accel[1] - (-g * d1 + ba[1]),
            accel[2] - (-g * d2 + ba[2]),
        )
        u = self._rest  # H[6:9, θ] = −g (Rᵀ e3)×, the rest constant
        u.Hx_flat[self._hrest_idx] = (g * d2, -g * d1, -g * d2, g * d0, g * d1, -g * d0)
        return self._fuse(Channel.AT_REST, y, u)

    def _fuse(self, ch: Channel, y: tuple[float, ...], u: _Fusion) -> Outcome:
        """Gate the residual ``y``, then the Joseph-form update and the injection into the nominal state.

        ``K = P Hᵀ S⁻¹``, ``δx = K y``, and with the reset Jacobian ``G`` (identity but for the
        attitude block ``I − ½ δθ×``) ``P ← G [(I − KH) P (I − KH)ᵀ + K R Kᵀ] Gᵀ`` (as ``_Fusion``
        says). On a non-finite ``δx`` or ``P`` the state is kept.
        """
        kf = self._kf
        P = kf.P
        M = u.M
        M[: self._n, : self._n] = P
        gain = _gain(M, u.Hx, y)
        if gain is None or not math.isfinite(gain[2]):
            return self._count(ch, Outcome.NUMERICAL)
        PHt, SiA, d2 = gain
        m = u.m
        key = ch._value_
        if d2 > self._gate[m]:
            self._gated_run[key] += 1
            if self._gated_run[key] <= self.config.gate_override_count:
                return self._count(ch, Outcome.GATED)
            # recovery: the state, not the sensor, is off; widen what this channel observes, within
            # its ceilings, and take the sample as noisy as its innovation says
            self._gate_overrides += 1
            widened = recovery_matrices(P, M, u.Hx, y, d2, self._recovery_states[ch], self._recovery_std)
            gain = None if widened is None else _gain(widened, u.Hx, y)
            if widened is None or gain is None:
                return self._count(ch, Outcome.NUMERICAL)
            M = widened  # the Joseph form below with P' and R'
            PHt, SiA, _ = gain
        else:
            self._gated_run[key] = 0
        KD = np.dot(PHt, SiA)  # [K | δx]
        dx: list[float] = KD[:, m].tolist()
        if not all(map(math.isfinite, dx)):
            return self._count(ch, Outcome.NUMERICAL)
        t0, t1, t2 = dx[0], dx[1], dx[2]
        G = self._G
        self._G_flat[self._g_idx] = (0.5 * t2, -0.5 * t1, -0.5 * t2, 0.5 * t0, 0.5 * t1, -0.5 * t0)
        W = np.dot(G, u.E - np.dot(KD[:, :m], u.Hx))
        P_new = np.dot(np.dot(W, M), W.T)
        if not np.isfinite(P_new).all():
            return self._count(ch, Outcome.NUMERICAL)
        self._q = quat_mul_exp(self._q, t0, t1, t2)
        bg, v, ba = self._bg, self._v, self._ba
        self._bg = (bg[0] + dx[3], bg[1] + dx[4], bg[2] + dx[5])
        self._v = (v[0] + dx[6], v[1] + dx[7], v[2] + dx[8])
        self._pd += dx[9]
        self._bb += dx[10]
        self._ba = (ba[0] + dx[11], ba[1] + dx[12], ba[2] + dx[13])
        if self._wind:
            w = self._w
            self._w = (w[0] + dx[14], w[1] + dx[15])
        kf.P = P_new
        self.history._replace_latest(self._q, self._v, self._pd)
        return self._count(ch, Outcome.ACCEPTED)


def _across(u: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors orthogonal to the unit vector ``u`` and to each other."""
    other = _EYE3[int(np.argmin(np.abs(u)))]
    e1 = np.cross(u, other)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(u, e1)


def recovery_std_ceilings(config: EkfConfig) -> NDArray[np.float64]:
    """Per error state, the most a gate recovery widens its sigma to (``inf``: not a recovery state)."""
    ceiling = np.full(N_ERR_WIND if config.estimate_wind else N_ERR, math.inf)
    ceiling[TH] = config.recovery_attitude_std_rad
    ceiling[BG] = config.recovery_gyro_bias_std_rad_s
    ceiling[VEL] = config.recovery_velocity_std_m_s
    ceiling[PD] = config.recovery_down_std_m
    if config.estimate_wind:
        ceiling[WIND] = config.recovery_wind_std_m_s
    return ceiling


def recovery_matrices(
    P: NDArray[np.float64],
    M: NDArray[np.float64],
    Hx: NDArray[np.float64],
    y: tuple[float, ...],
    d2: float,
    states: list[int],
    ceiling_std: NDArray[np.float64],
) -> NDArray[np.float64] | None:
    """``diag(P', R')`` of a forced re-fusion (a new matrix; ``M = diag(P, R)``, ``Hx = [H | I]``).

    ``P'``: ``P`` with the sigmas of ``states`` scaled toward ``√(d²/m)`` of themselves (which would
    make the innovation ≈ 1σ), each at most its ceiling and never narrowed, correlations kept.
    ``R'``: ``R``, or if the innovation is still beyond one sigma under ``P'`` (``d'² > m``),
    ``R + (c − 1) S'`` with ``c = d'²/m``, so that ``S'' = c S'`` and ``yᵀ S''⁻¹ y = m``. None if ``S'``
    is singular.
    """
    m = len(y)
    n = P.shape[0]
    out = M.copy()
    sd = np.sqrt(np.maximum(np.diag(P)[states], 0.0))
    wanted = np.minimum(sd * math.sqrt(d2 / m), ceiling_std[states])
    scale = np.ones(n)
    scale[states] = np.where(sd > 0.0, np.maximum(sd, wanted) / np.where(sd > 0.0, sd, 1.0), 1.0)
    out[:n, :n] = P * np.outer(scale, scale)
    gain = _gain(out, Hx, y)
    if gain is None:
        return None
    d2_widened = gain[2]
    if d2_widened > m:
        S = Hx @ out @ Hx.T
        out[n:, n:] += (d2_widened / m - 1.0) * S
    return out


def _gain(
    M: NDArray[np.float64], Hx: NDArray[np.float64], y: tuple[float, ...]
) -> tuple[NDArray[np.float64], NDArray[np.float64], float] | None:
    """``P Hᵀ``, ``[S⁻¹ | S⁻¹ y]`` and ``yᵀ S⁻¹ y`` for ``S = H P Hᵀ + R``; None if ``S`` is singular.

    ``M = diag(P, R)`` and ``Hx = [H | I]`` (see ``_Fusion``). One and two rows (the baro, the
    drag): ``S⁻¹`` in closed form; more: ``numpy.linalg.inv``.
    """
    MHt = np.dot(M, Hx.T)  # [P Hᵀ; R]
    S = np.dot(Hx, MHt)
    m = len(y)
    PHt = MHt[: M.shape[0] - m]
    if m == 1:
        s = float(S[0, 0])
        if s == 0.0:
            return None
        y0 = y[0]
        sy = y0 / s
        return PHt, np.array([[1.0 / s, sy]]), y0 * sy
    if m == 2:
        (s00, s01), (s10, s11) = S.tolist()
        det = s00 * s11 - s01 * s10
        if det == 0.0:
            return None
        y0, y1 = y
        i00, i01, i10, i11 = s11 / det, -s01 / det, -s10 / det, s00 / det
        sy0 = i00 * y0 + i01 * y1
        sy1 = i10 * y0 + i11 * y1
        return PHt, np.array([[i00, i01, sy0], [i10, i11, sy1]]), y0 * sy0 + y1 * sy1
    try:
        Si = np.linalg.inv(S)
    except np.linalg.LinAlgError:
        return None
    ya = np.array(y)
    Siy = np.dot(Si, ya)
    return PHt, np.concatenate((Si, Siy[:, None]), axis=1), float(ya @ Siy)
