"""``companion-sitl serve``: the SITL in real time, an emulated autopilot on MAVLink for a daemon.

The vehicle starts airborne at the scenario's initial state, armed in the flavour's altitude-hold
mode (PX4 ALTCTL, ArduCopter ALT_HOLD), as if a pilot had taken off and handed over: the companion
takes control by switching to OFFBOARD / GUIDED_NOGPS and streaming setpoints, and the autopilot's
own failsafes act when it stops. Physics runs at 400 Hz against the wall clock; every step the
emulated autopilot reads the datagrams that arrived, the inner loop tracks its demand, and the
sensors and streams go out. When rendered cameras are configured their frames are published on
the loopback frame stream (``companion.io.frame_stream``) stamped with their exposure instant on
``CLOCK_MONOTONIC``. With a signing key (``--signing-key-file``) the autopilot signs every frame
and drops every frame not signed with that key, as ArduPilot does once a key is set.

Faults (``sitl.faults``: the scenario's ``faults:`` and any added on the command line) act on
serve's own clock: simulated time ``t``, 0 at the instant ``RealTimeSitl`` starts its clock (after
the kernels' warm-up, just before serve prints where it listens; ``t0_wall_s`` in the report, on
``CLOCK_MONOTONIC``), which physics keeps up with. A fault with ``start_s: 20`` therefore starts
20 s after serve announced itself, whenever the companion connected. Where each acts:

- camera faults on the frames rendered at ``t`` (a dropped frame is not rendered), their latency
  spikes on the frames' delivery;
- IMU and barometer faults on the samples the autopilot encodes into MAVLink (a dropped IMU sample
  leaves the autopilot repeating the last one, stamp and all, which a companion drops as stale),
  their latency spikes on when the autopilot gets them;
- packet loss, duplication, reordering and link loss on the UDP datagrams: each round's frames are
  packed per channel (IMU, baro, the rest) and each datagram is one packet of that channel; the
  datagrams received are the uplink's packets;
- a spoofed HEARTBEAT from a second UDP socket to the same peers (not through the link's faults);
- the pilot's mode change through the autopilot's RC path (``pilot_set_mode``) at ``start_s``;
- the autopilot's estimator losing its GPS aiding (``aiding_loss``: ``set_velocity_aided``);
- a wrong hover throttle on the vehicle: its true hover throttle is the scenario's divided by
  ``factor``, so that a companion configured with the scenario's believes ``factor`` times the truth;
- wind gusts added to the mean wind.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companion.io.frame_stream import FrameStreamServer, StreamFrame
from companion.measurements import BaroSample, Frame, ImuSample
from sitl.ardupilot import ArduPilotCopter, CopterMode
from sitl.camera_rig import CameraRig
from sitl.faults import (
    DelayLine,
    Fault,
    HeartbeatSpoofer,
    LiveFaults,
    Sensor,
    WrongHoverThrottle,
)
from sitl.interfaces import TruthState
from sitl.lockstep import (
    PHYSICS_RATE_HZ,
    build_plant,
    emulated_autopilot,
    flight_controller_params,
    heartbeat_spoofers,
    hold_mode,
    signing_start_us,
    vehicle_params,
)
from sitl.mavlink_autopilot import MavlinkAutopilot
from sitl.scenario import AutopilotFlavour, Scenario, imu_params
from sitl.sensors import Barometer, BaroParams, Imu
from sitl.udp_transport import Address, UdpEndpoint
from sitl.vehicle import VehicleParams
from sitl.world import World

DEFAULT_COMPANION_PORT = {AutopilotFlavour.PX4: 14540, AutopilotFlavour.ARDUPILOT: 14550}
FAULT_SEED_OFFSET = 11  # the lockstep's: the same scenario draws the same losses in both shells
# physics caught up in one go at most, then the loop yields: on a machine too busy to keep real
# time, frames, MAVLink and signals are still served between bursts, and the physics falls behind
# the wall clock (counted in late_steps) instead of the loop never yielding
MAX_CATCH_UP_S = 0.05


def make_autopilot(scenario: Scenario, boot_wall_s: float, rng: np.random.Generator) -> MavlinkAutopilot[Any]:
    """The scenario's emulated autopilot, armed and airborne in its altitude-hold mode."""
    return emulated_autopilot(
        scenario, boot_wall_s, rng, dict(scenario.autopilot.params), CopterMode.ALT_HOLD
    )


