"""Which velocity the estimator flies on: the rotor drag's, or the autopilot's own while it is aided.

The rotor drag reads the *air*-relative velocity (``companion.estimation.ekf``): in a steady wind
``w`` the law, which needs the ground-relative velocity that the flows measure (``ŵ = v/d``), is
given ``v − w`` and settles where ``‖v − w‖/‖ŵ‖`` is the set distance — far from it (1 m/s of
head wind: 3.49 m for 1.5 m). An autopilot whose estimator fuses GPS or vision has the ground
velocity; one that dead-reckons has nothing better than the companion's own. So:

- ``drag`` (the default): the drag model alone, as the paper's experiments fly;
- ``autopilot``: the autopilot's velocity, fused only while its estimator reports its horizontal
  velocity aided (ArduPilot's EKF_STATUS_REPORT, PX4's ESTIMATOR_STATUS; ``companion.io.mavlink.velocity``)
  and the sample is fresh and finite. Without it there is no velocity to fly on: no setpoint, and the
  guard reacts as to a lost input (the config asked for this velocity and nothing else);
- ``auto``: the autopilot's while it is aided, else the drag's; every switch is reported with why.

While the autopilot's velocity is in use the estimator integrates the accelerometer's x/y instead of
the drag model (``Ekf.set_velocity_aided``): the drag model would pull the estimate back towards the
air velocity. ``VelocitySelector`` decides, per step, from the samples that arrived and the step's
instant; it does no I/O and reads no clock, like the rest of the core.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

from companion.measurements import AutopilotVelocitySample, VelocityAiding


class VelocitySource(enum.Enum):
    """What the config asks the estimator's velocity to come from."""

    DRAG = "drag"
    AUTOPILOT = "autopilot"
    AUTO = "auto"


class VelocityInUse(enum.Enum):
    """What the estimator's velocity comes from at a step."""

    DRAG = "drag"
    AUTOPILOT = "autopilot"
    NONE = "none"  # source ``autopilot`` without an aided sample: nothing to fly on


@dataclass(frozen=True)
class VelocitySourceConfig:
    """The velocity source and when an autopilot sample is fused."""

    source: VelocitySource = VelocitySource.DRAG
    # a sample older than this at the step is not fused, and the aiding counts as lost when the
    # newest aided one is older (the estimator would integrate the accelerometer unchecked), or at
    # once when a newer sample says it is not aided
    max_age_s: float = 0.3
    std_m_s: float = 0.1  # the sigma of a sample that reports none (ArduPilot's LOCAL_POSITION_NED)
    min_std_m_s: float = 0.02  # a reported sigma is taken as at least this (an autopilot's 0 is no sigma)

    def __post_init__(self) -> None:
        for name in ("max_age_s", "std_m_s", "min_std_m_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"VelocitySourceConfig.{name} must be positive and finite, got {value!r}")


@dataclass(frozen=True)
class VelocitySwitch:
    """The velocity in use changed at ``t_s``: from what, to what, and why."""

    t_s: float
    was: VelocityInUse
    now: VelocityInUse
    why: str

    def describe(self) -> str:
        """One line for the log and the GCS."""
        return f"velocity from {self.now.value} (was {self.was.value}): {self.why}"


@dataclass(frozen=True)
class FusedVelocity:
    """A sample to fuse, and the sigma to fuse it with."""

    sample: AutopilotVelocitySample
    std_m_s: float


class VelocitySelector:
    """Per step: the autopilot samples to fuse, and the velocity in use (``switches`` lists each change)."""

    def __init__(self, config: VelocitySourceConfig) -> None:
        self.config = config
        self.in_use = (
            VelocityInUse.DRAG if config.source is not VelocitySource.AUTOPILOT else VelocityInUse.NONE
        )
        self.switches: list[VelocitySwitch] = []
        self._last_aided_t = -math.inf
        self._why_not = ""
        self._refused_since_aided = False
        self.rejected = {"non_finite": 0, "stale": 0, "not_aided": 0}

    def select(self, samples: Sequence[AutopilotVelocitySample], t_s: float) -> list[FusedVelocity]:
        """The samples of this step to fuse (oldest first); ``in_use`` updated for the step at ``t_s``."""
        c = self.config
        fused: list[FusedVelocity] = []
        if c.source is VelocitySource.DRAG:
            return fused
        for s in sorted(samples, key=lambda s: s.t_s):
            v = s.v_ned_m_s
            if not (math.isfinite(s.t_s) and len(v) == 3 and all(math.isfinite(x) for x in v)):
                self.rejected["non_finite"] += 1
                self._refuse("its velocity is not finite")
                continue
            if not s.aided:
                self.rejected["not_aided"] += 1
                self._refuse(_NOT_AIDED[s.aiding])
                if s.t_s >= self._last_aided_t:  # the autopilot says so: no longer aided, now
                    self._last_aided_t = -math.inf
                continue
            age = t_s - s.t_s
            if abs(age) > c.max_age_s:  # ahead by as much: its stamp is wrong
                self.rejected["stale"] += 1
                self._refuse(f"its velocity is {age:.2f} s old (more than {c.max_age_s:g} s)")
                continue
            reported = s.std_m_s
            sd = (
                c.std_m_s if reported is None or not math.isfinite(reported) else max(reported, c.min_std_m_s)
            )
            fused.append(FusedVelocity(s, sd))
            self._last_aided_t = max(self._last_aided_t, s.t_s)
            self._refused_since_aided = False
        age = t_s - self._last_aided_t
        if age <= c.max_age_s:
            now, why = VelocityInUse.AUTOPILOT, "the autopilot's velocity is aided (GPS or vision)"
        else:
            now = VelocityInUse.DRAG if c.source is VelocitySource.AUTO else VelocityInUse.NONE
            why = self.why_not(t_s)
        if now is not self.in_use:
            self.switches.append(VelocitySwitch(t_s, self.in_use, now, why))
            self.in_use = now
        return fused

    def why_not(self, t_s: float) -> str:
        """Why no autopilot velocity is fused at ``t_s``: the last refusal, or how long none came."""
        if self._refused_since_aided:
            return self._why_not
        age = t_s - self._last_aided_t
        if math.isinf(age):
            return "no autopilot velocity yet"
        return f"no autopilot velocity for {age:.2f} s"

    def _refuse(self, why: str) -> None:
        self._why_not = why
        self._refused_since_aided = True

    def drain_switches(self) -> list[VelocitySwitch]:
        """The switches since the last call (a shell logs them)."""
        out, self.switches = self.switches, []
        return out


_NOT_AIDED = {
    VelocityAiding.NOT_AIDED: "the autopilot's estimator reports its horizontal velocity not aided",
    VelocityAiding.GLITCH: "the autopilot's estimator flags its GPS or itself as bad",
    VelocityAiding.NO_STATUS: "no estimator status from the autopilot lately",
    VelocityAiding.GPS_LOST: "the autopilot's GPS lost its fix (its estimator dead-reckons, not aided)",
    VelocityAiding.AIDED: "",
}
