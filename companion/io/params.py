"""Autopilot parameters over a MavlinkLink, and the one the companion's safety depends on.

``read_param`` / ``set_param``: PARAM_REQUEST_READ by name, PARAM_SET, each answered by a
PARAM_VALUE (retried). Both autopilots answer them for float parameters; the ones read here are
floats (ArduPilot's integer ones arrive cast to float, PX4's would arrive bytewise-encoded).

The setpoint timeout: once the companion's setpoints stop (a link loss, a companion that died, or
an unsigned spoof that made it let go) the autopilot flies the *last* setpoint alone until its own
timeout — PX4 ``COM_OF_LOSS_T`` (1 s by default), then its offboard-loss action; ArduCopter
``GUID_TIMEOUT`` (3 s by default), then level with climb rate 0. A setpoint sent while the law
tilts the vehicle toward a face, held for 1 s, adds a metre per second toward it (the fault
matrix's corner: from 0.2 to 1.4 m/s, into the face). ``ensure_setpoint_timeout`` reads it at
connection and refuses to fly with one longer than ``max_s`` unless allowed to lower it.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.io.autopilot import DEFAULT_MAX_SETPOINT_TIMEOUT_S, AutopilotError, AutopilotFlavour
from companion.io.mavlink_link import LinkError, LinkTimeoutError, MavlinkLink, Msg

__all__ = [
    "DEFAULT_MAX_SETPOINT_TIMEOUT_S",
    "HOVER_THROTTLE_PARAM",
    "SETPOINT_TIMEOUT_PARAM",
    "ensure_setpoint_timeout",
    "exchange",
    "read_hover_throttle",
    "read_param",
    "set_param",
]

# by flavour name (the SITL's scenarios have their own flavour enum)
SETPOINT_TIMEOUT_PARAM = {"px4": "COM_OF_LOSS_T", "ardupilot": "GUID_TIMEOUT"}
# the hover throttle each autopilot keeps: ArduCopter learns MOT_THST_HOVER in flight (MOT_HOVER_LEARN,
# saved at disarm by default); PX4's MPC_THR_HOVER is set by the user, and its own hover thrust
# estimator starts from it without writing it back
HOVER_THROTTLE_PARAM = {"px4": "MPC_THR_HOVER", "ardupilot": "MOT_THST_HOVER"}


def _value_of(name: str) -> Callable[[Msg], bool]:
    return lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name


async def exchange(
    link: MavlinkLink,
    msg: Msg | Callable[[int], Msg],
    reply: Callable[[Msg], bool],
    timeout_s: float,
    attempts: int,
    what: str,
) -> Msg:
    """``link.request``: send until ``reply`` matches; AutopilotError when no answer comes."""
    try:
        return await link.request(msg, reply, timeout_s, attempts, what)
    except LinkTimeoutError as exc:
        raise AutopilotError(f"the autopilot did not answer: {exc}") from exc
    except LinkError as exc:
        raise AutopilotError(f"link failure waiting for {what}: {exc}") from exc


async def _exchange(
    link: MavlinkLink, msg: Msg, name: str, timeout_s: float, attempts: int, what: str
) -> float:
    reply = await exchange(link, msg, _value_of(name), max(timeout_s, 0.05), attempts, what)
    value = float(reply.param_value)
    if not math.isfinite(value):
        raise AutopilotError(f"the autopilot sent a non-finite {name}: {value}")
    return value


async def read_param(link: MavlinkLink, name: str, timeout_s: float, attempts: int = 3) -> float:
    """One parameter's value (PARAM_REQUEST_READ by name)."""
    msg = link.mav.param_request_read_encode(
        link.target_system, link.target_component, name.encode("ascii"), -1
    )
    return await _exchange(link, msg, name, timeout_s, attempts, f"PARAM_VALUE {name}")


async def set_param(
    link: MavlinkLink, name: str, value: float, param_type: int, timeout_s: float, attempts: int = 3
) -> float:
    """Set a parameter with PARAM_SET; the value the autopilot echoes."""
    msg = link.mav.param_set_encode(
        link.target_system, link.target_component, name.encode("ascii"), float(value), param_type
    )
    return await _exchange(link, msg, name, timeout_s, attempts, f"PARAM_VALUE {name} after PARAM_SET")


async def ensure_setpoint_timeout(
    link: MavlinkLink, flavour: AutopilotFlavour, max_s: float, allow_set: bool, timeout_s: float
) -> tuple[float, float | None]:
    """The autopilot's setpoint timeout, lowered to ``max_s`` if allowed: ``(now, was)``.

    ``was`` is the value before the companion set it (None when it was already short enough).
    Raises ``AutopilotError`` saying what to set when it is longer and may not be lowered, or when
    the autopilot does not take the new value.
    """
    name = SETPOINT_TIMEOUT_PARAM[flavour.value]
    current = await read_param(link, name, timeout_s)
    if current <= max_s + 1e-6:
        return current, None
    if not allow_set:
        raise AutopilotError(
            f"refusing to fly: {name} is {current:g} s. Once setpoints stop (a link loss) the autopilot "
            f"flies the companion's last attitude that long, toward whatever is ahead. Set {name} to "
            f"{max_s:g} or less on the autopilot, or allow the companion to set it "
            "(autopilot allow_set_setpoint_timeout: true)"
        )
    echoed = await set_param(link, name, max_s, mav2.MAV_PARAM_TYPE_REAL32, timeout_s)
    if not echoed <= max_s + 1e-6:
        raise AutopilotError(f"the autopilot did not take {name} = {max_s:g} s (it reads {echoed:g} s)")
    return echoed, current


async def read_hover_throttle(
    link: MavlinkLink, flavour: AutopilotFlavour, timeout_s: float, attempts: int = 2
) -> float:
    """The autopilot's hover throttle (``HOVER_THROTTLE_PARAM``); AutopilotError when it does not
    answer, or answers a value no hover throttle can be (not within (0, 1))."""
    name = HOVER_THROTTLE_PARAM[flavour.value]
    value = await read_param(link, name, timeout_s, attempts)
    if not 0.0 < value < 1.0:
        raise AutopilotError(f"the autopilot's {name} is {value:g}, not a hover throttle in (0, 1)")
    return value
