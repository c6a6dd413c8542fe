"""The gain search: spec validation, scoring, the latency wrapper, a small campaign on every runner."""

from __future__ import annotations

import dataclasses
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from companion.cli import main
from companion.control.terrain import lemma1_gain_bounds
from companion.errors import ConfigError
from sitl.gains import (
    CampaignPlan,
    CampaignResult,
    DelayedFlows,
    FlightJob,
    FlightMetrics,
    Lemma1Status,
    PoolRunner,
    Progress,
    RayRunner,
    ScoringSpec,
    SerialRunner,
    fly_job,
    held_back_jobs,
    load_spec,
    plan_campaign,
    run_campaign,
    score_candidates,
    settling_time_s,
    spec_from_dict,
)
from sitl.lockstep import fly
from sitl.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
SMALL = ROOT / "configs" / "tune" / "small-gains.yaml"
EXAMPLE = ROOT / "configs" / "tune" / "ramp-gains.yaml"


def _small_dict() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load(SMALL.read_text())
    return data


@pytest.fixture(scope="module")
def small_plan() -> CampaignPlan:
    return plan_campaign(load_spec(SMALL), SMALL.parent, str(SMALL))


@pytest.fixture(scope="module")
def small_serial(small_plan: CampaignPlan) -> CampaignResult:
    return run_campaign(small_plan, SerialRunner())


def _same_flights(a: list[FlightMetrics], b: list[FlightMetrics]) -> bool:
    """Equal field by field, NaN equal to NaN (a collided flight has no RMS error)."""
    for x, y in zip(a, b, strict=True):
        for name, u in dataclasses.asdict(x).items():
            v = getattr(y, name)
            if u != v and not (isinstance(u, float) and math.isnan(u) and math.isnan(v)):
                return False
    return True


# ------------------------------------------------------------------------------------------- spec


@pytest.mark.parametrize(
    ("change", "field"),
    [
        (lambda d: d["variations"].update(slope_deg=[10]), "variations.slope_deg"),  # a typo
        (lambda d: d["candidates"][1].update(k_p=-1.0), "candidates[1].k_p"),
        (lambda d: d.update(grid={"k_d": [1.0, 0.0]}), "grid.k_d[1]"),
        (lambda d: d["variations"].update(speeds_m_s=[]), "variations.speeds_m_s"),
        (lambda d: d["variations"].update(hover_throttle_error=[0.7]), "variations.hover_throttle_error[0]"),
        (lambda d: d["held_back"][0].update(slope_deg=95), "held_back[0].slope_deg"),
        (lambda d: d.update(scoring={"rms": -1}), "scoring.rms"),
        (lambda d: d.update(base_scenario=""), "base_scenario"),
    ],
)
def test_that_a_bad_field_of_a_spec_is_named(change: Any, field: str) -> None:
    data = _small_dict()
    change(data)
    with pytest.raises(ConfigError) as exc:
        spec_from_dict(data, "spec.yaml")
    assert exc.value.field == field
    assert str(exc.value).startswith(f"spec.yaml: {field}: ")


def test_that_a_spec_needs_a_candidate_and_a_settling_start_within_the_flight() -> None:
    data = _small_dict()
    del data["candidates"]
    with pytest.raises(ConfigError, match="at least one candidate"):
        spec_from_dict(data, "spec.yaml")
    data = _small_dict()
    data["settle_after_s"] = data["duration_s"]
    with pytest.raises(ConfigError, match="settle_after_s"):
        spec_from_dict(data, "spec.yaml")
    data = _small_dict()
    del data["duration_s"]  # the base's 90 s
    data["settle_after_s"] = 95.0
    with pytest.raises(ConfigError) as exc:
        plan_campaign(spec_from_dict(data, "spec.yaml"), SMALL.parent, "spec.yaml")
    assert exc.value.field == "settle_after_s"


