"""Gain search: lockstep SITL flights of candidate gain sets over a spec's variations, scored and ranked.

``companion tune gains SPEC.yaml``. A spec names a base scenario, candidate gain sets (a grid and/or
a list), the variations each candidate flies (slopes, forward speeds, flow noise, a measurement
latency, a hover-throttle error, seeds: their product), scoring weights and a held-back set of
scenarios. Each (candidate, variation) is one seeded, deterministic lockstep flight of the oracle
controller (the law fed exact flows), so the ranking is the same whether the flights run in this
process, on a process pool or on a Ray cluster: results are gathered by index, never by arrival.
A measurement latency is flown by ``CampaignController``, which feeds the law the oracle's flows
``latency_s`` late; it also counts the setpoints that the tilt or thrust limits changed.

Scores, per candidate over its variations (lower is better)::

    score = w_clearance · max(0, 1 − min clearance / d*)      (the worst flight)
          + w_rms       · mean(RMS of d − d* after settle_after_s) / d*   (the report's rms_d_err_m)
          + w_settling  · mean(settling time) / duration
          + w_saturation · mean(fraction of setpoints tilt- or thrust-limited)

A collided flight counts as the worst of each term (clearance 0, RMS error d*, never settled). A
candidate that collided anywhere ranks after every candidate that did not (by its collision count,
then its score); ties go to the lower candidate index. Candidates whose ``kD/kP`` lies outside
Lemma 1's bounds (eq 25) for one of the spec's slopes are marked (not dropped). The best candidate
is the first ranked one that never collided and is inside the bounds; it then flies the held-back
scenarios.

Settling time: from when ``|d − d_target| / d_target`` stays below the band (5 %) to the end of the
flight, with ``d_target = χ d*`` of Lemma 1 (eq 23) for the unknown-normal law on the slope under
the aperture, ``d*`` for the known-normal law, and the pseudo-distance against ``d*`` for the
multi-aperture law.
"""

from __future__ import annotations

import csv
import enum
import importlib
import io
import itertools
import json
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Annotated, Any, Protocol, TextIO, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from companion.config import field_path, read_yaml
from companion.control.law import LawKind
from companion.control.setpoint import ThrustModel
from companion.control.terrain import lemma1_chi, lemma1_holds, steepest_guaranteed_slope_rad
from companion.errors import CompanionError, ConfigError
from companion.geometry import Vec3
from sitl.lockstep import (
    ControllerOutput,
    FlightLog,
    Observation,
    OracleController,
    aperture_axes,
    flight_controller_params,
    fly,
)
from sitl.oracle import OracleFlow
from sitl.scenario import Scenario, load_scenario, scenario_from_dict
from sitl.shipped import resolve_scenario
from sitl.world import World

CHUNK_TIMEOUT_S = 600.0  # no chunk of flights finishing for this long stops the campaign


class CampaignError(CompanionError):
    """A gain campaign could not run (a missing optional dependency, a worker that stopped answering)."""


# --------------------------------------------------------------------------------------------- spec


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Positive = Annotated[float, Field(gt=0.0)]
NonNegative = Annotated[float, Field(ge=0.0)]
GAIN_NAMES = ("k_p", "k_d", "k_v", "k_vi", "k_d2", "k_z_1_s", "vi_max_n", "drag_1_s")


class GainSet(_Strict):
    """One candidate: the gains it sets (the base scenario's value for the others), as in ``controller``."""

    k_p: Positive | None = None
    k_d: Positive | None = None
    k_v: Positive | None = None
    k_vi: NonNegative | None = None
    k_d2: NonNegative | None = None
    k_z_1_s: Positive | None = None
    vi_max_n: NonNegative | None = None
    drag_1_s: NonNegative | None = None

    def values(self) -> dict[str, float]:
        """The gains this set gives, by name."""
        return {k: v for k, v in self.model_dump().items() if v is not None}


class GainGrid(_Strict):
    """A grid of candidates: every combination of the listed values (in this field order)."""

    k_p: list[Positive] | None = Field(default=None, min_length=1)
    k_d: list[Positive] | None = Field(default=None, min_length=1)
    k_v: list[Positive] | None = Field(default=None, min_length=1)
    k_vi: list[NonNegative] | None = Field(default=None, min_length=1)
    k_d2: list[NonNegative] | None = Field(default=None, min_length=1)
    k_z_1_s: list[Positive] | None = Field(default=None, min_length=1)
    vi_max_n: list[NonNegative] | None = Field(default=None, min_length=1)
    drag_1_s: list[NonNegative] | None = Field(default=None, min_length=1)

    def sets(self) -> list[GainSet]:
        """The grid's candidates, the last field varying fastest."""
        axes = {k: v for k, v in self.model_dump().items() if v is not None}
        if not axes:
            return []
        return [GainSet(**dict(zip(axes, combo, strict=True))) for combo in itertools.product(*axes.values())]


Slope = Annotated[float, Field(ge=0.0, lt=80.0)]
Speed = Annotated[float, Field(gt=0.0, le=20.0)]
Latency = Annotated[float, Field(ge=0.0, le=1.0)]
HoverError = Annotated[float, Field(gt=-0.5, lt=0.5)]


class VariationsSpec(_Strict):
    """What every candidate flies: the product of the listed values (an axis not listed: the base's).

    ``slopes_deg`` replaces the base world with ground at z = 0 and a ramp rising toward +x from
    ``ramp_x0_m`` ahead of the start (0°: flat ground); ``speeds_m_s`` sets v* and the initial
    velocity along the heading; ``flow_noise_max_1_s`` the oracle's bounded flow noise;
    ``latency_s`` delays the flows the law is fed; ``hover_throttle_error`` is the companion's
    relative error on the hover throttle (it believes ``true · (1 + error)``); ``seeds`` the
    scenario's seed.
    """

    slopes_deg: list[Slope] | None = Field(default=None, min_length=1)
    ramp_x0_m: float = Field(default=2.0, ge=0.0, le=1000.0)
    speeds_m_s: list[Speed] | None = Field(default=None, min_length=1)
    flow_noise_max_1_s: list[NonNegative] | None = Field(default=None, min_length=1)
    latency_s: list[Latency] | None = Field(default=None, min_length=1)
    hover_throttle_error: list[HoverError] | None = Field(default=None, min_length=1)
    seeds: list[Annotated[int, Field(ge=0)]] | None = Field(default=None, min_length=1)


