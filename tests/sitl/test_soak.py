"""The soak on 75 simulated seconds, a fault every 9–11 s: every fault recovered, no collision, log complete.

Memory and timing need the hour (``make soak``): here they are reported, not judged.
"""

from __future__ import annotations

import itertools
import json
import shutil
from pathlib import Path
from typing import Any

import pytest

from companion.cli import main as companion_main
from sitl.cli import main as sitl_main
from sitl.fault_matrix import EXPECTED_ALL, Outcome
from sitl.soak import RESUME_WITHIN_S, SOAK_FAULTS, check_log, schedule

DURATION_S = 75.0


@pytest.fixture(scope="module")
def soak(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("soak")
    report, log = out / "soak.json", out / "soak.mcap"
    argv = ["soak", "--duration", str(DURATION_S), "--fault-every", "9", "11", "--quiet"]
    rc = sitl_main([*argv, "--report", str(report), "--log", str(log)])
    return rc, json.loads(report.read_text()), log


def test_that_the_soak_faults_are_those_the_guard_recovers_from_spread_over_the_hour() -> None:
    assert all(EXPECTED_ALL[name] is not Outcome.HANDED_BACK for name in SOAK_FAULTS)
    faults = schedule(3600.0, 721)
    assert faults == schedule(3600.0, 721) and faults != schedule(3600.0, 722)
    gaps = [b.spec.start_s - a.spec.start_s for a, b in itertools.pairwise(faults)]
    assert all(60.0 - 1e-3 <= g <= 120.0 + 1e-3 for g in gaps)
    assert faults[-1].spec.end_s + RESUME_WITHIN_S <= 3600.0
    counts = {name: sum(f.name == name for f in faults) for name in SOAK_FAULTS}
    assert min(counts.values()) >= 3, counts  # each kind once per round
    with pytest.raises(ValueError, match="overlap"):
        schedule(600.0, 1, every_s=(5.0, 6.0))  # a 3 s fault and its recovery do not fit in 5 s


@pytest.mark.slow
def test_that_a_short_soak_recovers_from_every_fault_without_collision(
    soak: tuple[int, dict[str, Any], Path],
) -> None:
    rc, report, _ = soak
    assert rc == 0, report["targets"]
    assert set(report) >= {
        "scenario",
        "flavour",
        "duration_s",
        "seed",
        "collided",
        "min_clearance_m",
        "handed_back",
        "faults",
        "memory",
        "timing",
        "clock",
        "log",
        "targets",
        "ok",
    }
    assert set(report["targets"]) == {
        "memory",
        "timing",
        "clock",
        "faults_recovered",
        "no_collision",
        "log_complete",
    }
    assert report["targets"]["memory"] is None and report["targets"]["timing"] is None  # need the hour
    assert report["collided"] is False and report["handed_back"] is None
    faults = report["faults"]
    assert len(faults) >= 6 and len({f["fault"] for f in faults}) == len(faults)
    for f in faults:
        assert f["recovered"], f
        assert f["resumed_after_end_s"] <= RESUME_WITHIN_S
    assert any(f["outcome"] == "degraded" for f in faults)  # the guard held, then flew on
    assert report["clock"]["max_error_s"] < 1e-6
    assert {"rss_kb", "growth", "rss_at_5min_kb", "rss_end_kb"} <= set(report["memory"])
    assert {"windows", "wall_drift", "cpu_drift"} <= set(report["timing"])


@pytest.mark.slow
def test_that_the_soak_log_holds_every_update_in_order_with_its_summary(
    soak: tuple[int, dict[str, Any], Path], capsys: pytest.CaptureFixture[str]
) -> None:
    _, report, log = soak
    lg = report["log"]
    assert lg["complete"] and lg["summary_and_footer"] and lg["numbered_in_order"]
    pre_roll_updates = 5.0 * 25
    assert lg["updates_read"] == lg["updates_written"] == DURATION_S * 25 + pre_roll_updates
    assert lg["setpoints_read"] == lg["setpoints_written"] == report["setpoints"]
    assert lg["events_read"] == lg["events_written"] >= 2 * len(report["faults"])
    assert lg["telemetry_gaps"] == 0
    capsys.readouterr()
    assert companion_main(["log", "info", str(log)]) == 0
    assert "complete" in capsys.readouterr().out


@pytest.mark.slow
def test_that_a_cut_soak_log_is_not_complete(soak: tuple[int, dict[str, Any], Path], tmp_path: Path) -> None:
    _, report, log = soak
    cut = tmp_path / "cut.mcap"
    shutil.copyfile(log, cut)
    with cut.open("r+b") as f:
        f.truncate(cut.stat().st_size // 2)
    lg = report["log"]
    checked = check_log(cut, lg["updates_written"], lg["setpoints_written"], lg["events_written"])
    assert not checked["complete"] and not checked["summary_and_footer"]
    assert checked["updates_read"] < lg["updates_written"]
