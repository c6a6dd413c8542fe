"""The PX4 autopilot adapter, through MAVSDK 4.1's asyncio API.

MAVSDK finds the autopilot and owns the link; the adapter talks MAVLink through its
``MavlinkDirect`` plugin: HEARTBEAT (mode, armed, liveness), SYS_STATUS (health), STATUSTEXT
(what PX4 says when it refuses), DO_SET_MODE with its COMMAND_ACK, and SET_ATTITUDE_TARGET with
the exact quaternion and normalized thrust. MAVSDK's Offboard plugin is not used: it takes Euler
degrees (one more conversion, gimbal-lock prone), re-sends the last setpoint at 20 Hz by itself
(so a stalled companion would keep PX4 in OFFBOARD on a stale setpoint and PX4's offboard-loss
failsafe would never fire), and its ``stop()`` asks for AUTO.LOITER, which PX4 refuses without a
position estimate (GPS-denied). Here the daemon's own stream is PX4's only proof of life.

PX4 accepts OFFBOARD only after > 2 Hz of setpoints for about a second (the PX4 user guide,
"Offboard Mode"), whoever asks for it: ``engage`` pre-streams for ``prestream_s`` before its own
request, and a daemon waiting for the pilot to select OFFBOARD streams a hold itself
(``mode_needs_setpoints_first``) and then takes over with ``engage(..., request_mode=False)``.
Leaving OFFBOARD (the pilot, a GCS, a failsafe) or disarming disengages at the first HEARTBEAT
that shows it; ``engage`` returns only once a HEARTBEAT shows OFFBOARD, so there is no window.
What goes over the link (the setpoint's fields, the mode commands, the mode table) is the codec's
(``companion.io.mavlink.px4``); the adapter only carries it through MAVSDK.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mavsdk.asyncio import Autopilot, ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkDirectError, MavlinkMessage

from companion.control.setpoint import AttitudeSetpoint
from companion.io.autopilot import AutopilotError, AutopilotState, HoldMode
from companion.io.mavlink.px4 import AUTOPILOT_COMPONENT_ID, Px4Codec, Px4Mode

__all__ = [
    "AUTOPILOT_COMPONENT_ID",
    "OFFBOARD_PRESTREAM_S",
    "Px4Adapter",
    "Px4Health",
    "Px4LinkStats",
    "Px4Mode",
    "Px4Timeouts",
]

MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_RESULT_ACCEPTED = 0
MAV_RESULTS = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}
# SYS_STATUS bits the adapter needs before it reports the autopilot engageable. PX4's SYS_STATUS
# stream (src/modules/mavlink/streams/SYS_STATUS.hpp) fills them from Commander's health report:
# *present* only where a check found the component (the sensors: gyro, accel, mag, baro, GPS, ...),
# *health* for every component it maps unless a check reports an error or a warning for it, and
# *enabled* where it is present or failing ("required, but missing"). The attitude estimate (AHRS
# and ATTITUDE_STABILIZATION) is never found present, so a healthy one is health only; the pre-arm
# bit is health only, set while the current mode could arm. The rule follows that: the sensors must
# be present and healthy, the estimate and the pre-arm check healthy.
SENSOR_3D_GYRO = 1 << 0
SENSOR_3D_ACCEL = 1 << 1
SENSOR_AHRS = 1 << 21
SENSOR_PREARM_CHECK = 1 << 28
NEEDED_PRESENT = SENSOR_3D_GYRO | SENSOR_3D_ACCEL  # hardware: PX4 reports it present when found
# each must be healthy; PX4 fills health whether present or not
HEALTH_NAMES = {SENSOR_3D_GYRO: "gyro", SENSOR_3D_ACCEL: "accel", SENSOR_AHRS: "attitude estimate"}
OFFBOARD_PRESTREAM_S = 1.1  # PX4 wants setpoints at > 2 Hz for 1 s before it accepts OFFBOARD


@dataclass(frozen=True)
class Px4Timeouts:
    """How long the adapter waits for each answer PX4 owes it."""

    command_ack_s: float = 3.0  # one DO_SET_MODE to its COMMAND_ACK (MAVSDK retransmits meanwhile)
    heartbeat_s: float = 2.0  # no HEARTBEAT for this long: the link counts as lost (PX4 sends 1 Hz)
    statustext_grace_s: float = 0.15  # after a refusal, how long to collect PX4's STATUSTEXT reasons
    close_s: float = 2.0  # close(): the readers' clean-up


@dataclass(frozen=True)
class Px4LinkStats:
    """What went over the link, for the status line and tests."""

    setpoints_sent: int
    heartbeats: int
    malformed: int


@dataclass(frozen=True)
class Px4Health:
    """The sensor words of one SYS_STATUS, read as PX4 fills them."""

    present: int
    enabled: int
    healthy: int

    def problems(self, armed: bool) -> list[str]:
        """What keeps the autopilot from being engageable ([] if nothing): a sensor PX4 did not find,
        a component it reports failing, and while disarmed a pre-arm check the current mode fails."""
        out: list[str] = []
        for bit, name in HEALTH_NAMES.items():
            if bit & NEEDED_PRESENT and not self.present & bit:
                out.append(f"no {name}")
            elif not self.healthy & bit:
                out.append(f"{name} failing")
        if not armed and not self.healthy & SENSOR_PREARM_CHECK:
            out.append("pre-arm checks failing")
        return out


class Px4Adapter:
    """PX4 through MAVSDK: connect, engage OFFBOARD, stream attitude + thrust, hand back, close."""

    def __init__(
        self,
        url: str,
        *,
        component_type: Any = None,
        timeouts: Px4Timeouts = Px4Timeouts(),
        prestream_s: float = OFFBOARD_PRESTREAM_S,
        hold_rate_hz: float = 30.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if prestream_s < OFFBOARD_PRESTREAM_S - 0.1:
            raise ValueError(f"PX4 needs ≥ 1 s of setpoints before OFFBOARD, got prestream_s={prestream_s}")
        if not hold_rate_hz > 2.0:
            raise ValueError(f"PX4 needs setpoints at > 2 Hz, got hold_rate_hz={hold_rate_hz}")
        self.url = url
        self._component_type = ComponentType.COMPANION_COMPUTER if component_type is None else component_type
        self._timeouts = timeouts
        self._prestream_s = prestream_s
        self._hold_period_s = 1.0 / hold_rate_hz
        self._clock = clock
        self._mavsdk: Any = None
        self._direct: Any = None
        self._system_id = 0
        self._tasks: set[asyncio.Task[None]] = set()
        self._connected = False
        self._closed = False
        self._engaged = False
        self._mode = Px4Mode.UNKNOWN
        self._armed = False
        self._last_heartbeat_s: float | None = None
        self._health: Px4Health | None = None
        self._texts: deque[tuple[float, int, str]] = deque(maxlen=32)
        self._updated = asyncio.Event()
        self._last_setpoint: AttitudeSetpoint | None = None
        self._setpoints_sent = 0
        self._heartbeats = 0
        self._malformed = 0
        self.engage_time_s: float | None = None  # how long the last successful engage() took
        self.connect_time_s: float | None = None  # how long the last successful connect() took

    # ------------------------------------------------------------------ the adapter contract

    @property
    def mode_needs_setpoints_first(self) -> bool:
        """PX4 takes OFFBOARD only while setpoints stream (> 2 Hz for about 1 s)."""
        return True

    async def connect(self, timeout_s: float) -> None:
        """Open ``url``, wait for PX4's heartbeat, then for attitude health and arming readiness."""
        if self._closed:
            raise AutopilotError("PX4 adapter is closed: make a new one to reconnect")
        if self._connected:
            return
        try:
            await self._connect(timeout_s)
        except BaseException:
            await self._teardown()  # a failed connect leaves nothing bound: connect() may be retried
            raise

    async def _connect(self, timeout_s: float) -> None:
        """connect() without the clean-up on failure."""
        deadline = self._clock() + timeout_s
        self._mavsdk = Mavsdk(Configuration.create_with_component_type(self._component_type))
        try:
            async with asyncio.timeout(timeout_s):
                await self._mavsdk.add_any_connection(self.url)
        except MavsdkConnectionError as e:
            raise AutopilotError(f"PX4 link {self.url}: cannot open it ({e})") from e
        except TimeoutError as e:
            raise AutopilotError(f"PX4 link {self.url}: opening it took over {timeout_s:g} s") from e
        left = max(deadline - self._clock(), 0.0)
        try:
            async with asyncio.timeout(left + 0.5):  # MAVSDK's own timeout ends it first
                system = await self._mavsdk.first_autopilot(timeout_s=left)
        except TimeoutError:
            system = None
        if system is None:
            raise AutopilotError(
                f"PX4 link {self.url}: no autopilot heartbeat within {timeout_s:g} s "
                "(is PX4 running and sending to this address?)"
            )
        kind = await system.autopilot_type()
        if kind not in (Autopilot.PX4, Autopilot.UNKNOWN):
            raise AutopilotError(f"PX4 link {self.url}: the autopilot there is {kind.name}, not PX4")
        self._system_id = int(await system.get_system_id())
        self._direct = MavlinkDirectAsync(system)
        self._own(self._read("HEARTBEAT", self._on_heartbeat), "heartbeat")
        self._own(self._read("SYS_STATUS", self._on_sys_status), "sys_status")
        self._own(self._read("STATUSTEXT", self._on_statustext), "statustext")
        self._connected = True
        await self._wait_until(
            lambda: self._last_heartbeat_s is not None and self._health is not None,
            deadline,
            "PX4 sent no HEARTBEAT and SYS_STATUS",
        )
        await self._wait_until(self._healthy, deadline, "PX4 is not healthy")
        self.connect_time_s = timeout_s - (deadline - self._clock())

    async def engage(self, first: AttitudeSetpoint, timeout_s: float, *, request_mode: bool = True) -> None:
        """Stream ``first`` for ``prestream_s``, switch to OFFBOARD, and wait until PX4 shows it.

        Without ``request_mode``: take over the OFFBOARD the pilot or a GCS selected (raise if not in it).
        """
        self._require_connected("engage")
        if self._mode is Px4Mode.OFFBOARD and self._engaged:
            await self.send_setpoint(first)
            return
        if not self._armed:
            raise AutopilotError("PX4 is disarmed: the companion arms nothing; arm and take off first")
        self._codec.setpoint(first, self._clock())  # refuse a bad one before any mode change
        if not request_mode:
            if self._mode is not Px4Mode.OFFBOARD:
                raise AutopilotError(f"cannot take over: PX4 is in {self._mode.value}, not OFFBOARD")
            await self.send_setpoint(first)
            self._engaged = True
            self.engage_time_s = 0.0
            return
        self._last_setpoint = first
        t_start = self._clock()
        outcome = await self._command_while_streaming(
            timeout_s, prestream_s=self._prestream_s, target=Px4Codec.control_mode
        )
        if outcome:
            # PX4 stays where it was (nothing to undo); the pre-stream simply stops here
            raise AutopilotError(f"PX4 did not enter OFFBOARD: {outcome}")
        self._engaged = True
        self.engage_time_s = self._clock() - t_start

    async def send_setpoint(self, setpoint: AttitudeSetpoint) -> None:
        """SET_ATTITUDE_TARGET: the exact quaternion (body → NED) and thrust 0..1 (PX4's meaning)."""
        self._require_connected("send a setpoint")
        self._codec.setpoint(setpoint, self._clock())  # refused here: the last good one stays
        self._last_setpoint = setpoint
        await self._send(setpoint)

    async def release(self, hold: HoldMode, timeout_s: float) -> None:
        """Ask PX4 for ``hold`` by DO_SET_MODE (not AUTO.LOITER: it needs a position) and verify it."""
        self._require_connected("release")
        if self._mode is not Px4Mode.OFFBOARD:
            self._engaged = False  # the pilot, a GCS or a failsafe has it already: do not fight them
            return
        target = Px4Codec.hold_mode(hold)
        outcome = await self._command_while_streaming(timeout_s, prestream_s=0.0, target=target)
        if outcome:
            raise AutopilotError(
                f"PX4 did not take {target.value} back: {outcome}; setpoints have stopped, so PX4's "
                "offboard-loss failsafe (COM_OBL_RC_ACT) takes over after COM_OF_LOSS_T"
            )
        self._engaged = False

    def state(self) -> AutopilotState:
        """Mode, armed and liveness from PX4's heartbeats; engaged only while PX4 shows OFFBOARD."""
        now = self._clock()
        beat = self._last_heartbeat_s
        alive = self._connected and beat is not None and now - beat <= self._timeouts.heartbeat_s
        offboard = alive and self._mode is Px4Mode.OFFBOARD
        return AutopilotState(
            t_s=now,
            connected=alive,
            armed=self._armed,
            mode=self._mode.value,
            engaged=offboard and self._engaged and self._armed,
            last_heartbeat_s=beat,
            in_control_mode=offboard,
        )

    async def close(self) -> None:
        """Stop the readers and release MAVSDK; safe to call twice, and before connect."""
        if self._closed:
            return
        self._closed = True
        await self._teardown()

    async def _teardown(self) -> None:
        """Cancel the readers, then destroy the MAVSDK plugin and instance."""
        self._connected = False
        self._engaged = False
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        if tasks:
            done, _ = await asyncio.wait(tasks, timeout=self._timeouts.close_s)
            for task in done:  # a reader that died before close(): its error is already moot
                if not task.cancelled():
                    task.exception()
        self._tasks.clear()
        direct, self._direct = self._direct, None
        mavsdk, self._mavsdk = self._mavsdk, None
        if direct is not None:
            direct.destroy()
        if mavsdk is not None:
            mavsdk.destroy()

    # ------------------------------------------------------------------ extras for the daemon

    @property
    def mode(self) -> Px4Mode:
        """PX4's mode as its last heartbeat showed it."""
        return self._mode

    def link_stats(self) -> Px4LinkStats:
        """Counters of the link."""
        return Px4LinkStats(self._setpoints_sent, self._heartbeats, self._malformed)

    async def __aenter__(self) -> Px4Adapter:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    # ------------------------------------------------------------------ internals

    @property
    def _codec(self) -> Px4Codec:
        """The codec addressed to the PX4 found at connect()."""
        return Px4Codec(self._system_id, AUTOPILOT_COMPONENT_ID)

    def _direct_message(self, name: str, fields: dict[str, Any]) -> Any:
        """The codec's ``fields`` as MAVSDK's MavlinkDirect message to PX4's autopilot component."""
        return MavlinkMessage(name, 0, 0, self._system_id, AUTOPILOT_COMPONENT_ID, json.dumps(fields))

    def _require_connected(self, what: str) -> None:
        """Raise unless connect() has succeeded and close() has not run."""
        if self._closed:
            raise AutopilotError(f"cannot {what}: the PX4 adapter is closed")
        if not self._connected or self._direct is None:
            raise AutopilotError(f"cannot {what} before connect(): the PX4 adapter has no link yet")

    def _healthy(self) -> bool:
        """Gyro, accel and attitude estimate healthy, and (disarmed) the pre-arm checks passing."""
        return self._health is not None and not self._health.problems(self._armed)

    def _health_problem(self) -> str:
        """Why ``_healthy`` is false, for the operator."""
        if self._health is None:
            return "no SYS_STATUS"
        return "not healthy: " + ", ".join(self._health.problems(self._armed))

    def _own(self, coro: Any, name: str) -> None:
        """Run ``coro`` as a task this adapter keeps, and cancels in close()."""
        task = asyncio.create_task(coro, name=f"px4-{name}")
        self._tasks.add(task)

    async def _read(self, message_name: str, handle: Callable[[dict[str, Any]], None]) -> None:
        """Feed every ``message_name`` from PX4's autopilot component to ``handle``."""
        gen = self._direct.subscribe_message(message_name)
        try:
            async for msg in gen:
                if msg.system_id != self._system_id or msg.component_id != AUTOPILOT_COMPONENT_ID:
                    continue
                try:
                    fields = json.loads(msg.fields_json)
                    handle(fields)
                except (ValueError, KeyError, TypeError):
                    self._malformed += 1
                    continue
                self._notify()
        finally:
            await gen.aclose()

    def _notify(self) -> None:
        """Wake everything waiting for a change of state."""
        self._updated.set()
        self._updated = asyncio.Event()

    def _on_heartbeat(self, fields: dict[str, Any]) -> None:
        self._mode = Px4Mode.from_custom_mode(int(fields["custom_mode"]))
        self._armed = bool(int(fields["base_mode"]) & MAV_MODE_FLAG_SAFETY_ARMED)
        if self._engaged and (self._mode is not Px4Mode.OFFBOARD or not self._armed):
            self._engaged = False  # taken back: a later OFFBOARD is not ours until engage() again
        self._last_heartbeat_s = self._clock()
        self._heartbeats += 1

    def _on_sys_status(self, fields: dict[str, Any]) -> None:
        self._health = Px4Health(
            int(fields["onboard_control_sensors_present"]),
            int(fields["onboard_control_sensors_enabled"]),
            int(fields["onboard_control_sensors_health"]),
        )

    def _on_statustext(self, fields: dict[str, Any]) -> None:
        text = fields["text"]
        if isinstance(text, list):  # char arrays may arrive as lists of characters or codes
            text = "".join(chr(c) if isinstance(c, int) else str(c) for c in text)
        self._texts.append((self._clock(), int(fields.get("severity", 6)), str(text).rstrip("\x00")))

    async def _wait_until(self, predicate: Callable[[], bool], deadline_s: float, what: str) -> None:
        """Wait for ``predicate`` until ``deadline_s`` (adapter clock); raise AutopilotError after."""
        try:
            async with asyncio.timeout(max(deadline_s - self._clock(), 0.0)):
                while not predicate():
                    await self._updated.wait()
        except TimeoutError as e:
            detail = self._health_problem() if what.endswith("healthy") else ""
            raise AutopilotError(f"PX4 link {self.url}: {what}{f' ({detail})' if detail else ''}") from e

    async def _send(self, setpoint: AttitudeSetpoint) -> None:
        """One SET_ATTITUDE_TARGET to PX4's autopilot component."""
        fields = self._codec.setpoint(setpoint, self._clock()).fields()
        message = self._direct_message("SET_ATTITUDE_TARGET", fields)
        try:
            await self._direct.send_message(message)
        except MavlinkDirectError as e:
            raise AutopilotError(f"PX4 link {self.url}: cannot send a setpoint ({e})") from e
        self._setpoints_sent += 1

    async def _stream_last(self, stop: asyncio.Event) -> None:
        """Re-send the last setpoint at the hold rate until ``stop`` (only inside engage/release)."""
        while not stop.is_set():
            if self._last_setpoint is not None:
                await self._send(self._last_setpoint)
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self._hold_period_s):
                    await stop.wait()

    async def _command_while_streaming(self, timeout_s: float, *, prestream_s: float, target: Px4Mode) -> str:
        """Stream, ask for ``target`` by DO_SET_MODE and wait for the heartbeat; '' or what went wrong."""
        deadline = self._clock() + timeout_s
        stop = asyncio.Event()
        outcome = ""

        async def command() -> None:
            nonlocal outcome
            try:
                await asyncio.sleep(prestream_s)
                outcome = await self._set_mode(target, deadline)
                if not outcome:
                    await self._wait_until(
                        lambda: self._mode is target, deadline, f"heartbeat never showed {target.value}"
                    )
            except AutopilotError as e:
                outcome = str(e)
            finally:
                stop.set()

        try:
            async with asyncio.timeout(timeout_s + 0.5), asyncio.TaskGroup() as tg:
                tg.create_task(self._stream_last(stop))
                tg.create_task(command())
        except* TimeoutError:
            outcome = outcome or f"no answer within {timeout_s:g} s"
        except* AutopilotError as group:  # a setpoint could not be sent
            outcome = "; ".join(str(e) for e in group.exceptions)
        return outcome

    async def _set_mode(self, target: Px4Mode, deadline_s: float) -> str:
        """DO_SET_MODE to PX4; '' if acknowledged ACCEPTED, else PX4's result and STATUSTEXT."""
        message = self._direct_message("COMMAND_LONG", self._codec.set_mode(target).fields())
        t_sent = self._clock()
        wait_s = max(min(self._timeouts.command_ack_s, deadline_s - t_sent), 0.0)
        try:
            async with asyncio.timeout(wait_s):
                ack = await self._direct.send_command(message)
            result = int(json.loads(ack.fields_json)["result"])
        except TimeoutError:
            return f"no COMMAND_ACK to DO_SET_MODE {target.value} within {wait_s:.1f} s"
        except MavlinkDirectError as e:
            return f"no COMMAND_ACK to DO_SET_MODE {target.value} ({e.result.name})"
        except (ValueError, KeyError, TypeError):
            return f"unreadable COMMAND_ACK to DO_SET_MODE {target.value}"
        if result == MAV_RESULT_ACCEPTED:
            return ""
        await asyncio.sleep(self._timeouts.statustext_grace_s)  # PX4 says why in a STATUSTEXT
        said = [text for t, _, text in self._texts if t >= t_sent - 0.05]
        name = MAV_RESULTS.get(result, str(result))
        return f"PX4 answered MAV_RESULT_{name}" + (f": {'; '.join(said)}" if said else "")
