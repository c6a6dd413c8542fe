"""``companion check-config`` finds what ``companion run`` would trip over in the URLs and devices."""

from __future__ import annotations

import os
import socket
import tty
from collections.abc import Iterator
from pathlib import Path

import pytest
import yaml

from companion.cli import main
from companion.config import config_from_dict
from companion.endpoints import CameraKind, check_endpoints, open_devices, parse_camera_url, parse_mavsdk_url
from companion.errors import ConfigError
from companion.io.mavlink_link import TransportKind, parse_link_url

ROOT = Path(__file__).resolve().parents[2]
VEHICLE_CONFIGS = sorted((ROOT / "configs").glob("vehicle-*.yaml"))


def vehicle_config(flavour: str) -> dict:
    return yaml.safe_load((ROOT / "configs" / f"vehicle-{flavour}-example.yaml").read_text())


def sitl_config(flavour: str) -> dict:
    return yaml.safe_load((ROOT / "configs" / f"sitl-{flavour}.yaml").read_text())


def check(data: dict, tmp_path: Path, *options: str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    """``companion check-config`` on ``data``: the exit code and what it printed (out and err)."""
    path = tmp_path / "companion.yaml"
    path.write_text(yaml.safe_dump(data))
    code = main(["check-config", str(path), *options])
    out = capsys.readouterr()
    return code, out.out + out.err


@pytest.fixture
def pty_device() -> Iterator[str]:
    """A serial port that exists: a pseudo-terminal's slave."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("path", VEHICLE_CONFIGS, ids=[p.stem for p in VEHICLE_CONFIGS])
def test_that_the_shipped_vehicle_configs_pass(path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config", str(path)]) == 0
    assert ": ok" in capsys.readouterr().out


def test_that_a_scheme_less_serial_url_is_refused_with_the_url_to_write(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = vehicle_config("ardupilot")
    cfg["autopilot"]["url"] = "/dev/ttyAMA0:921600"
    code, said = check(cfg, tmp_path, capsys=capsys)
    assert code == 2
    assert "autopilot.url: no scheme: a serial port is serial:///dev/ttyAMA0:921600" in said, said


def test_that_an_unknown_camera_scheme_is_refused_naming_the_camera(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = vehicle_config("ardupilot")
    cfg["cameras"][1]["source"] = "rtsp://cam/0"
    code, said = check(cfg, tmp_path, capsys=capsys)
    assert code == 2
    assert "cameras[1].source: unknown kind of source 'rtsp'" in said and "v4l2:///dev/videoN" in said, said


def test_that_a_px4_config_sharing_one_uart_is_refused_with_the_fix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The PX4 example as it shipped: no mavsdk_url, so MAVSDK would open the link's UART too."""
    cfg = vehicle_config("px4")
    cfg["autopilot"]["url"] = "serial:///dev/ttyAMA0:921600"
    del cfg["autopilot"]["mavsdk_url"]
    code, said = check(cfg, tmp_path, capsys=capsys)
    assert code == 2
    assert "autopilot.url: /dev/ttyAMA0: PX4's MAVSDK and the companion's link cannot share" in said, said
    assert "mavlink-router" in said and "mavsdk_url: udpin://127.0.0.1:14541" in said


def test_that_mavsdk_on_the_same_uart_by_another_name_is_refused(tmp_path: Path, pty_device: str) -> None:
    link = tmp_path / "ttyPX4"  # a udev symlink to the same port
    link.symlink_to(pty_device)
    cfg = vehicle_config("px4")
    cfg["autopilot"]["url"] = f"serial://{pty_device}:921600"
    cfg["autopilot"]["mavsdk_url"] = f"serial_flowcontrol://{link}:921600"
    with pytest.raises(ConfigError, match=r"autopilot\.mavsdk_url: .*cannot share one serial port"):
        check_endpoints(config_from_dict(cfg))


def test_that_two_listeners_on_one_udp_port_are_refused() -> None:
    cfg = vehicle_config("px4")
    cfg["autopilot"]["mavsdk_url"] = cfg["autopilot"]["url"]
    with pytest.raises(ConfigError, match=r"both listen on UDP 127\.0\.0\.1:14540"):
        check_endpoints(config_from_dict(cfg))


def test_that_two_cameras_on_one_v4l2_device_are_refused() -> None:
    cfg = vehicle_config("ardupilot")
    cfg["cameras"][1]["source"] = "v4l2:///dev/video0"
    with pytest.raises(ConfigError, match="a V4L2 device is one camera, but cameras 'down', 'forward'"):
        check_endpoints(config_from_dict(cfg))


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("serial:///dev/ttyAMA0:92160", "baud 92160 is not a UART rate"),
        ("serial:///dev/ttyAMA0", "expected serial:///dev/DEVICE:BAUD"),
        ("serial://ttyAMA0:921600", "expected serial:///dev/DEVICE:BAUD"),
        ("udp://127.0.0.1:14550", "expected udpin://"),
        ("ttyAMA0", "expected udpin://"),
    ],
)
def test_that_a_bad_link_url_says_what_is_wrong(url: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem):
        parse_link_url(url)


def test_that_flow_control_is_spelled_as_mavsdk_spells_it() -> None:
    u = parse_link_url("serial_flowcontrol:///dev/ttyTHS1:1500000")
    assert (u.kind, u.device, u.baud, u.flow_control) == (TransportKind.SERIAL, "/dev/ttyTHS1", 1500000, True)
    assert str(u) == "serial_flowcontrol:///dev/ttyTHS1:1500000"
    assert not parse_link_url("serial:///dev/ttyACM0:115200").flow_control


