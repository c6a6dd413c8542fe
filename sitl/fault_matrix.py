"""The fault matrix: every fault on several scenarios, both autopilot flavours, in lockstep.

Each row flies one base scenario (shortened to ``FLIGHT_S``, its terrain feature moved under the
vehicle's path during the fault) with one fault from ``FAULTS`` starting at ``FAULT_START_S``, by
the product's pipeline behind the daemon's supervisor through the emulated autopilot
(``sitl.companion_shell.fly_guarded``), rendered cameras at 160×120. The flight goes on after a
hand-back (the autopilot flying its hold mode), so that the clearance covers the aftermath.

Outcome of a row, from the fault's start on (the engagement transient before it is not counted):
- ``handed back``: control ended — the guard handed back (after ``hand_back_after_s`` of hold
  or climb, or at once on a non-finite estimate or link loss) or the HEARTBEAT showed the
  autopilot out of its companion mode;
- ``degraded``: not handed back, but the guard held or climbed, or the core flew on part of its
  apertures (its ``degraded`` state), for longer than one camera period (two or more consecutive
  updates: a single held update is one late frame);
- ``continued``: neither.

``CONDITIONS`` are rows of another sort: not a fault starting at ``FAULT_START_S`` but the
conditions people fly in (issue 16), stated from the start of the row's flight as truth apart from
belief by ``sitl.robustness.Condition`` — a steady wind, a sagging battery (15 % over the row's
9 s), the drag and the hover throttle believed off the truth, a slope beyond the gains' bound
moved under the path like the scenarios' features.

``EXPECTED_ALL`` declares the outcome of each fault and condition, ``EXPECTED_BY_ROW`` the
exceptions for one scenario (and flavour); ``NOT_MODELLED`` the rows left out.

The air gap (``with_air_gaps``): a row's minimum clearance less the vehicle's radius, against the
same scenario's and flavour's no-fault row; the figure asks every row to keep at least half of it.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sitl.faults import (
    BaroStep,
    BlackFrames,
    CameraDropout,
    FaultSpec,
    FrozenFrames,
    ImuDropout,
    ImuSpikes,
    LatencySpike,
    LinkLoss,
    ModeChange,
    PacketDuplication,
    PacketLoss,
    PacketReorder,
    SaturatedFrames,
    Sensor,
    SpoofHeartbeat,
    TexturelessFrames,
    TexturelessPatch,
    TimestampJump,
    WindGust,
    WrongHoverThrottle,
)
from sitl.robustness import Condition, ConditionKind
from sitl.scenario import AutopilotFlavour, Scenario, load_scenario, scenario_from_dict, with_imu
from sitl.sensors import ImuPreset
from sitl.shipped import scenario_path

FAULT_START_S = 2.0
FLIGHT_S = 9.0  # a hand-back comes by ~5 s: 4 s of the autopilot's hold mode after it
SCENARIOS = ("exp-flat-floor", "exp-ramp-25", "exp-corner-climb")
FLAVOURS = (AutopilotFlavour.PX4, AutopilotFlavour.ARDUPILOT)
# where each scenario's feature is moved to, so that it is under the path during the fault
FEATURE_AT_M = {"exp-ramp-25": ("x0_m", 1.0), "exp-corner-climb": ("front_x_m", 2.5)}

S = FAULT_START_S
FAULTS: dict[str, FaultSpec | None] = {
    "none": None,
    "camera dropout 0.2 s": CameraDropout(start_s=S, duration_s=0.2),
    "camera dropout 2 s": CameraDropout(start_s=S, duration_s=2.0),
    "camera dropout permanent": CameraDropout(start_s=S, duration_s=None),
    "frozen frames 1 s": FrozenFrames(start_s=S, duration_s=1.0),
    "black frames 1 s": BlackFrames(start_s=S, duration_s=1.0),
    "saturated frames 1 s": SaturatedFrames(start_s=S, duration_s=1.0),
    "textureless frames 1 s": TexturelessFrames(start_s=S, duration_s=1.0),
    "textureless patch 2 s": TexturelessPatch(start_s=S, duration_s=2.0, fraction=0.6),
    "camera timestamp jump +0.5 s": TimestampJump(
        start_s=S, duration_s=1.0, sensor=Sensor.CAMERA, jump_s=0.5
    ),
    "IMU timestamp jump +0.5 s": TimestampJump(start_s=S, duration_s=1.0, sensor=Sensor.IMU, jump_s=0.5),
    "IMU dropout 0.5 s": ImuDropout(start_s=S, duration_s=0.5),
    "IMU spikes 2 s": ImuSpikes(start_s=S, duration_s=2.0),
    "baro step +2 m": BaroStep(start_s=S, duration_s=None, step_m=2.0),
    "latency spike +0.5 s": LatencySpike(start_s=S, duration_s=1.0, extra_s=0.5),
    "packet loss 10 %": PacketLoss(start_s=S, duration_s=3.0, rate=0.1),
    "packet loss 50 %": PacketLoss(start_s=S, duration_s=3.0, rate=0.5),
    "packet duplication 20 %": PacketDuplication(start_s=S, duration_s=3.0, rate=0.2),
    "packet reordering 20 %": PacketReorder(start_s=S, duration_s=3.0, rate=0.2),
    "link loss 3 s": LinkLoss(start_s=S, duration_s=3.0),
    "spoofed HEARTBEAT, no signing": SpoofHeartbeat(start_s=S, duration_s=2.0, signing=False),
    "spoofed HEARTBEAT, signing": SpoofHeartbeat(start_s=S, duration_s=2.0, signing=True),
    "mode change by the pilot": ModeChange(start_s=S),
    "hover throttle believed +15 %": WrongHoverThrottle(factor=1.15),
    "wind gust 3 m/s": WindGust(start_s=S, duration_s=2.0, peak_ned_m_s=(2.5, 1.5, 0.5)),
}
_W, _SAG, _DRAG, _HOVER, _SLOPE = (
    ConditionKind.STEADY_WIND,
    ConditionKind.BATTERY_SAG,
    ConditionKind.DRAG_ERROR,
    ConditionKind.HOVER_ERROR,
    ConditionKind.SLOPE_BEYOND_GAINS,
)
CONDITIONS: dict[str, Condition] = {
    "steady wind 3 m/s from ahead": Condition(_W, 3.0, 0.0),
    "steady wind 3 m/s from behind": Condition(_W, 3.0, 180.0),
    "steady wind 3 m/s from 90°": Condition(_W, 3.0, 90.0),
    "battery sag 15 %": Condition(_SAG, 0.15),
    "drag believed +40 %": Condition(_DRAG, 0.4),
    "drag believed −40 %": Condition(_DRAG, -0.4),
    "hover throttle believed +20 %": Condition(_HOVER, 0.2),
    "hover throttle believed −20 %": Condition(_HOVER, -0.2),
    "slope 10° beyond the gains": Condition(_SLOPE, 10.0),
}
SLOPE_AHEAD_M = 1.0  # the slope's foot, ahead of the start: under the path from ~3 s on
HALF = 0.5  # the figure: every row keeps at least this fraction of its no-fault air gap


class Outcome(enum.Enum):
    """How a flight came through a fault."""

    CONTINUED = "continued"
    DEGRADED = "degraded"
    HANDED_BACK = "handed back"


C, D, H = Outcome.CONTINUED, Outcome.DEGRADED, Outcome.HANDED_BACK
# the outcome of each fault on both flavours, and why
EXPECTED_ALL: dict[str, Outcome] = {
    "none": C,
    "camera dropout 0.2 s": C,  # frames 0.24 s old at worst: under stale_camera_s (0.3 s)
    # stale after 0.3 s, hold; flow again 0.16 s after the frames return: 1.9 s of hold, under 2 s
    "camera dropout 2 s": D,
    "camera dropout permanent": H,  # hold for hand_back_after_s (2 s), then hand back
    # the core drops a camera's image repeated bit for bit: no flow, hold, flight resumes
    "frozen frames 1 s": D,
    "black frames 1 s": D,  # no texture: no flow, hold, flight resumes
    "saturated frames 1 s": D,
    "textureless frames 1 s": D,
    "textureless patch 2 s": D,
    "camera timestamp jump +0.5 s": D,  # frames stamped ahead of the estimator's history: rejected
    "IMU timestamp jump +0.5 s": D,
    "IMU dropout 0.5 s": D,  # stale IMU (0.1 s): hold, resume
    "IMU spikes 2 s": C,
    "baro step +2 m": C,  # the law flies on flow; the barometer only aids the EKF's vertical channel
    "latency spike +0.5 s": D,  # inputs 0.5 s late: stale, hold, resume
    "packet loss 10 %": C,
    "packet loss 50 %": H,  # two HEARTBEATs lost in a row (1 in 4 at each): link loss, hand back
    "packet duplication 20 %": C,
    "packet reordering 20 %": C,
    "link loss 3 s": H,  # no HEARTBEAT for link_loss_s (2 s): stop; the autopilot's failsafe holds
    "spoofed HEARTBEAT, no signing": H,  # taken for a mode change: control ends at once
    "spoofed HEARTBEAT, signing": C,  # the link refuses frames without the key's signature
    "mode change by the pilot": H,
    "hover throttle believed +15 %": C,  # the law's integral (k_vi) takes the thrust error
    # the gust's flow reads for 2-3 updates as a pseudo-distance under the floor: climb, resume
    "wind gust 3 m/s": D,
    # the conditions (CONDITIONS) as measured: the winds, the drag and the slope on main at
    # cb0f6e8, the sag and the hover throttle at ed0fe56 (the hover throttle learnt). A steady
    # wind: the drag's velocity is air-relative, so the wind reads as speed and the
    # pseudo-distance ‖v‖/‖w‖ falls under the guard's floor within ~1 s: 2 s of climb, hand back
    "steady wind 3 m/s from ahead": H,
    "steady wind 3 m/s from behind": H,
    "steady wind 3 m/s from 90°": H,
    # the hover throttle learnt in flight (companion/estimation) follows a sag of 15 % in 9 s
    "battery sag 15 %": C,
    "drag believed +40 %": C,  # d off d* by about the error, no guard reaction in 9 s
    "drag believed −40 %": C,
    # learnt from the believed one: the first seconds' thrust error (a flow error Δu/kP) sends
    # d up, or down to under half the air gap, unguarded
    "hover throttle believed +20 %": C,
    "hover throttle believed −20 %": C,
    # the guard reads the pseudo-distance along the aperture: contact comes first (collides)
    "slope 10° beyond the gains": C,
}
# the exceptions, per (fault, scenario, flavour or None for both)
CORNER = "exp-corner-climb"
EXPECTED_BY_ROW: dict[tuple[str, str, AutopilotFlavour | None], Outcome] = {
    # with no fault at all the corner's edge is passed on a partial forward view and 1.3 s of climb
    # on low clearance (the core's estimate at 0.29 m): every row that would be continued is degraded
    **{(f, CORNER, None): D for f, o in EXPECTED_ALL.items() if o is C},
    # seeded: no two HEARTBEATs lost in a row here (probability 1/4 at each HEARTBEAT)
    ("packet loss 50 %", "exp-ramp-25", AutopilotFlavour.ARDUPILOT): C,
    # the corner's conditions: a 3 m/s headwind and a thrust 20 % short put it on the floor
    # within 1.2 s, before the guard acts (collides), and so does the sag; from 1 m ahead the
    # 62.8° slope is climbed on both apertures without a held update
    ("steady wind 3 m/s from ahead", CORNER, None): C,
    ("hover throttle believed −20 %", CORNER, None): C,
    ("hover throttle believed −20 %", CORNER, AutopilotFlavour.ARDUPILOT): D,  # a held update first
    ("slope 10° beyond the gains", CORNER, None): C,
}
# PX4's adapter reads the HEARTBEAT through MAVSDK: how it takes a second sender is not modelled
NOT_MODELLED = frozenset(
    {
        ("spoofed HEARTBEAT, no signing", AutopilotFlavour.PX4),
        ("spoofed HEARTBEAT, signing", AutopilotFlavour.PX4),
    }
)


def expected(fault: str, scenario: str, flavour: AutopilotFlavour) -> Outcome:
    """The declared outcome of ``fault`` on ``scenario`` and ``flavour``."""
    for key in ((fault, scenario, flavour), (fault, scenario, None)):
        if key in EXPECTED_BY_ROW:
            return EXPECTED_BY_ROW[key]
    return EXPECTED_ALL[fault]


@dataclass(frozen=True)
class RowSpec:
    """One row to fly."""

    fault: str
    scenario: str
    flavour: AutopilotFlavour
    imu: ImuPreset | None = None  # the scenario's own IMU without


def rows(
    faults: Sequence[str] | None = None,
    scenarios: Sequence[str] | None = None,
    flavours: Sequence[AutopilotFlavour] = FLAVOURS,
    imu: ImuPreset | None = None,
) -> list[RowSpec]:
    """The matrix's rows (all by default), in table order; unknown names raise ``KeyError``."""
    known = [*FAULTS, *CONDITIONS]
    names = list(faults) if faults else known
    for n in names:
        if n not in known:
            raise KeyError(f"unknown fault {n!r}; known: {', '.join(known)}")
    return [
        RowSpec(f, s, fl, imu)
        for s in (scenarios or SCENARIOS)
        for f in names
        for fl in flavours
        if (f, fl) not in NOT_MODELLED
    ]


