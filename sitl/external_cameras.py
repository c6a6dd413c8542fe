"""``companion-sitl cameras``: our cameras of our world, flown by an external autopilot SITL.

PX4 and ArduPilot SITL simulate the vehicle but have no cameras. This tool connects to the
simulator's MAVLink output as another client, asks for its ground-truth pose — ArduPilot:
SIM_STATE (quaternion, latitude, longitude, altitude, NED velocity), falling back to SIMSTATE with
AHRS2's altitude; PX4: HIL_STATE_QUATERNION — turns it into NED about the world's origin, renders
the scenario's cameras from it at their rates, and publishes the frames on the loopback frame
stream exactly as ``companion-sitl serve`` does, reporting the true signed clearance to our world
and any collision as it goes.

The world's origin is ``--home`` (what the SITL was started with: where its ground is). HOME_POSITION
is used only when asked (``HomeSource.AUTOPILOT``), because it is the autopilot's *estimate* of
where it armed, which sits centimetres to decimetres off the simulator's ground.

Both autopilots report the position in 1e-7° (≈ 1 cm) steps, so a pose taken sample by sample
moves in steps that the optical flow sees. ``PoseTrack`` integrates the reported velocity between
samples and pulls slowly toward the quantised positions (a complementary filter), and gives the
pose at each frame's exposure instant. The samples are timed on arrival (``CLOCK_MONOTONIC``), so a
pose that travelled late shows as camera latency.

Messages the autopilot refuses (ArduPilot's STATUSTEXT "No ap_message for mavlink id (N)", or a
COMMAND_ACK refusing a SET_MESSAGE_INTERVAL) are not asked for again.
"""

from __future__ import annotations

import asyncio
import enum
import heapq
import math
import re
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.errors import CompanionError
from companion.geometry import (
    euler_to_quat,
    quat_normalize,
    quat_to_rotation,
    rotation_to_quat,
    rotvec_to_rotation,
)
from companion.io.frame_stream import FrameStreamServer, StreamFrame
from sitl.camera_rig import CameraRig
from sitl.mavlink_autopilot import HomePosition, global_to_ned
from sitl.scenario import CameraSpec, VehicleSpec
from sitl.world import World

POSE_RATE_HZ = 50.0
HOME_RATE_HZ = 1.0
ACK_TIMEOUT_S = 0.5  # a SET_MESSAGE_INTERVAL unanswered this long is taken as lost, the next one goes
HOME_MISMATCH_NOTE_M = 0.05  # HOME_POSITION this far from --home is worth a line
# a frame whose delivery instant passed this long ago is dropped unrendered: a tool that fell behind
# (a starved CPU) catches up at once instead of rendering a backlog that keeps it behind
LATE_FRAME_DROP_S = 0.1
CLEARANCE_SERIES_PERIOD_S = 0.1  # the report's clearance track: fine enough for a 30 s mean, small
DEFAULT_RADIUS_M = float(VehicleSpec.model_fields["radius_m"].default)

_NO_AP_MESSAGE = re.compile(r"No ap_message for mavlink id \((\d+)\)")
_ACK_OK = {mav2.MAV_RESULT_ACCEPTED, mav2.MAV_RESULT_IN_PROGRESS}
_POSE_IDS = (mav2.MAVLINK_MSG_ID_SIM_STATE, mav2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION)


class HomeSource(enum.Enum):
    """Where the world's origin (the NED origin of our world) comes from."""

    ARGUMENT = "--home"  # the simulator's home as given to it: where its ground is
    AUTOPILOT = "HOME_POSITION"  # the autopilot's estimate of where it armed


def pymavlink_address(url: str) -> str:
    """``udpin://h:p`` / ``udpout://h:p`` / ``tcp://h:p`` → pymavlink's ``udpin:h:p`` form."""
    for scheme in ("udpin", "udpout", "tcp"):
        prefix = f"{scheme}://"
        if url.startswith(prefix):
            rest = url[len(prefix) :]
            host, _, port = rest.rpartition(":")
            if not host or not port.isdigit():
                break
            return f"{scheme}:{host}:{port}"
    raise CompanionError(f"--pose {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT or tcp://HOST:PORT")


