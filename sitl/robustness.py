"""The robustness table: the paper's flights in the conditions people fly in (issue 16, item 6).

Rows are shipped scenarios (``ROWS``: the flat floor, the 25 % ramp, the steps, the corner climb),
columns are ``Condition``s (``CONDITIONS``): calm; a steady wind of 1, 2 and 3 m/s from ahead,
from behind and from the right (90°); gusts of σ 0.5 m/s; the hover throttle believed ±20 % off
the true one; the rotor drag believed ±40 % off the true one; a battery whose thrust sags 15 % over
the flight; 60 ms of camera latency the companion does not know of; a slope 10° steeper than the
steepest one Lemma 1 (eq 25) guarantees for the row's gains.

Each cell is a scenario built by stating the truth and the belief apart: a condition changes the
scenario's truth fields (``wind``, ``vehicle``, ``autopilot``, ``cameras``, ``world``, ``faults``)
and/or its ``companion:`` section, never one through the other. It is flown by the product's
pipeline on rendered frames in lockstep (``sitl.perception.fly_rendered``, as the paper's table of
``companion-sitl table --rendered``), for the shipped scenario's whole duration.

A cell reports the final true distance ``d`` against its target — ``χ d*`` of Lemma 1 (eq 23)
for the unknown-normal law over a slope, ``d*`` otherwise — and the minimum clearance (centre to
surface; the air gap is that less the vehicle's radius).

What "unmodelled latency" is here: the camera stamps each frame ``latency_s`` after its exposure
(a ``timestamp_jump`` of the camera for the whole flight, the frames delivered that much later
too, so that no stamp is ahead of its delivery), while the companion is told the stamp is the
exposure (its camera ``latency_s`` 0, ``told_by_truth``'s default).
"""

from __future__ import annotations

import enum
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from companion.control.law import LawKind
from companion.control.terrain import lemma1_chi, steepest_guaranteed_slope_rad
from sitl.faults import Sensor, TimestampJump
from sitl.scenario import (
    Scenario,
    flight_controller_params,
    load_scenario,
    overlaid,
    scenario_from_dict,
    vehicle_params,
)
from sitl.shipped import scenario_path

ROWS = ("exp-flat-floor", "exp-ramp-25", "steps-camera-down", "exp-corner-climb")
# where a slope beyond the gains starts, ahead of the start along the heading: a few seconds of
# level flight at v* first, so that the engagement's transient is over before the slope comes
SLOPE_AHEAD_M = 3.0


class ConditionKind(enum.Enum):
    """What a condition changes."""

    CALM = "calm"
    STEADY_WIND = "steady_wind"
    GUSTS = "gusts"
    HOVER_ERROR = "hover_error"
    DRAG_ERROR = "drag_error"
    BATTERY_SAG = "battery_sag"
    UNMODELLED_LATENCY = "unmodelled_latency"
    SLOPE_BEYOND_GAINS = "slope_beyond_gains"


def guaranteed_slope_rad(scenario: Scenario) -> float:
    """The steepest unknown slope for which (25) of Lemma 1 holds with the scenario's gains and aperture."""
    c = scenario.controller
    return steepest_guaranteed_slope_rad(math.radians(c.apertures[0].theta0_deg), c.k_p, c.k_d)


def ramp_world(
    slope_rad: float, x_start_m: float, ahead_m: float, reach_m: float, seed: int
) -> dict[str, Any]:
    """Ground at z = 0, then a slope of ``slope_rad`` rising toward +x from ``ahead_m`` past ``x_start_m``."""
    x0 = x_start_m + ahead_m
    return {
        "shapes": [
            {
                "kind": "ramp",
                "x0_m": x0,
                "angle_rad": slope_rad,
                "x_min_m": x_start_m - 100.0,
                "x_max_m": x0 + reach_m,
                "seed": seed,
            }
        ]
    }