def row_scenario(spec: RowSpec, base: Scenario | None = None) -> Scenario:
    """The row's scenario: the base one shortened, its feature moved, the flavour and the fault set."""
    s = with_imu(base or load_scenario(scenario_path(spec.scenario)), spec.imu)
    data = s.model_dump(mode="json")
    data["duration_s"] = FLIGHT_S
    data["settle_after_s"] = 0.0
    data["autopilot"]["flavour"] = spec.flavour.value
    if spec.scenario in FEATURE_AT_M:
        key, value = FEATURE_AT_M[spec.scenario]
        data["world"]["shapes"][0][key] = value
    if spec.fault in CONDITIONS:
        data["faults"] = []
        data = CONDITIONS[spec.fault].apply(data, slope_ahead_m=SLOPE_AHEAD_M)
        return scenario_from_dict(data, f"{spec.scenario} ({spec.fault})")
    fault = FAULTS[spec.fault]
    data["faults"] = [] if fault is None else [fault.model_dump(mode="json")]
    return Scenario.model_validate(data)


def classify(
    timeline: Sequence[tuple[float, str, str | None, str]],
    handed_back: bool,
    fault_start_s: float,
    camera_period_s: float,
) -> tuple[Outcome, float]:
    """The row's outcome and how long the guard acted after ``fault_start_s`` (see the module), from
    the supervised companion's timeline and whether its control ended."""
    timeline = [e for e in timeline if e[0] >= fault_start_s - 1e-9]
    acted_s = 0.0
    run = 0
    longest = 0
    for _t, action, _cause, core in timeline:
        off = action in ("hold", "climb") or (action == "fly" and core == "degraded")
        run = run + 1 if off else 0
        longest = max(longest, run)
        if action in ("hold", "climb"):
            acted_s += camera_period_s
    if handed_back:
        return Outcome.HANDED_BACK, acted_s
    return (Outcome.DEGRADED if longest >= 2 else Outcome.CONTINUED), acted_s


