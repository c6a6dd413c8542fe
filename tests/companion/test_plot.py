"""``companion plot``: the paper's figures from a flight log shaped like the daemon's."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.cli import main
from companion.control.setpoint import AttitudeSetpoint
from companion.geometry import euler_to_quat
from companion.measurements import BaroSample, Frame, ImuSample
from companion.plot import (
    DPI,
    PANEL_TITLES,
    derive,
    engaged_intervals,
    flight_figure,
    guard_intervals,
    load_flight,
    plot_log,
    reference_from_config,
)
from companion.record import LogError, Recorder, Severity, read_log

ROOT = Path(__file__).resolve().parents[2]
T0_NS = 500_000_000_000  # the daemon's log time is its monotonic clock: any origin
V_STAR, D_STAR = 0.3, 1.5
RHO_DOWN, RHO_FORWARD = 1.5, 3.0  # distances along the two apertures' directions
HEADING_DEG = 90.0  # flying east: the forward aperture and the forward speed follow the heading
SECONDS = 6.0
ENGAGE_S, GUARD_S, CLEARED_S, RELEASE_S = 1.0, 3.0, 3.5, 5.5


def _config_text() -> str:
    cfg = yaml.safe_load((ROOT / "configs" / "sitl-ardupilot.yaml").read_text())
    cfg["law"]["kind"] = "multi_aperture"
    cfg["apertures"] = [
        {"camera": "down", "direction": "down", "theta0_deg": 20},
        {"camera": "forward", "direction": "forward", "theta0_deg": 20},
    ]
    return yaml.safe_dump(cfg)


HOVER_AT_0, HOVER_RATE = 0.36, 0.001


def _telemetry(t_s: float, v_ned: np.ndarray, stale_forward: bool) -> dict[str, object]:
    """What ``Daemon.pipeline_step`` records for one step (ŵi = v/ρi along each aperture)."""
    t_flow = T0_NS / 1e9 + t_s - 0.08
    down = {"status": "ok", "t_s": t_flow, "w_ned_1_s": list(v_ned / RHO_DOWN), "points": 60, "inliers": 54}
    forward = {
        "status": "no_texture" if stale_forward else "ok",
        "t_s": t_flow - (1.0 if stale_forward else 0.0),
        "w_ned_1_s": list(v_ned / RHO_FORWARD),
        "points": 60,
        "inliers": 31,
    }
    return {
        "guard": "degraded" if stale_forward else "ok",
        "reason": "apertures without a fresh flow: 1" if stale_forward else "",
        "pseudo_distance_m": 1.0,
        "v_ned_m_s": list(v_ned),
        "down_m": -D_STAR,
        "apertures": [down, forward],
        "hover_throttle": HOVER_AT_0 + HOVER_RATE * t_s,  # learnt in flight, rising as a battery sags
    }


def write_daemon_log(path: Path, seconds: float = SECONDS) -> None:
    """A flight log with the daemon's channels: config, IMU, baro, frames, telemetry, setpoints, events."""
    image = np.random.default_rng(3).integers(0, 256, (24, 32), dtype=np.uint8)
    yaw = math.radians(HEADING_DEG)
    v_ned = np.array([0.0, V_STAR, 0.0])
    with Recorder(path) as rec:
        rec.write_config(_config_text(), T0_NS)
        rec.write_event("connected", "ardupilot on udpout://127.0.0.1:14550", T0_NS)
        for k in range(round(200 * seconds)):
            t_s = k / 200
            t_ns = T0_NS + k * 5_000_000
            rec.write_imu(ImuSample(t_s, np.zeros(3), np.array([0.0, 0.0, -9.81])), t_ns)
            if k % 20 == 0:
                rec.write_baro(BaroSample(t_s, 101_300.0, 20.0), t_ns)
            if k % 8 == 0:
                rec.write_frame(Frame(0, t_s, image, k // 8), t_ns)
                stale = GUARD_S <= t_s < CLEARED_S
                rec.write_telemetry(_telemetry(t_s, v_ned, stale), t_ns)
            if k % 4 == 0 and ENGAGE_S <= t_s < RELEASE_S:
                q = euler_to_quat(-0.02, 0.0, yaw)
                rec.write_setpoint(AttitudeSetpoint(q, 0.37, k % 40 == 0, False), t_ns)
            if k == round(ENGAGE_S * 200):
                rec.write_event("engaged", f"at start; heading {HEADING_DEG:.1f}°", t_ns)
            if k == round(GUARD_S * 200):
                rec.write_event("guard", "hold on no_flow: no fresh setpoint", t_ns, Severity.WARNING)
            if k == round(CLEARED_S * 200):
                rec.write_event("guard_cleared", "after 0.50 s", t_ns)
            if k == round(RELEASE_S * 200):
                rec.write_event("disengaged", "stopped: stopped by a signal", t_ns, Severity.WARNING)


@pytest.fixture(scope="module")
def flight_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("plot") / "flight.mcap"
    write_daemon_log(path)
    return path


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


@pytest.mark.slow
def test_that_the_plot_command_writes_a_png_of_the_figure_size_beside_the_log(
    flight_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    log = tmp_path / "copy.mcap"
    log.write_bytes(flight_log.read_bytes())
    assert main(["plot", str(log)]) == 0
    out = capsys.readouterr().out
    png = tmp_path / "copy.png"
    assert f"wrote {png} (1200×2200 px)" in out and "note: the EKF attitude is not recorded" in out
    assert _png_size(png) == (12 * DPI, round((1.0 + 2.1 * len(PANEL_TITLES)) * DPI)) == (1200, 2200)


def test_that_the_figure_has_the_papers_panels_on_one_time_axis(flight_log: Path) -> None:
    fig = flight_figure(load_flight(flight_log))
    axes = fig.axes
    assert len(axes) == len(PANEL_TITLES)
    for ax, title in zip(axes, PANEL_TITLES, strict=True):
        assert ax.get_title(loc="left").startswith(title)
        assert ax.get_shared_x_axes().joined(ax, axes[0])
    assert "not recorded" in axes[6].get_title(loc="left")  # the attitude panel says what it shows

    def reference(ax_index: int, name: str) -> float:
        labels = [line.get_label() for line in axes[ax_index].get_lines()]
        label = next(lab for lab in labels if lab.startswith(name + " = "))
        return float(label.split(" = ")[1])

    assert reference(0, "v*") == pytest.approx(V_STAR)
    assert reference(1, "ω*") == pytest.approx(V_STAR / D_STAR)
    assert reference(2, "d*") == pytest.approx(D_STAR)
    assert axes[-1].get_xlabel().startswith("time")
    assert axes[0].get_xlim() == pytest.approx((0.0, SECONDS - 0.04), abs=0.05)


def test_that_beta_and_the_forward_flow_follow_eq_30_from_the_current_recorded_flows(
    flight_log: Path,
) -> None:
    flight = load_flight(flight_log)
    d = derive(flight)
    t = flight.t_s
    both = (t > ENGAGE_S) & (t < GUARD_S)
    # two apertures, down at ρ1 and forward (east, the heading) at ρ2, v = v* east
    e_down, e_fwd = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    beta = (e_down / RHO_DOWN + e_fwd / RHO_FORWARD) / np.linalg.norm(e_down / RHO_DOWN + e_fwd / RHO_FORWARD)
    pseudo_d = 1.0 / np.linalg.norm(e_down / RHO_DOWN + e_fwd / RHO_FORWARD)
    v = np.array([0.0, V_STAR, 0.0])
    w_par = np.linalg.norm(v - np.dot(v, beta) * beta) / pseudo_d
    assert np.allclose(d.beta_ned[both], beta, atol=1e-9)
    assert np.allclose(d.w_par_1_s[both], w_par, rtol=1e-9)
    assert np.allclose(d.w_perp_1_s[both], np.dot(v, beta) / pseudo_d, rtol=1e-9)
    assert np.allclose(d.forward_speed_m_s[t > ENGAGE_S], V_STAR)  # along the heading (east)
    # the forward aperture's flow is a second old while it sees no texture: only the down one counts
    alone = (t > GUARD_S + 0.1) & (t < CLEARED_S - 0.1)
    assert alone.any()
    assert np.allclose(d.beta_ned[alone], e_down)
    assert np.allclose(d.w_par_1_s[alone], V_STAR / RHO_DOWN)


def test_that_the_thrust_panel_shows_the_hover_throttle_learnt_in_flight(flight_log: Path) -> None:
    flight = load_flight(flight_log)
    assert len(flight.hover_throttle) == len(flight.t_s)
    t_step = flight.t_s - flight.t_s[0]  # the steps' own times, the first at 0
    np.testing.assert_allclose(flight.hover_throttle, HOVER_AT_0 + HOVER_RATE * t_step, atol=1e-9)
    ax = flight_figure(flight).axes[8]
    (line,) = [ln for ln in ax.get_lines() if ln.get_label() == "hover throttle (learnt)"]
    np.testing.assert_allclose(line.get_ydata(), flight.hover_throttle)


def test_that_engaged_and_guard_intervals_come_from_the_events(flight_log: Path) -> None:
    flight = load_flight(flight_log)
    assert engaged_intervals(flight) == [pytest.approx((ENGAGE_S, RELEASE_S))]
    assert guard_intervals(flight) == [pytest.approx((GUARD_S, CLEARED_S))]
    kinds = [e.kind for _, e in flight.events]
    assert kinds == ["connected", "engaged", "guard", "guard_cleared", "disengaged"]
    assert flight.apertures[1].status.count("no_texture") > 0
    assert np.all(flight.apertures[0].inliers == 54)


def test_that_a_log_cut_by_power_loss_plots_what_is_readable_and_says_so(
    flight_log: Path, tmp_path: Path
) -> None:
    data = flight_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 6 // 10])
    flight = load_flight(cut)
    assert not flight.status.complete
    assert 1.0 < flight.end_s < SECONDS - 1.0
    assert any("damaged" in n for n in flight.notes)
    fig = flight_figure(flight)
    assert "RECOVERED" in fig.get_suptitle()
    assert engaged_intervals(flight)[0][1] == pytest.approx(flight.end_s)  # still engaged where it ends


def test_that_the_reader_gives_only_the_topics_asked_for(flight_log: Path) -> None:
    everything = read_log(flight_log)
    topics = {r.topic for r in everything}
    assert "/camera/0/image" in topics and "/imu" in topics
    some = read_log(flight_log, topics=("/telemetry", "/events"))
    assert {r.topic for r in some} == {"/telemetry", "/events"}
    assert some.status.complete and some.status.messages == everything.status.messages


def test_that_the_config_is_read_even_when_it_no_longer_validates() -> None:
    ref = reference_from_config("law: {v_star_m_s: 0.4, d_star_m: 0.8}\napertures: [{direction: down}]\n")
    assert (ref.v_star_m_s, ref.d_star_m, ref.directions) == (0.4, 0.8, ("down",))
    assert ref.omega_star_1_s == pytest.approx(0.5) and "does not validate" in ref.note
    assert reference_from_config(None).v_star_m_s is None


def test_that_bad_files_are_one_clear_error(
    flight_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"this is not a flight log" * 10)
    only_imu = tmp_path / "imu.mcap"
    with Recorder(only_imu) as rec:
        rec.write_imu(ImuSample(0.0, np.zeros(3), np.zeros(3)), 0)
    for bad, says in (
        (tmp_path / "missing.mcap", "cannot open"),
        (garbage, "not an MCAP file"),
        (only_imu, "nothing to plot"),
        (tmp_path, "cannot open"),  # a directory
    ):
        assert main(["plot", str(bad), "--out", str(tmp_path / "x.png")]) == 2
        err = capsys.readouterr().err
        assert says in err and str(bad) in err and "Traceback" not in err
    assert main(["plot", str(flight_log), "--out", str(tmp_path / "no" / "dir" / "x.png")]) == 2
    assert "cannot write the plot" in capsys.readouterr().err
    with pytest.raises(LogError, match="nothing to plot"):
        plot_log(only_imu, tmp_path / "y.png")
    assert not (tmp_path / "x.png").exists() and not (tmp_path / "y.png").exists()
