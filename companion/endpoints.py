"""Where a configuration sends the companion: its link, MAVSDK's connection and the cameras' sources.

``check_endpoints`` parses every URL as ``companion run`` will (the link with
``parse_link_url``, MAVSDK's with its own schemes, each camera source as ``open_camera_source``
dispatches it) and checks them against each other: two transports on one serial port (PX4's
MAVSDK and the pymavlink link both on the UART, which they cannot share), two listeners on one UDP
port, two cameras on one V4L2 device. ``open_devices`` then opens what the vehicle must have (the
serial ports, the V4L2 cameras, the UDP ports to listen on) once and closes it again, so that a
missing device or a permission is found before the service starts rather than in flight.
"""

from __future__ import annotations

import enum
import os
import socket
from collections.abc import Sequence
from dataclasses import dataclass
from urllib.parse import urlsplit

from companion.config import CompanionConfig
from companion.errors import ConfigError
from companion.io.autopilot import AutopilotFlavour
from companion.io.mavlink_link import LinkUrl, TransportKind, open_serial_port, parse_link_url

# MAVSDK's connection schemes (mavsdk::CliArg): udp and tcp are its older spellings of udpin and tcpout
_MAVSDK_NETWORK = {
    "udp": TransportKind.UDP_IN,
    "udpin": TransportKind.UDP_IN,
    "udpout": TransportKind.UDP_OUT,
    "tcp": TransportKind.TCP,
    "tcpin": TransportKind.TCP,
    "tcpout": TransportKind.TCP,
}
_MAVSDK_FORMS = "udpin://HOST:PORT, udpout://HOST:PORT, tcpout://HOST:PORT, serial:///dev/X:BAUD"

SPLIT_THE_UART = (
    "PX4's MAVSDK and the companion's link cannot share one serial port: run mavlink-router (or "
    "MAVProxy) on the UART and give each its own UDP endpoint, e.g. url: udpin://127.0.0.1:14540 and "
    "mavsdk_url: udpin://127.0.0.1:14541 (README, 'One UART, two endpoints')"
)


class CameraKind(enum.Enum):
    """The kinds of camera source ``open_camera_source`` opens."""

    SITL = "sitl"  # the SITL's loopback frame stream: several cameras
    V4L2 = "v4l2"  # a V4L2 device through OpenCV: one camera
    GST = "gst"  # a GStreamer pipeline ending in the companion's appsink: one camera
    MCAP = "mcap"  # a flight log's frames (replay)


CAMERA_FORMS = "v4l2:///dev/videoN, gst://PIPELINE, sitl://HOST:PORT or mcap://PATH.mcap"


@dataclass(frozen=True)
class CameraUrl:
    """A parsed camera source: ``target`` is the device or log path, or ``host``/``port``."""

    kind: CameraKind
    target: str = ""
    host: str = ""
    port: int = 0


def parse_camera_url(url: str) -> CameraUrl:
    """A camera source URL as ``open_camera_source`` reads it; ConfigError otherwise."""
    scheme, sep, rest = url.partition("://")
    if not sep and url.startswith("/"):
        raise ConfigError("camera source", url, f"no scheme: a V4L2 device is v4l2://{url}")
    try:
        kind = CameraKind(scheme) if sep else None
    except ValueError:
        kind = None
    if kind is None:
        raise ConfigError("camera source", url, f"unknown kind of source {scheme!r}; expected {CAMERA_FORMS}")
    if kind is CameraKind.SITL:
        try:
            parts = urlsplit(url)
            host, port = parts.hostname, parts.port
        except ValueError as exc:
            raise ConfigError(
                "camera source", url, f"bad address ({exc}); expected sitl://HOST:PORT"
            ) from None
        if not host or port is None or parts.path not in ("", "/") or parts.query:
            raise ConfigError("camera source", url, "expected sitl://HOST:PORT")
        return CameraUrl(kind, host=host, port=port)
    if kind is CameraKind.V4L2:
        if not rest.startswith("/") or "?" in rest or "#" in rest:
            raise ConfigError("camera source", url, "expected v4l2:///dev/videoN (an absolute device path)")
        return CameraUrl(kind, target=rest)
    if kind is CameraKind.GST:
        if not rest.strip():
            raise ConfigError("camera source", url, "expected gst://PIPELINE (a gst-launch-1.0 description)")
        return CameraUrl(kind, target=rest)
    if not rest:
        raise ConfigError("camera source", url, "expected mcap://PATH.mcap")
    return CameraUrl(kind, target=rest)


