"""``companion plot LOG.mcap``: the paper's figures for one flight, drawn from its log, on one time axis.

Panels, top to bottom, sharing the time axis (seconds from the log's first message, which is the
config the daemon records when the log opens): forward speed against ``v*``; forward flow
``‖w∥β‖`` against ``ω* = v*/d*``; pseudo-distance against ``d*`` (with the EKF's height); the
per-aperture flows ``ŵi``; their inliers; ``β``; the attitude; the EKF velocity; the thrust
setpoint; the core's guard state with the events. Engaged intervals are shaded green and guard
reactions red in every panel; warnings and errors are vertical lines.

What comes from where. The log's ``/telemetry`` (one record per core step) holds the EKF velocity
and down position, the pseudo-distance, the guard state and each aperture's latest flow, its
instant and inliers; ``/setpoint`` holds what was sent; ``/config`` the run's configuration
(``v*``, ``d*``, the apertures' directions); ``/events`` the events. ``β`` and ``‖w∥β‖`` are
computed from the recorded flows with the core's own ``combine_apertures`` (eq 30–33), taking
at each step every aperture's latest flow that is still current (``FLOW_CURRENT_S``: twice the
core's ``max_flow_age_s``, because the log stamps the telemetry when the step ends and does not
record when it began, from which the core counts); a log whose telemetry records
``beta_ned`` or the EKF attitude ``q_body_to_ned`` is plotted from those instead. When the EKF
attitude is not recorded the attitude panel shows the commanded attitude and says so. Frames are
never decoded (a topic filter skips them). A log cut by power loss is plotted up to the damage,
and the title says where it was cut.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from companion.config import CompanionConfig, config_from_dict
from companion.control.multi_aperture import combine_apertures
from companion.control.setpoint import AttitudeSetpoint
from companion.errors import CompanionError
from companion.geometry import quat_to_rotation, rotation_to_euler
from companion.pipeline import GuardState, PipelineConfig, axis_from_heading
from companion.record import ReadStatus, Severity, read_log
from companion.record import schemas as rs
from companion.record.schemas import ConfigRecord, EventRecord, LogError, TelemetryRecord

FloatArray = NDArray[np.float64]

PLOT_TOPICS = (rs.CONFIG.topic, rs.EVENTS.topic, rs.TELEMETRY.topic, rs.SETPOINT.topic)
# a flow older than the core's max_flow_age_s at a step's start is not flown on; the telemetry is
# stamped when the step ends (a step can take a frame period or more), so the plot allows twice it
FLOW_CURRENT_S: float = 2.0 * PipelineConfig.max_flow_age_s
DPI = 100
WIDTH_IN = 12.0
PANEL_HEIGHT_IN = 2.1
HEADER_IN = 1.0

PANEL_TITLES = (
    "Forward speed (EKF) against v*",
    "Forward flow ‖w∥β‖ against ω* = v*/d*",
    "Pseudo-distance against d*",
    "Per-aperture flows ŵi (NED)",
    "Per-aperture inliers",
    "β: normal of the virtual plane (NED)",
    "Attitude",
    "EKF velocity (NED)",
    "Thrust setpoint",
    "Guard state and events",
)
_GUARD_ORDER = [GuardState.INITIALISING.value, GuardState.NO_FLOW.value, GuardState.DEGRADED.value, "ok"]
_SEVERITY_COLOUR = {
    Severity.DEBUG: "0.7",
    Severity.INFO: "0.45",
    Severity.WARNING: "tab:orange",
    Severity.ERROR: "tab:red",
    Severity.FATAL: "darkred",
}
_ENGAGE_END = frozenset({"disengaged", "released"})
_GUARD_END = frozenset({"guard_cleared", "disengaged", "released"})
_USABLE_STATUS = frozenset({"ok", "partial"})
_AXIS_NAMES = ("N", "E", "D")
_MAX_EVENT_LABELS = 40


@dataclass(frozen=True)
class Reference:
    """What the recorded configuration says the flight aimed at."""

    v_star_m_s: float | None = None
    d_star_m: float | None = None
    hover_throttle: float | None = None
    law: str = ""
    directions: tuple[str | tuple[float, float, float], ...] = ()
    fixed_yaw_deg: float | None = None
    note: str = ""

    @property
    def omega_star_1_s(self) -> float | None:
        """``ω* = v*/d*``."""
        if self.v_star_m_s is None or not self.d_star_m:
            return None
        return self.v_star_m_s / self.d_star_m


@dataclass(frozen=True)
class ApertureSeries:
    """One aperture's recorded flows: per step (the latest flow) and per measurement (deduplicated)."""

    status: tuple[str, ...]  # per telemetry step
    step_t_flow_s: FloatArray  # per step: the instant of the latest flow (log time base, s)
    step_w_ned_1_s: FloatArray  # per step (N, 3)
    t_s: FloatArray  # per measured flow: its instant, from the log start
    w_ned_1_s: FloatArray  # per measured flow (M, 3)
    inliers: FloatArray
    points: FloatArray


