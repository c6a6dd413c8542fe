"""Fault injection: validated fault specs, and the pure transforms that apply them.

A scenario's ``faults:`` list declares what goes wrong and when; each fault has a ``kind``, a
``start_s`` and a ``duration_s`` (``null``: permanent) and its own parameters. The transforms take
time as an input and draw randomness from an injected ``numpy.random.Generator``, so that the
lockstep runner (``sitl.lockstep``) and a real-time shell apply the very same faults:

- frames (``FrameFaults.apply``: frame → frame or None): camera dropout, frozen frames (the last
  good image again, with new stamps), black, saturated and textureless frames, a textureless
  patch (a centred rectangle of the *image* made flat: fixed in the image rather than on the
  surface, which keeps it independent of the world's textures), timestamp jumps;
- sensor samples (``SampleFaults``: sample → sample or None): IMU dropout and spikes, IMU
  timestamp jumps, barometer steps;
- delivery (``FaultSet.delay_s``): latency spikes of the frames and samples reaching the companion;
- MAVLink packets (``PacketFaults.push``: packet → packets, one per channel: IMU, baro, the
  autopilot's frames to the companion (its HEARTBEAT), the companion's setpoints and commands):
  loss, duplication, reordering (a packet held back and sent after the next one);
- the link (``FaultSet.link_down``): nothing either way for a while;
- a second sender spoofing the autopilot's HEARTBEAT (``SpoofHeartbeat``), a mode change by the
  pilot (``ModeChange``), a wrong hover throttle believed by the companion, wind gusts (a 1 − cos
  gust added to the mean wind).

Every spec is strict (unknown fields refused); a bad one in a scenario file gives one
``ConfigError`` naming the file and the field (``sitl.scenario``).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterable, Sequence
from dataclasses import replace
from typing import Annotated, Any, Generic, Literal, TypeVar

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.measurements import BaroSample, Frame, ImuSample

# the ISA's pressure gradient at sea level: a baro step of h metres up is this many pascals down
PA_PER_M = 12.01
_T = TypeVar("_T")


class _Fault(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    start_s: float = Field(default=2.0, ge=0.0)
    duration_s: float | None = Field(default=2.0, gt=0.0)  # None: permanent

    def active(self, t_s: float) -> bool:
        """Whether the fault acts at ``t_s``."""
        return t_s >= self.start_s and (self.duration_s is None or t_s < self.start_s + self.duration_s)

    @property
    def end_s(self) -> float:
        """When the fault stops acting (``inf``: permanent)."""
        return math.inf if self.duration_s is None else self.start_s + self.duration_s


class _CameraFault(_Fault):
    camera: int | None = Field(default=None, ge=0)  # None: every camera

    def hits(self, frame: Frame, t_s: float) -> bool:
        """Whether the fault acts on ``frame`` delivered at ``t_s``."""
        return self.active(t_s) and (self.camera is None or self.camera == frame.camera_id)


class CameraDropout(_CameraFault):
    """No frames from the camera(s)."""

    kind: Literal["camera_dropout"] = "camera_dropout"


class FrozenFrames(_CameraFault):
    """The last good image again and again, with new stamps (a stuck driver buffer)."""

    kind: Literal["frozen_frames"] = "frozen_frames"


class BlackFrames(_CameraFault):
    """Every pixel 0 (a lens cap, a dead sensor)."""

    kind: Literal["black_frames"] = "black_frames"


class SaturatedFrames(_CameraFault):
    """Every pixel 255 (the sun, a stuck exposure)."""

    kind: Literal["saturated_frames"] = "saturated_frames"


class TexturelessFrames(_CameraFault):
    """Every pixel the image's mean (fog, a blank surface)."""

    kind: Literal["textureless_frames"] = "textureless_frames"


class TexturelessPatch(_CameraFault):
    """A centred rectangle, ``fraction`` of the width and of the height, at the image's mean."""

    kind: Literal["textureless_patch"] = "textureless_patch"
    fraction: float = Field(default=0.6, gt=0.0, le=1.0)


class Sensor(enum.Enum):
    """Which input a timing fault shifts."""

    CAMERA = "camera"
    IMU = "imu"
    BARO = "baro"