def mavlink2_connection(url: str) -> Any:
    """A pymavlink connection that speaks and reads MAVLink 2 from its first byte.

    Without ``MAVLINK20`` mavutil starts with MAVLink 1's dialect, which drops the extension fields
    (SIM_STATE's ``lat_int``/``lon_int``, COMMAND_ACK's target) until the first MAVLink 2 packet
    makes it switch (the process's dialect and environment with it): this one never switches.
    """
    conn = mavutil.mavlink_connection(
        pymavlink_address(url), source_system=1, source_component=mav2.MAV_COMP_ID_CAMERA
    )
    codec = mav2.MAVLink(conn, srcSystem=1, srcComponent=mav2.MAV_COMP_ID_CAMERA)
    codec.robust_parsing = True
    conn.mav = codec
    conn.WIRE_PROTOCOL_VERSION = "2.0"
    return conn


def has_peer(conn: Any) -> bool:
    """Whether what is sent on ``conn`` goes somewhere: a ``udpin`` link only once a packet came in."""
    return not isinstance(conn, mavutil.mavudp) or not conn.udp_server or bool(conn.clients)


def message_name(msg_id: int) -> str:
    """The MAVLink name of message ``msg_id`` (``#N`` if the dialect lacks it)."""
    cls = mav2.mavlink_map.get(msg_id)
    return str(cls.msgname) if cls is not None else f"#{msg_id}"


@dataclass(frozen=True)
class PoseSample:
    """One ground-truth report in our world's NED frame, timed on arrival (monotonic seconds).

    ``v_ned_m_s`` is None when the message carries no velocity (SIMSTATE).
    """

    t_arrival_s: float
    p_ned_m: NDArray[np.float64]
    q_body_to_ned: NDArray[np.float64]
    v_ned_m_s: NDArray[np.float64] | None
    omega_frd_rad_s: NDArray[np.float64]


@dataclass(frozen=True)
class Pose:
    """A true pose in our world's NED frame at instant ``t_s`` (monotonic seconds)."""

    t_s: float
    p_ned_m: NDArray[np.float64]
    q_body_to_ned: NDArray[np.float64]


def _nearest_to_home(home: HomePosition, candidates: list[tuple[float, float]]) -> tuple[float, float]:
    """The (lat, lon) reading nearest the home: resolves a field whose unit the senders disagree on."""
    return min(candidates, key=lambda c: abs(c[0] - home.lat_deg) + abs(c[1] - home.lon_deg))


def sim_state_lat_lon(msg: Any, home: HomePosition) -> tuple[float, float]:
    """SIM_STATE's latitude and longitude in degrees, as each ArduPilot sends them.

    ``lat_int``/``lon_int`` (degE7, a MAVLink 2 extension) are the finest: the ``lat``/``lon``
    floats are float32, so coarser than 1e-7° at any latitude. Without the extension (an older
    sender) the floats are the fallback, in degrees as the MAVLink spec says or in degE7 as
    ArduPilot's ``SIM::sim_state_send`` fills them (latitude × 1e7): the reading nearer the home wins.
    """
    if msg.lat_int or msg.lon_int:
        return msg.lat_int / 1e7, msg.lon_int / 1e7
    lat, lon = float(msg.lat), float(msg.lon)
    return _nearest_to_home(home, [(lat, lon), (lat / 1e7, lon / 1e7)])