@dataclass
class FlightLog:
    """The series a flight plot needs, read from one log."""

    path: str
    status: ReadStatus
    t0_ns: int
    reference: Reference
    t_s: FloatArray  # telemetry steps, from the log start
    v_ned_m_s: FloatArray  # (N, 3)
    pseudo_distance_m: FloatArray
    down_m: FloatArray
    guard: tuple[str, ...]
    apertures: tuple[ApertureSeries, ...]
    beta_recorded: FloatArray | None  # (N, 3) when the telemetry records beta_ned
    q_ekf: FloatArray | None  # (N, 4) when the telemetry records q_body_to_ned
    sp_t_s: FloatArray
    sp_q: FloatArray  # (M, 4)
    sp_thrust: FloatArray
    sp_tilt_limited: NDArray[np.bool_]
    sp_thrust_limited: NDArray[np.bool_]
    events: tuple[tuple[float, EventRecord], ...]
    end_s: float  # the last message read, from the log start
    notes: list[str] = field(default_factory=list)
    # the hover throttle the law flew, learnt in flight (telemetry steps; nan before it was recorded)
    hover_throttle: FloatArray = field(default_factory=lambda: np.empty(0))


@dataclass(frozen=True)
class PlotResult:
    """Where the plot went, how the log read, and what the log did not hold."""

    path: Path
    status: ReadStatus
    width_px: int
    height_px: int
    notes: tuple[str, ...]


# ---------------------------------------------------------------- reading


def _float(x: Any) -> float:
    """A telemetry number (JSON float, or "nan"/"inf" strings) as a float; anything else is nan."""
    if isinstance(x, bool):
        return math.nan
    if isinstance(x, int | float):
        return float(x)
    if isinstance(x, str):
        try:
            return float(x)
        except ValueError:
            return math.nan
    return math.nan


def _vector(x: Any, n: int) -> list[float]:
    if isinstance(x, list | tuple) and len(x) == n:
        return [_float(c) for c in x]
    return [math.nan] * n


def reference_from_config(text: str | None) -> Reference:
    """``v*``, ``d*``, the apertures and the hover throttle from the recorded config text."""
    if text is None:
        return Reference(note="no config in the log: no v*, d*, ω* lines; apertures taken as down")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError:
        return Reference(note="the recorded config is not valid YAML: no v*, d*, ω* lines")
    try:
        cfg: CompanionConfig = config_from_dict(data, "/config")
    except CompanionError as exc:
        return _reference_from_dict(data, f"the recorded config does not validate ({exc}): read as written")
    forward = cfg.engage.forward
    return Reference(
        v_star_m_s=cfg.law.v_star_m_s,
        d_star_m=cfg.law.d_star_m,
        hover_throttle=cfg.vehicle.hover_throttle,
        law=cfg.law.kind.value,
        directions=tuple(a.direction for a in cfg.apertures),
        fixed_yaw_deg=forward if isinstance(forward, float) else None,
    )


