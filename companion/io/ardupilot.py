"""The ArduPilot (ArduCopter) adapter: GUIDED_NOGPS with SET_ATTITUDE_TARGET over a MavlinkLink.

ArduCopter obeys SET_ATTITUDE_TARGET only in its guided modes; GUIDED_NOGPS needs no position
estimate. Its ``thrust`` field is a climb-rate demand unless GUID_OPTIONS bit 3 (value 8) is set,
when it is normalized throttle: the companion's law commands thrust, so the adapter engages only
with that bit set (setting it with PARAM_SET when ``ArduPilotConfig.allow_set_guid_options``
allows, and telling ``on_param_set`` so the flight log shows it; otherwise refusing with a
message that says what to set). With ATC_ANGLE_BOOST on (its default) ArduCopter divides the
throttle by cos(tilt) itself: ``angle_boost_enabled`` exposes it so the companion's thrust model
(``ThrustModel.autopilot_tilt_compensation``) does not do it twice; the adapter sends
``thrust_norm`` unchanged, and refuses one outside 0..1 (the codec's thrust rule). After
GUID_TIMEOUT (3 s by default) without a target ArduCopter levels and holds its climb rate at 0,
so setpoints must keep streaming.
ArduCopter obeys SET_ATTITUDE_TARGET in GUIDED too: a GUIDED the pilot or a GCS selected is taken
over like GUIDED_NOGPS (``engage(..., request_mode=False)``); the adapter itself asks for
GUIDED_NOGPS, which needs no position. Leaving both, or disarming, disengages at the next HEARTBEAT
(ArduCopter sends it at 1 Hz), except in the ``ENGAGE_CONFIRM_S`` after the adapter's own mode
request, while the HEARTBEAT may still show the mode before it.

What goes over the link (the setpoint's fields, the mode commands, the mode numbers) is the
codec's (``companion.io.mavlink.ardupilot``); the adapter sends it and waits for the answers.

The adapter does not own the link unless ``owns_link`` is set; the link's own tasks (heartbeat,
TIMESYNC, streams) run while it is open.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import AutopilotError, AutopilotState, HoldMode
from companion.io.mavlink.ardupilot import (
    CONTROL_MODES,
    GUID_OPTIONS_THRUST_IS_THROTTLE,
    HOLD_MODES,
    ArduCopterMode,
    ArduPilotCodec,
)
from companion.io.mavlink_link import Clock, LinkTimeoutError, MavlinkLink, Msg
from companion.io.params import exchange, read_param, set_param

__all__ = [
    "CONTROL_MODES",
    "ENGAGE_CONFIRM_S",
    "GUID_OPTIONS_THRUST_IS_THROTTLE",
    "HEARTBEAT_LOSS_S",
    "HOLD_MODES",
    "ArduCopterMode",
    "ArduPilotAdapter",
    "ArduPilotConfig",
    "ParamSet",
]

HEARTBEAT_LOSS_S = 3.0
ENGAGE_CONFIRM_S = 2.5  # how long a heartbeat may still show the old mode after an accepted change
_COPTER_TYPES = frozenset(
    {
        mav2.MAV_TYPE_QUADROTOR,
        mav2.MAV_TYPE_HEXAROTOR,
        mav2.MAV_TYPE_OCTOROTOR,
        mav2.MAV_TYPE_TRICOPTER,
        mav2.MAV_TYPE_COAXIAL,
        mav2.MAV_TYPE_HELICOPTER,
        mav2.MAV_TYPE_DECAROTOR,
        mav2.MAV_TYPE_DODECAROTOR,
    }
)


@dataclass(frozen=True)
class ArduPilotConfig:
    """What the adapter may do and how long it waits per exchange."""

    allow_set_guid_options: bool = False  # set GUID_OPTIONS bit 3 on the autopilot if it is clear
    exchange_timeout_s: float = 1.5  # one parameter read/write or command, all attempts
    attempts: int = 3


@dataclass(frozen=True)
class ParamSet:
    """A parameter the adapter changed on the autopilot, for the flight log."""

    name: str
    was: float
    now: float  # as the autopilot echoed it
    allowed_by: str  # the config field that let the adapter change it


def _result_name(result: int) -> str:
    """MAV_RESULT's name."""
    entry = mav2.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"result {result}"