@dataclass
class PoseDecoder:
    """Turns ground-truth MAVLink messages into pose samples about the world's origin.

    With ``home_source`` ARGUMENT the origin is ``home`` and HOME_POSITION is only remembered
    (``autopilot_home``); with AUTOPILOT the origin is the last HOME_POSITION.

    SIMSTATE takes its altitude from AHRS2, and only from an AHRS2 that carries a position:
    ArduPilot sends AHRS2 with latitude, longitude and altitude all 0 while its AHRS has no
    position (``GCS_MAVLINK::send_ahrs2`` fills a zeroed ``Location``), and ArduCopter SITL streams
    SIMSTATE and such an AHRS2 at boot, before the SIM_STATE asked for arrives: taken as an
    altitude, that 0 m AMSL put the vehicle 584 m under the SITL's ground.
    """

    home: HomePosition | None = None
    home_source: HomeSource = HomeSource.ARGUMENT
    autopilot_home: HomePosition | None = None
    _ahrs2_alt_m: float | None = None
    messages: dict[str, int] = field(default_factory=dict)

    def feed(self, msg: Any, t_arrival_s: float) -> PoseSample | None:
        """The pose sample a message carries, if it carries one and the origin is known."""
        kind = msg.get_type()
        self.messages[kind] = self.messages.get(kind, 0) + 1
        if kind == "HOME_POSITION":
            self.autopilot_home = HomePosition(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
            if self.home_source is HomeSource.AUTOPILOT:
                self.home = self.autopilot_home
            return None
        if kind == "AHRS2":
            # all three 0: the zeroed Location of an AHRS without a position, not a place
            has_position = msg.lat != 0 or msg.lng != 0 or msg.altitude != 0.0
            self._ahrs2_alt_m = float(msg.altitude) if has_position else None
            return None
        if self.home is None:
            return None
        if kind == "SIM_STATE":
            lat, lon = sim_state_lat_lon(msg, self.home)
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
            v = np.array([msg.vn, msg.ve, msg.vd], dtype=np.float64)
            w = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64)
            return self._sample(t_arrival_s, lat, lon, float(msg.alt), q, v, w)
        if kind == "HIL_STATE_QUATERNION":
            q = np.array(msg.attitude_quaternion, dtype=np.float64)
            v = np.array([msg.vx, msg.vy, msg.vz], dtype=np.float64) / 100.0
            w = np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=np.float64)
            return self._sample(t_arrival_s, msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3, q, v, w)
        if kind == "SIMSTATE" and self._ahrs2_alt_m is not None and not self.messages.get("SIM_STATE"):
            q = euler_to_quat(float(msg.roll), float(msg.pitch), float(msg.yaw))
            w = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=np.float64)
            return self._sample(t_arrival_s, msg.lat / 1e7, msg.lng / 1e7, self._ahrs2_alt_m, q, None, w)
        return None

    def _sample(
        self,
        t: float,
        lat: float,
        lon: float,
        alt: float,
        q: NDArray[np.float64],
        v: NDArray[np.float64] | None,
        omega: NDArray[np.float64],
    ) -> PoseSample | None:
        finite = all(math.isfinite(x) for x in (lat, lon, alt)) and bool(np.all(np.isfinite(q)))
        if not finite or not 0.5 < float(np.linalg.norm(q)) < 1.5:
            return None
        if v is not None and not np.all(np.isfinite(v)):
            v = None
        if not np.all(np.isfinite(omega)):
            omega = np.zeros(3)
        assert self.home is not None
        return PoseSample(t, global_to_ned(self.home, lat, lon, alt), quat_normalize(q), v, omega)


