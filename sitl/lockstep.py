"""The lockstep runner: one process, simulated time, as fast as the CPU allows.

Each physics step (400 Hz): the emulated autopilot's inner loop → wind → vehicle; at the
controller's rate the controller gets an observation and returns an attitude setpoint, which the
inner loop receives after its transport delay. Without cameras or sensors (which sample the truth
every step) the physics runs in chunks of steps between those events, in one compiled call each
(``FlightController.advance``), the same steps bit for bit. The true clearance to the terrain is
checked at every controller update and whenever the vehicle has moved 1 % of the last clearance;
touching the terrain (within the vehicle's radius) ends the flight as a collision.

By default the setpoint reaches the inner loop directly as a ``ControlDemand`` with the thrust
semantics the flavour gives it (PX4: normalized thrust; ArduPilot: throttle, as with
``GUID_OPTIONS`` bit 3, with its angle boost), not as MAVLink bytes. With ``autopilot=True`` the
emulated autopilot's MAVLink state machine (``sitl.px4``, ``sitl.ardupilot``) stands in between,
armed in its companion mode (PX4 OFFBOARD, ArduCopter GUIDED_NOGPS with ``GUID_OPTIONS`` bit 3):
the controller's setpoints and mode requests reach it as MAVLink 2 bytes, its frames (HEARTBEAT
…) reach the controller in ``Observation.mavlink``, and the inner loop tracks its demand, so that
its own offboard-loss behaviour (PX4 COM_OF_LOSS_T then COM_OBL_RC_ACT, ArduCopter GUID_TIMEOUT)
and its hold modes (level at the heading, climb rate 0) fly when the companion stops.

The scenario's faults (``sitl.faults``) act where the vehicle's data meets the companion: on the
rendered frames as they are delivered, on the IMU and barometer samples (the MAVLink-carried
ones: loss, duplication, reordering, link loss, latency), on the autopilot's frames to the
companion and the companion's to the autopilot, and on the wind (gusts).
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.assemble import law_config
from companion.control.baseline import LinearBaseline
from companion.control.hold import level_setpoint
from companion.control.law import LawKind, LawOutput, TerrainFollower
from companion.control.multi_aperture import pseudo_distance
from companion.control.setpoint import AttitudeSetpoint, ThrustModel
from companion.geometry import GRAVITY_M_S2, Vec3, euler_to_quat, float3
from companion.io.autopilot import HoldMode
from companion.io.mavlink import ArduCopterMode, ArduPilotCodec, AutopilotCodec, Px4Codec, Px4Mode
from companion.io.mavlink.ardupilot import GUID_OPTIONS_THRUST_IS_THROTTLE
from companion.measurements import AutopilotVelocitySample, BaroSample, Frame, ImuSample
from companion.optics.aperture import Aperture
from companion.pipeline import axis_from_heading
from sitl import plant_kernels as pk
from sitl.camera_rig import CameraRig
from sitl.faults import (
    SITL_SIGNING_KEY,
    Channel,
    FaultSet,
    HeartbeatSpoofer,
    ModeChange,
    Sensor,
    Signer,
    SpoofHeartbeat,
)
from sitl.flight_controller import FlightController, FlightControllerParams
from sitl.interfaces import ControlDemand, DemandKind, TruthState
from sitl.mavlink_autopilot import (
    AUTOPILOT_COMPONENT_ID,
    AUTOPILOT_SYSTEM_ID,
    MavlinkAutopilot,
    PositionNoise,
)
from sitl.oracle import OracleFlow
from sitl.report import FlightReport
from sitl.scenario import (
    AutopilotFlavour,
    Scenario,
    attitude_params,
    companion_config,
    flight_controller_params,
    imu_params,
    vehicle_params,
    velocity_estimate_params,
)
from sitl.sensors import AutopilotAttitude, AutopilotVelocityEstimate, Barometer, BaroParams, Imu
from sitl.vehicle import Float3, Vehicle, VehicleParams, VehicleState
from sitl.wind import Wind, WindParams
from sitl.world import World

PHYSICS_RATE_HZ = 400.0


@dataclass(frozen=True)
class Observation:
    """What a lockstep controller is given at its update instant.

    ``truth`` is for oracle controllers and the report only; a controller that stands for the
    product must use ``frames``, ``imu`` and ``baro`` (what arrived since its last update).
    """

    t_s: float
    truth: TruthState
    frames: tuple[Frame, ...] = ()
    imu: tuple[ImuSample, ...] = ()
    baro: tuple[BaroSample, ...] = ()
    at_rest: bool = False  # the pre-flight rest phase: the vehicle is known to be still
    mavlink: tuple[bytes, ...] = ()  # with the emulated autopilot: its frames since the last update
    # with sensors: the autopilot's attitude estimate (ATTITUDE_QUATERNION), (t_s, q_body_to_ned)
    attitude: tuple[tuple[float, NDArray[np.float64]], ...] = ()
    # with sensors: the autopilot's velocity estimate (LOCAL_POSITION_NED / ODOMETRY and its aiding)
    velocity: tuple[AutopilotVelocitySample, ...] = ()


@dataclass(frozen=True)
class ControllerOutput:
    """A controller's answer: the setpoint and, for the report, what explains it."""

    setpoint: AttitudeSetpoint
    pseudo_distance_m: float = float("nan")
    telemetry: dict[str, float] = field(default_factory=dict)
    # the facet hit and range along each of ``aperture_axes`` from the update's true position, when
    # the controller cast those rays anyway (the oracle): the runner's report reuses them
    axis_hits: tuple[NDArray[np.intp], NDArray[np.float64]] | None = None
    send: bool = True  # False: nothing is sent this update (control has ended, or not begun)
    release: bool = False  # ask the autopilot for its altitude hold mode (a hand-back)


