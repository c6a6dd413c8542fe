"""The JSON report of a flown scenario (DESIGN.md, "Machine-readable results"), typed.

A ``FlightReport`` is the dictionary ``companion-sitl fly --report`` writes, key for key: a
``TypedDict`` so that every reader (the table, the fault matrix, the soak, the gain campaign, the
tests) is checked against the keys the lockstep writes, and the JSON stays a plain mapping.
"""

from __future__ import annotations

from typing import Any, NotRequired, TypedDict


class FlownGains(TypedDict):
    """The law's gains as flown (what the companion was told)."""

    k_p: float
    k_d: float
    k_v: float
    k_vi: float
    k_d2: float
    drag_1_s: float
    omega_star_1_s: float


class PacketCounts(TypedDict):
    """What a channel's packet faults did."""

    lost: int
    duplicated: int
    reordered: int


class ControlEnd(TypedDict):
    """How the companion's control ended, in a supervised flight."""

    t_s: float
    why: str
    detail: str


class CompanionSummary(TypedDict):
    """The supervised companion's part of a report (``sitl.companion_shell``)."""

    ended: ControlEnd | None
    guard_updates: int
    # (t, guard action or "stopped", guard cause or None, the core's guard state) per update
    timeline: list[tuple[float, str, str | None, str]]


class FlightReport(TypedDict):
    """One flown scenario."""

    scenario: str
    measurement: str  # oracle or rendered
    controller: str
    flavour: str
    law: str
    duration_s: float
    collided: bool
    min_clearance_m: float  # from the vehicle's centre to any surface
    vehicle_radius_m: float
    d_star_m: float
    final_d_m: float  # the true orthogonal distance to the facet the first aperture observes
    final_true_pseudo_d_m: float  # eq 30–31 from the true geometry
    final_pseudo_d_m: float  # the controller's estimate of it
    rms_d_err_m: float  # after the first transient
    settle_after_s: float
    gains: FlownGains
    setpoints: int
    frames_rendered: int
    realtime_factor: float
    faults: list[dict[str, Any]]
    events: list[dict[str, Any]]
    frames_dropped: NotRequired[int]
    packets: NotRequired[dict[str, PacketCounts]]
    autopilot_mode: NotRequired[str]
    companion: NotRequired[CompanionSummary]