@dataclass
class PoseTrack:
    """The pose between and beyond the samples: reported velocity integrated, quantisation filtered.

    A complementary filter: between samples the position moves with the reported velocity; at a
    sample it moves ``1 − exp(−dt/tau_s)`` of the way to the (quantised) reported position, so the
    1e-7° steps average out instead of reaching the image. The residual lag is the velocity's own
    error times ``tau_s`` (PX4 reports it in cm/s: ≤ 2.5 mm at 0.5 s). A sample further than
    ``snap_m`` from the prediction, or after a gap of ``gap_s``, restarts the track (a reset or
    teleport of the simulator). Without a reported velocity, it is the positions' slope over
    ``slope_window_s``. The attitude (a float quaternion, not quantised) is the last sample's,
    turned with its body rates to the instant asked; no pose is extrapolated further than
    ``max_extrapolation_s`` (a stalled stream holds the last pose).
    """

    tau_s: float = 0.5
    snap_m: float = 0.5
    gap_s: float = 0.5
    max_extrapolation_s: float = 0.2
    slope_window_s: float = 0.2
    _t_s: float | None = None
    _p: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    _v: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    _q: NDArray[np.float64] = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    _omega: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    _recent: deque[tuple[float, NDArray[np.float64]]] = field(default_factory=deque)

    def add(self, s: PoseSample) -> None:
        """Take one sample in."""
        v = s.v_ned_m_s if s.v_ned_m_s is not None else self._slope(s)
        if self._t_s is None or not 0.0 <= s.t_arrival_s - self._t_s <= self.gap_s:
            self._p = s.p_ned_m.copy()
        else:
            dt = s.t_arrival_s - self._t_s
            p_pred = self._p + 0.5 * (self._v + v) * dt
            innovation = s.p_ned_m - p_pred
            if float(np.linalg.norm(innovation)) > self.snap_m:
                self._p = s.p_ned_m.copy()
            else:
                self._p = p_pred + (1.0 - math.exp(-dt / self.tau_s)) * innovation
        self._t_s, self._v = s.t_arrival_s, np.asarray(v, dtype=np.float64)
        self._q, self._omega = s.q_body_to_ned, s.omega_frd_rad_s

    @property
    def v_ned_m_s(self) -> NDArray[np.float64]:
        """The velocity the track moves with now (the last sample's, or the positions' slope)."""
        return self._v

    def _slope(self, s: PoseSample) -> NDArray[np.float64]:
        """The velocity of samples that carry none: the slope of the positions over a short window."""
        self._recent.append((s.t_arrival_s, s.p_ned_m))
        while len(self._recent) > 2 and s.t_arrival_s - self._recent[1][0] >= self.slope_window_s:
            self._recent.popleft()
        t0, p0 = self._recent[0]
        span = s.t_arrival_s - t0
        return (s.p_ned_m - p0) / span if span >= 0.5 * self.slope_window_s else self._v

    def at(self, t_s: float) -> Pose | None:
        """The pose at instant ``t_s`` (None before the first sample)."""
        if self._t_s is None:
            return None
        dt = min(max(t_s - self._t_s, -self.max_extrapolation_s), self.max_extrapolation_s)
        R = quat_to_rotation(self._q) @ rotvec_to_rotation(self._omega * dt)
        return Pose(t_s, self._p + self._v * dt, rotation_to_quat(R))


def signed_clearance(world: World, p_ned_m: NDArray[np.float64]) -> float:
    """Distance to the nearest surface, negative when ``p_ned_m`` is behind it (under the floor)."""
    index, distance = world.nearest_facet(p_ned_m)
    if index < 0:
        return math.inf
    return -distance if world.distance_to_plane(p_ned_m, index) < 0.0 else distance


@dataclass
class StreamRequests:
    """Which pose and home messages to ask for, one SET_MESSAGE_INTERVAL at a time.

    One request is outstanding at a time, so that the COMMAND_ACK (which does not say which message
    it answers) is attributed to the right one. A refused message is never asked for again.
    """

    refused: set[int] = field(default_factory=set)
    _queue: list[tuple[int, float]] = field(default_factory=list)
    _outstanding: int | None = None
    _sent_s: float = -math.inf

    def start_round(self, wanted: list[tuple[int, float]]) -> None:
        """Queue the wanted ``(message id, rate Hz)`` that are not refused and not queued already."""
        queued = {m for m, _ in self._queue}
        self._queue += [(m, r) for m, r in wanted if m not in self.refused and m not in queued]

    def next_request(self, now_s: float) -> tuple[int, float] | None:
        """The next request to send now, if the last one was answered or timed out."""
        if self._outstanding is not None and now_s - self._sent_s < ACK_TIMEOUT_S:
            return None
        self._outstanding = None
        while self._queue:
            msg_id, rate = self._queue.pop(0)
            if msg_id not in self.refused:
                self._outstanding, self._sent_s = msg_id, now_s
                return msg_id, rate
        return None

    def on_ack(self, result: int) -> int | None:
        """A SET_MESSAGE_INTERVAL's COMMAND_ACK: the message newly refused, if it refuses one."""
        msg_id, self._outstanding = self._outstanding, None
        if msg_id is None or result in _ACK_OK:
            return None
        return self.refuse(msg_id)

    def on_statustext(self, text: str) -> int | None:
        """A STATUSTEXT: the message newly refused, if it says the autopilot has no such message."""
        m = _NO_AP_MESSAGE.search(text)
        return None if m is None else self.refuse(int(m.group(1)))

    def refuse(self, msg_id: int) -> int | None:
        """Mark ``msg_id`` refused; it, if it was not already."""
        if msg_id in self.refused:
            return None
        self.refused.add(msg_id)
        self._queue = [(m, r) for m, r in self._queue if m != msg_id]
        return msg_id