class LockstepController(Protocol):
    """The small interface any controller flown in lockstep meets."""

    def update(self, obs: Observation) -> ControllerOutput:
        """One update at ``obs.t_s``."""
        ...


@runtime_checkable
class ReportingController(Protocol):
    """A controller with something of its own to add to the flight report."""

    def summary(self) -> dict[str, Any]:
        """JSON-ready fields for the report's ``companion`` entry."""
        ...


def aperture_axes(scenario: Scenario) -> list[Vec3]:
    """The inertial observation directions of the companion's apertures (heading at engagement)."""
    return [axis_from_heading(a.direction, scenario.yaw_rad) for a in companion_config(scenario).apertures]


def companion_thrust_model(scenario: Scenario, fc: FlightControllerParams) -> ThrustModel:
    """What the companion believes of the vehicle's thrust (a ``wrong_hover_throttle`` fault on top)."""
    model = companion_config(scenario).thrust_model(autopilot_tilt_compensation=fc.angle_boost)
    factor = FaultSet(scenario.faults, scenario.seed).hover_throttle_factor()
    return replace(model, hover_throttle=model.hover_throttle * factor)


class OracleController:
    """The paper's laws fed with exact flows from the world geometry (``--measurement oracle``).

    Velocity and position are the true ones. For the known-normal law the aperture is realigned
    each update on the true normal of the facet its nominal direction sees (the paper's "the
    profile of the terrain η(t) is known"). With ``baseline`` the linear height PD of
    ``companion.control.baseline`` flies instead, on the first aperture.
    """

    def __init__(
        self, scenario: Scenario, world: World, thrust_model: ThrustModel, baseline: bool = False
    ) -> None:
        told = companion_config(scenario)
        self.scenario = scenario
        self.world = world
        self.config = law_config(told.law, told.vehicle)
        self.axes = aperture_axes(scenario)
        self.theta0 = [math.radians(a.theta0_deg) for a in told.apertures]
        self.apertures = [Aperture.around(a, t) for a, t in zip(self.axes, self.theta0, strict=True)]
        # every cast also probes the aperture axes: the known-normal law's facet, and the report's
        self.oracle = OracleFlow(world, self.apertures, probes_ned=self.axes)
        forward = np.array([math.cos(scenario.yaw_rad), math.sin(scenario.yaw_rad), 0.0])
        engage = LinearBaseline.engage if baseline else TerrainFollower.engage
        self.follower: TerrainFollower | LinearBaseline = engage(self.config, thrust_model, forward)
        self.rng = np.random.default_rng(scenario.seed + 1)
        self.last: LawOutput | None = None
        self._known: dict[int | None, tuple[Aperture, OracleFlow]] = {}
        self._facet = world.facet_along(np.asarray(scenario.initial.p_ned_m, dtype=np.float64), self.axes[0])

    def _known_normal_oracle(self, facet: int | None) -> tuple[Aperture, OracleFlow]:
        """The aperture realigned on ``facet``'s true normal (the nominal one off the terrain)."""
        if facet not in self._known:
            eta = self.axes[0] if facet is None else -self.world.facets[facet].normal_ned
            aperture = Aperture.around(eta, self.theta0[0])
            self._known[facet] = (aperture, OracleFlow(self.world, [aperture], probes_ned=self.axes))
        return self._known[facet]

    def update(self, obs: Observation) -> ControllerOutput:
        """Exact flows → the law → the setpoint."""
        p, v = obs.truth.p_ned_m, obs.truth.v_ned_m_s
        if self.config.kind is LawKind.KNOWN_NORMAL:
            # cast with the aperture of the facet seen last; recast if the axis now sees another
            aperture, oracle = self._known_normal_oracle(self._facet)
            flows, facets, ranges = oracle.flows_and_probes(p, v)
            facet = int(facets[0]) if facets[0] >= 0 else None
            if facet != self._facet:
                self._facet = facet
                aperture, oracle = self._known_normal_oracle(facet)
                flows, facets, ranges = oracle.flows_and_probes(p, v)
            axes = [aperture.axis_ned]
        else:
            flows, facets, ranges = self.oracle.flows_and_probes(p, v)
            axes = self.axes
        c = self.scenario.controller
        if c.flow_noise_max_1_s > 0.0:
            flows = [w + self.rng.uniform(-c.flow_noise_max_1_s, c.flow_noise_max_1_s, 3) for w in flows]
        v_star = None
        if c.forward_speed_swing_m_s > 0.0:
            v_star = self.config.v_star_m_s + c.forward_speed_swing_m_s * math.sin(
                2 * math.pi * obs.t_s / c.forward_speed_period_s
            )
        self.follower, out = self.follower.step(obs.t_s, flows, axes, v, self.scenario.yaw_rad, v_star)
        self.last = out
        return ControllerOutput(out.setpoint, out.pseudo_distance_m, axis_hits=(facets, ranges))


