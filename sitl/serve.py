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
"""

from __future__ import annotations

import asyncio
import heapq
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from companion.io.frame_stream import FrameStreamServer, StreamFrame
from companion.measurements import BaroSample, ImuSample
from sitl.ardupilot import ArduPilotCopter, CopterMode
from sitl.camera_rig import CameraRig
from sitl.lockstep import PHYSICS_RATE_HZ, build_plant, flight_controller_params, vehicle_params
from sitl.mavlink_autopilot import MavlinkAutopilot
from sitl.px4 import Px4Autopilot, Px4Mode
from sitl.scenario import AutopilotFlavour, Scenario
from sitl.sensors import Barometer, BaroParams, Imu, ImuParams
from sitl.udp_transport import Address, UdpEndpoint
from sitl.vehicle import VehicleParams
from sitl.world import World

DEFAULT_COMPANION_PORT = {AutopilotFlavour.PX4: 14540, AutopilotFlavour.ARDUPILOT: 14550}


def make_autopilot(scenario: Scenario, boot_wall_s: float, rng: np.random.Generator) -> MavlinkAutopilot[Any]:
    """The scenario's emulated autopilot, armed and airborne in its altitude-hold mode."""
    params = dict(scenario.autopilot.params)
    if scenario.autopilot.flavour is AutopilotFlavour.PX4:
        return Px4Autopilot(boot_t_s=boot_wall_s, params=params, rng=rng, mode=Px4Mode.ALTCTL, armed=True)
    return ArduPilotCopter(boot_t_s=boot_wall_s, params=params, rng=rng, mode=CopterMode.ALT_HOLD, armed=True)


@dataclass
class ServeStats:
    """What a real-time run did, for the status line and the report."""

    steps: int = 0
    late_steps: int = 0  # steps that ran more than one physics period behind the wall clock
    frames_sent: int = 0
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
        fcp = flight_controller_params(scenario)
        if isinstance(self.autopilot, ArduPilotCopter):
            fcp = replace(fcp, angle_boost=self.autopilot.angle_boost_enabled)
        self.vehicle, self.fc, self.wind = build_plant(scenario, vp, fcp, rng, self.dt)
        self.imu = Imu(ImuParams(), rng)
        self.baro = Barometer(BaroParams(), rng)
        self.radius = scenario.vehicle.radius_m
        self.stats = ServeStats()
        self._last_imu: ImuSample | None = None
        self._last_baro: BaroSample | None = None
        self.rig = CameraRig.for_scenario(scenario, self.world) if frames is not None else None
        self._in_flight: list[tuple[float, int, StreamFrame]] = []  # (delivery wall time, order, frame)

    def sim_time_s(self) -> float:
        """Simulated time: seconds since the run started, on the wall clock."""
        return self.clock() - self.t0_wall

    def step(self) -> None:
        """One physics step with the autopilot's MAVLink round at its start."""
        t = self.vehicle.t_s
        truth = self.vehicle.truth()
        self.imu.push(truth)
        self.baro.push(truth)
        imu = self.imu.ready(t)
        baro = self.baro.ready(t)
        # samples are stamped on physics time; the autopilot's clock is the wall clock
        if imu:
            self._last_imu = replace(imu[-1], t_s=self.t0_wall + imu[-1].t_s)
        if baro:
            self._last_baro = replace(baro[-1], t_s=self.t0_wall + baro[-1].t_s)
        # the autopilot's clock is the wall clock; physics time is offset by the run's start
        t_ap = self.t0_wall + t
        # the truth too (ATTITUDE, ATTITUDE_QUATERNION, SIMSTATE stamp time_boot_ms from it)
        self.endpoint.pump(self.autopilot, t_ap, replace(truth, t_s=t_ap), self._last_imu, self._last_baro)
        self.fc.command(self.autopilot.demand(t_ap), t)
        if self.rig is not None and t + 1e-9 >= self.rig.next_exposure_s():
            for index, timing in self.rig.due(t):
                rendered = self.rig.render(index, timing, truth.p_ned_m, truth.q_body_to_ned)
                # stamped on CLOCK_MONOTONIC, the base every process on this machine shares
                wire = StreamFrame(
                    index, timing.seq, round((self.t0_wall + timing.t_stamp_s) * 1e9), rendered.frame.image
                )
                heapq.heappush(
                    self._in_flight, (self.t0_wall + timing.t_delivery_s, timing.seq * 16 + index, wire)
                )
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
            while self.vehicle.t_s + self.dt <= now:
                self.step()
                behind += 1
            if behind > 1:
                self.stats.late_steps += behind - 1
            wall = self.clock()
            while self.frames is not None and self._in_flight and self._in_flight[0][0] <= wall:
                self.frames.publish(heapq.heappop(self._in_flight)[2])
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
        return {
            "scenario": self.scenario.name,
            "flavour": self.scenario.autopilot.flavour.value,
            "duration_s": v.t_s,
            "collided": self.stats.collided,
            "min_clearance_m": self.stats.min_clearance_m,
            "final_p_ned_m": [v.pn, v.pe, v.pd],
            "final_clearance_m": self.world.clearance((v.pn, v.pe, v.pd)),
            "late_steps": self.stats.late_steps,
            "frames_sent": self.stats.frames_sent,
            "steps": self.stats.steps,
            "link": {
                "sent_to": list(self.endpoint.peer) if self.endpoint.peer else None,
                "signing": self.autopilot.signing,
                "frames_bad_signature": self.autopilot.stats.frames_bad_signature,
            },
            "events": self.stats.events + [e.as_dict() for e in self.autopilot.events],
            "trajectory": self.stats.trajectory,
            "t0_wall_s": self.t0_wall,  # the wall-clock instant of t = 0: events' t_s minus it is sim time
        }


def open_endpoint(scenario: Scenario, companion: Address | None, bind: Address) -> UdpEndpoint:
    """The autopilot's UDP endpoint, sending to the companion's usual port until it speaks."""
    remote = companion or ("127.0.0.1", DEFAULT_COMPANION_PORT[scenario.autopilot.flavour])
    return UdpEndpoint(local=bind, remote=remote)