class HeldBackSpec(_Strict):
    """A scenario the best candidate flies after the campaign: a name or path (default: the base),
    optionally varied like a campaign flight, for its own duration unless one is given."""

    scenario: str | None = None
    slope_deg: Slope | None = None
    speed_m_s: Speed | None = None
    flow_noise_max_1_s: NonNegative | None = None
    latency_s: Latency | None = None
    hover_throttle_error: HoverError | None = None
    seed: Annotated[int, Field(ge=0)] | None = None
    duration_s: Positive | None = None


class ScoringSpec(_Strict):
    """The weights of the score's terms and the settling band."""

    clearance: NonNegative = 1.0
    rms: NonNegative = 1.0
    settling: NonNegative = 0.5
    saturation: NonNegative = 1.0
    settle_band: float = Field(default=0.05, gt=0.0, lt=1.0)


class GainSpec(_Strict):
    """A gain campaign: ``companion tune gains SPEC.yaml``."""

    name: str = Field(min_length=1)
    description: str = ""
    base_scenario: str = Field(min_length=1)
    duration_s: float | None = Field(default=None, gt=0.0, le=3600.0)  # default: the base's
    settle_after_s: float | None = Field(default=None, ge=0.0)  # RMS error counted after this
    grid: GainGrid | None = None
    candidates: list[GainSet] = Field(default_factory=list)
    variations: VariationsSpec = VariationsSpec()
    held_back: list[HeldBackSpec] = Field(default_factory=list)
    scoring: ScoringSpec = ScoringSpec()

    @model_validator(mode="after")
    def _some_candidate(self) -> GainSpec:
        if not self.candidate_sets():
            raise ValueError("name at least one candidate: a non-empty grid or a candidates list")
        if (
            self.duration_s is not None
            and self.settle_after_s is not None
            and self.settle_after_s >= self.duration_s
        ):
            raise ValueError(
                f"settle_after_s ({self.settle_after_s}) must be less than duration_s ({self.duration_s})"
            )
        return self

    def candidate_sets(self) -> list[GainSet]:
        """The candidates in index order: the list first, then the grid."""
        return [*self.candidates, *(self.grid.sets() if self.grid is not None else [])]


def spec_from_dict(data: Any, source: str = "<spec>") -> GainSpec:
    """Validate ``data`` as a gain spec; the first bad field is named in the ``ConfigError``."""
    if not isinstance(data, dict):
        raise ConfigError(source, "", f"a gain spec must be a mapping, got {type(data).__name__}")
    try:
        return GainSpec.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        msg = str(first["msg"]).removeprefix("Value error, ")
        raise ConfigError(source, field_path(tuple(first["loc"])), msg) from None


def load_spec(path: str | Path) -> GainSpec:
    """Read and validate a gain spec YAML file."""
    return spec_from_dict(read_yaml(path, "gain spec"), str(path))


# ------------------------------------------------------------------------------------- the flights


@dataclass(frozen=True)
class Variation:
    """One point of the variations' product (None: the base scenario's)."""

    slope_deg: float | None = None
    speed_m_s: float | None = None
    flow_noise_max_1_s: float | None = None
    latency_s: float = 0.0
    hover_throttle_error: float | None = None
    seed: int | None = None

    @property
    def label(self) -> str:
        """A short name: ``slope 20° v 0.45 noise 0.03 lat 80 ms hover +5 % seed 1``."""
        return self.label_of(
            ("slope_deg", "speed_m_s", "flow_noise_max_1_s", "latency_s", "hover_throttle_error", "seed")
        )

    def label_of(self, names: Sequence[str]) -> str:
        """The label with only the fields ``names`` (those that vary across a campaign, say)."""
        words = (_LABEL_OF[name](x) for name in names if (x := getattr(self, name)) is not None)
        return " ".join(w for w in words if w) or "base"


_LABEL_OF: dict[str, Callable[[Any], str]] = {  # a field's words in a label (a field None: none)
    "slope_deg": lambda x: f"slope {x:g}°",
    "speed_m_s": lambda x: f"v {x:g}",
    "flow_noise_max_1_s": lambda x: f"noise {x:g}",
    "latency_s": lambda x: f"lat {1000 * x:g} ms" if x > 0.0 else "",
    "hover_throttle_error": lambda x: f"hover {100 * x:+g} %",
    "seed": lambda x: f"seed {x}",
}


def short_labels(variations: Sequence[Variation]) -> list[str]:
    """Each variation's label with only the fields that differ between them."""
    names = [f.name for f in fields(Variation) if len({getattr(v, f.name) for v in variations}) > 1]
    return [v.label_of(names) for v in variations]


def variations_of(spec: VariationsSpec) -> list[Variation]:
    """The product of the spec's variation axes, the last axis (seeds) varying fastest."""
    axes: list[Sequence[Any]] = [
        spec.slopes_deg or [None],
        spec.speeds_m_s or [None],
        spec.flow_noise_max_1_s or [None],
        spec.latency_s or [0.0],
        spec.hover_throttle_error or [None],
        spec.seeds or [None],
    ]
    return [Variation(*combo) for combo in itertools.product(*axes)]


def _ramp_world(
    slope_deg: float, x_start_m: float, ramp_x0_m: float, reach_m: float, seed: int
) -> dict[str, Any]:
    """Ground at z = 0, with a ramp rising toward +x from ``ramp_x0_m`` ahead of the start (0°: flat)."""
    if slope_deg == 0.0:
        half = abs(x_start_m) + reach_m + 100.0
        return {"shapes": [{"kind": "flat_ground", "half_size_m": half, "seed": seed}]}
    x0 = x_start_m + ramp_x0_m
    return {
        "shapes": [
            {
                "kind": "ramp",
                "x0_m": x0,
                "angle_rad": math.radians(slope_deg),
                "x_min_m": x_start_m - 100.0,
                "x_max_m": x0 + reach_m + 100.0,
                "seed": seed,
            }
        ]
    }


