"""Stream rates: our emulated PX4 and ArduCopter against the real ones, at the companion's requests.

The real figures come from the recordings (``tests/data/autopilots/``): what PX4 SIH and ArduCopter
SITL sent, counted on their own clocks, after the companion's own requests (recorded too, in the
``*.sent.tlog`` files). Here the emulators get those same request frames, byte for byte, and are
stepped on the serve shell's physics clock; each stream must come out within 20 % of the real rate
(issue 19's figure). ``fidelity_table`` prints the comparison (``python -m tests.sitl.test_stream_fidelity``).
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav2

from sitl.ardupilot import ArduPilotCopter
from sitl.lockstep import PHYSICS_RATE_HZ
from sitl.mavlink_autopilot import AUTOPILOT_SYSTEM_ID, MavlinkAutopilot
from sitl.px4 import Px4Autopilot
from tests.sitl.mavlink_clients import HOVER
from tests.tlog_replay import messages, read_tlog

TOLERANCE = 0.20  # issue 19: each stream within 20 % of the real autopilot's
SETTLE_S, MEASURE_S = 1.0, 3.0  # the emulator's rates are counted over [SETTLE_S, SETTLE_S + MEASURE_S)

RECORDINGS = {"px4": "px4_sih_onboard_connect", "ardupilot": "arducopter_plus_connect"}
# the streams the companion asks for (companion.io.mavlink_link.PX4_STREAMS / ARDUPILOT_STREAMS),
# and the unasked ones it reads (PX4: SYS_STATUS for health; both: HEARTBEAT)
STREAMS = {
    "px4": ("HIGHRES_IMU", "ATTITUDE_QUATERNION", "SCALED_PRESSURE", "SYS_STATUS", "HEARTBEAT"),
    "ardupilot": ("RAW_IMU", "ATTITUDE_QUATERNION", "SCALED_PRESSURE", "HEARTBEAT"),
}


def emulator(flavour: str) -> MavlinkAutopilot[Any]:
    """The emulated autopilot, booted well before the measurement (settled, disarmed)."""
    return Px4Autopilot(boot_t_s=-60.0) if flavour == "px4" else ArduPilotCopter(boot_t_s=-60.0)


def companion_requests(flavour: str) -> list[Any]:
    """The stream requests (SET_MESSAGE_INTERVAL) the companion sent the real autopilot, in order."""
    return [
        m
        for m in messages(read_tlog(f"{RECORDINGS[flavour]}.sent.tlog"), "COMMAND_LONG")
        if m.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL
    ]


def addressed_to_emulator(request: Any) -> bytes:
    """The same request to our emulator's system (the recorded PX4 was instance 2, system 3)."""
    enc = mav2.MAVLink(None, srcSystem=request.get_srcSystem(), srcComponent=request.get_srcComponent())
    fields = [request.param1, request.param2, request.param3, request.param4, request.param5]
    msg = enc.command_long_encode(
        AUTOPILOT_SYSTEM_ID,
        request.target_component,
        request.command,
        request.confirmation,
        *fields,
        request.param6,
        request.param7,
    )
    return bytes(msg.pack(enc))


def _stamp_s(msg: Any) -> float:
    """The autopilot's own time of a message (arrival for those that carry none)."""
    if hasattr(msg, "time_usec") and msg.time_usec:
        return float(msg.time_usec) * 1e-6
    if hasattr(msg, "time_boot_ms"):
        return float(msg.time_boot_ms) * 1e-3
    return float(msg._timestamp)


def real_rate_hz(flavour: str, name: str) -> float:
    """The real autopilot's rate of ``name`` in the recording, on its own clock."""
    msgs = messages(read_tlog(f"{RECORDINGS[flavour]}.tlog"), name)
    if name not in ("HEARTBEAT",):  # streams: the recorded window only
        stamps = [_stamp_s(m) for m in msgs]
    else:
        stamps = [float(m._timestamp) for m in msgs]
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


def emulated_rates_hz(flavour: str) -> dict[str, float]:
    """Our emulator's rates after the companion's recorded requests, stepped at the physics rate."""
    ap = emulator(flavour)
    dec = mav2.MAVLink(None)
    for request in companion_requests(flavour):
        ap.receive(addressed_to_emulator(request), 0.0)
    counts: Counter[str] = Counter()
    dt_s = 1.0 / PHYSICS_RATE_HZ
    for i in range(round((SETTLE_S + MEASURE_S) * PHYSICS_RATE_HZ)):
        t_s = i * dt_s
        for frame in ap.outgoing(t_s, HOVER):
            for m in dec.parse_buffer(frame) or []:
                if t_s >= SETTLE_S:
                    counts[m.get_type()] += 1
    return {name: n / MEASURE_S for name, n in counts.items()}