_mode_name = ArduPilotCodec.mode_name


class ArduPilotAdapter:
    """ArduCopter as an AutopilotAdapter: GUIDED_NOGPS, attitude + throttle setpoints, ALT_HOLD/LAND."""

    def __init__(
        self,
        link: MavlinkLink,
        config: ArduPilotConfig | None = None,
        *,
        clock: Clock | None = None,
        owns_link: bool = False,
        on_param_set: Callable[[ParamSet], None] | None = None,
    ) -> None:
        self._link = link
        self._on_param_set = on_param_set
        self._cfg = config or ArduPilotConfig()
        self._clock = clock or link.now_s
        self._owns_link = owns_link
        self._heartbeat: Msg | None = None
        self._heartbeat_s: float | None = None
        self._engaged = False
        self._engage_confirmed = False
        self._engaged_at_s = 0.0
        self._statustexts: deque[str] = deque(maxlen=8)
        self.guid_options: int | None = None
        self.angle_boost_enabled: bool | None = None  # ATC_ANGLE_BOOST ≠ 0: ArduCopter divides by cos(tilt)
        self.setpoints_sent = 0
        self.disengage_reason = ""
        self._unsubscribe = link.subscribe(self._on_message)

    # ------------------------------------------------------------------ the contract

    @property
    def mode_needs_setpoints_first(self) -> bool:
        """ArduCopter enters GUIDED_NOGPS without setpoints (it holds level, climb rate 0, until one)."""
        return False

    async def connect(self, timeout_s: float) -> None:
        """Wait for an ArduCopter HEARTBEAT, read GUID_OPTIONS and ATC_ANGLE_BOOST, wait for TIMESYNC."""
        deadline = self._clock() + timeout_s
        try:
            hb = await self._link.wait_for(
                lambda m: m.get_type() == "HEARTBEAT", timeout_s, "HEARTBEAT from the autopilot"
            )
        except LinkTimeoutError as exc:
            raise AutopilotError(
                f"no HEARTBEAT from system {self._link.target_system} component "
                f"{self._link.target_component} on {self._link.url.kind.value} within {timeout_s:g} s"
            ) from exc
        if hb.autopilot != mav2.MAV_AUTOPILOT_ARDUPILOTMEGA or hb.type not in _COPTER_TYPES:
            raise AutopilotError(
                f"the autopilot is not ArduCopter (HEARTBEAT autopilot {hb.autopilot}, type {hb.type}); "
                "use the adapter of its flavour"
            )
        self._on_message(hb)
        self.guid_options = round(await self.read_param("GUID_OPTIONS", self._left(deadline)))
        self.angle_boost_enabled = await self.read_param("ATC_ANGLE_BOOST", self._left(deadline)) != 0.0
        while not self._link.timesync.has_estimate:
            if self._clock() >= deadline:
                raise AutopilotError(f"no TIMESYNC answer from the autopilot within {timeout_s:g} s")
            await asyncio.sleep(0.02)

    async def engage(self, first: AttitudeSetpoint, timeout_s: float, *, request_mode: bool = True) -> None:
        """Check GUID_OPTIONS bit 3 (set it if allowed), send ``first``, switch to GUIDED_NOGPS (acked).

        Without ``request_mode``: take over the GUIDED_NOGPS or GUIDED the pilot or a GCS selected.
        """
        deadline = self._clock() + timeout_s
        state = self.state()
        if not state.connected:
            raise AutopilotError("cannot engage: no HEARTBEAT from the autopilot lately")
        if not state.armed:
            raise AutopilotError("cannot engage: the vehicle is not armed (the companion never arms it)")
        if not request_mode and not state.in_control_mode:
            raise AutopilotError(f"cannot take over: the autopilot is in {state.mode}, not GUIDED_NOGPS")
        setpoint_msg = self._setpoint_message(first)
        await self._ensure_thrust_is_throttle(deadline)
        self._link.send(setpoint_msg)
        self.setpoints_sent += 1
        if request_mode:
            await self._set_mode(ArduPilotCodec.control_mode, self._left(deadline))
        self._engaged, self._engage_confirmed = True, not request_mode
        self._engaged_at_s = self._clock()
        self.disengage_reason = ""
        await self.send_setpoint(first)

    async def send_setpoint(self, setpoint: AttitudeSetpoint) -> None:
        """SET_ATTITUDE_TARGET: quaternion, body rates ignored, thrust as normalized throttle."""
        self._link.send(self._setpoint_message(setpoint))
        self.setpoints_sent += 1

    async def release(self, hold: HoldMode, timeout_s: float) -> None:
        """Switch to ALT_HOLD or LAND and wait for the autopilot's acceptance."""
        mode = ArduPilotCodec.hold_mode(hold)
        await self._set_mode(mode, timeout_s)
        self._engaged = False
        self.disengage_reason = f"released into {mode.name}"

    def state(self) -> AutopilotState:
        """Mode and arming from the latest HEARTBEAT; engaged while GUIDED_NOGPS holds."""
        now = self._clock()
        hb = self._heartbeat
        connected = self._heartbeat_s is not None and now - self._heartbeat_s < HEARTBEAT_LOSS_S
        armed = hb is not None and bool(hb.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED)
        mode = _mode_name(hb.custom_mode) if hb is not None else "UNKNOWN"
        if self._engaged and not self._engage_confirmed and now - self._engaged_at_s > ENGAGE_CONFIRM_S:
            self._disengage(f"HEARTBEAT still shows {mode} {ENGAGE_CONFIRM_S:g} s after GUIDED_NOGPS")
        engaged = self._engaged and connected and armed
        in_control = connected and hb is not None and ArduPilotCodec.in_control_mode(hb.custom_mode)
        return AutopilotState(
            now, connected, armed, mode, engaged, self._heartbeat_s, in_control, self.disengage_reason
        )

    async def close(self) -> None:
        """Stop listening (and close the link when the adapter owns it); safe to call twice."""
        self._unsubscribe()
        self._engaged = False
        if self._owns_link:
            await self._link.close()

    # ------------------------------------------------------------------ parameters

    async def read_param(self, name: str, timeout_s: float | None = None) -> float:
        """One parameter's value (PARAM_REQUEST_READ by name; ArduPilot sends integers cast to float)."""
        return await read_param(self._link, name, self._exchange_s(timeout_s), self._cfg.attempts)

    async def set_param(
        self, name: str, value: float, param_type: int, timeout_s: float | None = None
    ) -> float:
        """Set a parameter with PARAM_SET and return the value the autopilot echoes."""
        return await set_param(
            self._link, name, value, param_type, self._exchange_s(timeout_s), self._cfg.attempts
        )

    async def _ensure_thrust_is_throttle(self, deadline_s: float) -> None:
        """Engage only with GUID_OPTIONS bit 3: read it fresh, set it if allowed, else refuse."""
        current = round(await self.read_param("GUID_OPTIONS", self._left(deadline_s)))
        self.guid_options = current
        if current & GUID_OPTIONS_THRUST_IS_THROTTLE:
            return
        wanted = current | GUID_OPTIONS_THRUST_IS_THROTTLE
        if not self._cfg.allow_set_guid_options:
            raise AutopilotError(
                f"refusing to engage: GUID_OPTIONS is {current}, without bit 3 (value 8) ArduCopter reads "
                f"SET_ATTITUDE_TARGET thrust as a climb rate, not throttle. Set GUID_OPTIONS = {wanted} on "
                "the autopilot, or allow the companion to set it (ardupilot allow_set_guid_options: true)"
            )
        echoed = round(
            await self.set_param("GUID_OPTIONS", wanted, mav2.MAV_PARAM_TYPE_INT32, self._left(deadline_s))
        )
        self.guid_options = echoed
        if echoed != current and self._on_param_set is not None:  # changed, even if not as asked
            self._on_param_set(ParamSet("GUID_OPTIONS", current, echoed, "allow_set_guid_options"))
        if not echoed & GUID_OPTIONS_THRUST_IS_THROTTLE:
            raise AutopilotError(f"the autopilot did not take GUID_OPTIONS = {wanted} (it reads {echoed})")

    # ------------------------------------------------------------------ commands

    async def _set_mode(self, mode: ArduCopterMode, timeout_s: float) -> None:
        """MAV_CMD_DO_SET_MODE with the custom-mode flag; raise unless the ack says ACCEPTED."""
        codec, mav = self._codec, self._link.mav

        def command(attempt: int) -> Msg:
            return codec.set_mode(mode, confirmation=attempt).encode(mav)

        what = f"COMMAND_ACK of the change to {mode.name}"
        reply = self._is_ack_of(mav2.MAV_CMD_DO_SET_MODE)
        ack = await exchange(
            self._link, command, reply, self._exchange_s(timeout_s), self._cfg.attempts, what
        )
        if ack.result != mav2.MAV_RESULT_ACCEPTED:
            said = f"; it said: {self._statustexts[-1]}" if self._statustexts else ""
            raise AutopilotError(f"the autopilot refused {mode.name}: {_result_name(ack.result)}{said}")

    def _is_ack_of(self, command: int) -> Callable[[Msg], bool]:
        """A predicate for the COMMAND_ACK of ``command`` addressed to us (or to nobody in particular)."""
        link = self._link

        def predicate(m: Msg) -> bool:
            if m.get_type() != "COMMAND_ACK" or m.command != command:
                return False
            target = getattr(m, "target_system", 0)
            return target in (0, link.source_system)

        return predicate

    def _exchange_s(self, timeout_s: float | None) -> float:
        """One exchange's time: ``exchange_timeout_s``, or less when less is left."""
        t = (
            self._cfg.exchange_timeout_s
            if timeout_s is None
            else min(timeout_s, self._cfg.exchange_timeout_s)
        )
        return max(t, 0.05)

    def _left(self, deadline_s: float) -> float:
        """Seconds to ``deadline_s`` (raise when none are left)."""
        left = deadline_s - self._clock()
        if left <= 0.0:
            raise AutopilotError("timed out")
        return left

    # ------------------------------------------------------------------ setpoints

    @property
    def _codec(self) -> ArduPilotCodec:
        """The codec addressed to the link's autopilot."""
        return ArduPilotCodec(self._link.target_system, self._link.target_component)

    def _setpoint_message(self, setpoint: AttitudeSetpoint) -> Msg:
        """SET_ATTITUDE_TARGET of a checked setpoint (the codec's rules), stamped on the companion clock."""
        return self._codec.setpoint(setpoint, self._clock()).encode(self._link.mav)

    # ------------------------------------------------------------------ incoming

    def _on_message(self, msg: Msg) -> None:
        """Track HEARTBEAT (mode, arming) and STATUSTEXT from the autopilot."""
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.autopilot != mav2.MAV_AUTOPILOT_ARDUPILOTMEGA:
                return
            self._heartbeat, self._heartbeat_s = msg, self._clock()
            in_guided = ArduPilotCodec.in_control_mode(msg.custom_mode)
            if self._engaged and in_guided:
                self._engage_confirmed = True
            elif self._engaged and self._engage_confirmed:
                self._disengage(f"mode changed to {_mode_name(msg.custom_mode)} by the pilot or a GCS")
            if self._engaged and not msg.base_mode & mav2.MAV_MODE_FLAG_SAFETY_ARMED:
                self._disengage("the vehicle disarmed")
        elif mtype == "STATUSTEXT":
            with contextlib.suppress(AttributeError, TypeError):
                self._statustexts.append(str(msg.text))

    def _disengage(self, reason: str) -> None:
        """Note that the companion's setpoints are no longer obeyed."""
        self._engaged = False
        self.disengage_reason = reason
