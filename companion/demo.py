"""``companion demo``: the paper's closed loop on the 25 % ramp, with its figures and a plot.

Until the SITL flies the full product, this runs the translational closed loop of eq 13 with ideal
flows (``companion.closed_loop``): it shows what the laws do, not what the vehicle does.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from companion.closed_loop import simulate_slope
from companion.control.terrain import FlowGains, lemma1_chi, lemma1_gain_bounds
from companion.geometry import E3

MASS_KG = 0.85
THETA0_RAD = math.radians(20.0)
SLOPE_RAD = math.atan(0.25)


def run_demo(out_dir: Path) -> dict[str, float]:
    """Fly the known- and unknown-normal laws over the 25 % ramp; write a report and a plot."""
    out_dir.mkdir(parents=True, exist_ok=True)
    gains = FlowGains(k_p=6.4, k_d=2.0, omega_star_1_s=0.2)
    d_star = 0.3 / gains.omega_star_1_s
    known = simulate_slope(SLOPE_RAD, None, gains, 0.3, k_v=20.0, mass_kg=MASS_KG, d0_m=1.0, duration_s=60.0)
    unknown = simulate_slope(SLOPE_RAD, E3, gains, 0.3, k_v=20.0, mass_kg=MASS_KG, d0_m=1.0, duration_s=60.0)
    chi = lemma1_chi(SLOPE_RAD, THETA0_RAD, gains.k_p, gains.k_d)
    low, high = lemma1_gain_bounds(SLOPE_RAD, THETA0_RAD)
    figures = {
        "d_star_m": d_star,
        "known_normal_final_d_m": float(known.d_m[-1]),
        "known_normal_min_d_m": float(known.d_m.min()),
        "unknown_normal_final_d_m": float(unknown.d_m[-1]),
        "unknown_normal_min_d_m": float(unknown.d_m.min()),
        "lemma1_chi_d_star_m": chi * d_star,
        "lemma1_kd_over_kp_low": low,
        "lemma1_kd_over_kp_high": high,
        "kd_over_kp": gains.k_d / gains.k_p,
    }
    (out_dir / "demo-report.json").write_text(json.dumps(figures, indent=2) + "\n")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(known.t_s, known.d_m, label="known normal, law (15)")
    ax.plot(unknown.t_s, unknown.d_m, label="camera down, unknown normal, law (21)")
    ax.axhline(d_star, color="k", ls="--", lw=0.8, label="d*")
    ax.axhline(chi * d_star, color="r", ls=":", lw=0.8, label="χ d* (Lemma 1)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance to the ramp (m)")
    ax.set_title("Closed-loop model, 25 % ramp, v* = 0.3 m/s, ω* = 0.2 1/s (ideal flows)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out_dir / "demo-ramp.png", dpi=110)
    plt.close(fig)
    return figures
