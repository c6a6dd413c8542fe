"""``companion-sitl cameras``: our cameras of our world, flown by an external autopilot SITL.

PX4 and ArduPilot SITL simulate the vehicle but have no cameras. This tool connects to the
simulator's MAVLink output as another client, asks for its ground-truth pose — ArduPilot:
SIM_STATE (quaternion, latitude, longitude, altitude), falling back to SIMSTATE with AHRS2's
altitude; PX4: HIL_STATE_QUATERNION — turns it into NED about the simulator's home position
(HOME_POSITION), renders the scenario's cameras from it at their rates, and publishes the frames
on the loopback frame stream exactly as ``companion-sitl serve`` does, reporting the true
clearance to our world as it goes. The exposure stamp is the instant the pose arrived
(``CLOCK_MONOTONIC``), so a pose that travelled late shows as camera latency.
"""

from __future__ import annotations

import asyncio
import heapq
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pymavlink import mavutil

from companion.errors import CompanionError
from companion.geometry import euler_to_quat, quat_normalize
from companion.io.frame_stream import FrameStreamServer, StreamFrame
from sitl.camera_rig import CameraRig
from sitl.mavlink_autopilot import HomePosition, global_to_ned
from sitl.scenario import CameraSpec
from sitl.world import World

POSE_RATE_HZ = 50.0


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


@dataclass(frozen=True)
class Pose:
    """A true pose in our world's NED frame, and when it arrived (monotonic seconds)."""

    t_arrival_s: float
    p_ned_m: NDArray[np.float64]
    q_body_to_ned: NDArray[np.float64]


@dataclass
class PoseDecoder:
    """Turns ground-truth MAVLink messages into poses about the simulator's home."""

    home: HomePosition | None = None
    _ahrs2_alt_m: float | None = None
    messages: dict[str, int] = field(default_factory=dict)

    def feed(self, msg: Any, t_arrival_s: float) -> Pose | None:
        """The pose a message carries, if it carries one and the home is known."""
        kind = msg.get_type()
        self.messages[kind] = self.messages.get(kind, 0) + 1
        if kind == "HOME_POSITION":
            self.home = HomePosition(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1e3)
            return None
        if kind == "AHRS2":
            self._ahrs2_alt_m = float(msg.altitude)
            return None
        if self.home is None:
            return None
        if kind == "SIM_STATE":
            lat = msg.lat_int / 1e7 if getattr(msg, "lat_int", 0) else float(msg.lat)
            lon = msg.lon_int / 1e7 if getattr(msg, "lon_int", 0) else float(msg.lon)
            q = np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=np.float64)
            return self._pose(t_arrival_s, lat, lon, float(msg.alt), q)
        if kind == "HIL_STATE_QUATERNION":
            q = np.array(msg.attitude_quaternion, dtype=np.float64)
            return self._pose(t_arrival_s, msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1e3, q)
        if kind == "SIMSTATE" and self._ahrs2_alt_m is not None and not self.messages.get("SIM_STATE"):
            q = euler_to_quat(float(msg.roll), float(msg.pitch), float(msg.yaw))
            return self._pose(t_arrival_s, msg.lat / 1e7, msg.lng / 1e7, self._ahrs2_alt_m, q)
        return None

    def _pose(self, t: float, lat: float, lon: float, alt: float, q: NDArray[np.float64]) -> Pose | None:
        if not (all(math.isfinite(x) for x in (lat, lon, alt)) and np.all(np.isfinite(q))):
            return None
        if not 0.5 < float(np.linalg.norm(q)) < 1.5:
            return None
        assert self.home is not None
        return Pose(t, global_to_ned(self.home, lat, lon, alt), quat_normalize(q))