@dataclass
class ExternalStats:
    """What a run did, for the status line and the report."""

    poses: int = 0
    frames_sent: int = 0
    frames_dropped_late: int = 0
    min_clearance_m: float = math.inf  # signed: negative is under a surface
    last_clearance_m: float = math.nan
    collisions: int = 0
    events: list[dict[str, Any]] = field(default_factory=list)
    # (monotonic s, signed clearance m) every CLEARANCE_SERIES_PERIOD_S: on the clock the companion's
    # log uses (CLOCK_MONOTONIC) when both run on one machine, so the two can be laid side by side
    clearance_series: list[tuple[float, float]] = field(default_factory=list)
    # with the true position, velocity and attitude at the same instants (NED about the world's origin)
    truth_series: list[tuple[list[float], list[float], list[float]]] = field(default_factory=list)


class ContactWatch:
    """Collisions from the signed clearance of the vehicle's centre.

    A collision is the centre within ``radius_m`` of a surface after it was clear of every surface
    (a vehicle resting on the ground before take-off is not one), or the centre more than
    ``behind_tolerance_m`` behind a surface at any time. One collision lasts until the vehicle is
    clear again. The tolerance is for a vehicle at rest: PX4's SIH holds its point-mass vehicle a
    hair under its ground altitude (its ground force acts once the altitude is below the reference),
    and both autopilots report the position in millimetre and 1e-7° (≈ 1 cm) steps.
    """

    def __init__(self, radius_m: float, behind_tolerance_m: float = 0.02) -> None:
        self.radius_m = radius_m
        self.behind_tolerance_m = behind_tolerance_m
        self._was_clear = False
        self._in_contact = False

    def check(self, clearance_m: float) -> bool:
        """Whether this clearance starts a collision."""
        if clearance_m > self.radius_m:
            self._was_clear, self._in_contact = True, False
            return False
        behind = clearance_m < -self.behind_tolerance_m
        starts = not self._in_contact and (self._was_clear or behind)
        self._in_contact = self._in_contact or starts
        return starts

    @property
    def in_contact(self) -> bool:
        """Whether a collision is going on."""
        return self._in_contact