def varied_scenario(
    base: dict[str, Any],
    variation: Variation,
    gains: GainSet | dict[str, float],
    *,
    ramp_x0_m: float = 2.0,
    duration_s: float | None = None,
    settle_after_s: float | None = None,
    source: str = "<spec>",
) -> Scenario:
    """The base scenario (a dict) flown with ``variation`` and ``gains``: a validated ``Scenario``."""
    d = json.loads(json.dumps(base))  # a deep copy of plain data
    if duration_s is not None:
        d["duration_s"] = duration_s
    if settle_after_s is not None:
        d["settle_after_s"] = settle_after_s
    elif d.get("settle_after_s") is not None and d["settle_after_s"] >= d["duration_s"]:
        d["settle_after_s"] = None  # a shortened flight: the default, its last 40 %
    c = d["controller"]
    c.update(gains.values() if isinstance(gains, GainSet) else gains)
    yaw = math.radians(d["initial"].get("yaw_deg", 0.0))
    speed = variation.speed_m_s
    if speed is not None:
        c["v_star_m_s"] = speed
        d["initial"]["v_ned_m_s"] = [speed * math.cos(yaw), speed * math.sin(yaw), 0.0]
    if variation.slope_deg is not None:
        if abs(yaw) > 1e-9:
            raise ConfigError(
                source, "variations.slopes_deg", "the ramp rises toward +x: the base must head north"
            )
        v_star = float(c["v_star_m_s"])
        reach = 2.0 * v_star * float(d["duration_s"]) + 10.0
        seed = int(d.get("seed", 0)) if variation.seed is None else variation.seed
        d["world"] = _ramp_world(
            variation.slope_deg, float(d["initial"]["p_ned_m"][0]), ramp_x0_m, reach, seed
        )
    if variation.flow_noise_max_1_s is not None:
        c["flow_noise_max_1_s"] = variation.flow_noise_max_1_s
    if variation.seed is not None:
        d["seed"] = variation.seed
    if variation.hover_throttle_error is not None:
        true_hover = flight_controller_params(
            scenario_from_dict(base, source)
        ).thrust_curve.true_hover_throttle
        believed = true_hover * (1.0 + variation.hover_throttle_error)
        if not 0.0 < believed < 1.0:
            raise ConfigError(
                source, "variations.hover_throttle_error", f"a believed hover throttle of {believed:.3f}"
            )
        d.setdefault("autopilot", {})["true_hover_throttle"] = true_hover
        c["hover_throttle"] = believed
    # the gains are judged as they are, not as the product's slope schedule lowers them where they do
    # not cover the slope: it rescues a candidate beyond Lemma 1's bounds, which the ranking must see
    told = d.get("companion")
    if told is None or isinstance(told, dict):
        told = dict(told or {})
        told["slope"] = {**told.get("slope", {}), "schedule": False}
        d["companion"] = told
    return scenario_from_dict(d, f"{source} ({variation.label})")


class DelayedFlows:
    """An oracle's flows as the law gets them ``latency_s`` late (linear between updates).

    Stands in for ``sitl.oracle.OracleFlow`` (``flows_and_probes``): the probes (what the report
    logs) are the current ones; the flows are those of ``latency_s`` before ``now_s``, which the
    controller sets before each update. Before the flight has lasted ``latency_s`` the first flows
    are held.
    """

    def __init__(self, inner: Any, latency_s: float) -> None:
        self.inner = inner
        self.latency_s = latency_s
        self.now_s = 0.0
        self._history: deque[tuple[float, list[Vec3]]] = deque()

    def delayed(self, t_s: float, flows: list[Vec3]) -> list[Vec3]:
        """Record ``flows`` measured at ``t_s``; the flows of ``t_s − latency_s``."""
        if self._history and self._history[-1][0] == t_s:
            self._history.pop()  # a second cast in the same update replaces the first
        self._history.append((t_s, [np.array(w, dtype=np.float64) for w in flows]))
        t_want = t_s - self.latency_s
        while len(self._history) > 1 and self._history[1][0] <= t_want:
            self._history.popleft()
        t0, w0 = self._history[0]
        if len(self._history) == 1 or t_want <= t0:
            return [w.copy() for w in w0]
        t1, w1 = self._history[1]
        a = (t_want - t0) / (t1 - t0)
        return [(1.0 - a) * x + a * y for x, y in zip(w0, w1, strict=True)]

    def flows_and_probes(
        self, p_ned_m: ArrayLike, v_ned_m_s: ArrayLike
    ) -> tuple[list[Vec3], NDArray[np.intp], NDArray[np.float64]]:
        """The delayed flows and the current probes."""
        flows, facets, ranges = self.inner.flows_and_probes(p_ned_m, v_ned_m_s)
        return self.delayed(self.now_s, flows), facets, ranges


class CampaignController:
    """The oracle controller, its flows ``latency_s`` late, counting the saturated setpoints.

    Latency is supported for the laws that cast one fixed set of apertures (unknown normal,
    multi-aperture); the known-normal law realigns its aperture each update and is flown without.
    """

    def __init__(
        self, scenario: Scenario, world: World, thrust_model: ThrustModel, latency_s: float = 0.0
    ) -> None:
        self.inner = OracleController(scenario, world, thrust_model)
        self.delay: DelayedFlows | None = None
        if latency_s > 0.0:
            if scenario.controller.law is LawKind.KNOWN_NORMAL:
                raise CampaignError("a measurement latency needs a fixed aperture: not the known-normal law")
            self.delay = DelayedFlows(self.inner.oracle, latency_s)
            # a duck-typed stand-in: the controller only calls ``flows_and_probes`` on it
            self.inner.oracle = cast("OracleFlow", self.delay)
        self.updates = 0
        self.saturated = 0

    def update(self, obs: Observation) -> ControllerOutput:
        """The oracle's update on the delayed flows."""
        if self.delay is not None:
            self.delay.now_s = obs.t_s
        out = self.inner.update(obs)
        self.updates += 1
        self.saturated += int(out.setpoint.saturated)
        return out


@dataclass(frozen=True)
class FlightJob:
    """One flight of the campaign: which candidate, which variation (or held-back index), the scenario."""

    candidate: int
    variation: int
    scenario: Scenario  # pydantic: pickles to any worker
    latency_s: float = 0.0
    settle_band: float = 0.05