def fidelity_table() -> list[tuple[str, str, float, float]]:
    """(flavour, stream, real Hz, ours Hz) for every stream compared."""
    rows = []
    for flavour, names in STREAMS.items():
        ours = emulated_rates_hz(flavour)
        rows += [(flavour, name, real_rate_hz(flavour, name), ours.get(name, 0.0)) for name in names]
    return rows


@pytest.mark.parametrize(("flavour", "name"), [(f, n) for f, names in STREAMS.items() for n in names])
def test_that_each_emulated_stream_runs_within_20_percent_of_the_real_autopilots(
    flavour: str, name: str
) -> None:
    real_hz = real_rate_hz(flavour, name)
    ours_hz = emulated_rates_hz(flavour).get(name, 0.0)
    assert ours_hz == pytest.approx(real_hz, rel=TOLERANCE), f"{flavour} {name}: real {real_hz:.1f} Hz"


@pytest.mark.parametrize(
    ("asked_hz", "sent_hz"), [(500.0, 250.0), (250.0, 250.0), (200.0, 125.0), (100.0, 100.0), (50.0, 50.0)]
)
def test_that_the_emulated_px4_sends_its_imu_on_fresh_4_ms_samples_as_px4s_scheduler_does(
    asked_hz: float, sent_hz: float
) -> None:
    """PX4's MavlinkStream rule on SIH's 4 ms samples: an interval rounds to whole samples, and one a
    little over a sample (200 Hz: 5 ms) slips to two (125 Hz, as the recording shows); at any step."""
    for physics_hz in (PHYSICS_RATE_HZ, 1000.0):
        ap = Px4Autopilot(boot_t_s=-60.0)
        enc = mav2.MAVLink(None, srcSystem=255, srcComponent=190)
        request = enc.command_long_encode(
            AUTOPILOT_SYSTEM_ID, 1, mav2.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 105, 1e6 / asked_hz, 0, 0, 0, 0, 0
        )
        ap.receive(bytes(request.pack(enc)), 0.0)
        dec, stamps = mav2.MAVLink(None), []
        for i in range(round(2.0 * physics_hz)):
            for frame in ap.outgoing(i / physics_hz, HOVER):
                stamps += [
                    i / physics_hz for m in dec.parse_buffer(frame) or [] if m.get_type() == "HIGHRES_IMU"
                ]
        late = [t for t in stamps if t >= 1.0]
        assert len(late) / 1.0 == pytest.approx(sent_hz, abs=1.0), physics_hz


def test_that_the_emulated_arducopter_refuses_a_message_it_has_not_as_the_real_one_did() -> None:
    """The recorded request for HIL_STATE_QUATERNION (115): real ArduCopter SITL said so in a
    STATUSTEXT, then acknowledged MAV_RESULT_DENIED; ours must answer the same, in that order."""
    hil_state = mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
    (request,) = [m for m in companion_requests("ardupilot") if round(m.param1) == hil_state]

    def answer(msgs: list[Any]) -> list[tuple[str, object]]:
        return [
            (m.get_type(), str(m.text) if m.get_type() == "STATUSTEXT" else (m.command, m.result))
            for m in msgs
            if (m.get_type() == "STATUSTEXT" and "ap_message" in str(m.text))
            or (m.get_type() == "COMMAND_ACK" and m.result != mav2.MAV_RESULT_ACCEPTED)
        ]

    real = answer(messages(read_tlog(f"{RECORDINGS['ardupilot']}.tlog"), "STATUSTEXT", "COMMAND_ACK"))
    assert real == [
        ("STATUSTEXT", "No ap_message for mavlink id (115)"),
        ("COMMAND_ACK", (mav2.MAV_CMD_SET_MESSAGE_INTERVAL, mav2.MAV_RESULT_DENIED)),
    ]
    ap = emulator("ardupilot")
    ap.receive(addressed_to_emulator(request), 0.0)
    dec = mav2.MAVLink(None)
    ours = [m for frame in ap.outgoing(0.0, HOVER) for m in dec.parse_buffer(frame) or []]
    assert answer(ours) == real


def test_that_the_companions_requests_in_the_recordings_are_the_ones_the_link_sends() -> None:
    """The requests fed to the emulators are the link's streams: the comparison is at the right rates."""
    from companion.io.mavlink_link import ARDUPILOT_STREAMS
    from tests.tlog_replay import RECORDED_PX4_STREAMS

    for flavour, streams in (("px4", RECORDED_PX4_STREAMS), ("ardupilot", ARDUPILOT_STREAMS)):
        asked = {(round(m.param1), m.param2) for m in companion_requests(flavour)}
        assert {(int(s.message), 1e6 / s.rate_hz) for s in streams} <= asked


if __name__ == "__main__":
    print("| autopilot | stream | real Hz | ours Hz |\n|---|---|---|---|")
    for flavour, name, real_hz, ours_hz in fidelity_table():
        print(f"| {flavour} | {name} | {real_hz:.1f} | {ours_hz:.1f} |")