def parse_mavsdk_url(url: str) -> LinkUrl:
    """MAVSDK's connection URL (``add_any_connection``) as a ``LinkUrl``; ConfigError otherwise."""
    scheme, sep, rest = url.partition("://")
    if scheme in ("serial", "serial_flowcontrol") and sep:
        try:
            return parse_link_url(url)
        except ConfigError as exc:
            raise ConfigError("mavsdk url", url, exc.problem) from None
    kind = _MAVSDK_NETWORK.get(scheme) if sep else None
    if kind is None:
        hint = (
            f"no scheme: a serial port is serial://{url}"
            if url.startswith("/")
            else f"expected {_MAVSDK_FORMS}"
        )
        raise ConfigError("mavsdk url", url, hint)
    try:
        parts = urlsplit(f"//{rest}")
        host, port = parts.hostname, parts.port
    except ValueError as exc:
        raise ConfigError("mavsdk url", url, f"bad host:port ({exc})") from None
    if not host and kind is TransportKind.UDP_IN:
        host = "0.0.0.0"  # MAVSDK's udp://:14540 (PX4's guides write it so): every interface
    if not host or port is None or parts.path or (port == 0 and kind is not TransportKind.UDP_IN):
        raise ConfigError("mavsdk url", url, f"expected {scheme}://HOST:PORT")
    return LinkUrl(kind, host=host, port=port)


@dataclass(frozen=True)
class Endpoints:
    """What ``companion run`` will open, parsed."""

    link: LinkUrl
    mavsdk: LinkUrl | None  # PX4 only: MAVSDK's own connection (the link's URL when not set)
    cameras: tuple[tuple[str, CameraUrl], ...]  # (source URL, parsed), one per distinct source

    def describe(self) -> list[str]:
        """One line per endpoint, for check-config."""
        lines = [f"link {self.link}"]
        if self.mavsdk is not None:
            lines.append(f"MAVSDK {self.mavsdk}")
        lines += [f"camera source {url}" for url, _ in self.cameras]
        return lines


def _serial_device(u: LinkUrl | None) -> str | None:
    return os.path.realpath(u.device) if u is not None and u.kind is TransportKind.SERIAL else None


def _udp_listen(u: LinkUrl | None) -> tuple[str, int] | None:
    return (u.host, u.port) if u is not None and u.kind is TransportKind.UDP_IN and u.port else None


def check_endpoints(cfg: CompanionConfig, source: str = "<config>") -> Endpoints:
    """Every URL of ``cfg`` parsed as ``run`` parses it, and checked against the others."""
    ap = cfg.autopilot
    try:
        link = parse_link_url(ap.url)
    except ConfigError as exc:
        raise ConfigError(source, "autopilot.url", exc.problem) from None
    mavsdk: LinkUrl | None = None
    if ap.flavour is AutopilotFlavour.PX4:
        if ap.mavsdk_url is None:
            mavsdk = link  # the daemon hands MAVSDK the link's URL
        else:
            try:
                mavsdk = parse_mavsdk_url(ap.mavsdk_url)
            except ConfigError as exc:
                raise ConfigError(source, "autopilot.mavsdk_url", exc.problem) from None
        device = _serial_device(link)
        if device is not None and device == _serial_device(mavsdk):
            field = "autopilot.url" if ap.mavsdk_url is None else "autopilot.mavsdk_url"
            raise ConfigError(source, field, f"{link.device}: {SPLIT_THE_UART}")
        listen = _udp_listen(link)
        if ap.mavsdk_url is not None and listen is not None and listen == _udp_listen(mavsdk):
            raise ConfigError(
                source,
                "autopilot.mavsdk_url",
                f"MAVSDK and the link would both listen on UDP {listen[0]}:{listen[1]}: "
                "give each its own port",
            )
    by_source: dict[str, list[str]] = {}
    for camera in cfg.cameras:
        by_source.setdefault(camera.source, []).append(camera.name)
    cameras: list[tuple[str, CameraUrl]] = []
    devices: dict[str, str] = {}
    for url, names in by_source.items():
        field = f"cameras[{[c.name for c in cfg.cameras].index(names[0])}].source"
        try:
            parsed = parse_camera_url(url)
        except ConfigError as exc:
            raise ConfigError(source, field, exc.problem) from None
        if parsed.kind is CameraKind.GST and len(names) > 1:
            shown = ", ".join(repr(n) for n in names)
            raise ConfigError(
                source, field, f"a GStreamer pipeline is one camera, but cameras {shown} all name it"
            )
        if parsed.kind is CameraKind.V4L2:
            shared = [f"{n!r}" for n in names]
            real = os.path.realpath(parsed.target)
            if len(names) > 1 or real in devices:
                others = shared + ([repr(devices[real])] if real in devices else [])
                raise ConfigError(
                    source, field, f"a V4L2 device is one camera, but cameras {', '.join(others)} all name it"
                )
            devices[real] = names[0]
        cameras.append((url, parsed))
    return Endpoints(link, mavsdk, tuple(cameras))