@dataclass(frozen=True)
class FlightMetrics:
    """What the score needs of one flight."""

    candidate: int
    variation: int
    scenario: str
    collided: bool
    min_clearance_m: float
    rms_d_err_m: float
    settling_time_s: float  # inf: never settled
    saturated_frac: float
    final_d_m: float
    target_d_m: float  # the distance the law converges to at the end (Lemma 1's χ d*)
    duration_s: float
    d_star_m: float


def alpha_e_tilde_rad(eta_ned: ArrayLike, axis_ned: ArrayLike) -> float:
    """The tilt ``α̃e`` between a plane's normal ``η`` (into the surface) and the observation axis."""
    c = float(np.clip(np.dot(eta_ned, axis_ned), -1.0, 1.0))
    return math.acos(c)


def _targets(scenario: Scenario, log: FlightLog) -> NDArray[np.float64]:
    """The distance each logged sample converges to: χ d* on the facet the aperture sees (eq 23)."""
    c = scenario.controller
    n = len(log.t_s)
    if c.law is not LawKind.UNKNOWN_NORMAL or n == 0:
        return np.full(n, c.d_star_m)
    world = World.from_dict(scenario.world)
    axis = aperture_axes(scenario)[0]
    theta0 = math.radians(c.apertures[0].theta0_deg)
    p = np.array(log.p_ned_m, dtype=np.float64).reshape(n, 3)
    facets, _ = world.raycast(p, np.broadcast_to(axis, p.shape))
    chi: dict[int, float] = {}
    out = np.full(n, math.nan)
    for k, f in enumerate(facets.tolist()):
        if f < 0:
            continue
        if f not in chi:
            a = alpha_e_tilde_rad(-world.facets[f].normal_ned, axis)
            chi[f] = lemma1_chi(a, theta0, c.k_p, c.k_d)
        out[k] = chi[f] * c.d_star_m
    return out


def settling_time_s(t_s: ArrayLike, d_m: ArrayLike, target_m: ArrayLike, band: float) -> float:
    """The time from which ``|d − target| / target`` stays below ``band`` to the end; inf if it never does."""
    t = np.asarray(t_s, dtype=np.float64)
    d = np.asarray(d_m, dtype=np.float64)
    target = np.asarray(target_m, dtype=np.float64)
    if t.size == 0:
        return math.inf
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = (target > 0.0) & (np.abs(d - target) < band * target)
    if not ok[-1]:
        return math.inf
    bad = np.flatnonzero(~ok)
    return float(t[0]) if bad.size == 0 else float(t[bad[-1] + 1])


def fly_job(job: FlightJob) -> FlightMetrics:
    """Fly one job (in whichever process runs it) and reduce it to its metrics."""
    made: list[CampaignController] = []

    def make(scenario: Scenario, world: World, thrust_model: ThrustModel) -> CampaignController:
        controller = CampaignController(scenario, world, thrust_model, job.latency_s)
        made.append(controller)
        return controller

    scenario = job.scenario
    result = fly(scenario, make_controller=make)
    r, log = result.report, result.log
    c = scenario.controller
    targets = _targets(scenario, log)
    if c.law is LawKind.MULTI_APERTURE:
        d = np.array(log.true_pseudo_d_m, dtype=np.float64)
    else:
        d = np.array(log.d_m, dtype=np.float64)
    collided = bool(r["collided"])
    settle = math.inf if collided else settling_time_s(log.t_s, d, targets, job.settle_band)
    ctrl = made[0]
    return FlightMetrics(
        candidate=job.candidate,
        variation=job.variation,
        scenario=str(r["scenario"]),
        collided=collided,
        min_clearance_m=float(r["min_clearance_m"]),
        rms_d_err_m=float(r["rms_d_err_m"]),
        settling_time_s=settle,
        saturated_frac=ctrl.saturated / ctrl.updates if ctrl.updates else 0.0,
        final_d_m=float(r["final_d_m"]),
        target_d_m=float(targets[-1]) if targets.size else math.nan,
        duration_s=float(scenario.duration_s),
        d_star_m=float(c.d_star_m),
    )


def fly_chunk(jobs: Sequence[FlightJob]) -> list[FlightMetrics]:
    """Fly several jobs in a row (one task for a worker: less overhead per flight)."""
    return [fly_job(j) for j in jobs]


# ------------------------------------------------------------------------------------------ runners


Done = Callable[[int], None]  # told how many more flights finished


class FlightRunner(Protocol):
    """Where the flights run: ``run`` returns the metrics in the jobs' order, whatever order they end in."""

    name: str

    def run(self, jobs: Sequence[FlightJob], done: Done) -> list[FlightMetrics]:
        """Fly every job."""
        ...