class _Series:
    """A scalar series of the ``FlightLog``, the column of its name, read as a list of floats."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.name = name

    def __get__(self, log: FlightLog | None, owner: type | None = None) -> list[float]:
        if log is None:
            raise AttributeError(f"{self.name} is read on a flight log")
        return log.columns(self.name).tolist()


class FlightLog:
    """Samples at the controller's rate, for the report and the plots.

    Stored as rows of float64 in fixed-size chunks (``ROW_BYTES`` a sample, nothing per sample
    on the Python heap), so that an hour's flight holds 8.6 MB rather than lists of floats and
    of array views, each view keeping the vehicle's whole state copy alive. The series read as
    before: the scalar ones as lists of floats, positions and velocities as ``(n, 3)`` arrays,
    each built on access (read a series once, not per sample).
    """

    COLUMNS = (
        "t_s",
        "pn_m",
        "pe_m",
        "pd_m",
        "vn_m_s",
        "ve_m_s",
        "vd_m_s",
        "d_m",
        "true_pseudo_d_m",
        "pseudo_d_m",
        "clearance_m",
        "thrust_norm",
    )
    ROW_BYTES = 8 * len(COLUMNS)
    CHUNK_ROWS = 1024  # 40 s at 25 Hz, 96 kB: the storage grows by one chunk at a time

    def __init__(self) -> None:
        self._chunks: list[NDArray[np.float64]] = []
        self._n = 0

    def append(
        self,
        t_s: float,
        p_ned_m: NDArray[np.float64],
        v_ned_m_s: NDArray[np.float64],
        d_m: float,
        true_pseudo_d_m: float,
        pseudo_d_m: float,
        clearance_m: float,
        thrust_norm: float,
    ) -> None:
        """One sample (the arrays are copied, not kept)."""
        k = self._n % self.CHUNK_ROWS
        if k == 0:
            self._chunks.append(np.empty((self.CHUNK_ROWS, len(self.COLUMNS))))
        row = self._chunks[-1][k]
        row[0] = t_s
        row[1:4] = p_ned_m
        row[4:7] = v_ned_m_s
        row[7:] = (d_m, true_pseudo_d_m, pseudo_d_m, clearance_m, thrust_norm)
        self._n += 1

    def __len__(self) -> int:
        return self._n

    @property
    def nbytes(self) -> int:
        """The bytes the samples' storage holds (whole chunks)."""
        return sum(c.nbytes for c in self._chunks)

    def columns(self, first: str, last: str | None = None) -> NDArray[np.float64]:
        """Column ``first`` (or ``first`` to ``last`` inclusive, as ``(n, k)``) of every sample, a copy."""
        i = self.COLUMNS.index(first)
        j = self.COLUMNS.index(last) + 1 if last is not None else i + 1
        if not self._chunks:
            out = np.empty((0, j - i))
        else:
            out = np.concatenate([c[:, i:j] for c in self._chunks])[: self._n]
        return out if last is not None else out[:, 0]

    t_s = _Series()  # time of each sample (s)
    d_m = _Series()  # true orthogonal distance to the facet the first aperture observes
    true_pseudo_d_m = _Series()  # the pseudo-distance of eq 30–31 from the true geometry
    pseudo_d_m = _Series()  # the controller's pseudo-distance
    clearance_m = _Series()  # true clearance to any surface (to the vehicle's centre)
    thrust_norm = _Series()  # the thrust setpoint sent (NaN: none sent)

    @property
    def p_ned_m(self) -> NDArray[np.float64]:
        """True position, ``(n, 3)``."""
        return self.columns("pn_m", "pd_m")

    @property
    def v_ned_m_s(self) -> NDArray[np.float64]:
        """True velocity, ``(n, 3)``."""
        return self.columns("vn_m_s", "vd_m_s")


@dataclass(frozen=True)
class FlightResult:
    """A flown scenario: its report (the JSON of DESIGN.md) and its samples."""

    report: FlightReport
    log: FlightLog


def build_plant(
    scenario: Scenario,
    vp: VehicleParams,
    fcp: FlightControllerParams,
    rng: np.random.Generator,
    dt_s: float,
    start_at_rest: bool = False,
) -> tuple[Vehicle, FlightController, Wind]:
    """The vehicle hovering at the scenario's start, its inner loop already flying, and the wind."""
    init = scenario.initial
    vn, ve, vd = (0.0, 0.0, 0.0) if start_at_rest else init.v_ned_m_s
    state = replace(VehicleState.hovering(vp, init.p_ned_m, scenario.yaw_rad), v_ned_m_s=(vn, ve, vd))
    vehicle = Vehicle(vp, state, dt_s=dt_s)
    fc = FlightController(fcp, vp, rng, dt_s=dt_s, initial_throttle=fcp.thrust_curve.true_hover_throttle)
    w = scenario.wind
    wind = Wind(
        WindParams.isotropic(w.mean_ned_m_s, w.gust_std_m_s, w.gust_correlation_time_s), rng, dt_s=dt_s
    )
    return vehicle, fc, wind