def _reference_from_dict(data: Any, note: str) -> Reference:
    """What can be read from a config that does not validate (older or partial files)."""
    if not isinstance(data, Mapping):
        return Reference(note=note)
    law = _section(data, "law")
    vehicle = _section(data, "vehicle")

    def num(m: Mapping[str, Any], key: str) -> float | None:
        v = _float(m.get(key))
        return v if math.isfinite(v) else None

    directions: list[str | tuple[float, float, float]] = []
    for a in data.get("apertures") or []:
        d = a.get("direction") if isinstance(a, Mapping) else None
        if isinstance(d, str):
            directions.append(d)
        elif isinstance(d, list | tuple) and len(d) == 3:
            x, y, z = (_float(c) for c in d)
            directions.append((x, y, z))
    return Reference(
        v_star_m_s=num(law, "v_star_m_s"),
        d_star_m=num(law, "d_star_m"),
        hover_throttle=num(vehicle, "hover_throttle"),
        law=str(law.get("kind", "")),
        directions=tuple(directions),
        note=note,
    )


def _section(data: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = data.get(key)
    return value if isinstance(value, Mapping) else {}


def load_flight(path: str | os.PathLike[str]) -> FlightLog:
    """Read the series of a flight plot from ``path`` (frames are skipped, not decoded)."""
    log = read_log(path, topics=PLOT_TOPICS)
    config_text: str | None = None
    tel_t: list[int] = []
    v: list[list[float]] = []
    pseudo: list[float] = []
    down: list[float] = []
    hover: list[float] = []
    guard: list[str] = []
    aps: list[list[Any]] = []
    beta: list[list[float]] = []
    q_ekf: list[list[float]] = []
    has_beta = has_q = False
    sp_t: list[int] = []
    sp_q: list[list[float]] = []
    sp_thrust: list[float] = []
    sp_tilt: list[bool] = []
    sp_limit: list[bool] = []
    events: list[tuple[int, EventRecord]] = []
    first: int | None = None
    last: int | None = None
    for rec in log:
        t = rec.log_time_ns
        first = t if first is None else min(first, t)
        last = t if last is None else max(last, t)
        value = rec.value
        if isinstance(value, TelemetryRecord):
            m = value.values
            tel_t.append(t)
            v.append(_vector(m.get("v_ned_m_s"), 3))
            pseudo.append(_float(m.get("pseudo_distance_m")))
            down.append(_float(m.get("down_m")))
            hover.append(_float(m.get("hover_throttle")))
            guard.append(str(m.get("guard", "")))
            raw_aps = m.get("apertures")
            aps.append(list(raw_aps) if isinstance(raw_aps, list) else [])
            has_beta = has_beta or "beta_ned" in m
            has_q = has_q or "q_body_to_ned" in m
            beta.append(_vector(m.get("beta_ned"), 3))
            q_ekf.append(_vector(m.get("q_body_to_ned"), 4))
        elif isinstance(value, AttitudeSetpoint):
            sp_t.append(t)
            sp_q.append([float(c) for c in value.q_body_to_ned])
            sp_thrust.append(float(value.thrust_norm))
            sp_tilt.append(value.tilt_limited)
            sp_limit.append(value.thrust_limited)
        elif isinstance(value, EventRecord):
            events.append((t, value))
        elif isinstance(value, ConfigRecord) and config_text is None:
            config_text = value.text
    status = log.status
    if first is None or last is None:
        where = status.stopped_at if status.stopped_at is not None else 0
        raise LogError(
            status.path, where, f"nothing to plot: no telemetry, setpoint or event read ({status.reason})"
        )
    t0 = first
    ref = reference_from_config(config_text)
    n_ap = max([len(a) for a in aps] + [len(ref.directions)])
    flight = FlightLog(
        path=status.path,
        status=status,
        t0_ns=t0,
        reference=ref,
        t_s=(np.array(tel_t, dtype=np.int64) - t0) / 1e9,
        v_ned_m_s=np.array(v, dtype=np.float64).reshape(-1, 3),
        pseudo_distance_m=np.array(pseudo, dtype=np.float64),
        down_m=np.array(down, dtype=np.float64),
        guard=tuple(guard),
        apertures=tuple(_aperture_series(aps, i, t0) for i in range(n_ap)),
        beta_recorded=np.array(beta, dtype=np.float64).reshape(-1, 3) if has_beta else None,
        q_ekf=np.array(q_ekf, dtype=np.float64).reshape(-1, 4) if has_q else None,
        sp_t_s=(np.array(sp_t, dtype=np.int64) - t0) / 1e9,
        sp_q=np.array(sp_q, dtype=np.float64).reshape(-1, 4),
        sp_thrust=np.array(sp_thrust, dtype=np.float64),
        sp_tilt_limited=np.array(sp_tilt, dtype=bool),
        sp_thrust_limited=np.array(sp_limit, dtype=bool),
        events=tuple(((t - t0) / 1e9, e) for t, e in events),
        end_s=(last - t0) / 1e9,
        hover_throttle=np.array(hover, dtype=np.float64),
    )
    if ref.note:
        flight.notes.append(ref.note)
    if not tel_t:
        flight.notes.append("no /telemetry in the log: speed, flows, distances and β are empty")
    if not has_q:
        flight.notes.append(
            "the EKF attitude is not recorded: the attitude panel shows the commanded attitude"
        )
    if not has_beta and tel_t:
        flight.notes.append("β is not recorded: computed from the recorded flows (eq 30)")
    if not sp_t:
        flight.notes.append("no setpoint was sent: the thrust panel is empty")
    if not status.complete:
        flight.notes.append(f"the log is damaged: plotted what was readable ({_damage_text(status)})")
    return flight


def _aperture_series(aps: Sequence[Sequence[Any]], i: int, t0_ns: int) -> ApertureSeries:
    status: list[str] = []
    step_t: list[float] = []
    step_w: list[list[float]] = []
    seen: dict[float, tuple[list[float], float, float]] = {}
    for step in aps:
        a = step[i] if i < len(step) and isinstance(step[i], Mapping) else {}
        status.append(str(a.get("status", "missing")))
        t_flow = _float(a.get("t_s"))
        w = _vector(a.get("w_ned_1_s"), 3)
        step_t.append(t_flow)
        step_w.append(w)
        if math.isfinite(t_flow) and t_flow not in seen:
            seen[t_flow] = (w, _float(a.get("inliers")), _float(a.get("points")))
    times = sorted(seen)
    return ApertureSeries(
        status=tuple(status),
        step_t_flow_s=np.array(step_t, dtype=np.float64),
        step_w_ned_1_s=np.array(step_w, dtype=np.float64).reshape(-1, 3),
        t_s=np.array(times, dtype=np.float64) - t0_ns / 1e9,
        w_ned_1_s=np.array([seen[t][0] for t in times], dtype=np.float64).reshape(-1, 3),
        inliers=np.array([seen[t][1] for t in times], dtype=np.float64),
        points=np.array([seen[t][2] for t in times], dtype=np.float64),
    )


def _damage_text(status: ReadStatus) -> str:
    where = (
        f"stopped at byte {status.stopped_at} of {status.file_size}" if status.stopped_at is not None else ""
    )
    return "; ".join(x for x in (where, status.reason) if x)


# ---------------------------------------------------------------- derived series


def _yaw_deg(q: FloatArray) -> FloatArray:
    return np.array([math.degrees(rotation_to_euler(quat_to_rotation(qi))[2]) for qi in q], dtype=np.float64)


def _euler_deg(q: FloatArray) -> FloatArray:
    out = np.full((len(q), 3), math.nan)
    for k, qk in enumerate(q):
        if np.all(np.isfinite(qk)) and np.linalg.norm(qk) > 0.5:
            out[k] = np.degrees(rotation_to_euler(quat_to_rotation(qk)))
    return out


def heading_deg(flight: FlightLog) -> FloatArray:
    """The heading the core flew at each telemetry step: the commanded yaw nearest in time."""
    ref = flight.reference
    if ref.fixed_yaw_deg is not None:
        return np.full(len(flight.t_s), ref.fixed_yaw_deg)
    if len(flight.sp_t_s) == 0:
        return np.zeros(len(flight.t_s))
    yaw = _yaw_deg(flight.sp_q)
    k = np.clip(np.searchsorted(flight.sp_t_s, flight.t_s), 0, len(yaw) - 1)
    before = np.clip(k - 1, 0, len(yaw) - 1)
    nearer = np.abs(flight.sp_t_s[before] - flight.t_s) < np.abs(flight.sp_t_s[k] - flight.t_s)
    return np.where(nearer, yaw[before], yaw[k])


@dataclass(frozen=True)
class Derived:
    """What the plot computes from the recorded series (per telemetry step)."""

    forward_speed_m_s: FloatArray
    w_par_1_s: FloatArray  # ‖w∥β‖
    w_perp_1_s: FloatArray  # w⊥β
    beta_ned: FloatArray  # (N, 3)


def derive(flight: FlightLog) -> Derived:
    """Forward speed along the heading, and β, ‖w∥β‖, w⊥β from the current flows (eq 30–33)."""
    n = len(flight.t_s)
    yaw = np.radians(heading_deg(flight))
    forward = np.stack([np.cos(yaw), np.sin(yaw), np.zeros(n)], axis=1) if n else np.zeros((0, 3))
    speed = np.einsum("ij,ij->i", flight.v_ned_m_s, forward) if n else np.zeros(0)
    w_par = np.full(n, math.nan)
    w_perp = np.full(n, math.nan)
    beta = np.full((n, 3), math.nan)
    directions = flight.reference.directions
    t_log_s = flight.t_s + flight.t0_ns / 1e9
    for k in range(n):
        flows, axes = [], []
        for i, ap in enumerate(flight.apertures):
            w = ap.step_w_ned_1_s[k]
            if not (t_log_s[k] - ap.step_t_flow_s[k] <= FLOW_CURRENT_S and np.all(np.isfinite(w))):
                continue
            direction = directions[i] if i < len(directions) else "down"
            flows.append(w)
            axes.append(axis_from_heading(direction, float(yaw[k])))
        if not flows:
            continue
        combined = combine_apertures(flows, axes)
        w_par[k] = float(np.linalg.norm(combined.w_par_ned_1_s))
        w_perp[k] = combined.w_perp_1_s
        beta[k] = combined.beta_ned
    if flight.beta_recorded is not None:
        beta = flight.beta_recorded
    return Derived(speed, w_par, w_perp, beta)


def _intervals(
    events: Sequence[tuple[float, EventRecord]], start: frozenset[str], end: frozenset[str], end_s: float
) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    since: float | None = None
    for t, e in events:
        if e.kind in start and since is None:
            since = t
        elif e.kind in end and since is not None:
            out.append((since, t))
            since = None
    if since is not None:
        out.append((since, end_s))
    return out


def engaged_intervals(flight: FlightLog) -> list[tuple[float, float]]:
    """``engaged`` → ``disengaged``/``released`` (or the end of the log), from the log start."""
    return _intervals(flight.events, frozenset({"engaged"}), _ENGAGE_END, flight.end_s)


def guard_intervals(flight: FlightLog) -> list[tuple[float, float]]:
    """A guard reaction: ``guard`` → ``guard_cleared``/``disengaged``/``released`` (or the end)."""
    return _intervals(flight.events, frozenset({"guard"}), _GUARD_END, flight.end_s)


# ---------------------------------------------------------------- drawing


class PlotNotInstalledError(CompanionError):
    """``companion plot`` ran where matplotlib (the ``plot`` extra) is not installed."""


def require_matplotlib() -> None:
    """Raise ``PlotNotInstalledError`` before reading a log that could not be drawn."""
    from importlib.util import find_spec

    # the vehicle install leaves matplotlib out: logs are plotted on the ground
    if find_spec("matplotlib") is None:
        raise PlotNotInstalledError(
            "companion plot needs matplotlib, which is not installed: pip install 'flight-companion[plot]' "
            "(or [sitl]; in a checkout: make setup)"
        )


def flight_figure(flight: FlightLog) -> Any:
    """The figure (a ``matplotlib.figure.Figure``, Agg canvas) with one panel per ``PANEL_TITLES``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    n_panels = len(PANEL_TITLES)
    fig = Figure(figsize=(WIDTH_IN, HEADER_IN + PANEL_HEIGHT_IN * n_panels), dpi=DPI)
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_panels, 1, sharex=True)
    ref = flight.reference
    d = derive(flight)
    t = flight.t_s
    engaged, guarded = engaged_intervals(flight), guard_intervals(flight)
    for ax, title in zip(axes, PANEL_TITLES, strict=True):
        ax.set_title(title, loc="left", fontsize=10)
        ax.grid(True, lw=0.3, alpha=0.6)
        for a, b in engaged:
            ax.axvspan(a, b, color="tab:green", alpha=0.07, lw=0)
        for a, b in guarded:
            ax.axvspan(a, b, color="tab:red", alpha=0.12, lw=0)
        for te, e in flight.events:
            if e.severity >= Severity.WARNING:
                ax.axvline(te, color=_SEVERITY_COLOUR[e.severity], lw=0.6, alpha=0.7)
        if not flight.status.complete:
            ax.axvline(flight.end_s, color="k", ls="--", lw=1.0)

    ax = axes[0]
    ax.plot(t, d.forward_speed_m_s, lw=1.0, label="EKF velocity along the heading")
    ax.plot(t, np.linalg.norm(flight.v_ned_m_s[:, :2], axis=1), lw=0.7, alpha=0.6, label="horizontal speed")
    _ref_line(ax, ref.v_star_m_s, "v*")
    _finish(ax, "m/s", bool(len(t)))

    ax = axes[1]
    ax.plot(t, d.w_par_1_s, lw=1.0, label="‖w∥β‖ (forward)")
    ax.plot(t, d.w_perp_1_s, lw=0.7, alpha=0.7, label="w⊥β = −ḋ/d (normal)")
    _ref_line(ax, ref.omega_star_1_s, "ω*")
    _finish(ax, "1/s", bool(np.isfinite(d.w_par_1_s).any()))

    ax = axes[2]
    ax.plot(t, flight.pseudo_distance_m, lw=1.0, label="pseudo-distance (eq 31)")
    ax.plot(t, -flight.down_m, lw=0.8, alpha=0.7, label="EKF height −p_d (baro)")
    _ref_line(ax, ref.d_star_m, "d*")
    if ref.d_star_m is not None:  # d* in view: far-off transients (d = v/w as w → 0) are clipped
        top = 3.0 * ref.d_star_m
        shown = np.concatenate([flight.pseudo_distance_m, -flight.down_m])
        low = float(np.nanmin(shown)) if np.isfinite(shown).any() else 0.0
        ax.set_ylim(max(min(0.0, low), -top) - 0.05 * top, top)
        if np.nanmax(flight.pseudo_distance_m, initial=-math.inf) > top:
            ax.text(0.01, 0.92, f"clipped at {top:.3g} m", transform=ax.transAxes, fontsize=7, color="0.4")
    _finish(ax, "m", bool(len(t)))

    ax = axes[3]
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown"]
    styles = ["-", ":", "--"]
    for i, ap in enumerate(flight.apertures):
        name = _aperture_name(ref, i)
        for c in range(3):
            ax.plot(
                ap.t_s,
                ap.w_ned_1_s[:, c],
                ls=styles[c],
                lw=0.9,
                color=colours[i % len(colours)],
                label=f"{name} ŵ_{_AXIS_NAMES[c]}",
            )
    _finish(ax, "1/s", any(len(ap.t_s) for ap in flight.apertures))

    ax = axes[4]
    for i, ap in enumerate(flight.apertures):
        colour = colours[i % len(colours)]
        name = _aperture_name(ref, i)
        ax.plot(ap.t_s, ap.inliers, "-", lw=1.0, color=colour, label=f"{name} inliers")
        ax.plot(ap.t_s, ap.points, ":", lw=0.8, color=colour, label=f"{name} points used")
        bad = [k for k, s in enumerate(ap.status) if s not in _USABLE_STATUS and s != "missing"]
        if bad:
            kinds = sorted({ap.status[k] for k in bad})
            ax.plot(
                t[bad],
                np.zeros(len(bad)),
                "|",
                ms=6,
                color=colour,
                label=f"{name} rejected: {', '.join(kinds)}",
            )
    _finish(ax, "count", any(len(ap.t_s) for ap in flight.apertures))

    ax = axes[5]
    for c in range(3):
        ax.plot(t, d.beta_ned[:, c], lw=1.0, label=f"β_{_AXIS_NAMES[c]}")
    if flight.beta_recorded is None:
        ax.set_title(PANEL_TITLES[5] + ", computed from the recorded flows", loc="left", fontsize=10)
    ax.set_ylim(-1.1, 1.1)
    _finish(ax, "unit vector", bool(np.isfinite(d.beta_ned).any()))

    ax = axes[6]
    if flight.q_ekf is not None:
        euler, times, what = _euler_deg(flight.q_ekf), t, "EKF"
    else:
        euler, times, what = _euler_deg(flight.sp_q), flight.sp_t_s, "commanded"
        ax.set_title(
            PANEL_TITLES[6] + ": commanded (setpoints); the EKF attitude is not recorded",
            loc="left",
            fontsize=10,
        )
    ax.plot(times, euler[:, 0], lw=1.0, label=f"{what} roll")
    ax.plot(times, euler[:, 1], lw=1.0, label=f"{what} pitch")
    finite_yaw = euler[np.isfinite(euler[:, 2]), 2]
    if len(finite_yaw):
        yaw0 = float(finite_yaw[0])
        yaw_rel = (euler[:, 2] - yaw0 + 180.0) % 360.0 - 180.0
        ax.plot(times, yaw_rel, lw=0.8, alpha=0.7, label=f"{what} yaw − {yaw0:.1f}°")
    _finish(ax, "deg", bool(len(times)))

    ax = axes[7]
    for c in range(3):
        ax.plot(t, flight.v_ned_m_s[:, c], lw=1.0, label=f"v_{_AXIS_NAMES[c]}")
    _finish(ax, "m/s", bool(len(t)))

    ax = axes[8]
    ax.plot(flight.sp_t_s, flight.sp_thrust, lw=0.9, label="thrust setpoint")
    tilt, lim = flight.sp_tilt_limited, flight.sp_thrust_limited
    if tilt.any():
        ax.plot(
            flight.sp_t_s[tilt], flight.sp_thrust[tilt], "x", ms=3, color="tab:orange", label="tilt limited"
        )
    if lim.any():
        ax.plot(flight.sp_t_s[lim], flight.sp_thrust[lim], ".", ms=3, color="tab:red", label="thrust limited")
    _ref_line(ax, ref.hover_throttle, "hover throttle (config)")
    if len(flight.hover_throttle) == len(t) and np.isfinite(flight.hover_throttle).any():
        ax.plot(t, flight.hover_throttle, lw=0.9, color="tab:green", label="hover throttle (learnt)")
    _finish(ax, "normalized 0–1", bool(len(flight.sp_t_s)))

    ax = axes[9]
    levels = [_GUARD_ORDER.index(g) if g in _GUARD_ORDER else -1 for g in flight.guard]
    ax.step(t, levels, where="post", lw=1.0, color="k", label="core guard state")
    ax.set_yticks(range(-1, len(_GUARD_ORDER)), ["other", *_GUARD_ORDER], fontsize=7)
    ax.set_ylim(-1.5, len(_GUARD_ORDER) + 1.5)
    _draw_events(ax, flight.events)
    handles, labels = ax.get_legend_handles_labels()
    handles += [Patch(color="tab:green", alpha=0.25), Patch(color="tab:red", alpha=0.3)]
    labels += ["engaged", "guard reacting"]
    ax.legend(handles, labels, loc="lower right", fontsize=7, ncol=3)
    ax.set_xlabel("time from the log start (s)")
    ax.set_ylabel("guard")

    axes[0].set_xlim(0.0, max(flight.end_s, 1e-3))
    name = Path(flight.path).name
    s = flight.status
    duration = f"{flight.end_s:.1f} s"
    headline = f"{name}: {duration}, law {ref.law or '?'}"
    if ref.v_star_m_s is not None and ref.d_star_m is not None:
        headline += (
            f", v* = {ref.v_star_m_s:g} m/s, d* = {ref.d_star_m:g} m, ω* = {ref.omega_star_1_s:.3g} 1/s"
        )
    height_in = HEADER_IN + PANEL_HEIGHT_IN * n_panels
    title_y = 1.0 - 0.15 / height_in
    if s.complete:
        fig.suptitle(headline, fontsize=12, y=title_y, va="top")
    else:
        fig.suptitle(
            headline + f"\nRECOVERED: plotted up to {flight.end_s:.2f} s, the log is cut ({_damage_text(s)})",
            fontsize=11,
            color="tab:red",
            y=title_y,
            va="top",
        )
    # fixed margins (a layout engine costs half the drawing time and the page size never changes)
    fig.subplots_adjust(
        left=0.07, right=0.985, bottom=0.45 / height_in, top=1.0 - HEADER_IN / height_in, hspace=0.42
    )
    return fig


def _aperture_name(ref: Reference, i: int) -> str:
    direction = ref.directions[i] if i < len(ref.directions) else None
    return f"ap{i} ({direction})" if isinstance(direction, str) else f"ap{i}"


def _ref_line(ax: Any, value: float | None, label: str) -> None:
    if value is not None and math.isfinite(value):
        ax.axhline(value, color="k", ls="--", lw=0.9, label=f"{label} = {value:.3g}")


def _finish(ax: Any, unit: str, has_data: bool) -> None:
    ax.set_ylabel(unit)
    if not has_data:
        ax.text(0.5, 0.5, "not in this log", transform=ax.transAxes, ha="center", va="center", color="0.5")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize=7, ncol=3)


def _draw_events(ax: Any, events: Sequence[tuple[float, EventRecord]]) -> None:
    """A line per event, labelled with its kind (the first of each kind and every warning if many)."""
    top = len(_GUARD_ORDER) + 1.2
    labelled: set[str] = set()
    many = len(events) > _MAX_EVENT_LABELS
    for t, e in events:
        colour = _SEVERITY_COLOUR[e.severity]
        ax.axvline(t, color=colour, lw=0.8, alpha=0.8)
        if many and e.severity < Severity.WARNING and e.kind in labelled:
            continue
        labelled.add(e.kind)
        ax.text(t, top, f" {e.kind}", rotation=90, va="top", ha="right", fontsize=6, color=colour)


def plot_log(log_path: str | os.PathLike[str], out: str | os.PathLike[str] | None = None) -> PlotResult:
    """Draw the flight plot of ``log_path`` into ``out`` (default: beside the log, ``.png``)."""
    require_matplotlib()
    src = Path(log_path)
    dst = Path(out) if out is not None else src.with_suffix(".png")
    if not dst.parent.is_dir():
        raise LogError(str(dst), 0, f"cannot write the plot: no directory {dst.parent}")
    flight = load_flight(src)
    fig = flight_figure(flight)
    try:
        fig.savefig(dst, dpi=DPI)
    except OSError as exc:
        raise LogError(str(dst), 0, f"cannot write the plot: {exc.strerror or exc}") from None
    width, height = (round(x) for x in fig.get_size_inches() * DPI)
    return PlotResult(dst, flight.status, width, height, tuple(flight.notes))