class TimestampJump(_Fault):
    """The stamps of one input jump by ``jump_s`` while the fault lasts (a clock step)."""

    kind: Literal["timestamp_jump"] = "timestamp_jump"
    sensor: Sensor = Sensor.CAMERA
    jump_s: float = Field(default=0.5)

    @model_validator(mode="after")
    def _nonzero(self) -> TimestampJump:
        if self.jump_s == 0.0 or not math.isfinite(self.jump_s):
            raise ValueError("jump_s must be finite and not 0")
        return self


class ImuDropout(_Fault):
    """No IMU samples."""

    kind: Literal["imu_dropout"] = "imu_dropout"


class ImuSpikes(_Fault):
    """Each IMU sample, with ``probability``, gets a spike of these magnitudes on a random axis."""

    kind: Literal["imu_spikes"] = "imu_spikes"
    probability: float = Field(default=0.05, gt=0.0, le=1.0)
    gyro_rad_s: float = Field(default=5.0, ge=0.0)
    accel_m_s2: float = Field(default=50.0, ge=0.0)


class BaroStep(_Fault):
    """The barometer reads ``step_m`` higher (its pressure that much lower) while the fault lasts."""

    kind: Literal["baro_step"] = "baro_step"
    step_m: float = 2.0


class LatencySpike(_Fault):
    """Frames and samples reach the companion ``extra_s`` later while the fault lasts."""

    kind: Literal["latency_spike"] = "latency_spike"
    extra_s: float = Field(default=0.5, gt=0.0, le=10.0)
    sensors: tuple[Sensor, ...] = (Sensor.CAMERA, Sensor.IMU, Sensor.BARO)


class Channel(enum.Enum):
    """A MAVLink-carried stream between the autopilot and the companion."""

    IMU = "imu"  # HIGHRES_IMU / RAW_IMU samples to the companion
    BARO = "baro"  # SCALED_PRESSURE
    DOWNLINK = "downlink"  # the autopilot's other frames to the companion: HEARTBEAT, acks
    UPLINK = "uplink"  # the companion's SET_ATTITUDE_TARGET and commands to the autopilot


ALL_CHANNELS = (Channel.IMU, Channel.BARO, Channel.DOWNLINK, Channel.UPLINK)


class _PacketFault(_Fault):
    rate: float = Field(default=0.1, gt=0.0, le=1.0)
    channels: tuple[Channel, ...] = ALL_CHANNELS


class PacketLoss(_PacketFault):
    """Each packet lost with probability ``rate``."""

    kind: Literal["packet_loss"] = "packet_loss"


class PacketDuplication(_PacketFault):
    """Each packet sent twice with probability ``rate``."""

    kind: Literal["packet_duplication"] = "packet_duplication"


class PacketReorder(_PacketFault):
    """Each packet held back, with probability ``rate``, and delivered after the next one."""

    kind: Literal["packet_reorder"] = "packet_reorder"


class LinkLoss(_Fault):
    """Nothing either way on the MAVLink link (samples, HEARTBEAT, setpoints)."""

    kind: Literal["link_loss"] = "link_loss"


class SpoofHeartbeat(_Fault):
    """A second sender with the autopilot's system and component id sends HEARTBEATs in ``mode``.

    ``signing``: the companion's link signs and checks signatures (the genuine autopilot's frames
    are signed with the shared key; the spoofer signs with a wrong one).
    """

    kind: Literal["spoof_heartbeat"] = "spoof_heartbeat"
    mode: Literal["hold", "land"] = "hold"
    rate_hz: float = Field(default=2.0, gt=0.0, le=50.0)
    signing: bool = False


class ModeChange(_Fault):
    """The pilot or a GCS switches the autopilot to its altitude hold (or land) mode at ``start_s``."""

    kind: Literal["mode_change"] = "mode_change"
    mode: Literal["hold", "land"] = "hold"
    duration_s: float | None = None


