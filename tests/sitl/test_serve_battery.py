"""serve's plant flies the scenario's battery sag, as the lockstep's does (``build_plant``)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from sitl.interfaces import ControlDemand, DemandKind
from sitl.scenario import flight_controller_params, scenario_from_dict, vehicle_params
from sitl.serve import RealTimeSitl
from sitl.udp_transport import UdpEndpoint
from sitl.vehicle import Vehicle, VehicleState

FLAT = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"


@pytest.mark.parametrize(("sag", "factor"), [(0.0, 1.0), (0.15, 0.925)])
def test_that_serve_s_inner_loop_gives_less_thrust_at_the_same_throttle_as_the_battery_sags(
    sag: float, factor: float
) -> None:
    d = yaml.safe_load(FLAT.read_text())
    d["vehicle"] = {"battery_sag_fraction": sag, "battery_sag_duration_s": 600.0}
    scenario = scenario_from_dict(d)
    endpoint = UdpEndpoint()
    try:
        sitl = RealTimeSitl(scenario, endpoint, clock=lambda: 0.0)
        vp = vehicle_params(scenario)
        hover = flight_controller_params(scenario).thrust_curve.true_hover_throttle
        # 300 s into the flight, at the true hover throttle: half the sag
        v = Vehicle(vp, dataclasses.replace(VehicleState.hovering(vp, (0.0, 0.0, -1.0)), t_s=300.0))
        sitl.fc.reset(ControlDemand(DemandKind.ATTITUDE_THROTTLE, throttle=hover), v)
        thrust, _ = sitl.fc.step(v)
    finally:
        endpoint.close()
    assert thrust == pytest.approx(factor * vp.weight_n, rel=1e-6)