@dataclass(frozen=True)
class Condition:
    """A named change of a scenario's truth, of what its companion believes, or of both.

    ``value`` is the condition's magnitude: a wind speed (m/s), a gust σ (m/s), a relative error of
    the belief (+0.2: believed 20 % above the truth), a sag fraction, a latency (s), the degrees
    beyond the gains' bound. ``bearing_deg`` is where a steady wind comes from, relative to the
    heading (0: ahead, 180: behind, 90: the right).
    """

    kind: ConditionKind
    value: float = 0.0
    bearing_deg: float = 0.0

    @property
    def label(self) -> str:
        """The column's name: ``wind 2 m/s from ahead``, ``hover throttle +20 %``, ..."""
        k, v = self.kind, self.value
        if k is ConditionKind.CALM:
            return "calm"
        if k is ConditionKind.STEADY_WIND:
            side = {0.0: "ahead", 180.0: "behind", 90.0: "90°"}.get(
                self.bearing_deg, f"{self.bearing_deg:g}°"
            )
            return f"wind {v:g} m/s from {side}"
        if k is ConditionKind.GUSTS:
            return f"gusts σ {v:g} m/s"
        if k is ConditionKind.HOVER_ERROR:
            return f"hover throttle {100 * v:+g} %"
        if k is ConditionKind.DRAG_ERROR:
            return f"drag {100 * v:+g} %"
        if k is ConditionKind.BATTERY_SAG:
            return f"battery sag {100 * v:g} %"
        if k is ConditionKind.UNMODELLED_LATENCY:
            return f"latency +{1000 * v:g} ms"
        return f"slope bound +{v:g}°"

    @property
    def truth_and_belief(self) -> str:
        """What the condition states, in words (the table's legend)."""
        k, v = self.kind, self.value
        if k is ConditionKind.CALM:
            return "the shipped scenario: no wind, the companion told the truth"
        if k is ConditionKind.STEADY_WIND:
            return f"truth: a mean wind of {v:g} m/s blowing from {self.bearing_deg:g}° off the heading"
        if k is ConditionKind.GUSTS:
            return f"truth: isotropic gusts of σ {v:g} m/s (correlation 2 s), no mean wind"
        if k is ConditionKind.HOVER_ERROR:
            return f"belief: the hover throttle {100 * v:+g} % off the autopilot's true one"
        if k is ConditionKind.DRAG_ERROR:
            return f"belief: the rotor drag (estimator and law) {100 * v:+g} % off the airframe's"
        if k is ConditionKind.BATTERY_SAG:
            return f"truth: the thrust per unit throttle falls by {100 * v:g} % over the flight"
        if k is ConditionKind.UNMODELLED_LATENCY:
            return f"truth: frames stamped {1000 * v:g} ms after exposure; belief: stamped at exposure"
        return f"truth: a slope {v:g}° steeper than the steepest (25) covers with the gains"

    def apply(self, data: dict[str, Any], slope_ahead_m: float = SLOPE_AHEAD_M) -> dict[str, Any]:
        """``data`` (a scenario dumped as JSON) with the condition stated in it; the truth it is
        relative to (hover throttle, drag, cameras, gains) is ``data``'s own."""
        k, v = self.kind, self.value
        d = dict(data)
        if k is ConditionKind.CALM:
            return d
        base = Scenario.model_validate(d)
        if k is ConditionKind.STEADY_WIND:
            towards = math.radians(base.initial.yaw_deg + self.bearing_deg)
            # blowing *from* the bearing: the air moves the other way
            mean = [-v * math.cos(towards), -v * math.sin(towards), 0.0]
            d["wind"] = {**d.get("wind", {}), "mean_ned_m_s": [round(x, 12) for x in mean]}
        elif k is ConditionKind.GUSTS:
            d["wind"] = {**d.get("wind", {}), "gust_std_m_s": v}
        elif k is ConditionKind.HOVER_ERROR:
            true_hover = flight_controller_params(base).thrust_curve.true_hover_throttle
            d["autopilot"] = {**d.get("autopilot", {}), "true_hover_throttle": true_hover}
            d["companion"] = _told(d, {"vehicle": {"hover_throttle": true_hover * (1.0 + v)}})
        elif k is ConditionKind.DRAG_ERROR:
            true_drag = vehicle_params(base).rotor_drag_1_s
            believed = true_drag * (1.0 + v)
            d["vehicle"] = {**d.get("vehicle", {}), "rotor_drag_1_s": true_drag}
            d["companion"] = _told(
                d, {"vehicle": {"rotor_drag_1_s": believed}, "law": {"drag_1_s": believed}}
            )
        elif k is ConditionKind.BATTERY_SAG:
            d["vehicle"] = {
                **d.get("vehicle", {}),
                "battery_sag_fraction": v,
                "battery_sag_duration_s": float(d["duration_s"]),
            }
        elif k is ConditionKind.UNMODELLED_LATENCY:
            d["cameras"] = [
                spec.model_dump(mode="json") | {"latency_s": spec.latency_s + v} for spec in base.camera_specs
            ]
            jump = TimestampJump(start_s=0.0, duration_s=None, sensor=Sensor.CAMERA, jump_s=v)
            d["faults"] = [*d.get("faults", []), jump.model_dump(mode="json")]
        elif k is ConditionKind.SLOPE_BEYOND_GAINS:
            slope = guaranteed_slope_rad(base) + math.radians(v)  # the gains are data's
            v_star = float(d["controller"]["v_star_m_s"])
            reach = v_star * float(d["duration_s"]) + 10.0
            x_start = float(d["initial"]["p_ned_m"][0])
            d["world"] = ramp_world(slope, x_start, slope_ahead_m, reach, int(d.get("seed", 0)))
        return d

    def slope_rad(self, base: Scenario) -> float | None:
        """The slope this condition puts under the path (None: the scenario's own terrain)."""
        if self.kind is ConditionKind.SLOPE_BEYOND_GAINS:
            return guaranteed_slope_rad(base) + math.radians(self.value)
        return None