def _chunks(jobs: Sequence[FlightJob], workers: int) -> list[list[FlightJob]]:
    """The jobs in consecutive chunks, about four per worker, at most 16 flights each."""
    size = max(1, min(16, len(jobs) // (4 * max(workers, 1))))
    return [list(jobs[i : i + size]) for i in range(0, len(jobs), size)]


class SerialRunner:
    """Every flight in this process, one after the other."""

    name = "serial"

    def run(self, jobs: Sequence[FlightJob], done: Done) -> list[FlightMetrics]:
        """Fly every job here."""
        out = []
        for job in jobs:
            out.append(fly_job(job))
            done(1)
        return out


class PoolRunner:
    """A local process pool (``concurrent.futures.ProcessPoolExecutor``), ``workers`` processes."""

    def __init__(self, workers: int | None = None) -> None:
        self.workers = workers or os.cpu_count() or 1
        self.name = f"process pool ({self.workers} workers)"

    def run(self, jobs: Sequence[FlightJob], done: Done) -> list[FlightMetrics]:
        """Fly the jobs in chunks on the pool; gather by chunk index."""
        chunks = _chunks(jobs, self.workers)
        results: list[list[FlightMetrics] | None] = [None] * len(chunks)
        with ProcessPoolExecutor(max_workers=self.workers) as pool:
            index: dict[Future[list[FlightMetrics]], int] = {
                pool.submit(fly_chunk, chunk): i for i, chunk in enumerate(chunks)
            }
            pending = set(index)
            try:
                while pending:
                    finished, pending = wait(pending, timeout=CHUNK_TIMEOUT_S, return_when=FIRST_COMPLETED)
                    if not finished:
                        raise CampaignError(
                            f"no flight finished in {CHUNK_TIMEOUT_S:.0f} s on the process pool"
                        )
                    for fut in finished:
                        results[index[fut]] = fut.result()
                        done(len(chunks[index[fut]]))
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)  # Ctrl-C or a failure: drop the rest
                raise
        return [m for chunk in results if chunk is not None for m in chunk]


class RayRunner:
    """A Ray cluster at ``address`` (``local``: start a single-node Ray here with ``workers`` CPUs).

    Every node needs this package installed (``pip install 'flight-companion[ray]'``). A Ray
    already initialised in this process is used as it is, and left running.
    """

    def __init__(self, address: str, workers: int | None = None) -> None:
        self.address = address
        self.workers = workers or os.cpu_count() or 1
        self.name = f"ray ({address})"

    def run(self, jobs: Sequence[FlightJob], done: Done) -> list[FlightMetrics]:
        """Fly the jobs in chunks as Ray tasks; gather by chunk index."""
        try:
            ray = importlib.import_module("ray")
        except ImportError:
            raise CampaignError(
                "--ray needs Ray: pip install 'flight-companion[ray]' (or 'ray>=2.40,<3')"
            ) from None
        started = False
        if not ray.is_initialized():
            if self.address == "local":
                ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=self.address, log_to_driver=False)
            started = True
        try:
            remote = ray.remote(num_cpus=1)(fly_chunk)
            workers = int(ray.cluster_resources().get("CPU", self.workers))
            chunks = _chunks(jobs, workers)
            refs = [remote.remote(chunk) for chunk in chunks]
            index = {ref: i for i, ref in enumerate(refs)}
            results: list[list[FlightMetrics] | None] = [None] * len(chunks)
            pending = list(refs)
            while pending:
                finished, pending = ray.wait(pending, num_returns=1, timeout=CHUNK_TIMEOUT_S)
                if not finished:
                    raise CampaignError(
                        f"no flight finished in {CHUNK_TIMEOUT_S:.0f} s on Ray at {self.address}"
                    )
                for ref in finished:
                    i = index[ref]
                    results[i] = ray.get(ref, timeout=CHUNK_TIMEOUT_S)
                    done(len(chunks[i]))
            return [m for chunk in results if chunk is not None for m in chunk]
        finally:
            if started:
                ray.shutdown()


def make_runner(ray_address: str | None = None, workers: int | None = None) -> FlightRunner:
    """Ray at ``ray_address`` if given, else a process pool (``workers == 1``: this process)."""
    if ray_address:
        return RayRunner(ray_address, workers)
    if workers == 1:
        return SerialRunner()
    return PoolRunner(workers)


class Progress:
    """The campaign's progress on a stream: a bar rewritten in place on a terminal, else plain lines
    every 10 %."""

    def __init__(
        self, total: int, stream: TextIO | None = None, tty: bool | None = None, label: str = ""
    ) -> None:
        self.total = total
        self.count = 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.label = label or "flights"
        self.t0 = time.perf_counter()
        self._next_line = 0.1

    def __call__(self, n: int) -> None:
        self.count = min(self.total, self.count + n)
        frac = self.count / self.total if self.total else 1.0
        elapsed = time.perf_counter() - self.t0
        eta = elapsed * (1.0 - frac) / frac if frac > 0 else math.inf
        text = (
            f"{self.label}: {self.count}/{self.total} ({100 * frac:.0f} %), {elapsed:.1f} s, eta {eta:.0f} s"
        )
        if self.tty:
            filled = round(30 * frac)
            print(f"\r[{'#' * filled}{'-' * (30 - filled)}] {text}", end="", file=self.stream, flush=True)
            if self.count >= self.total:
                print(file=self.stream, flush=True)
        elif frac + 1e-12 >= self._next_line or self.count >= self.total:
            print(text, file=self.stream, flush=True)
            while self._next_line <= frac + 1e-12:
                self._next_line += 0.1


# ----------------------------------------------------------------------------------------- scoring


class Lemma1Status(enum.Enum):
    """Where a candidate's ``kD/kP`` lies against Lemma 1's bounds (eq 25) on the spec's slopes."""

    INSIDE = "inside"
    OUTSIDE = "outside"
    NOT_APPLICABLE = "n/a"  # the multi-aperture law: (25) is a single-aperture bound


@dataclass(frozen=True)
class Candidate:
    """A candidate gain set as flown: its full gains and its place against Lemma 1."""

    index: int
    gains: dict[str, float]  # every gain of GAIN_NAMES, the base's where the candidate sets none
    varied: dict[str, float]  # those the candidate sets
    lemma1: Lemma1Status
    outside_slopes_deg: tuple[float, ...]  # the spec's slopes on which (25) fails
    steepest_guaranteed_deg: float  # the steepest unknown slope (25) still covers

    @property
    def label(self) -> str:
        """``k_p=24 k_d=7.2``."""
        return " ".join(f"{k}={v:g}" for k, v in self.varied.items()) or "base gains"


@dataclass(frozen=True)
class CandidateScore:
    """A candidate's score over its variations (lower is better) and its terms."""

    index: int
    rank: int
    flights: int
    collisions: int
    min_clearance_m: float
    rms_d_err_m: float  # mean over the flights that did not collide (nan: none)
    settling_time_s: float  # mean, a flight that never settled counting its duration
    saturated_frac: float
    score: float
    terms: dict[str, float]


def lemma1_marks(
    gains: dict[str, float], law: LawKind, theta0_rad: float, slopes_rad: Sequence[float]
) -> tuple[Lemma1Status, tuple[float, ...], float]:
    """``(status, slopes where (25) fails (deg), steepest guaranteed slope (deg))`` for ``kD/kP``."""
    k_p, k_d = gains["k_p"], gains["k_d"]
    steepest = math.degrees(steepest_guaranteed_slope_rad(theta0_rad, k_p, k_d))
    if law is LawKind.MULTI_APERTURE:
        return Lemma1Status.NOT_APPLICABLE, (), steepest
    if law is LawKind.KNOWN_NORMAL:  # realigned on the true normal: α̃e = 0
        return Lemma1Status.INSIDE, (), math.degrees(math.pi / 2 - theta0_rad)
    bad = tuple(
        round(math.degrees(a), 6) for a in slopes_rad if a > 0.0 and not lemma1_holds(a, theta0_rad, k_p, k_d)
    )
    return (Lemma1Status.OUTSIDE if bad else Lemma1Status.INSIDE), bad, steepest


