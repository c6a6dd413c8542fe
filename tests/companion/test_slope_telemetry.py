"""The slope in the daemon's ``/telemetry``: estimate, cover and schedule, JSON-ready."""

from __future__ import annotations

import json
import math

from companion.control.slope_schedule import SlopeAction
from companion.control.slope_watch import SlopeTelemetry
from companion.daemon import telemetry_values
from companion.pipeline import GuardState, Telemetry


def test_that_the_telemetry_says_the_slope_the_cover_and_the_schedule_in_degrees() -> None:
    slope = SlopeTelemetry(
        alpha_rad=(math.radians(61.0),),
        sigma_rad=(math.inf,),
        covered_rad=math.radians(42.0),
        action=SlopeAction.CLIMB,
        k_d=3.5,
        d_star_m=3.06,
        clearance_m=math.nan,
    )
    tel = Telemetry(0.0, GuardState.OK, "", (), None, 1.0, (1.0, 0.0, 0.0, 0.0), (0.3, 0.0, -0.5), -2.0)
    assert telemetry_values(tel)["slope"] is None
    values = telemetry_values(Telemetry(**{**tel.__dict__, "slope": slope}))
    said = json.loads(json.dumps(values["slope"], allow_nan=False))
    assert said == {
        "alpha_deg": [61.0],
        "sigma_deg": [None],
        "covered_deg": 42.0,
        "action": "climb",
        "k_d": 3.5,
        "d_star_m": 3.06,
        "clearance_m": None,
    }