class _ClearanceWatch:
    """The flight's clearance checks, scheduled so that no contact is missed.

    Clearance is 1-Lipschitz in position: the next check comes after the step that takes the
    vehicle 1 % of the clearance away from where it was checked (``FlightController.advance``
    stops there), so between checks the clearance stays above 99 % of the last one: the minimum
    is exact to 1 % and no contact is missed.
    """

    def __init__(self, world: World, radius_m: float) -> None:
        self.world = world
        self.radius_m = radius_m
        self.min_m = math.inf  # the smallest clearance seen, less the vehicle's radius
        self.last_m = math.inf  # the clearance at the last check (to the vehicle's centre)
        self.origin_ned_m: Float3 = (0.0, 0.0, 0.0)
        self.within_m = 0.0  # the next check is due once the vehicle is this far from the origin

    def due(self, vehicle: Vehicle) -> bool:
        """Whether the vehicle has moved far enough for the next check (or is not finite)."""
        on, oe, od = self.origin_ned_m
        return pk.beyond(vehicle.pn, vehicle.pe, vehicle.pd, on, oe, od, self.within_m)

    def check(self, t_s: float, p_ned_m: Float3) -> dict[str, Any] | None:
        """Check the clearance at ``p_ned_m``; the event ending the flight (collision, divergence) or None."""
        self.last_m = self.world.clearance(p_ned_m)
        clearance = self.last_m - self.radius_m
        self.origin_ned_m = p_ned_m
        self.within_m = 0.01 * max(clearance, 0.0)
        self.min_m = min(self.min_m, clearance)
        if clearance <= 0.0:
            return {"t_s": t_s, "event": "collision", "p_ned_m": list(p_ned_m)}
        if not math.isfinite(p_ned_m[2]):
            return {"t_s": t_s, "event": "diverged"}
        return None


def baseline_controller(scenario: Scenario, world: World, thrust_model: ThrustModel) -> OracleController:
    """The linear height PD baseline of earlier optic-flow work, on exact flows."""
    return OracleController(scenario, world, thrust_model, baseline=True)


AUTOPILOT_BOOT_S = 30.0  # the emulated autopilot booted this long before t = 0 (its estimator settled)
COMPANION_SYSTEM_ID, COMPANION_COMPONENT_ID = 1, 191  # the companion link's defaults
SIGNING_EPOCH_UNIX_S = 1420070400  # MAVLink 2 signing timestamps: 10 µs since 2015-01-01


def lockstep_autopilot(scenario: Scenario, rng: np.random.Generator) -> MavlinkAutopilot[Any]:
    """The scenario's emulated autopilot, armed and airborne.

    PX4 in ALTCTL (``engage_autopilot`` streams setpoints and switches to OFFBOARD, as MAVSDK does);
    ArduCopter in GUIDED_NOGPS with ``GUID_OPTIONS`` bit 3 (thrust is throttle, as the adapter sets it).
    Its setpoint timeout (COM_OF_LOSS_T, GUID_TIMEOUT) is the companion's default maximum, as the
    daemon's connection check requires (``companion.io.params``), unless the scenario sets it.
    """
    from companion.config import DEFAULT_MAX_SETPOINT_TIMEOUT_S
    from companion.io.params import SETPOINT_TIMEOUT_PARAM

    params = dict(scenario.autopilot.params)
    timeout_param = SETPOINT_TIMEOUT_PARAM[scenario.autopilot.flavour.value]
    params.setdefault(timeout_param, DEFAULT_MAX_SETPOINT_TIMEOUT_S)
    if scenario.autopilot.flavour is AutopilotFlavour.ARDUPILOT:
        params["GUID_OPTIONS"] = int(params.get("GUID_OPTIONS", 0)) | GUID_OPTIONS_THRUST_IS_THROTTLE
    return emulated_autopilot(scenario, -AUTOPILOT_BOOT_S, rng, params, ArduPilotCodec.control_mode)


def emulated_autopilot(
    scenario: Scenario,
    boot_t_s: float,
    rng: np.random.Generator,
    params: dict[str, float],
    ardupilot_mode: ArduCopterMode,
) -> MavlinkAutopilot[Any]:
    """The scenario's emulated autopilot with ``params``, armed: PX4 in ALTCTL, ArduCopter in
    ``ardupilot_mode``; the attitude error and hover drift the scenario gives it, and its hover
    throttle parameter (the lockstep's and serve's alike)."""
    from companion.io.params import HOVER_THROTTLE_PARAM
    from sitl.ardupilot import ArduPilotCopter, hover_drift
    from sitl.px4 import Px4Autopilot

    # GPS-aided: a position estimate, its velocity noise the scenario's (none: today's GPS-denied one)
    aided = scenario.autopilot.velocity_aided
    noise = PositionNoise(vel_std_m_s=scenario.autopilot.velocity_std_m_s) if aided else None
    # its hover throttle parameter (MPC_THR_HOVER, MOT_THST_HOVER) is the true one, as a tuned PX4's
    # and an ArduCopter's after a minute in the air (MOT_HOVER_LEARN: its real SITL's 0.39 default
    # reads 0.366-0.369 then, README), unless the scenario says what it believes or sets the parameter
    params = dict(params)
    told = scenario.autopilot.believed_hover_throttle
    hover = flight_controller_params(scenario).thrust_curve.true_hover_throttle if told is None else told
    params.setdefault(HOVER_THROTTLE_PARAM[scenario.autopilot.flavour.value], hover)
    if scenario.autopilot.flavour is AutopilotFlavour.PX4:
        return Px4Autopilot(
            boot_t_s=boot_t_s,
            params=params,
            rng=rng,
            mode=Px4Mode.ALTCTL,
            armed=True,
            attitude_error_rpy_rad=attitude_params(scenario).error_rpy_rad,
            position_noise=noise,
        )
    return ArduPilotCopter(
        boot_t_s=boot_t_s,
        params=params,
        rng=rng,
        mode=ardupilot_mode,
        armed=True,
        hover_drift=hover_drift(scenario.autopilot.hover_drift_tilt_deg, scenario.seed),
        position_noise=noise,
    )


