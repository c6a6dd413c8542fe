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
- the link (``LinkLoss``, on every channel of ``PacketFaults``): nothing either way for a while;
- a second sender spoofing the autopilot's HEARTBEAT (``SpoofHeartbeat``), a mode change by the
  pilot (``ModeChange``), a wrong hover throttle believed by the companion, wind gusts (a 1 − cos
  gust added to the mean wind), the autopilot's estimator losing its GPS aiding (``AidingLoss``).

Every spec is strict (unknown fields refused); a bad one in a scenario file gives one
``ConfigError`` naming the file and the field (``sitl.scenario``), and so does one on the command
line (``parse_fault``: ``KIND:key=value,...``) or in a list file (``load_faults``).

A real-time shell (``sitl.serve``) holds a ``LiveFaults``: the same ``FaultSet`` on the shell's
clock, the autopilot's frames sorted into channels by message id (``channel_of``) so that each UDP
datagram is one packet, delays held in a ``DelayLine``, and what each fault did counted for the report.
"""

from __future__ import annotations

import enum
import heapq
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any, Generic, Literal, TypeVar, get_args

import numpy as np
import yaml
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator
from pymavlink.dialects.v20 import ardupilotmega as mav2

from companion.config import field_path, read_yaml
from companion.errors import ConfigError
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
    ATTITUDE = "attitude"  # ATTITUDE_QUATERNION, the autopilot's estimate (its IMU's timing faults)


ALL_CHANNELS = (Channel.IMU, Channel.BARO, Channel.DOWNLINK, Channel.UPLINK, Channel.ATTITUDE)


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


class AidingLoss(_Fault):
    """The autopilot's estimator loses its GPS/vision aiding: its velocity goes out flagged not aided."""

    kind: Literal["aiding_loss"] = "aiding_loss"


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
    | WindGust
    | AidingLoss,
    Field(discriminator="kind"),
]
FAULT_MODELS: dict[str, type[_Fault]] = {  # in the order of ``FaultSpec``: camera, sensors, link, rest
    str(m.model_fields["kind"].default): m for m in get_args(get_args(FaultSpec)[0])
}
FAULT_KINDS = frozenset(FAULT_MODELS)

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

    def dropout(self, camera_id: int, t_s: float) -> CameraDropout | None:
        """The first dropout that loses camera ``camera_id``'s frame of ``t_s``, if any."""
        for f in self.faults:
            if isinstance(f, CameraDropout) and f.active(t_s) and f.camera in (None, camera_id):
                return f
        return None

    def dropped(self, camera_id: int, t_s: float) -> bool:
        """Whether camera ``camera_id``'s frame of ``t_s`` is lost (so that it need not be rendered)."""
        return self.dropout(camera_id, t_s) is not None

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
        return replace(frame, image=image, t_stamp_s=frame.t_stamp_s + jump)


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

    def gust_ned_m_s(self, t_s: float) -> NDArray[np.float64]:
        """The sum of the gusts at ``t_s``."""
        total = np.zeros(3)
        for g in self.gusts:
            total += g.wind_ned_m_s(t_s)
        return total

    def velocity_aided(self, t_s: float) -> bool:
        """Whether no ``AidingLoss`` acts at ``t_s`` (the scenario's own aiding is the autopilot's)."""
        return not any(isinstance(f, AidingLoss) and f.active(t_s) for f in self.faults)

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


# --------------------------------------------------------------------------- real time

Fault = _Fault  # the base of every spec (``FaultSpec`` is their tagged union)
_FAULT_LIST: TypeAdapter[list[FaultSpec]] = TypeAdapter(list[FaultSpec])


def faults_from_list(data: Any, source: str) -> list[Fault]:
    """``data``, a list of mappings as in a scenario's ``faults:``, validated; errors name the field."""
    if not isinstance(data, list):
        raise ConfigError(source, "", f"expected a list of faults, got {type(data).__name__}")
    for i, item in enumerate(data):
        kind = item.get("kind") if isinstance(item, dict) else None
        if isinstance(kind, str) and kind not in FAULT_MODELS:
            raise ConfigError(
                source, f"[{i}].kind", f"unknown fault kind {kind!r} (kinds: {', '.join(FAULT_MODELS)})"
            )
    try:
        return list(_FAULT_LIST.validate_python(data))
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = tuple(first["loc"])
        if len(loc) > 1 and isinstance(loc[1], str) and loc[1] in FAULT_KINDS:
            loc = loc[:1] + loc[2:]  # the union's tag: [0].rate, not [0].packet_loss.rate
        raise ConfigError(source, field_path(loc), first["msg"]) from None