class DeviceCheck(enum.Enum):
    """What ``open_devices`` did with one endpoint."""

    OPENED = "opened and closed"
    BOUND = "bound and released"
    BUILT = "pipeline built"


@dataclass(frozen=True)
class DeviceResult:
    """One endpoint opened once on the vehicle."""

    what: str
    check: DeviceCheck

    def describe(self) -> str:
        return f"{self.what}: {self.check.value}"


def _open_serial(u: LinkUrl, what: str, source: str, field: str) -> DeviceResult:
    try:
        conn = open_serial_port(u, 1, 191)
    except ImportError as exc:
        raise ConfigError(source, field, f"{u}: cannot open it: {exc} (install pyserial)") from None
    except (OSError, ValueError) as exc:
        hint = (
            " (is this user in the dialout group?)"
            if isinstance(exc, OSError) and "ermission" in str(exc)
            else ""
        )
        raise ConfigError(source, field, f"{u}: cannot open it: {exc}{hint}") from None
    conn.close()
    return DeviceResult(f"{what} {u}", DeviceCheck.OPENED)


def _bind_udp(u: LinkUrl, what: str, source: str, field: str) -> DeviceResult:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind((u.host, u.port))
        except OSError as exc:
            raise ConfigError(source, field, f"{u}: cannot listen there: {exc}") from None
    return DeviceResult(f"{what} {u}", DeviceCheck.BOUND)


def _open_v4l2(device: str, source: str, field: str) -> DeviceResult:
    import cv2

    if not os.path.exists(device):
        raise ConfigError(source, field, f"v4l2://{device}: no such device (is the camera connected?)")
    try:
        fd = os.open(device, os.O_RDWR | os.O_NONBLOCK)
    except OSError as exc:
        hint = " (is this user in the video group?)" if exc.errno == 13 else ""
        raise ConfigError(source, field, f"v4l2://{device}: cannot open it: {exc.strerror}{hint}") from None
    os.close(fd)
    cap = cv2.VideoCapture(device, cv2.CAP_V4L2)
    try:
        if not cap.isOpened():
            raise ConfigError(
                source, field, f"v4l2://{device}: OpenCV cannot capture from it (is it a camera?)"
            )
    finally:
        cap.release()
    return DeviceResult(f"camera v4l2://{device}", DeviceCheck.OPENED)


def _build_gst(description: str, source: str, field: str) -> DeviceResult:
    """The pipeline built as the camera source builds it (its elements found, its syntax right), not
    started: the camera it reads is opened by ``run``."""
    from companion.io.gstreamer import SINK_TAIL, _gst_modules, gstreamer_unavailable

    why = gstreamer_unavailable()
    if why is not None:
        raise ConfigError(source, field, f"gst://{description}: {why}")
    Gst = _gst_modules()[0]
    try:
        pipeline = Gst.parse_launch(f"{description} ! {SINK_TAIL}")
    except Exception as exc:  # GLib.Error: an unknown element, a bad property, bad syntax
        raise ConfigError(source, field, f"gst://{description}: cannot build the pipeline: {exc}") from None
    pipeline.set_state(Gst.State.NULL)
    return DeviceResult(f"camera gst://{description}", DeviceCheck.BUILT)


def open_devices(
    cfg: CompanionConfig, endpoints: Endpoints, source: str = "<config>"
) -> Sequence[DeviceResult]:
    """Open each serial port and V4L2 camera, and bind each UDP port to listen on, once; ConfigError
    naming the first that fails. Network peers are not contacted: they may start after the service."""
    results: list[DeviceResult] = []
    link, mavsdk = endpoints.link, endpoints.mavsdk
    for u, what, field in (
        (link, "link", "autopilot.url"),
        (mavsdk if mavsdk is not link else None, "MAVSDK", "autopilot.mavsdk_url"),
    ):
        if u is None:
            continue
        if u.kind is TransportKind.SERIAL:
            results.append(_open_serial(u, what, source, field))
        elif u.kind is TransportKind.UDP_IN and u.port:
            results.append(_bind_udp(u, what, source, field))
    names = [c.source for c in cfg.cameras]
    for url, parsed in endpoints.cameras:
        field = f"cameras[{names.index(url)}].source"
        if parsed.kind is CameraKind.V4L2:
            results.append(_open_v4l2(parsed.target, source, field))
        elif parsed.kind is CameraKind.GST:
            results.append(_build_gst(parsed.target, source, field))
        elif parsed.kind is CameraKind.MCAP and not os.path.isfile(parsed.target):
            raise ConfigError(source, field, f"{url}: no such log file")
    return results