def score_candidates(
    flights: Sequence[FlightMetrics], n_candidates: int, weights: ScoringSpec
) -> list[CandidateScore]:
    """Scores by candidate, ranked: never-collided first by score, then by collisions; ties by index."""
    by: dict[int, list[FlightMetrics]] = {i: [] for i in range(n_candidates)}
    for m in flights:
        by[m.candidate].append(m)
    rows = []
    for i in range(n_candidates):
        ms = by[i]
        if not ms:
            raise CampaignError(f"candidate {i} flew no flight")
        collisions = sum(m.collided for m in ms)
        min_clear = min(m.min_clearance_m for m in ms)
        d_star = ms[0].d_star_m
        clean = [m.rms_d_err_m for m in ms if not m.collided and math.isfinite(m.rms_d_err_m)]
        rms = float(np.mean(clean)) if clean else math.nan
        rms_term = float(
            np.mean(
                [
                    1.0 if m.collided or not math.isfinite(m.rms_d_err_m) else m.rms_d_err_m / m.d_star_m
                    for m in ms
                ]
            )
        )
        settle = [m.duration_s if not math.isfinite(m.settling_time_s) else m.settling_time_s for m in ms]
        settle_term = float(np.mean([s / m.duration_s for s, m in zip(settle, ms, strict=True)]))
        sat = float(np.mean([m.saturated_frac for m in ms]))
        terms = {
            "clearance": max(0.0, 1.0 - (0.0 if collisions else min_clear) / d_star),
            "rms": rms_term,
            "settling": settle_term,
            "saturation": sat,
        }
        score = sum(getattr(weights, term) * value for term, value in terms.items())
        rows.append((i, len(ms), collisions, min_clear, rms, float(np.mean(settle)), sat, score, terms))
    rows.sort(key=lambda r: (r[2] > 0, r[2], r[7], r[0]))
    return [
        CandidateScore(i, rank, n, col, mc, rms, st, sat, score, terms)
        for rank, (i, n, col, mc, rms, st, sat, score, terms) in enumerate(rows, start=1)
    ]


# ---------------------------------------------------------------------------------------- campaign


@dataclass(frozen=True)
class CampaignPlan:
    """Everything a campaign flies, built (and validated) before the first flight."""

    spec: GainSpec
    source: str
    base_name: str
    candidates: list[Candidate]
    variations: list[Variation]
    jobs: list[FlightJob]
    base: dict[str, Any]  # the base scenario as plain data
    base_dir: Path


@dataclass(frozen=True)
class HeldBackResult:
    """The best candidate on one held-back scenario."""

    label: str
    metrics: FlightMetrics


@dataclass(frozen=True)
class CampaignResult:
    """A finished campaign."""

    plan: CampaignPlan
    flights: list[FlightMetrics]
    ranking: list[CandidateScore]
    best: int | None  # the candidate index that flies the held-back set
    held_back: list[HeldBackResult]
    runner: str
    wall_s: float
    held_back_wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)


def plan_campaign(spec: GainSpec, base_dir: Path | str = ".", source: str = "<spec>") -> CampaignPlan:
    """Resolve the base scenario and build every flight's scenario (a bad one fails here, named)."""
    base_dir = Path(base_dir)
    try:
        base_scenario = load_scenario(resolve_scenario(spec.base_scenario, base_dir))
    except ConfigError as exc:
        raise ConfigError(source, "base_scenario", str(exc)) from None
    base = base_scenario.model_dump(mode="json")
    duration = spec.duration_s if spec.duration_s is not None else base_scenario.duration_s
    if spec.settle_after_s is not None and spec.settle_after_s >= duration:
        raise ConfigError(
            source, "settle_after_s", f"{spec.settle_after_s} s is past the flights' end ({duration} s)"
        )
    c = base_scenario.controller
    base_gains = {k: float(getattr(c, k)) for k in GAIN_NAMES}
    theta0 = math.radians(c.apertures[0].theta0_deg)
    axis = aperture_axes(base_scenario)[0]
    if spec.variations.slopes_deg is not None:
        slopes = [math.radians(s) for s in spec.variations.slopes_deg]
    else:  # the base world's facets that face the aperture
        world = World.from_dict(base_scenario.world)
        slopes = sorted(
            {
                round(alpha_e_tilde_rad(-f.normal_ned, axis), 9)
                for f in world.facets
                if float(np.dot(-f.normal_ned, axis)) > 0.0
            }
        )
    candidates = []
    for i, gs in enumerate(spec.candidate_sets()):
        gains = {**base_gains, **gs.values()}
        status, bad, steepest = lemma1_marks(gains, c.law, theta0, slopes)
        candidates.append(Candidate(i, gains, gs.values(), status, bad, steepest))
    variations = variations_of(spec.variations)
    if c.law is LawKind.KNOWN_NORMAL and any(v.latency_s > 0.0 for v in variations):
        raise ConfigError(
            source, "variations.latency_s", "a latency needs a fixed aperture: the base flies known_normal"
        )
    jobs = [
        _flight_job(spec, base, cand, j, var, source, spec.duration_s, spec.settle_after_s)
        for cand in candidates
        for j, var in enumerate(variations)
    ]
    return CampaignPlan(spec, source, base_scenario.name, candidates, variations, jobs, base, base_dir)


def _flight_job(
    spec: GainSpec,
    base: dict[str, Any],
    candidate: Candidate,
    index: int,
    variation: Variation,
    source: str,
    duration_s: float | None,
    settle_after_s: float | None = None,
) -> FlightJob:
    """``candidate`` flying ``variation`` of the base scenario ``base``, as ``spec`` flies it."""
    scenario = varied_scenario(
        base,
        variation,
        candidate.gains,
        ramp_x0_m=spec.variations.ramp_x0_m,
        duration_s=duration_s,
        settle_after_s=settle_after_s,
        source=source,
    )
    return FlightJob(candidate.index, index, scenario, variation.latency_s, spec.scoring.settle_band)