_CODECS: dict[AutopilotFlavour, type[Px4Codec] | type[ArduPilotCodec]] = {
    AutopilotFlavour.PX4: Px4Codec,
    AutopilotFlavour.ARDUPILOT: ArduPilotCodec,
}


def _hold(which: str) -> HoldMode:
    """A scenario's ``hold`` or ``land`` (anything but ``hold`` lands)."""
    return HoldMode.ALTITUDE_HOLD if which == "hold" else HoldMode.LAND


def hold_mode(flavour: AutopilotFlavour, which: str = "hold") -> Px4Mode | ArduCopterMode:
    """The flavour's altitude hold (PX4 ALTCTL, ArduCopter ALT_HOLD) or land mode, as the codec asks."""
    return _CODECS[flavour].hold_mode(_hold(which))


def hold_custom_mode(flavour: AutopilotFlavour, which: str = "hold") -> int:
    """HEARTBEAT ``custom_mode`` of ``hold_mode``."""
    return _CODECS[flavour].hold_custom_mode(_hold(which))


def signing_start_us() -> int:
    """Now as a MAVLink 2 signing timestamp (µs since 2015 on the wall clock: a receiver refuses a
    stream whose timestamps are a minute old)."""
    return round((time.time() - SIGNING_EPOCH_UNIX_S) * 1e6)


def heartbeat_spoofers(
    faults: Iterable[object], flavour: AutopilotFlavour, start_us: int
) -> list[HeartbeatSpoofer]:
    """A sender per spoofed HEARTBEAT fault, posing as the autopilot in the fault's hold mode."""
    autopilot_type = (
        mav2.MAV_AUTOPILOT_PX4 if flavour is AutopilotFlavour.PX4 else mav2.MAV_AUTOPILOT_ARDUPILOTMEGA
    )
    spoofers = []
    for f in faults:
        if isinstance(f, SpoofHeartbeat):
            custom = hold_custom_mode(flavour, f.mode)
            spoofers.append(
                HeartbeatSpoofer(
                    f, AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID, custom, start_us, autopilot_type
                )
            )
    return spoofers


class CompanionUplink:
    """The companion's frames to the autopilot: the flavour's codec, as its adapters send them (MAVLink 2)."""

    def __init__(self, flavour: AutopilotFlavour) -> None:
        self.flavour = flavour
        self.codec: AutopilotCodec = _CODECS[flavour](AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID)
        self.mav = mav2.MAVLink(None, srcSystem=COMPANION_SYSTEM_ID, srcComponent=COMPANION_COMPONENT_ID)

    def setpoint(self, sp: AttitudeSetpoint, t_s: float) -> bytes:
        """SET_ATTITUDE_TARGET: attitude + thrust, body rates ignored, stamped with the simulated clock."""
        return bytes(self.codec.setpoint(sp, t_s).encode(self.mav).pack(self.mav))

    def release(self) -> bytes:
        """MAV_CMD_DO_SET_MODE to the altitude hold mode (the adapters' ``release``)."""
        return self.set_mode(self.codec.hold_custom_mode(HoldMode.ALTITUDE_HOLD))

    def set_mode(self, custom_mode: int) -> bytes:
        """MAV_CMD_DO_SET_MODE to the mode a HEARTBEAT shows as ``custom_mode``."""
        return bytes(self.codec.set_custom_mode(custom_mode).encode(self.mav).pack(self.mav))


def engage_autopilot(ap: MavlinkAutopilot[Any], uplink: CompanionUplink, first: AttitudeSetpoint) -> None:
    """The adapters' ``engage`` up to ``t = 0``: PX4 gets ``first`` at 25 Hz for 1.2 s, then OFFBOARD."""
    if uplink.flavour is not AutopilotFlavour.PX4:
        ap.receive(uplink.setpoint(first, 0.0), 0.0)
        return
    for k in range(30):
        t = -1.2 + 0.04 * k
        ap.receive(uplink.setpoint(first, t), t)
    ap.receive(uplink.set_mode(Px4Codec.control_mode.custom_mode), 0.0)
    if ap.mode is not Px4Codec.control_mode:
        raise RuntimeError(f"the emulated PX4 refused OFFBOARD: {ap.events[-1:] or 'no event'}")


def _demand_key(d: ControlDemand) -> tuple[Any, ...]:
    """What makes two demands the same (a demand re-commanded unchanged would restart its loops)."""
    return (d.kind, tuple(np.asarray(d.q_body_to_ned).tolist()), d.throttle, d.climb_rate_m_s, d.yaw_rad)