def _told(data: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """The scenario's ``companion:`` mapping with ``over`` laid over it (a config file is refused)."""
    told = data.get("companion")
    if isinstance(told, str):
        raise ValueError("a condition on the belief needs the companion: section as a mapping, not a file")
    return overlaid(told or {}, over)


CONDITIONS: tuple[Condition, ...] = (
    Condition(ConditionKind.CALM),
    *(
        Condition(ConditionKind.STEADY_WIND, speed, bearing)
        for speed in (1.0, 2.0, 3.0)
        for bearing in (0.0, 180.0, 90.0)
    ),
    Condition(ConditionKind.GUSTS, 0.5),
    Condition(ConditionKind.HOVER_ERROR, 0.2),
    Condition(ConditionKind.HOVER_ERROR, -0.2),
    Condition(ConditionKind.DRAG_ERROR, 0.4),
    Condition(ConditionKind.DRAG_ERROR, -0.4),
    Condition(ConditionKind.BATTERY_SAG, 0.15),
    Condition(ConditionKind.UNMODELLED_LATENCY, 0.06),
    Condition(ConditionKind.SLOPE_BEYOND_GAINS, 10.0),
)
BY_LABEL = {c.label: c for c in CONDITIONS}


def shipped_slope_rad(scenario: Scenario) -> float:
    """The slope of a shipped scenario's ramp (0 for anything else): what the first aperture ends on."""
    for shape in scenario.world.get("shapes", []):
        if shape.get("kind") == "ramp":
            if shape.get("angle_rad") is not None:
                return float(shape["angle_rad"])
            return math.atan(float(shape["percent"]) / 100.0)
    return 0.0


def target_d_m(scenario: Scenario, slope_rad: float) -> float:
    """Where ``d`` settles over ``slope_rad``: ``χ d*`` (eq 23) for the unknown-normal law, else ``d*``."""
    c = scenario.controller
    if c.law is LawKind.UNKNOWN_NORMAL and slope_rad > 0.0:
        return c.d_star_m * lemma1_chi(slope_rad, math.radians(c.apertures[0].theta0_deg), c.k_p, c.k_d)
    return c.d_star_m


@dataclass(frozen=True)
class Cell:
    """One cell to fly: a shipped scenario under a condition."""

    scenario: str
    condition: Condition


def cells(scenarios: Sequence[str] | None = None, conditions: Sequence[str] | None = None) -> list[Cell]:
    """The table's cells, row by row (all by default); an unknown column name raises ``KeyError``."""
    names = list(conditions) if conditions else list(BY_LABEL)
    for n in names:
        if n not in BY_LABEL:
            raise KeyError(f"unknown condition {n!r}; known: {', '.join(BY_LABEL)}")
    return [Cell(s, BY_LABEL[n]) for s in (scenarios or ROWS) for n in names]


def cell_scenario(cell: Cell, base: Scenario | None = None, duration_s: float | None = None) -> Scenario:
    """The cell's scenario: the shipped one (shortened to ``duration_s`` if given) with its condition
    stated (validated, named after both)."""
    base = base or load_scenario(scenario_path(cell.scenario))
    data = base.model_dump(mode="json")
    if duration_s is not None:
        data["duration_s"] = duration_s
        if base.settle_time_s >= duration_s:
            data["settle_after_s"] = None  # its last 40 %
    data = cell.condition.apply(data)
    data["name"] = f"{base.name} / {cell.condition.label}"
    return scenario_from_dict(data, f"{cell.scenario} ({cell.condition.label})")


def fly_cell(cell: Cell, duration_s: float | None = None) -> dict[str, Any]:
    """Fly one cell rendered in lockstep (for the shipped duration unless ``duration_s``); its JSON row."""
    row: dict[str, Any] = {
        "scenario": cell.scenario,
        "condition": cell.condition.label,
        "kind": cell.condition.kind.value,
        "value": cell.condition.value,
        "states": cell.condition.truth_and_belief,
    }
    base = load_scenario(scenario_path(cell.scenario))
    slope = cell.condition.slope_rad(base)
    target = target_d_m(base, shipped_slope_rad(base) if slope is None else slope)
    from sitl.perception import fly_rendered

    scenario = cell_scenario(cell, base, duration_s)
    t0 = time.perf_counter()
    result = fly_rendered(scenario)
    r = result.report
    # where it ended, and how fast over the ground: what explains a final d far off, or none
    p_end = [round(float(x), 3) for x in result.log.p_ned_m[-1]] if len(result.log) else None
    v_end = [round(float(x), 3) for x in result.log.v_ned_m_s[-1]] if len(result.log) else None
    final = r["final_d_m"] if math.isfinite(r["final_d_m"]) else None  # JSON has no infinity
    return row | {
        "d_star_m": r["d_star_m"],
        "target_d_m": target,
        "slope_deg": None if slope is None else math.degrees(slope),
        "final_d_m": final,  # None: no surface along the first aperture at the end
        "final_d_rel_err": None if final is None else final / target - 1.0,
        "min_clearance_m": r["min_clearance_m"],
        "vehicle_radius_m": r["vehicle_radius_m"],
        "collided": r["collided"],
        "final_p_ned_m": p_end,
        "final_v_ned_m_s": v_end,
        "duration_s": r["duration_s"],
        "wall_s": round(time.perf_counter() - t0, 1),
        "events": [e.get("event") for e in r["events"]],
    }


def fly_cells(
    todo: Sequence[Cell],
    jobs: int = 1,
    note: Callable[[dict[str, Any]], None] | None = None,
    duration_s: float | None = None,
) -> list[dict[str, Any]]:
    """Every cell flown (``jobs`` at a time on a process pool), in ``todo``'s order, each for the
    shipped scenario's duration or ``duration_s``."""
    results: list[dict[str, Any]] = []
    if jobs <= 1:
        for c in todo:
            results.append(fly_cell(c, duration_s))
            if note:
                note(results[-1])
        return results
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for r in pool.map(fly_cell, todo, [duration_s] * len(todo)):
            results.append(r)
            if note:
                note(r)
    return results


def cell_text(r: dict[str, Any]) -> str:
    """A cell as the table shows it: ``1.506 (+0.4 %) / 0.823``, or why there is none."""
    clearance = f"{r['min_clearance_m']:.3f}"
    if r["collided"]:
        return f"**collided** / {clearance}"
    if r["final_d_m"] is None:
        return f"no surface under the aperture / {clearance}"
    return f"{r['final_d_m']:.3f} ({100 * r['final_d_rel_err']:+.1f} %) / {clearance}"


def table(results: Sequence[dict[str, Any]]) -> str:
    """The table as markdown: a line per scenario, a column per condition, then the legend."""
    labels = list(dict.fromkeys(r["condition"] for r in results))
    by = {(r["scenario"], r["condition"]): r for r in results}
    scenarios = list(dict.fromkeys(r["scenario"] for r in results))
    lines = [
        "| scenario | target d (m) |" + "".join(f" {lab} |" for lab in labels),
        "|---|---|" + "---|" * len(labels),
    ]
    for s in scenarios:
        # the scenario's own target (a slope condition has its own, in the legend)
        own = [by[s, lab] for lab in labels if (s, lab) in by and by[s, lab].get("slope_deg") is None]
        target = f"{own[0]['target_d_m']:.3f}" if own else "–"
        lines.append(
            f"| {s} | {target} |"
            + "".join(f" {cell_text(by[s, lab]) if (s, lab) in by else '–'} |" for lab in labels)
        )
    lines += ["", "Each cell: final d (m) (its error against the target) / minimum clearance (m)."]
    lines += [f"- {lab}: {BY_LABEL[lab].truth_and_belief}" for lab in labels if lab in BY_LABEL]
    slopes = {r["scenario"]: r["slope_deg"] for r in results if r.get("slope_deg") is not None}
    if slopes:
        lines.append(
            "- slope flown (target χ d* for the unknown-normal law): "
            + ", ".join(f"{s} {a:.1f}°" for s, a in slopes.items())
        )
    return "\n".join(lines) + "\n"


def summary(results: Sequence[dict[str, Any]]) -> str:
    """One line: cells flown, collisions, within 10 % of the target, the smallest air gap."""
    flown = list(results)
    collided = sum(r["collided"] for r in flown)
    within = sum(
        not r["collided"] and r["final_d_rel_err"] is not None and abs(r["final_d_rel_err"]) <= 0.10
        for r in flown
    )
    gap = min((r["min_clearance_m"] - r["vehicle_radius_m"] for r in flown), default=math.nan)
    return (
        f"{len(flown)} cells flown, {collided} collided, "
        f"{within} within 10 % of the target d, smallest air gap {gap:.3f} m"
    )