@pytest.mark.parametrize(
    ("url", "kind"),
    [
        ("udpin://0.0.0.0:14541", TransportKind.UDP_IN),
        ("udp://:14540", TransportKind.UDP_IN),  # PX4's guides' spelling: every interface
        ("udpout://:14540", None),  # nowhere to send to
        ("tcpout://127.0.0.1:0", None),
        ("udpin://127.0.0.1:99999", None),
        ("udpout://127.0.0.1:14580", TransportKind.UDP_OUT),
        ("tcpout://127.0.0.1:5760", TransportKind.TCP),
        ("serial:///dev/ttyACM0:57600", TransportKind.SERIAL),
        ("rtsp://x:1", None),
    ],
)
def test_that_mavsdk_urls_are_parsed_as_mavsdk_reads_them(url: str, kind: TransportKind | None) -> None:
    if kind is None:
        with pytest.raises(ConfigError, match="mavsdk url"):
            parse_mavsdk_url(url)
    else:
        assert parse_mavsdk_url(url).kind is kind


@pytest.mark.parametrize(
    ("url", "kind"),
    [
        ("v4l2:///dev/video0", CameraKind.V4L2),
        ("sitl://127.0.0.1:5600", CameraKind.SITL),
        ("mcap://out/flight.mcap", CameraKind.MCAP),
        ("gst://videotestsrc is-live=true ! videoconvert", CameraKind.GST),
    ],
)
def test_that_each_camera_kind_parses(url: str, kind: CameraKind) -> None:
    assert parse_camera_url(url).kind is kind


@pytest.mark.parametrize(
    ("url", "problem"),
    [
        ("/dev/video0", "no scheme: a V4L2 device is v4l2:///dev/video0"),
        ("v4l2://video0", "an absolute device path"),
        ("sitl://127.0.0.1", "expected sitl://HOST:PORT"),
        ("mcap://", "expected mcap://PATH.mcap"),
        ("gst:// ", "expected gst://PIPELINE"),
        ("rtsp://cam/0", "unknown kind of source 'rtsp'"),
    ],
)
def test_that_a_bad_camera_url_says_what_is_wrong(url: str, problem: str) -> None:
    with pytest.raises(ConfigError, match=problem):
        parse_camera_url(url)


# ------------------------------------------------------------------ on the vehicle


def test_that_on_the_vehicle_a_missing_uart_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = sitl_config("ardupilot")
    cfg["autopilot"]["url"] = "serial:///dev/ttyNOSUCH9:921600"
    assert check(cfg, tmp_path, capsys=capsys)[0] == 0  # only parsed: the device may be elsewhere
    code, said = check(cfg, tmp_path, "--on-vehicle", capsys=capsys)
    assert code == 2
    assert "autopilot.url: serial:///dev/ttyNOSUCH9:921600: cannot open it" in said, said


def test_that_on_the_vehicle_a_missing_camera_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = sitl_config("ardupilot")
    cfg["autopilot"]["url"] = "udpin://127.0.0.1:0"
    cfg["cameras"][0]["source"] = "v4l2:///dev/videoNOSUCH"
    code, said = check(cfg, tmp_path, "--on-vehicle", capsys=capsys)
    assert code == 2
    assert "cameras[0].source: v4l2:///dev/videoNOSUCH: no such device" in said, said


def test_that_on_the_vehicle_a_uart_that_opens_is_opened_and_closed(
    tmp_path: Path, pty_device: str, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = sitl_config("ardupilot")
    cfg["autopilot"]["url"] = f"serial://{pty_device}:921600"
    code, said = check(cfg, tmp_path, "--on-vehicle", capsys=capsys)
    assert code == 0, said
    assert f"on the vehicle: link serial://{pty_device}:921600: opened and closed" in said
    # closed again: the port opens at once for the next (pyserial would raise if it were held exclusively)
    open_devices(config_from_dict(cfg), check_endpoints(config_from_dict(cfg)))


def test_that_on_the_vehicle_a_udp_port_taken_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        cfg = sitl_config("ardupilot")
        cfg["autopilot"]["url"] = f"udpin://127.0.0.1:{port}"
        code, said = check(cfg, tmp_path, "--on-vehicle", capsys=capsys)
    assert code == 2
    assert f"autopilot.url: udpin://127.0.0.1:{port}: cannot listen there" in said, said


def test_that_on_the_vehicle_a_gst_pipeline_that_cannot_be_built_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Without GStreamer the message says what to install; with it, the unknown element fails the build."""
    cfg = sitl_config("ardupilot")
    cfg["autopilot"]["url"] = "udpin://127.0.0.1:0"
    cfg["cameras"] = [dict(cfg["cameras"][0], source="gst://nosuchelement0 ! videoconvert")]
    assert check(cfg, tmp_path, capsys=capsys)[0] == 0  # parsed: a pipeline
    code, said = check(cfg, tmp_path, "--on-vehicle", capsys=capsys)
    assert code == 2
    assert "cameras[0].source: gst://nosuchelement0 ! videoconvert: " in said, said
    assert "cannot build the pipeline" in said or "is not installed" in said, said


def test_that_two_cameras_on_one_gst_pipeline_are_refused() -> None:
    cfg = sitl_config("ardupilot")
    for cam in cfg["cameras"]:
        cam["source"] = "gst://videotestsrc ! videoconvert"
    with pytest.raises(ConfigError, match="a GStreamer pipeline is one camera"):
        check_endpoints(config_from_dict(cfg))