class WrongHoverThrottle(_Fault):
    """The companion believes the hover throttle is ``factor`` times the true one (all flight)."""

    kind: Literal["wrong_hover_throttle"] = "wrong_hover_throttle"
    factor: float = Field(default=1.15, gt=0.5, lt=1.5)
    start_s: float = Field(default=0.0, ge=0.0, le=0.0)
    duration_s: float | None = None


class WindGust(_Fault):
    """A 1 − cos gust peaking at ``peak_ned_m_s`` halfway through the fault, added to the mean wind."""

    kind: Literal["wind_gust"] = "wind_gust"
    peak_ned_m_s: tuple[float, float, float] = (3.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _has_duration(self) -> WindGust:
        if self.duration_s is None:
            raise ValueError("a gust needs a duration_s (use the scenario's wind for a steady one)")
        return self

    def wind_ned_m_s(self, t_s: float) -> NDArray[np.float64]:
        """The gust's velocity at ``t_s`` (zero outside the fault)."""
        if not self.active(t_s) or self.duration_s is None:
            return np.zeros(3)
        phase = (t_s - self.start_s) / self.duration_s
        return np.asarray(self.peak_ned_m_s, dtype=np.float64) * 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))


FaultSpec = Annotated[
    CameraDropout
    | FrozenFrames
    | BlackFrames
    | SaturatedFrames
    | TexturelessFrames
    | TexturelessPatch
    | TimestampJump
    | ImuDropout
    | ImuSpikes
    | BaroStep
    | LatencySpike
    | PacketLoss
    | PacketDuplication
    | PacketReorder
    | LinkLoss
    | SpoofHeartbeat
    | ModeChange
    | WrongHoverThrottle
    | WindGust,
    Field(discriminator="kind"),
]
FAULT_KINDS = frozenset(
    str(m.model_fields["kind"].default)
    for m in (*_Fault.__subclasses__(), *_CameraFault.__subclasses__(), *_PacketFault.__subclasses__())
    if "kind" in m.model_fields
)

# --------------------------------------------------------------------------- image transforms


