"""What the guard is told: the reaction to each cause and the limits it checks (``guard.*`` of a config).

Below both ``companion.config`` (which validates the section from YAML) and the guard (which only
reads it), so that neither imports the other: the guard states the fields it reads as a Protocol,
and the config's ``GuardSection`` is one such object.
"""

from __future__ import annotations

import enum
from typing import Protocol


class GuardReaction(enum.Enum):
    """What the guard does about a bad input."""

    HOLD = "hold"  # level at hover thrust at the heading of engagement
    CLIMB = "climb"  # level, thrust for a steady climb at guard.climb_rate_m_s (vehicle.vertical_drag_1_s)
    HAND_BACK = "hand_back"  # release control to the autopilot's hold mode now (link loss: stop sending)


class GuardSettings(Protocol):
    """The guard's limits and reactions, as ``companion.config.GuardSection`` holds them."""

    @property
    def stale_camera_s(self) -> float: ...
    @property
    def stale_imu_s(self) -> float: ...
    @property
    def min_clearance_m(self) -> float: ...
    @property
    def link_loss_s(self) -> float: ...
    @property
    def clearance_margin_m(self) -> float: ...
    @property
    def clearance_confirm_s(self) -> float: ...
    @property
    def clearance_min_speed_m_s(self) -> float: ...
    @property
    def climb_rate_m_s(self) -> float: ...
    @property
    def hand_back_after_s(self) -> float: ...
    @property
    def no_flow(self) -> GuardReaction: ...
    @property
    def stale_input(self) -> GuardReaction: ...
    @property
    def low_clearance(self) -> GuardReaction: ...
    @property
    def non_finite(self) -> GuardReaction: ...
    @property
    def link_loss(self) -> GuardReaction: ...