def fly_row(spec: RowSpec) -> dict[str, Any]:
    """Fly one row; its JSON row (the issue's keys, and what explains them)."""
    from sitl.companion_shell import fly_guarded

    scenario = row_scenario(spec)
    report = fly_guarded(scenario).report
    period = 1.0 / scenario.controller.rate_hz
    companion = report["companion"]
    ended = companion["ended"]
    outcome, guard_s = classify(companion["timeline"], ended is not None, FAULT_START_S, period)
    want = expected(spec.fault, spec.scenario, spec.flavour)
    keep = ("t_s", "event", "kind", "mode", "detail", "accepted")
    events = [{k: v for k, v in e.items() if k in keep} for e in report["events"]]
    return {
        "fault": spec.fault,
        "scenario": spec.scenario,
        "flavour": spec.flavour.value,
        "expected": want.value,
        "outcome": outcome.value,
        "min_clearance_m": report["min_clearance_m"],
        "vehicle_radius_m": report["vehicle_radius_m"],
        "collided": report["collided"],
        "events": events,
        "guard_s": round(guard_s, 3),
        "handed_back_at_s": None if ended is None else ended["t_s"],
        "hand_back_why": None if ended is None else ended["why"],
        "autopilot_mode": report.get("autopilot_mode"),
        "setpoints": report["setpoints"],
        "final_d_m": report["final_d_m"],
        "d_star_m": report["d_star_m"],
        "fault_spec": report["faults"],
        "condition": CONDITIONS[spec.fault].truth_and_belief if spec.fault in CONDITIONS else None,
        "duration_s": report["duration_s"],
        "ok": outcome is want and not report["collided"],
    }