def black(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Every pixel 0."""
    return np.zeros_like(image)


def saturated(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Every pixel 255."""
    return np.full_like(image, 255)


def textureless(image: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Every pixel the image's (rounded) mean."""
    return np.full_like(image, round(float(image.mean())))


def textureless_patch(image: NDArray[np.uint8], fraction: float) -> NDArray[np.uint8]:
    """A centred rectangle (``fraction`` of each side) at the image's mean; the rest untouched."""
    h, w = image.shape[:2]
    ph, pw = round(h * fraction), round(w * fraction)
    top, left = (h - ph) // 2, (w - pw) // 2
    out = image.copy()
    out[top : top + ph, left : left + pw] = round(float(image.mean()))
    return out


# --------------------------------------------------------------------------- the transforms


class FrameFaults:
    """The camera faults of a scenario, applied to each frame as it is delivered."""

    def __init__(self, faults: Sequence[_Fault]) -> None:
        self.faults = [f for f in faults if isinstance(f, _CameraFault)]
        self.jumps = [f for f in faults if isinstance(f, TimestampJump) and f.sensor is Sensor.CAMERA]
        self._last_good: dict[int, NDArray[np.uint8]] = {}

    def dropped(self, camera_id: int, t_s: float) -> bool:
        """Whether camera ``camera_id``'s frame of ``t_s`` is lost (so that it need not be rendered)."""
        return any(
            isinstance(f, CameraDropout) and f.active(t_s) and f.camera in (None, camera_id)
            for f in self.faults
        )

    def apply(self, frame: Frame, t_s: float) -> Frame | None:
        """``frame``, delivered at ``t_s``, as the faults leave it (None: lost)."""
        image = frame.image
        frozen = False
        for f in self.faults:
            if not f.hits(frame, t_s):
                continue
            if isinstance(f, CameraDropout):
                return None
            if isinstance(f, FrozenFrames):
                frozen = True
            elif isinstance(f, BlackFrames):
                image = black(image)
            elif isinstance(f, SaturatedFrames):
                image = saturated(image)
            elif isinstance(f, TexturelessFrames):
                image = textureless(image)
            elif isinstance(f, TexturelessPatch):
                image = textureless_patch(image, f.fraction)
        if frozen and frame.camera_id in self._last_good:
            image = self._last_good[frame.camera_id]
        else:
            self._last_good[frame.camera_id] = image
        jump = sum(f.jump_s for f in self.jumps if f.active(t_s))
        if image is frame.image and jump == 0.0:
            return frame
        return replace(frame, image=image, t_exposure_s=frame.t_exposure_s + jump)


class SampleFaults:
    """The IMU and barometer faults of a scenario, applied to each sample as it is delivered."""

    def __init__(self, faults: Sequence[_Fault], rng: np.random.Generator) -> None:
        self.faults = list(faults)
        self.rng = rng

    def imu(self, sample: ImuSample, t_s: float) -> ImuSample | None:
        """``sample``, delivered at ``t_s``, as the faults leave it (None: lost)."""
        out = sample
        for f in self.faults:
            if not f.active(t_s):
                continue
            if isinstance(f, ImuDropout):
                return None
            if isinstance(f, ImuSpikes) and self.rng.random() < f.probability:
                axis = int(self.rng.integers(3))
                sign = 1.0 if self.rng.random() < 0.5 else -1.0
                gyro = out.gyro_frd_rad_s.copy()
                accel = out.accel_frd_m_s2.copy()
                gyro[axis] += sign * f.gyro_rad_s
                accel[axis] += sign * f.accel_m_s2
                out = replace(out, gyro_frd_rad_s=gyro, accel_frd_m_s2=accel)
            elif isinstance(f, TimestampJump) and f.sensor is Sensor.IMU:
                out = replace(out, t_s=out.t_s + f.jump_s)
        return out

    def baro(self, sample: BaroSample, t_s: float) -> BaroSample:
        """``sample``, delivered at ``t_s``, as the faults leave it."""
        out = sample
        for f in self.faults:
            if not f.active(t_s):
                continue
            if isinstance(f, BaroStep):
                out = replace(out, pressure_pa=out.pressure_pa - PA_PER_M * f.step_m)
            elif isinstance(f, TimestampJump) and f.sensor is Sensor.BARO:
                out = replace(out, t_s=out.t_s + f.jump_s)
        return out


class PacketFaults(Generic[_T]):
    """Loss, duplication and reordering on one channel: ``push`` a packet, get what is delivered now.

    A reordered packet is held back and delivered right after the next one; one held back when
    the fault ends is delivered with the next packet (or by ``flush``).
    """

    def __init__(self, faults: Sequence[_Fault], channel: Channel, rng: np.random.Generator) -> None:
        self.faults = [f for f in faults if isinstance(f, _PacketFault) and channel in f.channels]
        self.link = [f for f in faults if isinstance(f, LinkLoss)]
        self.channel = channel
        self.rng = rng
        self._held: list[_T] = []
        self.lost = 0
        self.duplicated = 0
        self.reordered = 0

    def push(self, packet: _T, t_s: float) -> list[_T]:
        """The packets delivered at ``t_s`` when ``packet`` is sent then."""
        if any(f.active(t_s) for f in self.link):
            self.lost += 1
            return []
        out: list[_T] = [packet]
        for f in self.faults:
            if not f.active(t_s):
                continue
            if isinstance(f, PacketLoss) and self.rng.random() < f.rate:
                self.lost += 1
                return self._release([])
            if isinstance(f, PacketDuplication) and self.rng.random() < f.rate:
                self.duplicated += 1
                out = [packet, packet]
            elif isinstance(f, PacketReorder) and not self._held and self.rng.random() < f.rate:
                self.reordered += 1
                self._held = out
                return []
        return self._release(out)

    def _release(self, out: list[_T]) -> list[_T]:
        held, self._held = self._held, []
        return out + held

    def flush(self) -> list[_T]:
        """Whatever is held back."""
        return self._release([])


class FaultSet:
    """All faults of one flight, with a generator per consumer: the one object a shell holds."""

    def __init__(self, faults: Iterable[_Fault], seed: int) -> None:
        self.faults = list(faults)
        self.frames = FrameFaults(self.faults)
        self.samples = SampleFaults(self.faults, np.random.default_rng([seed, 1]))
        self.packets: dict[Channel, PacketFaults[Any]] = {
            ch: PacketFaults(self.faults, ch, np.random.default_rng([seed, 2 + i]))
            for i, ch in enumerate(ALL_CHANNELS)
        }
        self.gusts = [f for f in self.faults if isinstance(f, WindGust)]

    def of_kind(self, kind: type[_Fault]) -> list[_Fault]:
        """The faults of one kind."""
        return [f for f in self.faults if isinstance(f, kind)]

    def delay_s(self, sensor: Sensor, t_s: float) -> float:
        """The extra delivery delay of ``sensor``'s data sent at ``t_s``."""
        return sum(
            f.extra_s
            for f in self.faults
            if isinstance(f, LatencySpike) and sensor in f.sensors and f.active(t_s)
        )

    def link_down(self, t_s: float) -> bool:
        """Whether the MAVLink link carries nothing at ``t_s``."""
        return any(isinstance(f, LinkLoss) and f.active(t_s) for f in self.faults)

    def gust_ned_m_s(self, t_s: float) -> NDArray[np.float64]:
        """The sum of the gusts at ``t_s``."""
        total = np.zeros(3)
        for g in self.gusts:
            total += g.wind_ned_m_s(t_s)
        return total

    def hover_throttle_factor(self) -> float:
        """How wrong the companion's hover throttle is (1: right)."""
        factor = 1.0
        for f in self.faults:
            if isinstance(f, WrongHoverThrottle):
                factor *= f.factor
        return factor


# --------------------------------------------------------------------------- MAVLink frames

SITL_SIGNING_KEY = bytes(range(32))  # the key the emulated autopilot and the companion share
SPOOFER_KEY = bytes(range(32, 64))  # what a second sender without the key signs with


class Signer:
    """Re-signs an unsigned sender's frames with a MAVLink 2 key (as a signing autopilot sends them)."""

    def __init__(self, key: bytes, system: int, component: int, start_us: int = 0) -> None:
        self._dec = mav2.MAVLink(None)
        self._dec.robust_parsing = True
        self._enc = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
        s = self._enc.signing
        s.secret_key, s.sign_outgoing, s.link_id = key, True, 0
        s.timestamp = start_us // 10  # MAVLink 2 signing counts 10 µs

    def sign(self, frame: bytes) -> list[bytes]:
        """``frame`` (one or more unsigned frames) signed."""
        msgs = self._dec.parse_buffer(frame) or []
        return [bytes(m.pack(self._enc)) for m in msgs if m.get_type() != "BAD_DATA"]


class HeartbeatSpoofer:
    """A second sender with the autopilot's ids: HEARTBEATs claiming ``custom_mode``, at ``rate_hz``."""

    def __init__(
        self,
        fault: SpoofHeartbeat,
        system: int,
        component: int,
        custom_mode: int,
        start_us: int,
        autopilot: int = mav2.MAV_AUTOPILOT_ARDUPILOTMEGA,
    ) -> None:
        self.fault = fault
        self.autopilot = autopilot
        self.custom_mode = custom_mode
        self._enc = mav2.MAVLink(None, srcSystem=system, srcComponent=component)
        if fault.signing:  # it signs, but cannot know the key
            s = self._enc.signing
            s.secret_key, s.sign_outgoing, s.link_id = SPOOFER_KEY, True, 0
            s.timestamp = start_us // 10
        self._next_s = fault.start_s
        self.sent = 0

    def frames(self, t_s: float) -> list[bytes]:
        """The frames it sends up to ``t_s``."""
        out = []
        while self._next_s <= t_s and self.fault.active(self._next_s):
            msg = self._enc.heartbeat_encode(
                mav2.MAV_TYPE_QUADROTOR,
                self.autopilot,
                mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav2.MAV_MODE_FLAG_SAFETY_ARMED,
                self.custom_mode,
                mav2.MAV_STATE_ACTIVE,
            )
            out.append(bytes(msg.pack(self._enc)))
            self.sent += 1
            self._next_s += 1.0 / self.fault.rate_hz
        return out