@dataclass
class ExternalStats:
    """What a run did, for the status line and the report."""

    poses: int = 0
    frames_sent: int = 0
    min_clearance_m: float = math.inf
    last_clearance_m: float = math.nan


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
    ) -> None:
        self.world = world
        self.rig = CameraRig.from_specs(world, cameras, seed)
        self.frames = frames
        self.clock = clock
        self.conn = mavutil.mavlink_connection(
            pymavlink_address(url), source_system=1, source_component=mavutil.mavlink.MAV_COMP_ID_CAMERA
        )
        self.decoder = PoseDecoder(home=home)
        self.stats = ExternalStats()
        self.pose: Pose | None = None
        self._t0: float | None = None
        self._in_flight: list[tuple[float, int, StreamFrame]] = []
        self._next_request_s = 0.0

    def _request_streams(self) -> None:
        """Ask for the ground truth and the home (both flavours; each ignores what it lacks)."""
        mav, m = self.conn.mav, mavutil.mavlink
        target = (self.conn.target_system or 1, self.conn.target_component or 1)
        home, set_interval = m.MAVLINK_MSG_ID_HOME_POSITION, m.MAV_CMD_SET_MESSAGE_INTERVAL
        for msg_id, rate in (
            (m.MAVLINK_MSG_ID_SIM_STATE, POSE_RATE_HZ),
            (m.MAVLINK_MSG_ID_HIL_STATE_QUATERNION, POSE_RATE_HZ),
            (home, 1.0),
        ):
            mav.command_long_send(*target, set_interval, 0, msg_id, 1e6 / rate, 0, 0, 0, 0, 0)
        mav.command_long_send(*target, m.MAV_CMD_REQUEST_MESSAGE, 0, home, 0, 0, 0, 0, 0, 0)
        mav.request_data_stream_send(*target, m.MAV_DATA_STREAM_EXTRA1, int(POSE_RATE_HZ), 1)
        mav.heartbeat_send(m.MAV_TYPE_CAMERA, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def poll(self) -> None:
        """Read what arrived; render and queue the frames that fell due; publish those delivered."""
        now = self.clock()
        if now >= self._next_request_s:
            self._request_streams()
            self._next_request_s = now + (1.0 if self.pose is None else 5.0)
        while (msg := self.conn.recv_match(blocking=False)) is not None:
            pose = self.decoder.feed(msg, now)
            if pose is not None:
                self.pose = pose
                self.stats.poses += 1
        if self.pose is None:
            return
        if self._t0 is None:
            self._t0 = self.pose.t_arrival_s
        p, q = self.pose.p_ned_m, self.pose.q_body_to_ned
        clearance = self.world.clearance(p)
        self.stats.last_clearance_m = clearance
        self.stats.min_clearance_m = min(self.stats.min_clearance_m, clearance)
        for index, timing in self.rig.due(now - self._t0):
            image = self.rig.render(index, timing, p, q).frame.image
            wire = StreamFrame(index, timing.seq, round((self._t0 + timing.t_stamp_s) * 1e9), image)
            heapq.heappush(self._in_flight, (self._t0 + timing.t_delivery_s, timing.seq * 16 + index, wire))
        while self._in_flight and self._in_flight[0][0] <= now:
            self.frames.publish(heapq.heappop(self._in_flight)[2])
            self.stats.frames_sent += 1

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
                if self.pose is None and self.decoder.home is None:
                    status(
                        "no HOME_POSITION from the simulator (ArduPilot sends none without a position "
                        "estimate): pass --home LAT,LON,ALT as given to the SITL's --home"
                    )
                elif self.pose is None:
                    status(f"waiting for the simulator's pose (got {self.decoder.messages or 'nothing'})")
                else:
                    p = self.pose.p_ned_m
                    status(
                        f"pose NED ({p[0]:7.2f}, {p[1]:7.2f}, {p[2]:7.2f}) m  clearance "
                        f"{self.stats.last_clearance_m:6.2f} m  frames {self.stats.frames_sent}"
                    )
            await asyncio.sleep(0.002)

    def report(self) -> dict[str, Any]:
        """What was seen: poses, frames, clearance."""
        return {
            "poses": self.stats.poses,
            "frames_sent": self.stats.frames_sent,
            "min_clearance_m": self.stats.min_clearance_m,
            "last_clearance_m": self.stats.last_clearance_m,
            "last_p_ned_m": None if self.pose is None else [float(c) for c in self.pose.p_ned_m],
            "messages": dict(self.decoder.messages),
        }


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
