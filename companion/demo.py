"""``companion demo``: fly the 25 % ramp in the SITL and write its report and plot.

The vehicle, the emulated ArduPilot inner loop and the terrain are simulated; the law is fed the
exact average flows of the world's geometry (``--measurement oracle``), because the perception
pipeline (camera model, tracker, EKF) is not built yet. The demo says so when it runs.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from companion.control.terrain import lemma1_chi, lemma1_gain_bounds

DEMO_SCENARIO = "exp-ramp-25"


def run_demo(out_dir: Path) -> dict[str, Any]:
    """Fly the demo scenario in lockstep; write ``demo-report.json`` and ``demo-flight.png``."""
    from sitl.cli import SCENARIO_DIR
    from sitl.lockstep import fly
    from sitl.plot import plot_flight
    from sitl.scenario import load_scenario

    out_dir.mkdir(parents=True, exist_ok=True)
    scenario = load_scenario(SCENARIO_DIR / f"{DEMO_SCENARIO}.yaml")
    result = fly(scenario)
    c = scenario.controller
    slope = math.atan(0.25)
    theta0 = math.radians(c.apertures[0].theta0_deg)
    report = dict(result.report)
    report["lemma1_chi_d_star_m"] = lemma1_chi(slope, theta0, c.k_p, c.k_d) * c.d_star_m
    report["lemma1_kd_over_kp_bounds"] = list(lemma1_gain_bounds(slope, theta0))
    (out_dir / "demo-report.json").write_text(json.dumps(report, indent=2) + "\n")
    plot_flight(result, scenario, out_dir / "demo-flight.png")
    return report