class ExternalCameras:
    """Renders the scenario's cameras from the poses an external simulator reports."""

    def __init__(
        self,
        world: World,
        cameras: list[CameraSpec],
        url: str,
        frames: FrameStreamServer,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
        home: HomePosition | None = None,
        home_source: HomeSource = HomeSource.ARGUMENT,
        radius_m: float = DEFAULT_RADIUS_M,
        log: Callable[[str], None] = lambda line: print(line, flush=True),
    ) -> None:
        if home_source is HomeSource.ARGUMENT and home is None:
            raise CompanionError(
                "no world origin: pass --home LAT,LON,ALT (as given to the SITL's home), or "
                "--home-from-autopilot to use its HOME_POSITION (its estimate at arming)"
            )
        self.world = world
        self.rig = CameraRig.from_specs(world, cameras, seed)
        self.frames = frames
        self.clock = clock
        self.log = log
        self.conn = mavlink2_connection(url)
        self.home_source = home_source
        self.decoder = PoseDecoder(
            home=home if home_source is HomeSource.ARGUMENT else None, home_source=home_source
        )
        self.track = PoseTrack()
        self.requests = StreamRequests()
        self.contact = ContactWatch(radius_m)
        self.stats = ExternalStats()
        self.pose: Pose | None = None
        self._pose_kind: str | None = None
        self._home_noted = False
        self._t0: float | None = None
        self._in_flight: list[tuple[float, int, StreamFrame]] = []
        self._next_round_s = 0.0

    def _target(self) -> tuple[int, int]:
        return self.conn.target_system or 1, self.conn.target_component or 1

    def _wanted(self) -> list[tuple[int, float]]:
        """The messages to ask for: the pose (the one flowing, once one flows) and the home if needed."""
        m = mav2
        kinds = {
            "SIM_STATE": m.MAVLINK_MSG_ID_SIM_STATE,
            "HIL_STATE_QUATERNION": m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION,
        }
        pose_ids = [kinds[self._pose_kind]] if self._pose_kind in kinds else list(_POSE_IDS)
        wanted = [(i, POSE_RATE_HZ) for i in pose_ids]
        if self.home_source is HomeSource.AUTOPILOT:
            wanted.append((m.MAVLINK_MSG_ID_HOME_POSITION, HOME_RATE_HZ))
        return wanted

    def _start_round(self) -> None:
        """Queue the interval requests; ask for the home once and for the EXTRA1 group; say who we are."""
        mav, m = self.conn.mav, mav2
        self.requests.start_round(self._wanted())
        home = m.MAVLINK_MSG_ID_HOME_POSITION
        if self.home_source is HomeSource.AUTOPILOT and self.decoder.home is None:
            # even if its interval was refused: an autopilot has a home only once it has a position
            mav.command_long_send(*self._target(), m.MAV_CMD_REQUEST_MESSAGE, 0, home, 0, 0, 0, 0, 0, 0)
        mav.request_data_stream_send(*self._target(), m.MAV_DATA_STREAM_EXTRA1, int(POSE_RATE_HZ), 1)
        mav.heartbeat_send(m.MAV_TYPE_CAMERA, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _send_next_request(self, now: float) -> None:
        request = self.requests.next_request(now)
        if request is not None:
            msg_id, rate = request
            m = mav2
            self.conn.mav.command_long_send(
                *self._target(), m.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / rate, 0, 0, 0, 0, 0
            )

    def _event(self, now: float, event: str, line: str, **detail: Any) -> None:
        """Record an event for the report and say it once."""
        t = now - (self._t0 if self._t0 is not None else now)
        self.stats.events.append({"t_s": round(t, 3), "event": event, **detail})
        self.log(line)

    def _refused(self, now: float, msg_id: int | None, how: str) -> None:
        """Say a refusal once; unless the message flows (then the refusal answered another request)."""
        if msg_id is not None:
            name = message_name(msg_id)
            if name in self.decoder.messages:  # e.g. an ACK come later than ACK_TIMEOUT_S, or not ours
                self.requests.refused.discard(msg_id)
                return
            self._event(
                now,
                "message_refused",
                f"the autopilot refuses {name} ({msg_id}, {how}): not asking for it again",
                msg_id=msg_id,
                name=name,
            )

    def _handle(self, msg: Any, now: float) -> None:
        """Refusals and the home check; pose samples into the track."""
        kind = msg.get_type()
        if kind == "STATUSTEXT":
            self._refused(now, self.requests.on_statustext(str(msg.text)), "STATUSTEXT")
        elif kind == "COMMAND_ACK" and self._answers_our_interval_request(msg):
            self._refused(now, self.requests.on_ack(int(msg.result)), f"COMMAND_ACK result {msg.result}")
        sample = self.decoder.feed(msg, now)
        if kind == "HOME_POSITION":
            self._note_home(now)
        if sample is not None:
            self._pose_kind = kind
            self.track.add(sample)
            self.stats.poses += 1
            if self._t0 is None:
                self._t0 = sample.t_arrival_s
            self._check_clearance(now)

    @staticmethod
    def _answers_our_interval_request(ack: Any) -> bool:
        """Whether a COMMAND_ACK answers a SET_MESSAGE_INTERVAL of ours (0: a sender that names nobody)."""
        ours = ack.target_component in (0, mav2.MAV_COMP_ID_CAMERA)
        return bool(ours and ack.command == mav2.MAV_CMD_SET_MESSAGE_INTERVAL)

    def _note_home(self, now: float) -> None:
        """Say once how far the autopilot's HOME_POSITION sits from the origin given by --home."""
        reported, origin = self.decoder.autopilot_home, self.decoder.home
        if self._home_noted or reported is None or origin is None or self.home_source is HomeSource.AUTOPILOT:
            return
        self._home_noted = True
        offset = global_to_ned(origin, reported.lat_deg, reported.lon_deg, reported.alt_amsl_m)
        if float(np.linalg.norm(offset)) > HOME_MISMATCH_NOTE_M:
            n, e, d = (float(x) for x in offset)
            self._event(
                now,
                "home_mismatch",
                f"HOME_POSITION (the autopilot's estimate at arming) is at NED ({n:+.2f}, {e:+.2f}, "
                f"{d:+.2f}) m from --home; the world stays on --home",
                offset_ned_m=[n, e, d],
            )

    def _check_clearance(self, now: float) -> None:
        pose = self.track.at(now)
        assert pose is not None
        clearance = signed_clearance(self.world, pose.p_ned_m)
        self.stats.last_clearance_m = clearance
        self.stats.min_clearance_m = min(self.stats.min_clearance_m, clearance)
        series = self.stats.clearance_series
        if not series or now - series[-1][0] >= CLEARANCE_SERIES_PERIOD_S:
            series.append((now, clearance))
            p, v = (
                (round(float(x), 4) for x in pose.p_ned_m),
                (round(float(x), 4) for x in self.track.v_ned_m_s),
            )
            q = [round(float(x), 6) for x in pose.q_body_to_ned]
            self.stats.truth_series.append((list(p), list(v), q))
        if self.contact.check(clearance):
            self.stats.collisions += 1
            n, e, d = (float(x) for x in pose.p_ned_m)
            self._event(
                now,
                "collision",
                f"COLLISION: clearance {clearance:+.2f} m (vehicle radius {self.contact.radius_m:.2f} m) "
                f"at NED ({n:.2f}, {e:.2f}, {d:.2f}) m",
                clearance_m=clearance,
                p_ned_m=[n, e, d],
            )

    def poll(self) -> None:
        """Read what arrived; render and queue the frames that fell due; publish those delivered."""
        now = self.clock()
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            self._handle(msg, now)
        if has_peer(self.conn):  # a request sent before would go nowhere, and wait for an ACK in vain
            if now >= self._next_round_s:
                self._start_round()
                self._next_round_s = now + (1.0 if self._t0 is None else 5.0)
            self._send_next_request(now)
        self.pose = self.track.at(now)
        if self.pose is None or self._t0 is None:
            return
        for index, timing in self.rig.due(now - self._t0):
            if self._t0 + timing.t_delivery_s < now - LATE_FRAME_DROP_S:
                self.stats.frames_dropped_late += 1
                continue
            exposed = self.track.at(self._t0 + timing.t_exposure_s)
            assert exposed is not None
            image = self.rig.render(index, timing, exposed.p_ned_m, exposed.q_body_to_ned).frame.image
            wire = StreamFrame(index, timing.seq, round((self._t0 + timing.t_stamp_s) * 1e9), image)
            heapq.heappush(self._in_flight, (self._t0 + timing.t_delivery_s, timing.seq * 16 + index, wire))
        while self._in_flight and self._in_flight[0][0] <= now:
            self.frames.publish(heapq.heappop(self._in_flight)[2])
            self.stats.frames_sent += 1

    def status_line(self) -> str:
        """One line on what the tool sees now."""
        if self.pose is None and self.decoder.home is None:
            return (
                "waiting for HOME_POSITION (--home-from-autopilot; ArduPilot sends none before a "
                "position estimate)"
            )
        if self.pose is None:
            return f"waiting for the simulator's pose (got {self.decoder.messages or 'nothing'})"
        p = self.pose.p_ned_m
        contact = "  IN COLLISION" if self.contact.in_contact else ""
        return (
            f"pose NED ({p[0]:7.2f}, {p[1]:7.2f}, {p[2]:7.2f}) m  clearance "
            f"{self.stats.last_clearance_m:+6.2f} m  frames {self.stats.frames_sent}{contact}"
        )

    async def run(
        self, duration_s: float | None, stop: asyncio.Event, status: Callable[[str], None] | None
    ) -> None:
        """Poll every 2 ms until ``duration_s`` or ``stop``; a status line each second."""
        start = self.clock()
        next_status = start + 1.0
        while not stop.is_set() and (duration_s is None or self.clock() - start < duration_s):
            self.poll()
            if status is not None and self.clock() >= next_status:
                next_status += 1.0
                status(self.status_line())
            await asyncio.sleep(0.002)

    def report(self) -> dict[str, Any]:
        """What was seen: poses, frames, signed clearance, collisions, refusals, the origin used."""
        home = self.decoder.home
        return {
            "poses": self.stats.poses,
            "frames_sent": self.stats.frames_sent,
            "frames_dropped_late": self.stats.frames_dropped_late,
            "min_clearance_m": self.stats.min_clearance_m,
            "last_clearance_m": self.stats.last_clearance_m,
            "vehicle_radius_m": self.contact.radius_m,
            "collided": self.stats.collisions > 0,
            "collisions": self.stats.collisions,
            "events": list(self.stats.events),
            "home_source": self.home_source.value,
            "home": None if home is None else [home.lat_deg, home.lon_deg, home.alt_amsl_m],
            "refused_messages": sorted(self.requests.refused),
            "last_p_ned_m": None if self.pose is None else [float(c) for c in self.pose.p_ned_m],
            "messages": dict(self.decoder.messages),
            "clearance_series": {
                "clock": "monotonic",
                "t_s": [round(t, 4) for t, _ in self.stats.clearance_series],
                "clearance_m": [round(c, 4) for _, c in self.stats.clearance_series],
                "p_ned_m": [p for p, _, _ in self.stats.truth_series],
                "v_ned_m_s": [v for _, v, _ in self.stats.truth_series],
                "q_body_to_ned": [q for _, _, q in self.stats.truth_series],
            },
        }

    def summary_line(self) -> str:
        """The run in one line."""
        s = self.stats
        collided = f"COLLIDED ({s.collisions}×)" if s.collisions else "no collision"
        return (
            f"{s.poses} poses, {s.frames_sent} frames, min clearance {s.min_clearance_m:+.3f} m, {collided}"
        )


def load_vehicle_radius_m(path: str) -> float:
    """A scenario's ``vehicle.radius_m`` (the scenario default for a world file or when absent)."""
    from pathlib import Path

    import yaml

    try:
        data = yaml.safe_load(Path(path).read_text())
    except (OSError, yaml.YAMLError):
        return DEFAULT_RADIUS_M  # load_world_and_cameras reports the file's problem
    vehicle = data.get("vehicle") if isinstance(data, dict) else None
    if not isinstance(vehicle, dict) or "radius_m" not in vehicle:
        return DEFAULT_RADIUS_M
    return float(VehicleSpec.model_validate(vehicle).radius_m)


def load_world_and_cameras(path: str) -> tuple[World, list[CameraSpec]]:
    """A scenario file (its world and cameras) or a world file with an optional ``cameras`` list."""
    from pathlib import Path

    import yaml
    from pydantic import ValidationError

    from companion.errors import ConfigError

    try:
        data = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(path, "", f"not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(path, "", "expected a mapping (a scenario or a world)")
    world_spec = dict(data["world"]) if "world" in data else dict(data)
    camera_items = data.get("cameras", []) if "world" in data else world_spec.pop("cameras", [])
    try:
        cameras = [CameraSpec.model_validate(c) for c in camera_items or []]
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ConfigError(path, "cameras." + ".".join(str(x) for x in first["loc"]), first["msg"]) from None
    return World.from_dict(world_spec, source=path), cameras
