"""The product's pipeline flown in lockstep on rendered images (``--measurement rendered``).

``PipelineController`` builds the companion's ``Pipeline`` as the daemon does
(``companion.assemble``) from what the scenario tells the companion (``sitl.scenario.companion_config``:
by default a perfectly calibrated vehicle, its cameras stamped at exposure, each aperture hosted
by the camera whose optical axis is nearest to it at engagement) and feeds it only what the
vehicle would have: rendered frames (stamped at exposure, with jitter), IMU and barometer samples
after their latencies, and the autopilot's attitude, which the daemon's estimator fuses too
(``step_core``). The truth in the observation is used for one thing only: the known-normal law (eq
15) is told the normal of the facet under its aperture, the paper's premise that the terrain's
profile is known. While the pipeline has no safe setpoint the controller holds level at the hover
throttle it believes, as the daemon's guard would.

Before the flight the scenario runs ``PRE_ROLL_S`` of simulated time with the vehicle at rest (as
on the ground before take-off), which lets the EKF pin its gyro and accelerometer biases: with
drag as the only velocity sensor, a bias left unknown would bias the velocity, hence the distance.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

from companion.assemble import build_pipeline, step_core
from companion.control.hold import level_setpoint
from companion.control.law import LawKind
from companion.control.setpoint import ThrustModel
from companion.pipeline import PipelineInputs, PipelineOutput, Telemetry
from sitl.lockstep import ControllerOutput, FlightResult, Observation, fly
from sitl.scenario import Scenario, companion_config
from sitl.world import World

PRE_ROLL_S = 5.0


class PipelineController:
    """The companion's pipeline as a lockstep controller."""

    def __init__(self, scenario: Scenario, world: World, thrust_model: ThrustModel) -> None:
        told = companion_config(scenario)
        self.pipeline = build_pipeline(told, thrust_model, scenario.yaw_rad)
        self.config = self.pipeline.config
        self.thrust_model = thrust_model
        self.scenario_yaw = scenario.yaw_rad
        self.guard_counts: dict[str, int] = {}
        self.world = world
        self.known_normal = told.law.kind is LawKind.KNOWN_NORMAL
        self.last_telemetry: Telemetry | None = None
        self.events: list[dict[str, Any]] = []  # the core's own: each switch of the velocity source
        self.flying_core = False  # the last update flew the pipeline's setpoint (not the level hold)

    def step(self, obs: Observation, setpoint_flown: bool | None = None) -> PipelineOutput:
        """Frames and samples in, the pipeline's output (setpoint or None, and telemetry) out.

        ``setpoint_flown``: whether the pipeline's last setpoint was flown since (a shell with a
        guard says; None: it was whenever there was one, as ``update`` flies it)."""
        normal = None
        if self.known_normal:
            # the paper's premise for eq 15: the terrain's profile is known (here, from the world)
            facet = self.world.facet_along(obs.truth.p_ned_m, self.config.apertures[0].aperture.axis_ned)
            normal = None if facet is None else -self.world.facets[facet].normal_ned
        flown = self.flying_core if setpoint_flown is None else setpoint_flown
        inputs = PipelineInputs(
            obs.t_s, obs.frames, obs.imu, obs.baro, normal, obs.velocity, setpoint_flown=flown
        )
        out = step_core(self.pipeline, obs.attitude, inputs, obs.at_rest)
        self.flying_core = out.setpoint is not None and not obs.at_rest
        for switch in out.velocity_switches:
            self.events.append({"t_s": switch.t_s, "event": "velocity_source", "detail": switch.describe()})
        self.last_telemetry = out.telemetry
        key = out.telemetry.guard.value
        self.guard_counts[key] = self.guard_counts.get(key, 0) + 1
        return out

    def update(self, obs: Observation) -> ControllerOutput:
        """Frames and samples in, the pipeline's setpoint out (a level hold when it has none)."""
        out = self.step(obs)
        if out.setpoint is None:
            # the level hold at the hover throttle learnt so far (the configured one without learning)
            return ControllerOutput(level_setpoint(self.pipeline.thrust_model, self.scenario_yaw), math.nan)
        return ControllerOutput(out.setpoint, out.telemetry.pseudo_distance_m)


def fly_rendered(scenario: Scenario, progress: Callable[[float], None] | None = None) -> FlightResult:
    """``scenario`` flown in lockstep by the product's pipeline on rendered frames, IMU and baro."""
    return fly(
        scenario,
        PipelineController,
        measurement="rendered",
        progress=progress,
        controller_name="pipeline",
        render=True,
        sensors=True,
        pre_roll_s=PRE_ROLL_S,
    )