def _split_top_level(text: str) -> list[str]:
    """``text`` split at the commas outside brackets (``peak_ned_m_s=[3,0,0]`` stays whole)."""
    parts, depth, start = [], 0, 0
    for i, c in enumerate(text):
        depth += (c in "[(") - (c in "])")
        if c == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts if p.strip()]


def parse_fault(text: str) -> Fault:
    """``KIND:key=value,...`` (values in YAML: ``null``, ``[imu,baro]``) as a validated fault."""
    source = f"--fault {text}"
    kind, _, rest = text.partition(":")
    spec: dict[str, Any] = {"kind": kind.strip()}
    for part in _split_top_level(rest):
        key, eq, value = part.partition("=")
        if not eq or not key.strip():
            raise ConfigError(source, "", f"expected key=value, got {part!r}")
        try:
            spec[key.strip()] = yaml.safe_load(value) if value.strip() else None
        except yaml.YAMLError:
            raise ConfigError(source, key.strip(), f"cannot read the value {value!r}") from None
    try:
        (fault,) = faults_from_list([spec], source)
    except ConfigError as exc:
        raise ConfigError(source, exc.field.removeprefix("[0]").lstrip("."), exc.problem) from None
    return fault


def load_faults(path: str | Path) -> list[Fault]:
    """The faults listed in a YAML file (a list of mappings, as a scenario's ``faults:``)."""
    return faults_from_list(read_yaml(path, "fault list"), str(path))


def _plain(value: Any) -> Any:
    """A default as a user writes it (enum members as their values)."""
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    return value.value if isinstance(value, enum.Enum) else value


def fault_kinds() -> list[tuple[str, str, dict[str, Any]]]:
    """Each kind: its one-line description and its parameters with their defaults."""
    out = []
    for kind, model in FAULT_MODELS.items():
        doc = (model.__doc__ or "").strip().splitlines()[0]
        params = {name: _plain(f.default) for name, f in model.model_fields.items() if name != "kind"}
        out.append((kind, doc, params))
    return out


# MAVLink message ids of the autopilot's sample streams (the rest travel as ``Channel.DOWNLINK``)
_IMU_MSG_IDS = frozenset(
    {mav2.MAVLINK_MSG_ID_HIGHRES_IMU, mav2.MAVLINK_MSG_ID_RAW_IMU, mav2.MAVLINK_MSG_ID_SCALED_IMU}
)
_BARO_MSG_IDS = frozenset({mav2.MAVLINK_MSG_ID_SCALED_PRESSURE})
_ATTITUDE_MSG_IDS = frozenset({mav2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mav2.MAVLINK_MSG_ID_ATTITUDE})


def channel_of(frame: bytes) -> Channel:
    """The channel one of the autopilot's MAVLink frames travels on, by its message id."""
    if len(frame) >= 10 and frame[0] == 0xFD:  # MAVLink 2: 24-bit id at bytes 7..9
        msg_id = frame[7] | frame[8] << 8 | frame[9] << 16
    elif len(frame) >= 6 and frame[0] == 0xFE:
        msg_id = frame[5]
    else:
        return Channel.DOWNLINK
    if msg_id in _IMU_MSG_IDS:
        return Channel.IMU
    if msg_id in _ATTITUDE_MSG_IDS:
        return Channel.ATTITUDE
    return Channel.BARO if msg_id in _BARO_MSG_IDS else Channel.DOWNLINK