def with_air_gaps(results: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The rows with their air gap (min clearance less the vehicle's radius), the fraction of the
    same scenario's and flavour's no-fault air gap it keeps (None without a ``none`` row, or when
    that gap is not positive) and whether that is at least ``HALF``."""
    nominal = {
        (r["scenario"], r["flavour"]): r["min_clearance_m"] - r["vehicle_radius_m"]
        for r in results
        if r["fault"] == "none"
    }
    out = []
    for r in results:
        gap = r["min_clearance_m"] - r["vehicle_radius_m"]
        base = nominal.get((r["scenario"], r["flavour"]))
        kept = gap / base if base is not None and base > 0.0 else None
        out.append(
            r
            | {
                "air_gap_m": gap,
                "air_gap_kept": kept,
                "keeps_half_air_gap": None if kept is None else bool(kept >= HALF and not r["collided"]),
            }
        )
    return out


def table(results: Sequence[dict[str, Any]]) -> str:
    """The matrix as markdown: one line per (scenario, fault), the two flavours side by side; each
    flavour's outcome, minimum clearance and the share of its no-fault air gap kept (bold: under half)."""
    by: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for r in with_air_gaps(results):
        by.setdefault((r["scenario"], r["fault"]), {})[r["flavour"]] = r
    head = (
        "| scenario | fault | PX4: outcome | PX4: min clearance (m) | PX4: air gap kept "
        "| ArduPilot: outcome | ArduPilot: min clearance (m) | ArduPilot: air gap kept |"
    )
    lines = [head, "|---|---|---|---|---|---|---|---|"]

    def cell(r: dict[str, Any] | None) -> str:
        if r is None:
            return " not modelled | – | – |"
        mark = "" if r["outcome"] == r["expected"] else f" **(expected {r['expected']})**"
        coll = " **collided**" if r["collided"] else ""
        back = f" at {r['handed_back_at_s']:.1f} s" if r["handed_back_at_s"] is not None else ""
        kept = r["air_gap_kept"]
        share = "–" if kept is None else f"{100 * max(kept, 0.0):.0f} %"  # at contact: none left
        if r["keeps_half_air_gap"] is False:
            share = f"**{share}**"
        return f" {r['outcome']}{back}{mark}{coll} | {r['min_clearance_m']:.2f} | {share} |"

    for (scenario, fault), flav in by.items():
        lines.append(f"| {scenario} | {fault} |" + cell(flav.get("px4")) + cell(flav.get("ardupilot")))
    return "\n".join(lines) + "\n"


def summary(results: Sequence[dict[str, Any]]) -> str:
    """One line: rows, mismatches, collisions, the smallest clearance, the rows keeping half their air gap."""
    matched = sum(r["outcome"] == r["expected"] for r in results)
    collided = sum(r["collided"] for r in results)
    low = min((r["min_clearance_m"] for r in results), default=math.nan)
    gaps = [r for r in with_air_gaps(results) if r["keeps_half_air_gap"] is not None]
    worst = min(gaps, key=lambda r: r["air_gap_kept"], default=None)
    worst_text = (
        ""
        if worst is None
        else f" (worst: {worst['scenario']} / {worst['flavour']} / {worst['fault']}, "
        f"{1000 * worst['air_gap_m']:.1f} mm, {100 * worst['air_gap_kept']:.0f} %)"
    )
    return (
        f"{len(results)} rows, {matched} outcomes as expected, {collided} collided, "
        f"min clearance {low:.2f} m, "
        f"{sum(r['keeps_half_air_gap'] for r in gaps)} of {len(gaps)} keep half their no-fault air gap"
        + worst_text
    )