def held_back_jobs(plan: CampaignPlan, candidate: Candidate) -> list[tuple[str, FlightJob]]:
    """The held-back scenarios flown with ``candidate``'s gains (each for its own duration by default)."""
    out = []
    for k, hb in enumerate(plan.spec.held_back):
        where = f"held_back[{k}]"
        if hb.scenario is None:
            base, name = plan.base, plan.base_name
        else:
            try:
                loaded = load_scenario(resolve_scenario(hb.scenario, plan.base_dir))
            except ConfigError as exc:
                raise ConfigError(plan.source, f"{where}.scenario", str(exc)) from None
            base, name = loaded.model_dump(mode="json"), loaded.name
        var = Variation(
            hb.slope_deg,
            hb.speed_m_s,
            hb.flow_noise_max_1_s,
            hb.latency_s or 0.0,
            hb.hover_throttle_error,
            hb.seed,
        )
        if base["controller"]["law"] == LawKind.KNOWN_NORMAL.value and var.latency_s > 0.0:
            raise ConfigError(
                plan.source, f"{where}.latency_s", "a latency needs a fixed aperture, not known_normal"
            )
        label = name if var.label == "base" else f"{name} ({var.label})"
        out.append(
            (label, _flight_job(plan.spec, base, candidate, k, var, f"{plan.source}: {where}", hb.duration_s))
        )
    return out


def best_candidate(plan: CampaignPlan, ranking: Sequence[CandidateScore]) -> int | None:
    """The first ranked candidate that never collided and is inside Lemma 1's bounds (else never collided)."""
    clean = [s for s in ranking if s.collisions == 0]
    inside = [s for s in clean if plan.candidates[s.index].lemma1 is not Lemma1Status.OUTSIDE]
    pick = inside or clean
    return pick[0].index if pick else None


def run_campaign(
    plan: CampaignPlan,
    runner: FlightRunner | None = None,
    progress: Done | None = None,
    held_back: bool = True,
) -> CampaignResult:
    """Fly the plan on ``runner`` (default: serial), rank, then fly the held-back set with the best."""
    runner = runner or SerialRunner()
    tick = progress or (lambda _n: None)
    t0 = time.perf_counter()
    flights = runner.run(plan.jobs, tick)
    wall = time.perf_counter() - t0
    ranking = score_candidates(flights, len(plan.candidates), plan.spec.scoring)
    best = best_candidate(plan, ranking)
    results: list[HeldBackResult] = []
    t1 = time.perf_counter()
    if held_back and best is not None and plan.spec.held_back:
        labelled = held_back_jobs(plan, plan.candidates[best])
        metrics = SerialRunner().run([j for _, j in labelled], lambda _n: None)
        results = [HeldBackResult(label, m) for (label, _), m in zip(labelled, metrics, strict=True)]
    return CampaignResult(plan, flights, ranking, best, results, runner.name, wall, time.perf_counter() - t1)


# ------------------------------------------------------------------------------------------ outputs


def _fmt(x: float, digits: int = 3) -> str:
    return "—" if not math.isfinite(x) else f"{x:.{digits}f}"


def _table_rows(result: CampaignResult) -> list[dict[str, Any]]:
    rows = []
    for s in result.ranking:
        cand = result.plan.candidates[s.index]
        rows.append(
            {
                "rank": s.rank,
                "candidate": s.index,
                **{k: cand.gains[k] for k in GAIN_NAMES},
                "kd_over_kp": cand.gains["k_d"] / cand.gains["k_p"],
                "score": s.score,
                "flights": s.flights,
                "collisions": s.collisions,
                "min_clearance_m": s.min_clearance_m,
                "rms_d_err_m": s.rms_d_err_m,
                "settling_time_s": s.settling_time_s,
                "saturated_frac": s.saturated_frac,
                "lemma1": cand.lemma1.value,
                "lemma1_outside_slopes_deg": list(cand.outside_slopes_deg),
                "steepest_guaranteed_deg": cand.steepest_guaranteed_deg,
                **{f"term_{k}": v for k, v in s.terms.items()},
            }
        )
    return rows


