"""The emulated autopilots' velocity estimate and estimator status, read by the companion's own decoder.

A scenario's ``autopilot.velocity_aided`` gives the emulators a GPS-like estimate: ArduCopter's
LOCAL_POSITION_NED and EKF_STATUS_REPORT, PX4's ODOMETRY and ESTIMATOR_STATUS, at the rates the companion
asks for (``companion.io.mavlink_link.*_VELOCITY_STREAMS``); losing the aiding (the ``aiding_loss``
fault, ``set_velocity_aided``) flips the status at once while the estimate goes on, as the real
ones' do (``tests/companion/io/test_recorded_velocity.py``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.io.mavlink import ArduCopterMode
from companion.io.mavlink.velocity import VelocityDecoder, decode_velocity
from companion.io.mavlink_link import ARDUPILOT_VELOCITY_STREAMS, PX4_VELOCITY_STREAMS
from companion.measurements import VelocityAiding
from sitl.faults import AidingLoss, FaultSet
from sitl.lockstep import emulated_autopilot
from sitl.scenario import load_scenario, scenario_from_dict
from sitl.shipped import scenario_path
from tests.sitl.mavlink_clients import HOVER, Client

V_TRUE = np.array([0.4, -0.3, 0.1])
STD = 0.05


def scenario(flavour: str, aided: bool) -> Any:
    """The flat floor's scenario with the autopilot ``flavour``, aided or not."""
    data = load_scenario(scenario_path("exp-flat-floor")).model_dump(mode="json")
    data["autopilot"] |= {"flavour": flavour, "velocity_aided": aided, "velocity_std_m_s": STD}
    return scenario_from_dict(data)


def fly_emulator(
    flavour: str, aided: bool, seconds: float, lose_at_s: float | None = None
) -> list[tuple[float, Any]]:
    """The emulator asked for the companion's velocity streams, stepped at 400 Hz for ``seconds``
    on a truth moving at ``V_TRUE``; every message it sent, with the instant."""
    ap = emulated_autopilot(
        scenario(flavour, aided), -30.0, np.random.default_rng(1), {}, ArduCopterMode.GUIDED_NOGPS
    )
    client = Client()
    streams = PX4_VELOCITY_STREAMS if flavour == "px4" else ARDUPILOT_VELOCITY_STREAMS
    out: list[tuple[float, Any]] = []
    truth = dataclasses.replace(HOVER, v_ned_m_s=V_TRUE)
    for r in streams:
        ap.receive(
            client.command(
                mav2.MAV_CMD_SET_MESSAGE_INTERVAL, float(r.message), 1e6 / r.rate_hz, 0, 0, 0, 0, 0
            ),
            0.0,
        )
    for k in range(round(seconds * 400)):
        t = k / 400.0
        if lose_at_s is not None:
            ap.set_velocity_aided(t < lose_at_s)
        out += [(t, m) for m in client.decode(ap.outgoing(t, dataclasses.replace(truth, t_s=t)))]
    return out


@pytest.mark.parametrize(("flavour", "velocity"), [("ardupilot", "LOCAL_POSITION_NED"), ("px4", "ODOMETRY")])
def test_that_an_aided_emulator_sends_the_truth_with_its_noise_and_says_aided(
    flavour: str, velocity: str
) -> None:
    msgs = fly_emulator(flavour, True, 2.0)
    dec = VelocityDecoder()
    samples = []
    for t, m in msgs:
        dec.status(m, t)
        d = decode_velocity(m) if m.get_type() == velocity else None
        if d is not None:
            samples.append(dec.sample(d, t, t))
    assert len(samples) == pytest.approx(60, abs=3)  # 30 Hz, as asked
    later = [s for s in samples if s.t_s > 0.5]  # once a status arrived
    assert all(s.aiding is VelocityAiding.AIDED for s in later)
    v = np.array([s.v_ned_m_s for s in later])
    assert np.all(np.abs(v - V_TRUE) < 5 * STD)
    assert np.std(v[:, 0]) == pytest.approx(STD, rel=0.35)
    if flavour == "px4":
        assert later[0].std_m_s == pytest.approx(STD)
    else:
        assert later[0].std_m_s is None


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_that_losing_the_aiding_flips_the_status_and_the_estimate_goes_on(flavour: str) -> None:
    msgs = fly_emulator(flavour, True, 2.0, lose_at_s=1.0)
    status_type = "ESTIMATOR_STATUS" if flavour == "px4" else "EKF_STATUS_REPORT"
    velocity_type = "ODOMETRY" if flavour == "px4" else "LOCAL_POSITION_NED"
    dec = VelocityDecoder()
    aiding = [(t, dec.aiding(t)) for t, m in msgs if dec.status(m, t) and m.get_type() == status_type]
    assert {a for t, a in aiding if t < 1.0} == {VelocityAiding.AIDED}
    assert {a for t, a in aiding if t >= 1.0} == {VelocityAiding.NOT_AIDED}
    assert len([t for t, m in msgs if m.get_type() == velocity_type and t >= 1.0]) == pytest.approx(30, abs=2)


@pytest.mark.parametrize("flavour", ["ardupilot", "px4"])
def test_that_a_gps_denied_emulator_sends_no_estimate_and_says_not_aided(flavour: str) -> None:
    msgs = fly_emulator(flavour, False, 1.5)
    types = {m.get_type() for _, m in msgs}
    assert not types & {"LOCAL_POSITION_NED", "ODOMETRY"}
    dec = VelocityDecoder()
    assert [dec.aiding(t) for t, m in msgs if dec.status(m, t)][-1] is VelocityAiding.NOT_AIDED


def test_that_the_aiding_loss_fault_acts_over_its_window() -> None:
    faults = FaultSet([AidingLoss(start_s=3.0, duration_s=2.0)], 0)
    assert [faults.velocity_aided(t) for t in (2.9, 3.0, 4.9, 5.0)] == [True, False, False, True]
