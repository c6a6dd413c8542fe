"""Named vehicles a scenario starts from (``vehicle: {preset: ...}``); light to import.

``sitl.vehicle.preset_params`` turns a name into ``VehicleParams``.
"""

from __future__ import annotations

from enum import StrEnum


class VehiclePreset(StrEnum):
    """Named vehicles a scenario can start from (its ``vehicle`` fields override the preset's)."""

    PAPER = "paper"  # the default: linear drag, the 0.39 1/s ArduCopter SITL has at 4.5 m/s
    ARDUCOPTER_SITL_PLUS = "arducopter-sitl-plus"  # ArduCopter SITL's ``+`` frame, its drag law


# ArduCopter SITL's drag (``+`` frame): a/v = k + k₂·|v| fitted to the speeds it flies at constant
# pitch and altitude (the figures are in tests/arducopter_sitl.py). k₂ is within 5 % of SITL's own
# ½ρ/BCOEF (ρ 1.225 kg/m³ over the EK3_DRAG_BCOEF 17.2 it prints at start: 0.0356 1/m); k is 14 %
# above the EK3_DRAG_MCOEF 0.209 it prints. SITL applies the same law along body z; the preset keeps
# the linear vertical damping the climb-rate responses were fitted to (issue 3), measured directly.
ARDUCOPTER_SITL_PLUS_ROTOR_DRAG_1_S = 0.238
ARDUCOPTER_SITL_PLUS_ROTOR_DRAG_QUADRATIC_1_M = 0.034