@dataclass
class ServeStats:
    """What a real-time run did, for the status line and the report."""

    steps: int = 0
    late_steps: int = 0  # steps that ran more than one physics period behind the wall clock
    frames_sent: int = 0
    frames_dropped: int = 0  # by camera faults
    min_clearance_m: float = math.inf
    collided: bool = False
    events: list[dict[str, Any]] = field(default_factory=list)
    trajectory: list[list[float]] = field(default_factory=list)  # [t, north, east, down, clearance] at 5 Hz


def warm_up_kernels(scenario: Scenario, vp: VehicleParams, world: World, dt_s: float) -> None:
    """Compile (or load) the plant's and the world's numba kernels with one step of a scratch plant.

    On a fresh install the first call compiles for seconds: against the wall clock it would start
    the run that far behind, then step in a burst to catch up (streams at many times their rate).
    """
    vehicle, fc, wind = build_plant(
        scenario, vp, flight_controller_params(scenario), np.random.default_rng(0), dt_s
    )
    thrust, torque = fc.step(vehicle)
    vehicle.step(thrust, torque, wind.step())
    world.clearance((vehicle.pn, vehicle.pe, vehicle.pd))


class RealTimeSitl:
    """The scenario's vehicle, inner loop, sensors and autopilot, stepped against a wall clock."""

    def __init__(
        self,
        scenario: Scenario,
        endpoint: UdpEndpoint,
        clock: Callable[[], float] = time.monotonic,
        frames: FrameStreamServer | None = None,
        signing_key: bytes | None = None,
        extra_faults: Sequence[Fault] = (),
    ) -> None:
        self.scenario = scenario
        self.endpoint = endpoint
        self.frames = frames
        self.clock = clock
        self.dt = 1.0 / PHYSICS_RATE_HZ
        rng = np.random.default_rng(scenario.seed)
        self.world = World.from_dict(scenario.world)
        vp = vehicle_params(scenario)
        warm_up_kernels(scenario, vp, self.world, self.dt)
        self.t0_wall = clock()
        self.autopilot = make_autopilot(scenario, self.t0_wall, rng)
        if signing_key is not None:  # as after SETUP_SIGNING: signs all, drops what is not signed
            self.autopilot.enable_signing(signing_key)
        faults = [*scenario.faults, *extra_faults]
        sources = ["scenario"] * len(scenario.faults) + ["command line"] * len(extra_faults)
        self.faults = LiveFaults(faults, scenario.seed + FAULT_SEED_OFFSET, sources) if faults else None
        fcp = flight_controller_params(scenario)
        if isinstance(self.autopilot, ArduPilotCopter):
            fcp = replace(fcp, angle_boost=self.autopilot.angle_boost_enabled)
        if self.faults is not None and self.faults.set.hover_throttle_factor() != 1.0:
            # the companion's belief is its config's; the vehicle changes so that it is wrong by factor
            true_hover = fcp.thrust_curve.true_hover_throttle / self.faults.set.hover_throttle_factor()
            fcp = replace(fcp, thrust_curve=replace(fcp.thrust_curve, true_hover_throttle=true_hover))
            for f in self.faults.faults:
                if isinstance(f, WrongHoverThrottle):
                    self.faults.record(f, "true_hover_throttle", round(true_hover, 4))
        self.vehicle, self.fc, self.wind = build_plant(scenario, vp, fcp, rng, self.dt)
        self.mean_wind_ned_m_s = np.asarray(scenario.wind.mean_ned_m_s, dtype=np.float64)
        self.imu = Imu(imu_params(scenario), rng)
        self._weight_n = vp.weight_n  # the IMU's vibration follows the motors' thrust
        self.baro = Barometer(BaroParams(), rng)
        self.radius = scenario.vehicle.radius_m
        self.stats = ServeStats()
        self._last_imu: ImuSample | None = None
        self._last_baro: BaroSample | None = None
        self.rig = CameraRig.for_scenario(scenario, self.world) if frames is not None else None
        self._in_flight: DelayLine[StreamFrame] = DelayLine()  # on the wall clock
        self._samples: DelayLine[ImuSample | BaroSample] = DelayLine()  # on physics time
        self.spoofers: list[HeartbeatSpoofer] = []
        self.spoof_endpoint: UdpEndpoint | None = None
        if self.faults is not None:
            self._add_spoofers(endpoint.local_address[0])

    def _add_spoofers(self, host: str) -> None:
        """A second sender per spoofed HEARTBEAT, on one socket of its own."""
        assert self.faults is not None
        flavour = self.scenario.autopilot.flavour
        self.spoofers = heartbeat_spoofers(self.faults.faults, flavour, signing_start_us())
        if self.spoofers:
            self.spoof_endpoint = UdpEndpoint(local=(host, 0))

    def close(self) -> None:
        """Release the spoofer's socket (the endpoint is the caller's)."""
        if self.spoof_endpoint is not None:
            self.spoof_endpoint.close()

    def sim_time_s(self) -> float:
        """Simulated time: seconds since the run started, on the wall clock."""
        return self.clock() - self.t0_wall

    def step(self) -> None:
        """One physics step with the autopilot's MAVLink round at its start."""
        t = self.vehicle.t_s
        truth = self.vehicle.truth()
        self.imu.push(truth, self.vehicle.thrust_n / self._weight_n)
        self.baro.push(truth)
        self._deliver_samples(t)
        # the autopilot's clock is the wall clock; physics time is offset by the run's start
        t_ap = self.t0_wall + t
        # the truth too (ATTITUDE, ATTITUDE_QUATERNION, SIMSTATE stamp time_boot_ms from it)
        truth_ap = replace(truth, t_s=t_ap)
        if self.faults is None:
            self.endpoint.pump(self.autopilot, t_ap, truth_ap, self._last_imu, self._last_baro)
        else:
            self._faulty_round(t, t_ap, truth_ap)
        self.fc.command(self.autopilot.demand(t_ap), t)
        if self.rig is not None and t + 1e-9 >= self.rig.next_stamp_s():
            self._render(t, truth)
        if self.faults is not None and self.faults.set.gusts:
            self.wind.set_mean(self.mean_wind_ned_m_s + self.faults.gust_ned_m_s(t))
        if self.stats.collided:
            return
        thrust, torque = self.fc.step(self.vehicle)
        self.vehicle.step(thrust, torque, self.wind.step())
        self.stats.steps += 1
        clearance = self.world.clearance((self.vehicle.pn, self.vehicle.pe, self.vehicle.pd)) - self.radius
        self.stats.min_clearance_m = min(self.stats.min_clearance_m, clearance + self.radius)
        if self.stats.steps % 80 == 0:
            v = self.vehicle
            self.stats.trajectory.append([v.t_s, v.pn, v.pe, v.pd, clearance + self.radius])
        if clearance <= 0.0:
            self.stats.collided = True
            self.stats.events.append({"t_s": self.vehicle.t_s, "event": "collision"})

    def _deliver_samples(self, t: float) -> None:
        """The IMU and baro samples ready at ``t``, through their faults, to the autopilot when due."""
        lf = self.faults
        for s_imu in self.imu.ready(t):
            faulted = s_imu if lf is None else lf.imu(s_imu, t)
            if faulted is not None:
                self._samples.push(faulted, t if lf is None else t + lf.delay_s(Sensor.IMU, t))
        for s_baro in self.baro.ready(t):
            self._samples.push(
                s_baro if lf is None else lf.baro(s_baro, t),
                t if lf is None else t + lf.delay_s(Sensor.BARO, t),
            )
        # samples are stamped on physics time; the autopilot's clock is the wall clock
        for sample in self._samples.due(t):
            stamped = replace(sample, t_s=self.t0_wall + sample.t_s)
            if isinstance(stamped, ImuSample):
                self._last_imu = stamped
            else:
                self._last_baro = stamped

    def _faulty_round(self, t: float, t_ap: float, truth_ap: TruthState) -> None:
        """The autopilot's MAVLink round through the link's faults, the pilot's and a spoofer's doings."""
        lf = self.faults
        assert lf is not None
        self.autopilot.set_velocity_aided(lf.set.velocity_aided(t))  # an aiding_loss acting now
        for change in lf.due_mode_changes(t):
            accepted = self.autopilot.pilot_set_mode(
                hold_mode(self.scenario.autopilot.flavour, change.mode), t_ap
            )
            lf.record(change, "accepted", accepted)
            self.stats.events.append({"t_s": t_ap, "event": "pilot_mode_change", "accepted": accepted})
        for datagram in self.endpoint.receive():
            for d in lf.uplink(datagram, t):
                self.autopilot.receive(d, t_ap)
        frames = self.autopilot.outgoing(t_ap, truth_ap, self._last_imu, self._last_baro)
        self.endpoint.send_datagrams(lf.downlink(frames, t, self.endpoint.pack))
        if self.spoof_endpoint is not None:
            spoofed = [f for spoofer in self.spoofers for f in spoofer.frames(t)]
            if spoofed:
                self.spoof_endpoint.send(spoofed, to=self.endpoint.peers)

    def _render(self, t: float, truth: TruthState) -> None:
        """The frames exposed by ``t``, through the camera faults, on their way to the stream."""
        assert self.rig is not None
        lf = self.faults
        for index, timing in self.rig.due(t):
            if lf is not None and lf.frame_dropped(index, t):
                self.stats.frames_dropped += 1
                continue
            rendered = self.rig.render(index, timing, truth.p_ned_m, truth.q_body_to_ned).frame
            frame: Frame | None = rendered
            delay = 0.0
            if lf is not None:
                frame = lf.frame(rendered, t)
                delay = lf.delay_s(Sensor.CAMERA, t)
            if frame is None:
                self.stats.frames_dropped += 1
                continue
            # stamped on CLOCK_MONOTONIC, the base every process on this machine shares
            wire = StreamFrame(index, timing.seq, round((self.t0_wall + frame.t_stamp_s) * 1e9), frame.image)
            self._in_flight.push(wire, self.t0_wall + timing.t_delivery_s + delay)

    async def run(
        self, duration_s: float | None, stop: asyncio.Event, status: Callable[[str], None] | None = None
    ) -> None:
        """Step physics to keep up with the wall clock until ``duration_s`` or ``stop``."""
        next_status = 1.0
        while not stop.is_set():
            now = self.sim_time_s()
            if duration_s is not None and now >= duration_s:
                break
            behind = 0
            burst_end = self.vehicle.t_s + MAX_CATCH_UP_S
            while self.vehicle.t_s + self.dt <= min(now, burst_end):
                self.step()
                behind += 1
            if behind > 1:
                self.stats.late_steps += behind - 1
            if self.frames is not None:
                for wire in self._in_flight.due(self.clock()):
                    self.frames.publish(wire)
                    self.stats.frames_sent += 1
            if status is not None and now >= next_status:
                next_status += 1.0
                v = self.vehicle
                armed = "armed" if self.autopilot.armed else "disarmed"
                clearance = self.world.clearance((v.pn, v.pe, v.pd))
                status(
                    f"t {now:6.1f} s  {self.autopilot.mode.name:12s} {armed}"
                    f"  height {-v.pd:6.2f} m  clearance {clearance:6.2f} m"
                )
            timeout = max(0.0, self.vehicle.t_s + self.dt - self.sim_time_s())
            await asyncio.sleep(min(timeout, 0.002))

    def report(self) -> dict[str, Any]:
        """The run's report (a subset of the lockstep report's fields, plus the autopilot's events)."""
        v = self.vehicle
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "flavour": self.scenario.autopilot.flavour.value,
            "duration_s": v.t_s,
            "collided": self.stats.collided,
            "min_clearance_m": self.stats.min_clearance_m,
            "final_p_ned_m": [v.pn, v.pe, v.pd],
            "final_clearance_m": self.world.clearance((v.pn, v.pe, v.pd)),
            "late_steps": self.stats.late_steps,
            "frames_sent": self.stats.frames_sent,
            "frames_dropped": self.stats.frames_dropped,
            "steps": self.stats.steps,
            "link": {
                "sent_to": list(self.endpoint.peer) if self.endpoint.peer else None,
                "signing": self.autopilot.signing,
                "frames_bad_signature": self.autopilot.stats.frames_bad_signature,
            },
            "faults": [] if self.faults is None else self._fault_report(),
            "events": self.stats.events + [e.as_dict() for e in self.autopilot.events],
            "trajectory": self.stats.trajectory,
            "t0_wall_s": self.t0_wall,  # the wall-clock instant of t = 0: events' t_s minus it is sim time
        }
        if self.faults is not None:
            out["packets"] = self.faults.packet_totals()
        return out

    def _fault_report(self) -> list[dict[str, Any]]:
        """The faults with their windows (sim time, and on the wall clock) and what each did."""
        assert self.faults is not None
        for spoofer in self.spoofers:
            self.faults.record(spoofer.fault, "heartbeats_sent", spoofer.sent)
        return self.faults.report(self.t0_wall)


def open_endpoint(scenario: Scenario, companion: Address | None, bind: Address) -> UdpEndpoint:
    """The autopilot's UDP endpoint, sending to the companion's usual port until it speaks."""
    remote = companion or ("127.0.0.1", DEFAULT_COMPANION_PORT[scenario.autopilot.flavour])
    return UdpEndpoint(local=bind, remote=remote)