def fly(
    scenario: Scenario,
    make_controller: Callable[[Scenario, World, ThrustModel], LockstepController] | None = None,
    measurement: str = "oracle",
    progress: Callable[[float], None] | None = None,
    controller_name: str = "law",
    render: bool = False,
    sensors: bool = False,
    pre_roll_s: float = 0.0,
    autopilot: bool = False,
) -> FlightResult:
    """Fly ``scenario`` in lockstep with the controller ``make_controller`` builds (default: oracle).

    ``render`` renders the scenario's cameras and hands each frame to the controller once its
    latency has passed; ``sensors`` runs the IMU and barometer models likewise. ``pre_roll_s``
    first runs the sensors that long with the vehicle at rest at its start (before take-off),
    the controller told so, then flies from ``t = 0`` starting at rest (the scenario's initial
    velocity is not used then). ``autopilot`` puts the emulated autopilot's MAVLink state machine
    between the controller and the inner loop (see the module's docstring).
    """
    world = World.from_dict(scenario.world)
    vp = vehicle_params(scenario)
    fcp = flight_controller_params(scenario)
    thrust_model = companion_thrust_model(scenario, fcp)
    controller = (make_controller or OracleController)(scenario, world, thrust_model)
    dt = 1.0 / PHYSICS_RATE_HZ
    rng = np.random.default_rng(scenario.seed)
    # after a rest phase the flight starts at rest: a vehicle cannot be still, then already moving
    vehicle, fc, wind = build_plant(scenario, vp, fcp, rng, dt, start_at_rest=pre_roll_s > 0.0)
    fc.command(
        ControlDemand(
            DemandKind.ATTITUDE_THROTTLE,
            euler_to_quat(0.0, 0.0, scenario.yaw_rad),
            throttle=fcp.thrust_curve.true_hover_throttle,
        ),
        0.0,
    )
    faults = FaultSet(scenario.faults, scenario.seed + 11) if scenario.faults else None
    flavour = scenario.autopilot.flavour
    ap = lockstep_autopilot(scenario, np.random.default_rng(scenario.seed + 5)) if autopilot else None
    uplink = CompanionUplink(flavour)
    last_demand: tuple[Any, ...] | None = None
    signer: Signer | None = None
    spoofers: list[HeartbeatSpoofer] = []
    pending_modes: list[ModeChange] = []
    if faults is not None and ap is not None:
        pending_modes = [f for f in faults.of_kind(ModeChange) if isinstance(f, ModeChange)]
        start_us = signing_start_us()
        spoofers = heartbeat_spoofers(faults.faults, flavour, start_us)
        if any(s.fault.signing for s in spoofers):
            signer = Signer(SITL_SIGNING_KEY, AUTOPILOT_SYSTEM_ID, AUTOPILOT_COMPONENT_ID, start_us)
    mean_wind = np.asarray(scenario.wind.mean_ned_m_s, dtype=np.float64)
    axes = aperture_axes(scenario)
    axes_array = np.array(axes)
    axes_f = [float3(a) for a in axes]  # for the report's pseudo-distance, on float 3-tuples
    radius = scenario.vehicle.radius_m
    ctrl_period = 1.0 / scenario.controller.rate_hz
    n_steps = round(scenario.duration_s / dt)
    t_next_ctrl = 0.0
    watch = _ClearanceWatch(world, radius)
    log = FlightLog()
    events: list[dict[str, Any]] = []
    setpoints = 0
    last_pseudo = float("nan")
    rig = CameraRig.for_scenario(scenario, world) if render else None
    imu = Imu(imu_params(scenario), np.random.default_rng(scenario.seed + 3)) if sensors else None
    baro = Barometer(BaroParams(), np.random.default_rng(scenario.seed + 4)) if sensors else None
    attitude = AutopilotAttitude(attitude_params(scenario)) if sensors else None
    velocity = (
        AutopilotVelocityEstimate(
            velocity_estimate_params(scenario), np.random.default_rng(scenario.seed + 6)
        )
        if sensors
        else None
    )

    def velocity_aided(t: float) -> bool:
        return scenario.autopilot.velocity_aided and (faults is None or faults.velocity_aided(t))

    weight_n = vp.weight_n  # the IMU's vibration follows the motors' thrust
    # cameras and sensors sample the truth every step; without them the plant runs in chunks
    step_by_step = rig is not None or imu is not None
    in_flight: list[tuple[float, int, Frame]] = []  # (delivery time, order, frame)
    # the same, with faults
    samples_in_flight: list[
        tuple[float, int, ImuSample | BaroSample | tuple[float, NDArray[np.float64]]]
    ] = []
    frames_rendered = 0
    frames_dropped = 0
    samples_sent = 0
    wall0 = time.perf_counter()
    if pre_roll_s > 0.0 and imu is not None and baro is not None:
        start = vehicle.truth()
        rest = replace(
            start,
            v_ned_m_s=np.zeros(3),
            omega_frd_rad_s=np.zeros(3),
            specific_force_frd_m_s2=np.array([0.0, 0.0, -GRAVITY_M_S2]),
        )
        n_pre = round(pre_roll_s / dt)
        t_pre_ctrl = -pre_roll_s
        for k in range(n_pre):
            t = -pre_roll_s + k * dt
            truth_k = replace(rest, t_s=t)
            imu.push(truth_k)
            baro.push(truth_k)
            assert attitude is not None and velocity is not None
            attitude.push(truth_k)
            velocity.push(truth_k, velocity_aided(t))
            if t + 1e-9 >= t_pre_ctrl:
                controller.update(
                    Observation(
                        t,
                        truth_k,
                        (),
                        tuple(imu.ready(t)),
                        tuple(baro.ready(t)),
                        True,
                        attitude=tuple(attitude.ready(t)),
                        velocity=tuple(velocity.ready(t)),
                    )
                )
                t_pre_ctrl += ctrl_period

    def deliver_samples(
        t: float,
    ) -> tuple[tuple[ImuSample, ...], tuple[BaroSample, ...], tuple[tuple[float, NDArray[np.float64]], ...]]:
        """The IMU, baro and autopilot-attitude samples reaching the companion at ``t``, after the faults."""
        nonlocal samples_sent
        assert imu is not None and baro is not None and attitude is not None
        if faults is None:
            return tuple(imu.ready(t)), tuple(baro.ready(t)), tuple(attitude.ready(t))
        imu_out = (f for s in imu.ready(t) if (f := faults.samples.imu(s, t)) is not None)
        sent: list[tuple[ImuSample | BaroSample | tuple[float, NDArray[np.float64]], Sensor, Channel]] = [
            *((f, Sensor.IMU, Channel.IMU) for f in imu_out),
            *((faults.samples.baro(s, t), Sensor.BARO, Channel.BARO) for s in baro.ready(t)),
            # the IMU's latency spikes: the same stream of the autopilot
            *((s, Sensor.IMU, Channel.ATTITUDE) for s in attitude.ready(t)),
        ]
        for sample, sensor, channel in sent:
            delay = faults.delay_s(sensor, t)
            for p in faults.packets[channel].push(sample, t):
                heapq.heappush(samples_in_flight, (t + delay, samples_sent, p))
                samples_sent += 1
        got_imu: list[ImuSample] = []
        got_baro: list[BaroSample] = []
        got_att: list[tuple[float, NDArray[np.float64]]] = []
        while samples_in_flight and samples_in_flight[0][0] <= t + 1e-9:
            sample = heapq.heappop(samples_in_flight)[2]
            if isinstance(sample, ImuSample):
                got_imu.append(sample)
            elif isinstance(sample, BaroSample):
                got_baro.append(sample)
            else:
                got_att.append(sample)
        return tuple(got_imu), tuple(got_baro), tuple(got_att)

    def to_autopilot(frame: bytes, t: float) -> None:
        """One of the companion's frames, through the uplink's faults, into the autopilot."""
        assert ap is not None
        packets = [frame] if faults is None else faults.packets[Channel.UPLINK].push(frame, t)
        for p in packets:
            ap.receive(p, t)

    def from_autopilot(t: float, truth: TruthState) -> tuple[bytes, ...]:
        """The frames reaching the companion at ``t``: the autopilot's (and a spoofer's), after the faults."""
        assert ap is not None
        sent = ap.outgoing(t, truth)
        if signer is not None:
            sent = [signed for f in sent for signed in signer.sign(f)]
        for spoofer in spoofers:
            sent += spoofer.frames(t)
        if faults is None:
            return tuple(sent)
        out: list[bytes] = []
        for f in sent:
            out += faults.packets[Channel.DOWNLINK].push(f, t)
        return tuple(out)

    if ap is not None:
        engage_autopilot(ap, uplink, level_setpoint(thrust_model, scenario.yaw_rad))
    steps = 0
    while steps < n_steps:
        t = vehicle.t_s
        truth_now: TruthState | None = None
        if rig is not None and t + 1e-9 >= rig.next_stamp_s():
            truth_now = vehicle.truth()
            for index, timing in rig.due(t):
                if faults is not None and faults.frames.dropped(index, t):
                    frames_dropped += 1
                    continue
                rendered = rig.render(index, timing, truth_now.p_ned_m, truth_now.q_body_to_ned)
                frames_rendered += 1
                frame: Frame | None = rendered.frame
                delivery = timing.t_delivery_s
                if faults is not None:
                    frame = faults.frames.apply(rendered.frame, t)
                    delivery += faults.delay_s(Sensor.CAMERA, t)
                if frame is not None:
                    heapq.heappush(in_flight, (delivery, frames_rendered, frame))
        if imu is not None and baro is not None:
            truth_now = truth_now or vehicle.truth()
            imu.push(truth_now, vehicle.thrust_n / weight_n)
            baro.push(truth_now)
            assert attitude is not None and velocity is not None
            attitude.push(truth_now)
            velocity.push(truth_now, velocity_aided(t))
        if t + 1e-9 >= t_next_ctrl:
            truth = truth_now or vehicle.truth()
            arrived = []
            while in_flight and in_flight[0][0] <= t + 1e-9:
                arrived.append(heapq.heappop(in_flight)[2])
            got_imu, got_baro, got_att = deliver_samples(t) if imu is not None else ((), (), ())
            downlink: tuple[bytes, ...] = ()
            if ap is not None:
                for change in [m for m in pending_modes if t + 1e-9 >= m.start_s]:
                    pending_modes.remove(change)
                    accepted = ap.pilot_set_mode(hold_mode(flavour, change.mode), t)
                    events.append({"t_s": t, "event": "pilot_mode_change", "accepted": accepted})
                ap.set_velocity_aided(velocity_aided(t))
                downlink = from_autopilot(t, truth)
            got_vel = tuple(velocity.ready(t)) if velocity is not None else ()
            obs = Observation(
                t,
                truth,
                tuple(arrived),
                got_imu,
                got_baro,
                mavlink=downlink,
                attitude=got_att,
                velocity=got_vel,
            )
            out = controller.update(obs)
            sp = out.setpoint if out.send else None
            if ap is not None:
                if sp is not None:
                    to_autopilot(uplink.setpoint(sp, t), t)
                if out.release:
                    to_autopilot(uplink.release(), t)
                demand = ap.demand(t)
                key = _demand_key(demand)
                if key != last_demand:
                    fc.command(demand, t)
                    last_demand = key
            elif sp is not None:
                fc.command(
                    ControlDemand(DemandKind.ATTITUDE_THROTTLE, sp.q_body_to_ned, throttle=sp.thrust_norm), t
                )
            if sp is not None:
                setpoints += 1
            last_pseudo = out.pseudo_distance_m
            p = truth.p_ned_m
            pn, pe, pd = p.tolist()
            p_f = (pn, pe, pd)
            if out.axis_hits is not None:
                facets, rho = out.axis_hits
            else:
                facets, rho = world.raycast(p, axes_array)
            hit = facets.tolist()
            rho_m = [r if f >= 0 else math.inf for f, r in zip(hit, rho.tolist(), strict=True)]
            d_first = world.distance_to_plane(p_f, hit[0]) if hit[0] >= 0 else math.inf
            true_pseudo = pseudo_distance(rho_m, axes_f) if all(map(math.isfinite, rho_m)) else math.inf
            # the report's clearance sample is a clearance check too
            stop = watch.check(t, p_f)
            thrust = sp.thrust_norm if sp is not None else math.nan
            log.append(t, p, truth.v_ned_m_s, d_first, true_pseudo, last_pseudo, watch.last_m, thrust)
            t_next_ctrl += ctrl_period
            if progress is not None and len(log) % 25 == 0:
                progress(t / scenario.duration_s)
            if stop is not None:
                events.append(stop)
                break
        if faults is not None and faults.gusts:
            wind.set_mean(mean_wind + faults.gust_ned_m_s(vehicle.t_s))
        n = 1 if step_by_step else n_steps - steps
        steps += fc.advance(
            vehicle, wind, n, t_next_ctrl, stop_beyond_m=watch.within_m, origin_ned_m=watch.origin_ned_m
        )
        if not watch.due(vehicle):
            continue
        stop = watch.check(vehicle.t_s, (vehicle.pn, vehicle.pe, vehicle.pd))
        if stop is not None:
            events.append(stop)
            break
    collided = any(e["event"] in ("collision", "diverged") for e in events)
    min_clearance = watch.min_m
    wall = time.perf_counter() - wall0
    flown = vehicle.t_s
    t_arr = log.columns("t_s")
    d_arr = log.columns("d_m")
    settled = t_arr >= scenario.settle_time_s
    told = companion_config(scenario)  # the law as flown: what the companion was told
    c = told.law
    d_star = c.d_star_m
    rms = float(np.sqrt(np.mean((d_arr[settled] - d_star) ** 2))) if np.any(settled) else float("nan")
    if ap is not None:
        events += [{"event": "autopilot", **e.as_dict()} for e in ap.events]
    companion = controller.summary() if isinstance(controller, ReportingController) else None
    if companion is not None:
        events += companion.get("events", [])
    events.sort(key=lambda e: float(e.get("t_s", 0.0)))
    report: FlightReport = {
        "scenario": scenario.name,
        "measurement": measurement,
        "controller": controller_name,
        "flavour": flavour.value,
        "law": c.kind.value,
        "duration_s": flown,
        "collided": collided,
        "min_clearance_m": float(min_clearance + radius),
        "vehicle_radius_m": radius,
        "d_star_m": d_star,
        "final_d_m": float(d_arr[-1]) if d_arr.size else float("nan"),
        "final_true_pseudo_d_m": float(log.columns("true_pseudo_d_m")[-1]) if len(log) else float("nan"),
        "final_pseudo_d_m": float(last_pseudo),
        "rms_d_err_m": rms,
        "settle_after_s": scenario.settle_time_s,
        "gains": {
            "k_p": c.k_p,
            "k_d": c.k_d,
            "k_v": c.k_v,
            "k_vi": c.k_vi,
            "k_d2": c.k_d2,
            "drag_1_s": c.drag_feedforward_1_s(told.vehicle),
            "omega_star_1_s": c.v_star_m_s / d_star,
        },
        "setpoints": setpoints,
        "frames_rendered": frames_rendered,
        "realtime_factor": flown / wall if wall > 0 else float("inf"),
        "faults": [f.model_dump(mode="json") for f in scenario.faults],
        "events": events,
    }
    if faults is not None:
        report["frames_dropped"] = frames_dropped
        report["packets"] = {
            ch.value: {"lost": pf.lost, "duplicated": pf.duplicated, "reordered": pf.reordered}
            for ch, pf in faults.packets.items()
        }
    if ap is not None:
        report["autopilot_mode"] = ap.mode.name
    if companion is not None:
        report["companion"] = {
            "ended": companion["ended"],
            "guard_updates": companion["guard_updates"],
            "timeline": companion["timeline"],
        }
    return FlightResult(report, log)
