"""A flight on one page: the path over the terrain, distance against d*, speed, thrust."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sitl.lockstep import FlightResult
from sitl.scenario import Scenario
from sitl.world import World


def plot_flight(result: FlightResult, scenario: Scenario, out: Path) -> None:
    """Write a PNG of the flight: side view with the terrain, distances, forward speed, thrust."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log = result.log
    t = np.array(log.t_s)
    p = np.array(log.p_ned_m)
    v = np.array(log.v_ned_m_s)
    d_star = scenario.controller.d_star_m
    fig, axes = plt.subplots(4, 1, figsize=(9, 10), gridspec_kw={"height_ratios": [2, 1.3, 1, 1]})
    ax = axes[0]
    world = World.from_dict(scenario.world)
    y_mid = float(np.median(p[:, 1])) if p.size else 0.0
    for facet in world.facets:
        verts = facet.vertices_ned
        near = np.abs(verts[:, 1] - y_mid)
        if np.ptp(verts[:, 1]) > 1e-6 or near.min() < 1e-6:  # facets crossing the flight's plane
            xs = verts[:, 0]
            zs = -verts[:, 2]
            ax.fill(xs, zs, color="0.8", edgecolor="0.4", lw=0.8)
    ax.plot(p[:, 0], -p[:, 2], "b-", lw=1.5, label="vehicle")
    ax.set_xlim(p[:, 0].min() - 2.0, p[:, 0].max() + 2.0)
    ax.set_ylim(min(-p[:, 2].min(), 0.0) - 1.0, -p[:, 2].max() + 2.0 * d_star)
    ax.set_xlabel("north (m)")
    ax.set_ylabel("height (m)")
    ax.set_title(
        f"{scenario.name}: side view ({'collided' if result.report['collided'] else 'no collision'})"
    )
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="upper left")
    ax = axes[1]
    ax.plot(t, log.d_m, label="true distance to the first aperture's facet")
    ax.plot(t, log.true_pseudo_d_m, label="true pseudo-distance (eq 30–31)")
    ax.plot(t, log.pseudo_d_m, "--", label="controller's pseudo-distance")
    ax.plot(t, log.clearance_m, ":", label="clearance to any surface")
    ax.axhline(d_star, color="k", lw=0.8, ls="--", label="d*")
    ax.set_ylim(0.0, 2.5 * d_star)
    ax.set_ylabel("m")
    ax.legend(fontsize=7, loc="upper right")
    ax = axes[2]
    ax.plot(t, np.linalg.norm(v, axis=1), label="|v|")
    ax.axhline(scenario.controller.v_star_m_s, color="k", lw=0.8, ls="--", label="v*")
    ax.set_ylabel("speed (m/s)")
    ax.legend(fontsize=7)
    ax = axes[3]
    ax.plot(t, log.thrust_norm)
    ax.set_ylabel("thrust setpoint (0..1)")
    ax.set_xlabel("time (s)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
