"""The wind state: observed through the flows' direction with vertical motion, unobserved without.

Flights in the SITL's vehicle and inner loop, in a steady wind, over a flat floor at height ``d``
(the NED origin's down is the floor): the IMU and barometer models, the autopilot's attitude as
the companion always fuses it, and a downward aperture's average flow ``w = v/d`` with the
tracker's noise (σ 0.02 1/s per axis) every 40 ms. Forward at 0.3 m/s over the ground, as the
paper's §7.2.1; with or without a vertical excitation of the height (``HeightExcitation``'s:
± 0.1 d* over 6 s, a climb rate of ≈ 0.16 m/s at most). The filter starts calm (w = 0, σ 3 m/s).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import pytest
from numpy.typing import NDArray

from companion.estimation import Ekf, EkfConfig, Outcome
from companion.geometry import GRAVITY_M_S2
from sitl.flight_controller import FlightController, FlightControllerParams
from sitl.interfaces import ControlDemand, DemandKind
from sitl.sensors import Barometer, BaroParams, Imu, ImuParams
from sitl.vehicle import Vehicle, VehicleParams, VehicleState
from tests.companion.estimation.test_ekf import _demand_q

Array = NDArray[np.float64]
DT_S = 1.0 / 400.0
FLOW_PERIOD_S = 0.04
FLOW_NOISE_1_S = 0.02
HEIGHT_M = 1.5
SPEED_M_S = 0.3
EXCITATION = (0.1 * HEIGHT_M, 6.0)  # amplitude (m), period (s)
DURATION_S = 16.0
WIND = EkfConfig(fuse_autopilot_attitude=True, estimate_wind=True)


@dataclass(frozen=True)
class WindRun:
    """The filter's wind and its sigma after every flow, and the truth."""

    t_s: Array
    wind: Array  # (n, 2)
    wind_std: Array  # (n, 2)
    true_wind: Array  # (2,)
    v_err: Array  # (n, 3) estimated minus true ground velocity
    flow_outcomes: dict[Outcome, int]


def fly_in_wind(wind_ne_m_s: tuple[float, float], excite: bool, seed: int = 5) -> WindRun:
    """Fly north at 0.3 m/s over the ground in a steady wind, the filter fed as the pipeline feeds it."""
    vp = VehicleParams()
    rng = np.random.default_rng(seed)
    r_fc, r_imu, r_baro, r_flow = (np.random.default_rng(int(s)) for s in rng.integers(0, 2**32, 4))
    vehicle = Vehicle(vp, VehicleState.hovering(vp, (0.0, 0.0, -HEIGHT_M)))
    fc = FlightController(FlightControllerParams.ardupilot(), vp, r_fc)
    level = np.array([1.0, 0.0, 0.0, 0.0])
    fc.reset(ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=level), vehicle)
    imu = Imu(ImuParams(), r_imu)
    baro = Barometer(BaroParams(), r_baro)
    wind3 = (wind_ne_m_s[0], wind_ne_m_s[1], 0.0)
    w_true = np.array(wind3)
    t0 = vehicle.t_s
    truth0 = vehicle.truth()
    ekf = Ekf.seeded_in_flight(WIND, t0, truth0.q_body_to_ned, truth0.v_ned_m_s, down0_m=-HEIGHT_M)
    amp, period = EXCITATION
    out_t, out_w, out_sd, out_ve = [], [], [], []
    outcomes: dict[Outcome, int] = {}
    next_cmd_s = next_flow_s = next_ap_s = t0
    for _ in range(round(DURATION_S / DT_S)):
        now = vehicle.t_s
        if now + 1e-9 >= next_cmd_s:
            next_cmd_s += 0.02
            v = np.array([vehicle.vn, vehicle.ve])
            v_ref = np.array([SPEED_M_S * min((now - t0) / 2.0, 1.0), 0.0])
            a = 1.0 * (v_ref - v) + vp.rotor_drag_1_s * (v - w_true[:2])
            climb = 0.0
            if excite:  # the height d* (1 + a sin 2πt/T): its rate, and a pull back onto it
                phase = 2.0 * math.pi * (now - t0) / period
                wanted_h = HEIGHT_M + amp * math.sin(phase)
                climb = amp * 2.0 * math.pi / period * math.cos(phase) + 1.0 * (wanted_h + vehicle.pd)
            qd = _demand_q(np.array([a[0], a[1], -GRAVITY_M_S2]), 0.0)
            fc.command(
                ControlDemand(DemandKind.ATTITUDE_CLIMB_RATE, q_body_to_ned=qd, climb_rate_m_s=climb), now
            )
        thrust, torque = fc.step(vehicle)
        vehicle.step(thrust, torque, wind3)
        truth = vehicle.truth()
        imu.push(truth)
        baro.push(truth)
        for s in imu.ready(truth.t_s):
            ekf.step_imu(s)
        for b in baro.ready(truth.t_s):
            ekf.update_baro(b)
        if truth.t_s + 1e-9 >= next_ap_s:  # the autopilot's attitude, as the companion fuses it
            next_ap_s += 0.02
            ekf.update_autopilot_attitude(truth.t_s, truth.q_body_to_ned)
        if truth.t_s + 1e-9 >= next_flow_s:
            next_flow_s += FLOW_PERIOD_S
            height = -float(truth.p_ned_m[2])
            w = truth.v_ned_m_s / height + r_flow.normal(0.0, FLOW_NOISE_1_S, 3)
            o = ekf.update_flow(truth.t_s, w)
            outcomes[o] = outcomes.get(o, 0) + 1
            st = ekf.state()
            out_t.append(truth.t_s - t0)
            out_w.append(st.wind_ned_m_s)
            out_sd.append(st.wind_std_ned_m_s)
            out_ve.append(st.v_ned_m_s - truth.v_ned_m_s)
    return WindRun(np.array(out_t), np.array(out_w), np.array(out_sd), w_true[:2], np.array(out_ve), outcomes)