class DelayLine(Generic[_T]):
    """Items held until their delivery time, released in delivery order (ties: in push order)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, _T]] = []
        self._pushed = 0

    def push(self, item: _T, t_delivery_s: float) -> None:
        """Hold ``item`` until ``t_delivery_s``."""
        heapq.heappush(self._heap, (t_delivery_s, self._pushed, item))
        self._pushed += 1

    def due(self, t_s: float) -> list[_T]:
        """The items whose delivery time is ``t_s`` or earlier."""
        out = []
        while self._heap and self._heap[0][0] <= t_s + 1e-9:
            out.append(heapq.heappop(self._heap)[2])
        return out

    def __len__(self) -> int:
        return len(self._heap)


_DELAYED = {
    Sensor.CAMERA: "frames_delayed",
    Sensor.IMU: "imu_samples_delayed",
    Sensor.BARO: "baro_samples_delayed",
}


class LiveFaults:
    """A flight's faults for a real-time shell: ``FaultSet`` on its clock, and what each fault did.

    The counts (frames dropped, samples changed, datagrams lost, ...) are for the report. Every
    MAVLink datagram is a packet of ``PacketFaults``: the autopilot's frames of one round are
    grouped by channel (``channel_of``) and packed per channel, so that a loss on ``imu`` loses IMU
    datagrams only. What a datagram suffers is counted against the first active fault of its kind.
    """

    def __init__(self, faults: Iterable[Fault], seed: int, sources: Sequence[str] | None = None) -> None:
        self.faults = list(faults)
        self.sources = list(sources) if sources is not None else ["scenario"] * len(self.faults)
        if len(self.sources) != len(self.faults):
            raise ValueError("one source per fault")
        self.set = FaultSet(self.faults, seed)
        self.effects: list[dict[str, Any]] = [{} for _ in self.faults]
        self._index = {id(f): i for i, f in enumerate(self.faults)}
        self.on_link = any(isinstance(f, _PacketFault | LinkLoss) for f in self.faults)
        self._pending_modes = [f for f in self.faults if isinstance(f, ModeChange)]

    def note(self, fault: Fault, what: str, n: int = 1, channel: Channel | None = None) -> None:
        """Count ``n`` of ``what`` against ``fault`` (per channel when given)."""
        effect = self.effects[self._index[id(fault)]]
        if channel is None:
            effect[what] = effect.get(what, 0) + n
        else:
            by_channel = effect.setdefault(what, {})
            by_channel[channel.value] = by_channel.get(channel.value, 0) + n

    def record(self, fault: Fault, what: str, value: Any) -> None:
        """Set ``what`` of ``fault``'s effect to ``value`` (a measure rather than a count)."""
        self.effects[self._index[id(fault)]][what] = value

    def _first(self, kind: type[_Fault] | tuple[type[_Fault], ...], t_s: float, **match: Any) -> Fault | None:
        """The first fault of ``kind`` active at ``t_s`` whose attributes match ``match``."""
        for f in self.faults:
            if isinstance(f, kind) and f.active(t_s) and all(getattr(f, k) == v for k, v in match.items()):
                return f
        return None

    # ---------------------------------------------------------------- camera

    def frame_dropped(self, camera_id: int, t_s: float) -> bool:
        """Whether camera ``camera_id``'s frame due at ``t_s`` is lost (then it need not be rendered)."""
        dropout = self.set.frames.dropout(camera_id, t_s)
        if dropout is not None:
            self.note(dropout, "frames_dropped")
        return dropout is not None

    def frame(self, frame: Frame, t_s: float) -> Frame | None:
        """``frame``, rendered for ``t_s``, as the camera faults leave it (None: lost)."""
        out = self.set.frames.apply(frame, t_s)
        if out is None:
            return None
        for f in self.set.frames.faults:
            if f.hits(frame, t_s):
                self.note(f, "frames_frozen" if isinstance(f, FrozenFrames) else "frames_altered")
        for j in self.set.frames.jumps:
            if j.active(t_s):
                self.note(j, "frames_restamped")
        return out

    def delay_s(self, sensor: Sensor, t_s: float) -> float:
        """The extra delay of ``sensor``'s data produced at ``t_s`` (counted against the spikes)."""
        extra = self.set.delay_s(sensor, t_s)
        if extra > 0.0:
            for f in self.faults:
                if isinstance(f, LatencySpike) and sensor in f.sensors and f.active(t_s):
                    self.note(f, _DELAYED[sensor])
        return extra

    # ---------------------------------------------------------------- IMU and barometer

    def imu(self, sample: ImuSample, t_s: float) -> ImuSample | None:
        """``sample``, produced at ``t_s``, as the IMU faults leave it (None: lost)."""
        out = self.set.samples.imu(sample, t_s)
        if out is None:
            dropout = self._first(ImuDropout, t_s)
            if dropout is not None:
                self.note(dropout, "imu_samples_dropped")
            return None
        if out is not sample:
            spikes = self._first(ImuSpikes, t_s)
            if spikes is not None and not np.array_equal(out.gyro_frd_rad_s, sample.gyro_frd_rad_s):
                self.note(spikes, "imu_samples_spiked")
            jump = self._first(TimestampJump, t_s, sensor=Sensor.IMU)
            if jump is not None:
                self.note(jump, "imu_samples_restamped")
        return out

    def baro(self, sample: BaroSample, t_s: float) -> BaroSample:
        """``sample``, produced at ``t_s``, as the barometer faults leave it."""
        out = self.set.samples.baro(sample, t_s)
        if out is not sample:
            for f in self.faults:
                if isinstance(f, BaroStep) and f.active(t_s):
                    self.note(f, "baro_samples_stepped")
                elif isinstance(f, TimestampJump) and f.sensor is Sensor.BARO and f.active(t_s):
                    self.note(f, "baro_samples_restamped")
        return out

    # ---------------------------------------------------------------- MAVLink datagrams

    def packet(self, channel: Channel, datagram: bytes, t_s: float) -> list[bytes]:
        """The datagrams delivered at ``t_s`` on ``channel`` when ``datagram`` is sent then."""
        pf = self.set.packets[channel]
        lost0, duplicated0, reordered0 = pf.lost, pf.duplicated, pf.reordered
        out: list[bytes] = pf.push(datagram, t_s)
        lost, duplicated, reordered = pf.lost - lost0, pf.duplicated - duplicated0, pf.reordered - reordered0
        for n, what, kind in (
            (lost, "datagrams_lost", PacketLoss),
            (duplicated, "datagrams_duplicated", PacketDuplication),
            (reordered, "datagrams_reordered", PacketReorder),
        ):
            if not n:
                continue
            cause = self._first(LinkLoss, t_s) if kind is PacketLoss else None
            if cause is None:
                cause = next((f for f in pf.faults if isinstance(f, kind) and f.active(t_s)), None)
            if cause is not None:
                self.note(cause, what, n, channel)
        return out

    def downlink(
        self, frames: Sequence[bytes], t_s: float, pack: Callable[[Sequence[bytes]], list[bytes]]
    ) -> list[bytes]:
        """The datagrams to send for the autopilot's ``frames`` of ``t_s``: packed per channel, faulted."""
        if not self.on_link:
            return pack(frames)
        by_channel: dict[Channel, list[bytes]] = {}
        for frame in frames:
            by_channel.setdefault(channel_of(frame), []).append(frame)
        out: list[bytes] = []
        for channel, group in by_channel.items():
            for datagram in pack(group):
                out += self.packet(channel, datagram, t_s)
        return out

    def uplink(self, datagram: bytes, t_s: float) -> list[bytes]:
        """The datagrams reaching the autopilot at ``t_s`` when ``datagram`` arrives then."""
        return self.packet(Channel.UPLINK, datagram, t_s) if self.on_link else [datagram]

    # ---------------------------------------------------------------- the pilot, the air

    def due_mode_changes(self, t_s: float) -> list[ModeChange]:
        """The pilot's mode changes due by ``t_s`` (each returned once)."""
        due = [f for f in self._pending_modes if t_s + 1e-9 >= f.start_s]
        self._pending_modes = [f for f in self._pending_modes if t_s + 1e-9 < f.start_s]
        return due

    def gust_ned_m_s(self, t_s: float) -> NDArray[np.float64]:
        """The gusts' sum at ``t_s``; each gust's strongest so far is kept for the report."""
        total = np.zeros(3)
        for g in self.set.gusts:
            w = g.wind_ned_m_s(t_s)
            speed = float(np.linalg.norm(w))
            effect = self.effects[self._index[id(g)]]
            if speed > effect.get("max_gust_m_s", 0.0):
                effect["max_gust_m_s"] = round(speed, 3)
            total += w
        return total

    # ---------------------------------------------------------------- the report

    def report(self, t0_wall_s: float | None = None) -> list[dict[str, Any]]:
        """Each fault as declared, where it came from, its window and what it did."""
        out = []
        for f, source, effect in zip(self.faults, self.sources, self.effects, strict=True):
            entry: dict[str, Any] = f.model_dump(mode="json")
            end = None if math.isinf(f.end_s) else f.end_s
            entry["source"] = source
            entry["window_s"] = [f.start_s, end]
            if t0_wall_s is not None:
                entry["window_wall_s"] = [t0_wall_s + f.start_s, None if end is None else t0_wall_s + end]
            entry["effect"] = dict(effect)
            out.append(entry)
        return out

    def packet_totals(self) -> dict[str, dict[str, int]]:
        """Per channel: datagrams lost, duplicated, reordered (as the lockstep report's ``packets``)."""
        return {
            ch.value: {"lost": pf.lost, "duplicated": pf.duplicated, "reordered": pf.reordered}
            for ch, pf in self.set.packets.items()
        }