def markdown_table(result: CampaignResult) -> str:
    """The ranked table, with the held-back flights of the best candidate."""
    plan = result.plan
    n_flights = len(result.flights)
    lines = [
        f"# Gain campaign `{plan.spec.name}`",
        "",
        f"Base scenario `{plan.base_name}`; {len(plan.candidates)} candidates × {len(plan.variations)} "
        f"variations = {n_flights} flights of {plan.jobs[0].scenario.duration_s:g} s on {result.runner} "
        f"in {result.wall_s:.1f} s. Lower score is better; a candidate that collided ranks last. "
        "Lemma 1: `outside` marks kD/kP outside the bounds (25) on one of the slopes.",
        "",
        "| rank | candidate | gains | kD/kP | score | collisions | min clearance (m) | RMS err (m) "
        "| settling (s) | saturated | Lemma 1 |",
        "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for s in result.ranking:
        cand = plan.candidates[s.index]
        lemma = cand.lemma1.value
        if cand.outside_slopes_deg:
            lemma += " (" + ", ".join(f"{a:g}°" for a in cand.outside_slopes_deg) + ")"
        lines.append(
            f"| {s.rank} | {s.index} | {cand.label} | {cand.gains['k_d'] / cand.gains['k_p']:.4f} "
            f"| {s.score:.4f} | {s.collisions}/{s.flights} | {s.min_clearance_m:.3f} | {_fmt(s.rms_d_err_m)} "
            f"| {_fmt(s.settling_time_s, 1)} | {100 * s.saturated_frac:.1f} % | {lemma} |"
        )
    lines.append("")
    if result.best is None:
        lines.append("No candidate flew every variation without collision: no held-back flights.")
    else:
        best = plan.candidates[result.best]
        lines += [
            f"Best: candidate {best.index} ({best.label}). Held-back scenarios:",
            "",
            "| scenario | collided | min clearance (m) | final d (m) | χd* (m) | RMS err (m) |",
            "|---|---|---:|---:|---:|---:|",
        ]
        for hb in result.held_back:
            m = hb.metrics
            lines.append(
                f"| {hb.label} | {'yes' if m.collided else 'no'} | {m.min_clearance_m:.3f} "
                f"| {_fmt(m.final_d_m)} | {_fmt(m.target_d_m)} | {_fmt(m.rms_d_err_m)} |"
            )
    return "\n".join(lines) + "\n"


def _jsonable(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, enum.Enum):
        return x.value
    return x


def result_json(result: CampaignResult) -> dict[str, Any]:
    """The campaign as JSON data: spec, ranking, every flight, the held-back flights."""
    plan = result.plan
    return _jsonable(
        {
            "spec": plan.spec.model_dump(mode="json"),
            "base_scenario": plan.base_name,
            "runner": result.runner,
            "wall_s": result.wall_s,
            "flights": len(result.flights),
            "ranking": _table_rows(result),
            "best": result.best,
            "variations": [
                {"index": j, "label": v.label, **asdict(v)} for j, v in enumerate(plan.variations)
            ],
            "per_flight": [asdict(m) for m in result.flights],
            "held_back": [{"label": h.label, **asdict(h.metrics)} for h in result.held_back],
            "held_back_wall_s": result.held_back_wall_s,
        }
    )


def csv_table(result: CampaignResult) -> str:
    """The ranked table as CSV."""
    rows = _table_rows(result)
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
    writer.writeheader()
    for row in rows:
        writer.writerow({k: (" ".join(map(str, v)) if isinstance(v, list) else v) for k, v in row.items()})
    return buf.getvalue()


def plot_scores(result: CampaignResult, path: Path) -> None:
    """Score against each gain that the candidates vary (and kD/kP): ✕ collided, hollow outside (25)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plan = result.plan
    varied = [k for k in GAIN_NAMES if len({c.gains[k] for c in plan.candidates}) > 1]
    fields = [*varied, "kD/kP"]
    fig, axes = plt.subplots(1, len(fields), figsize=(4.2 * len(fields), 3.6), squeeze=False)
    score = {s.index: s for s in result.ranking}
    for ax, name in zip(axes[0], fields, strict=True):
        xs = [c.gains["k_d"] / c.gains["k_p"] if name == "kD/kP" else c.gains[name] for c in plan.candidates]
        for c, x in zip(plan.candidates, xs, strict=True):
            s = score[c.index]
            if s.collisions:
                ax.plot(x, s.score, "x", color="tab:red", ms=8)
            else:
                face = "none" if c.lemma1 is Lemma1Status.OUTSIDE else "tab:blue"
                ax.plot(x, s.score, "o", mfc=face, mec="tab:blue", ms=7)
        positive = [x for x in xs if x > 0]
        if positive and max(positive) / min(positive) > 10.0:
            ax.set_xscale("log")
        ax.set_xlabel(name)
        ax.set_ylabel("score (lower is better)")
        ax.grid(alpha=0.3)
    axes[0][0].set_title(f"{plan.spec.name}: × collided, ○ outside Lemma 1", fontsize=9, loc="left")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_clearance(result: CampaignResult, path: Path, top: int = 3) -> None:
    """The min clearance of each variation for the top candidates (and the collision line)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plan = result.plan
    n = len(plan.variations)
    fig, ax = plt.subplots(figsize=(max(6.0, 0.32 * n + 2.0), 4.4))
    clear = {(m.candidate, m.variation): m for m in result.flights}
    for s in result.ranking[:top]:
        cand = plan.candidates[s.index]
        ys = [clear[(s.index, j)].min_clearance_m for j in range(n)]
        ax.plot(range(n), ys, "o-", ms=4, label=f"#{s.rank}: {cand.label}")
    radius = float(plan.base.get("vehicle", {}).get("radius_m", 0.25))
    ax.axhline(radius, color="tab:red", ls=":", lw=1.0, label="contact (vehicle radius)")
    ax.axhline(float(plan.base["controller"]["d_star_m"]), color="k", ls="--", lw=0.8, label="d*")
    ax.set_xticks(range(n))
    ax.set_xticklabels(short_labels(plan.variations), rotation=90, fontsize=7)
    ax.set_ylabel("min clearance (m)")
    ax.set_title(f"{plan.spec.name}: min clearance per variation, top {min(top, len(result.ranking))}")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_outputs(result: CampaignResult, out_dir: Path | str) -> list[Path]:
    """ranking.md, ranking.csv, campaign.json and the two plots in ``out_dir``; the paths written."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "md": out / "ranking.md",
        "csv": out / "ranking.csv",
        "json": out / "campaign.json",
        "scores": out / "score-vs-gains.png",
        "clearance": out / "clearance-per-variation.png",
    }
    paths["md"].write_text(markdown_table(result))
    paths["csv"].write_text(csv_table(result))
    paths["json"].write_text(json.dumps(result_json(result), indent=2))
    plot_scores(result, paths["scores"])
    plot_clearance(result, paths["clearance"])
    return list(paths.values())


def iter_summary(result: CampaignResult, top: int = 5) -> Iterator[str]:
    """A few lines for the terminal: size, time, the top of the ranking, the held-back flights."""
    plan = result.plan
    yield (
        f"{plan.spec.name}: {len(plan.candidates)} candidates × {len(plan.variations)} variations = "
        f"{len(result.flights)} flights on {result.runner} in {result.wall_s:.1f} s"
    )
    for s in result.ranking[:top]:
        cand = plan.candidates[s.index]
        mark = " [outside Lemma 1]" if cand.lemma1 is Lemma1Status.OUTSIDE else ""
        yield (
            f"  #{s.rank} candidate {s.index} ({cand.label}): score {s.score:.4f}, collisions "
            f"{s.collisions}/{s.flights}, min clearance {s.min_clearance_m:.3f} m{mark}"
        )
    last = [s for s in result.ranking if s.collisions]
    if last:
        yield f"  {len(last)} candidate(s) collided: ranked last"
    outside = [c.index for c in plan.candidates if c.lemma1 is Lemma1Status.OUTSIDE]
    if outside:
        yield f"  outside Lemma 1's bounds (25): candidates {', '.join(map(str, outside))}"
    if result.best is None:
        yield "  no candidate flew every variation without collision"
        return
    yield f"  best: candidate {result.best} ({plan.candidates[result.best].label}); held back:"
    for hb in result.held_back:
        m = hb.metrics
        yield (
            f"    {hb.label}: {'COLLIDED' if m.collided else 'no collision'}, min clearance "
            f"{m.min_clearance_m:.3f} m, final d {_fmt(m.final_d_m)} m (χd* {_fmt(m.target_d_m)} m)"
        )