@pytest.fixture(scope="module")
def head_on_excited() -> WindRun:
    return fly_in_wind((-1.0, 0.0), excite=True)


@pytest.fixture(scope="module")
def head_on_level() -> WindRun:
    return fly_in_wind((-1.0, 0.0), excite=False)


def test_that_with_vertical_excitation_a_head_on_wind_converges(head_on_excited: WindRun) -> None:
    r = head_on_excited
    late = r.t_s > 8.0
    err = np.abs(r.wind[late] - r.true_wind).max(axis=0)
    # along the track within 0.2 m/s of 1 m/s from 8 s on, across within 0.06; the sigma says so
    assert err[0] < 0.2 and err[1] < 0.06, err
    assert r.wind_std[late][-1].max() < 0.1
    assert np.all(np.abs(r.wind[late] - r.true_wind) < 3.0 * r.wind_std[late] + 0.02)
    # and the ground velocity the law flies on with it
    assert np.abs(r.v_err[late][:, :2]).max() < 0.2


def test_that_without_vertical_motion_the_along_track_wind_stays_unobserved(head_on_level: WindRun) -> None:
    r = head_on_level
    after_5 = r.t_s > 5.0
    sd_along = r.wind_std[after_5][:, 0]
    # the start's velocity (the autopilot's, σ 0.1) put a figure on it; level, nothing adds to it:
    # its variance grows at no less than half the walk's rate q² (the drag and the tilt keep a
    # little), never shrinks, and the estimate stays within it (nothing diverges)
    grown = sd_along[-1] ** 2 - sd_along[0] ** 2
    elapsed = r.t_s[after_5][-1] - r.t_s[after_5][0]
    assert grown > 0.5 * WIND.wind_random_walk_m_s2_rt_hz**2 * elapsed
    assert np.all(np.diff(sd_along) > -1e-3)
    assert np.all(np.abs(r.wind[after_5] - r.true_wind) < 3.0 * r.wind_std[after_5])
    assert np.all(np.isfinite(r.wind))


def test_that_without_the_wind_state_the_flow_is_not_fused() -> None:
    ekf = Ekf(dataclasses.replace(WIND, estimate_wind=False), 0.0, (1.0, 0.0, 0.0, 0.0))
    assert ekf.update_flow(0.0, (0.2, 0.0, 0.01)) is Outcome.DISABLED
    st = ekf.state()
    assert st.covariance.shape == (14, 14) and all(math.isnan(x) for x in st.wind_ned_m_s)


@pytest.mark.parametrize(
    ("w", "outcome"),
    [
        ((0.01, 0.0, 0.0), Outcome.OUT_OF_RANGE),  # hover: no direction
        ((math.nan, 0.0, 0.1), Outcome.NON_FINITE),
        ((0.1, 0.2), Outcome.MALFORMED),
        ((1e3, 0.0, 0.0), Outcome.OUT_OF_RANGE),
    ],
)
def test_that_a_bad_flow_is_refused_and_leaves_the_state(w: tuple[float, ...], outcome: Outcome) -> None:
    ekf = Ekf(WIND, 0.0, (1.0, 0.0, 0.0, 0.0))
    before = ekf.state()
    assert ekf.update_flow(0.0, w) is outcome
    after = ekf.state()
    assert np.array_equal(before.covariance, after.covariance)
    assert before.wind_ned_m_s == after.wind_ned_m_s