def test_that_a_missing_base_scenario_is_named(tmp_path: Path) -> None:
    data = _small_dict()
    data["base_scenario"] = "no-such-scenario"
    with pytest.raises(ConfigError) as exc:
        plan_campaign(spec_from_dict(data, "spec.yaml"), tmp_path, "spec.yaml")
    assert exc.value.field == "base_scenario"
    assert "no-such-scenario" in str(exc.value)


def test_that_a_latency_on_the_known_normal_law_is_refused() -> None:
    data = _small_dict()
    data["base_scenario"] = "exp-flat-floor"
    with pytest.raises(ConfigError) as exc:
        plan_campaign(spec_from_dict(data, "spec.yaml"), SMALL.parent, "spec.yaml")
    assert exc.value.field == "variations.latency_s"


def test_that_the_cli_reports_a_bad_spec_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = _small_dict()
    data["variations"]["latency_s"] = [2.0]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    assert main(["tune", "gains", str(bad), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "variations.latency_s[0]" in err[0]


@pytest.mark.slow
def test_that_the_shipped_example_flies_at_least_200_short_flights_with_held_back_scenarios() -> None:
    plan = plan_campaign(load_spec(EXAMPLE), EXAMPLE.parent, str(EXAMPLE))
    assert len(plan.jobs) >= 200
    assert all(j.scenario.duration_s <= 30.0 for j in plan.jobs)
    assert plan.spec.held_back
    # the slopes and speeds are built into the flights: ramp angle, v* and the start velocity
    slopes = {v.slope_deg for v in plan.variations}
    assert {0.0, 30.0} <= slopes
    job = next(j for j in plan.jobs if plan.variations[j.variation].slope_deg == 30.0)
    ramp = job.scenario.world["shapes"][0]
    assert ramp["kind"] == "ramp"
    assert ramp["angle_rad"] == pytest.approx(math.radians(30.0))
    speed = plan.variations[job.variation].speed_m_s
    assert job.scenario.controller.v_star_m_s == speed
    assert job.scenario.initial.v_ned_m_s[0] == speed


def test_that_a_hover_throttle_error_sets_what_the_companion_believes(small_plan: CampaignPlan) -> None:
    data = _small_dict()
    data["variations"]["hover_throttle_error"] = [0.1]
    plan = plan_campaign(spec_from_dict(data, "spec.yaml"), SMALL.parent, "spec.yaml")
    s = plan.jobs[0].scenario
    assert s.autopilot.true_hover_throttle is not None
    assert s.controller.hover_throttle == pytest.approx(1.1 * s.autopilot.true_hover_throttle)


# ------------------------------------------------------------------------------ scoring primitives


def test_that_settling_is_when_the_error_stays_inside_the_band() -> None:
    t = np.arange(10.0)
    target = np.full(10, 2.0)
    d = np.array([3.0, 2.5, 2.0, 2.2, 2.05, 2.04, 1.97, 2.0, 2.0, 2.0])  # 5 % of 2.0 = 0.1
    assert settling_time_s(t, d, target, 0.05) == 4.0
    assert settling_time_s(t, np.full(10, 2.0), target, 0.05) == 0.0
    d[-1] = 2.5
    assert settling_time_s(t, d, target, 0.05) == math.inf
    assert settling_time_s(t, np.full(10, 0.0), np.full(10, -1.0), 0.05) == math.inf  # χ < 0


def _metrics(
    candidate: int, collided: bool = False, rms: float = 0.1, clearance: float = 1.0
) -> FlightMetrics:
    return FlightMetrics(
        candidate=candidate,
        variation=0,
        scenario="s",
        collided=collided,
        min_clearance_m=0.25 if collided else clearance,
        rms_d_err_m=math.nan if collided else rms,
        settling_time_s=math.inf if collided else 5.0,
        saturated_frac=0.0,
        final_d_m=1.5,
        target_d_m=1.5,
        duration_s=10.0,
        d_star_m=1.5,
    )


def test_that_a_collision_ranks_last_whatever_the_rest_of_the_score_and_ties_go_by_index() -> None:
    # candidate 0 collided once but flew its other flight perfectly; 1 and 2 tie; 3 is poor but clean
    flights = [
        _metrics(0, collided=True),
        _metrics(0, rms=0.0, clearance=1.5),
        _metrics(1),
        _metrics(1),
        _metrics(2),
        _metrics(2),
        _metrics(3, rms=1.0, clearance=0.4),
        _metrics(3, rms=1.0, clearance=0.4),
    ]
    ranking = score_candidates(flights, 4, ScoringSpec())
    assert [s.index for s in ranking] == [1, 2, 3, 0]
    assert [s.rank for s in ranking] == [1, 2, 3, 4]
    assert ranking[0].score == ranking[1].score
    assert ranking[-1].collisions == 1
    # the collided flight counts as the worst of every term
    assert ranking[-1].terms["clearance"] == 1.0
    assert ranking[-1].rms_d_err_m == 0.0  # over the clean flights only
    assert ranking[-1].terms["rms"] == pytest.approx(0.5)


# ------------------------------------------------------------------------------- latency wrapper


def test_that_delayed_flows_are_the_flows_of_latency_ago_interpolated_and_held_at_the_start() -> None:
    delay = DelayedFlows(inner=None, latency_s=0.06)
    period = 0.04
    out = []
    for k in range(8):
        t = k * period
        out.append(delay.delayed(t, [np.array([t, 2 * t, 0.0])])[0])
    assert out[0] == pytest.approx([0.0, 0.0, 0.0])
    assert out[1] == pytest.approx([0.0, 0.0, 0.0])  # held: nothing 60 ms old yet
    for k in range(2, 8):
        t = k * period - 0.06
        assert out[k] == pytest.approx([t, 2 * t, 0.0])
    # a second cast in the same update replaces the first
    again = delay.delayed(7 * period, [np.array([100.0, 0.0, 0.0])])[0]
    assert again == pytest.approx(out[7])


def test_that_a_zero_latency_flight_is_the_oracle_flight_and_a_latency_changes_it(
    small_plan: CampaignPlan,
) -> None:
    scenario = small_plan.jobs[0].scenario
    plain = fly(scenario).report
    wrapped = fly_job(FlightJob(0, 0, scenario, 0.0))
    assert wrapped.min_clearance_m == plain["min_clearance_m"]
    assert wrapped.final_d_m == plain["final_d_m"]
    late = fly_job(FlightJob(0, 0, scenario, 0.25))
    assert late.final_d_m != plain["final_d_m"]


# ------------------------------------------------------------------------------ a small campaign


@pytest.mark.slow
def test_that_the_small_campaign_ranks_the_same_serially_and_on_a_process_pool(
    small_plan: CampaignPlan, small_serial: CampaignResult
) -> None:
    assert 12 <= len(small_plan.jobs) <= 20
    pooled = run_campaign(small_plan, PoolRunner(2), held_back=False)
    assert [s.index for s in pooled.ranking] == [s.index for s in small_serial.ranking]
    assert [s.score for s in pooled.ranking] == [s.score for s in small_serial.ranking]
    assert _same_flights(pooled.flights, small_serial.flights)


@pytest.mark.slow
def test_that_candidates_outside_lemma1s_bounds_are_marked(small_serial: CampaignResult) -> None:
    theta0 = math.radians(20.0)
    marks = {c.index: c for c in small_serial.plan.candidates}
    assert marks[0].lemma1 is Lemma1Status.INSIDE
    assert marks[1].lemma1 is Lemma1Status.INSIDE
    # candidate 2: kD/kP = 0.005, under λ tan α̃e on both slopes; 3: kD/kP = 2, over the upper bound at 26°
    assert marks[2].lemma1 is Lemma1Status.OUTSIDE
    assert marks[2].outside_slopes_deg == (10.0, 26.0)
    assert lemma1_gain_bounds(math.radians(10.0), theta0)[0] > 0.005
    assert marks[3].lemma1 is Lemma1Status.OUTSIDE
    assert marks[3].outside_slopes_deg == (26.0,)
    assert lemma1_gain_bounds(math.radians(26.0), theta0)[1] < 2.0


@pytest.mark.slow
def test_that_a_colliding_candidate_ranks_last_and_the_best_flies_the_held_back_set(
    small_serial: CampaignResult,
) -> None:
    last = small_serial.ranking[-1]
    assert last.index == 3
    assert last.collisions > 0
    assert all(s.collisions == 0 for s in small_serial.ranking[:-1])
    best = small_serial.best
    assert best is not None
    assert small_serial.plan.candidates[best].lemma1 is Lemma1Status.INSIDE
    assert small_serial.held_back
    for hb in small_serial.held_back:
        assert not hb.metrics.collided
        assert hb.metrics.min_clearance_m > 0.5 * hb.metrics.d_star_m


@pytest.mark.integration
def test_that_the_same_campaign_ranks_the_same_on_a_local_ray(
    small_plan: CampaignPlan, small_serial: CampaignResult
) -> None:
    # Ray ≥ 2.5x removed ray.init(local_mode=True): "local" is a real single-node Ray started here
    pytest.importorskip("ray")
    on_ray = run_campaign(small_plan, RayRunner("local", 2), held_back=False)
    assert on_ray.runner == "ray (local)"
    assert [s.index for s in on_ray.ranking] == [s.index for s in small_serial.ranking]
    assert _same_flights(on_ray.flights, small_serial.flights)


@pytest.mark.slow
def test_that_tune_gains_writes_the_ranked_table_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert main(["tune", "gains", str(SMALL), "--workers", "1", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "16 flights" in text
    assert "outside Lemma 1" in text
    ranking = json.loads((out / "campaign.json").read_text())
    assert ranking["flights"] == 16
    assert [r["candidate"] for r in ranking["ranking"]][-1] == 3
    assert ranking["held_back"] and not ranking["held_back"][0]["collided"]
    md = (out / "ranking.md").read_text()
    assert "| rank |" in md
    assert "outside (10°, 26°)" in md
    assert (out / "ranking.csv").read_text().startswith("rank,candidate,k_p,k_d")
    for png in ("score-vs-gains.png", "clearance-per-variation.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_that_progress_is_a_bar_on_a_terminal_and_plain_lines_otherwise() -> None:
    plain = io.StringIO()
    p = Progress(20, plain, tty=False, label="c")
    for _ in range(20):
        p(1)
    lines = plain.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[-1].startswith("c: 20/20 (100 %)")
    bar = io.StringIO()
    q = Progress(4, bar, tty=True, label="c")
    for _ in range(4):
        q(1)
    assert bar.getvalue().count("\r") == 4
    assert "[" + "#" * 30 + "]" in bar.getvalue()
    assert bar.getvalue().endswith("\n")


def test_that_a_held_back_scenario_keeps_its_own_duration_unless_the_spec_gives_one() -> None:
    data = _small_dict()
    data["held_back"] = [{"scenario": "exp-ramp-25"}, {"scenario": "exp-ramp-25", "duration_s": 12}]
    plan = plan_campaign(spec_from_dict(data, "spec.yaml"), SMALL.parent, "spec.yaml")
    shipped = load_scenario(ROOT / "configs" / "scenarios" / "exp-ramp-25.yaml")
    (label, full), (_, short) = held_back_jobs(plan, plan.candidates[1])
    assert label == "exp-ramp-25"
    assert full.scenario.duration_s == shipped.duration_s
    assert full.scenario.settle_after_s == shipped.settle_after_s
    assert full.scenario.world == shipped.world
    assert (full.scenario.controller.k_p, full.scenario.controller.k_d) == (22.5, 2.0)  # the candidate's
    assert short.scenario.duration_s == 12.0
    assert short.scenario.settle_after_s is None  # 60 s would be past its end: the default, its last 40 %
