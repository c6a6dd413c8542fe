"""The core's per-stage costs that exist so far: average flow of one aperture, laws, setpoint."""

from __future__ import annotations

import numpy as np

from benchmarks.timing import Timing, time_call
from companion.control.multi_aperture import ReferenceVelocity, combine_apertures, thrust_vector
from companion.control.setpoint import ThrustModel, thrust_vector_to_setpoint
from companion.control.terrain import FlowGains
from companion.geometry import unit
from companion.optics.aperture import Aperture
from companion.optics.average_flow import FlowPoints, average_flows


def run() -> list[Timing]:
    """Time each stage on synthetic data of the paper's size (210 points, θ0 = 20°)."""
    aperture = Aperture.around([0.0, 0.0, 1.0], np.radians(20.0))
    q0 = aperture.sample_directions_ned(210)
    P = q0 * (2.0 / q0[:, 2])[:, None]
    q1 = unit(P - np.array([0.5, 0.0, 0.0]) * 0.04)
    eye = np.eye(3)
    timings = [
        time_call(
            "average_flow_210_points",
            lambda: average_flows([FlowPoints.from_bearings(aperture, q0, q1, eye, 0.04, eye)])[0],
        )
    ]

    v = np.array([0.5, 0.0, 0.0])
    w = [v / 2.0, v / 4.0]
    eta = [np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])]
    gains = FlowGains(k_p=6.4, k_d=2.0, omega_star_1_s=0.2)
    combined = combine_apertures(w, eta)
    ref = ReferenceVelocity.start([1.0, 0.0, 0.0], combined.beta_ned, 0.5)
    timings.append(
        time_call(
            "multi_aperture_law",
            lambda: thrust_vector(
                combine_apertures(w, eta), v, ref.advance(combined.beta_ned, 0.04), gains, 20.0, 1.5
            ),
        )
    )
    model = ThrustModel(mass_kg=1.5, hover_throttle=0.4)
    timings.append(time_call("setpoint", lambda: thrust_vector_to_setpoint([1.0, 0.5, 15.0], 0.2, model)))
    return timings
