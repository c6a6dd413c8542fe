"""The International Standard Atmosphere (troposphere): pressure ↔ altitude for the barometer."""

from __future__ import annotations

from companion.geometry import GRAVITY_M_S2

# International Standard Atmosphere, troposphere (ISO 2533 / ICAO).
ISA_SEA_LEVEL_PRESSURE_PA = 101_325.0
ISA_SEA_LEVEL_TEMPERATURE_K = 288.15
ISA_LAPSE_RATE_K_M = 0.0065
ISA_AIR_GAS_CONSTANT_J_KG_K = 287.05287  # specific gas constant of dry air, as ISO 2533 defines it
_ISA_EXPONENT = GRAVITY_M_S2 / (ISA_AIR_GAS_CONSTANT_J_KG_K * ISA_LAPSE_RATE_K_M)  # ≈ 5.25588
KELVIN_TO_CELSIUS = -273.15


def isa_pressure_pa(
    altitude_m: float,
    sea_level_pressure_pa: float = ISA_SEA_LEVEL_PRESSURE_PA,
    sea_level_temperature_k: float = ISA_SEA_LEVEL_TEMPERATURE_K,
) -> float:
    """Static pressure at geopotential ``altitude_m`` above mean sea level (ISA troposphere)."""
    base = 1.0 - ISA_LAPSE_RATE_K_M * altitude_m / sea_level_temperature_k
    if base <= 0.0:
        raise ValueError(f"altitude {altitude_m} m is beyond the ISA troposphere model")
    return sea_level_pressure_pa * base**_ISA_EXPONENT


def isa_altitude_m(
    pressure_pa: float,
    sea_level_pressure_pa: float = ISA_SEA_LEVEL_PRESSURE_PA,
    sea_level_temperature_k: float = ISA_SEA_LEVEL_TEMPERATURE_K,
) -> float:
    """Geopotential altitude above mean sea level at which the ISA troposphere has ``pressure_pa``."""
    if pressure_pa <= 0.0:
        raise ValueError(f"pressure must be positive, got {pressure_pa} Pa")
    ratio = pressure_pa / sea_level_pressure_pa
    return sea_level_temperature_k / ISA_LAPSE_RATE_K_M * (1.0 - ratio ** (1.0 / _ISA_EXPONENT))


def isa_temperature_k(
    altitude_m: float, sea_level_temperature_k: float = ISA_SEA_LEVEL_TEMPERATURE_K
) -> float:
    """Air temperature at geopotential ``altitude_m`` above mean sea level (ISA troposphere)."""
    return sea_level_temperature_k - ISA_LAPSE_RATE_K_M * altitude_m


def isa_density_kg_m3(
    pressure_pa: float,
    sea_level_pressure_pa: float = ISA_SEA_LEVEL_PRESSURE_PA,
    sea_level_temperature_k: float = ISA_SEA_LEVEL_TEMPERATURE_K,
) -> float:
    """Air density ``ρ = p / (R T)`` at a measured static pressure, ``T`` the ISA's at its altitude."""
    altitude_m = isa_altitude_m(pressure_pa, sea_level_pressure_pa, sea_level_temperature_k)
    temperature_k = isa_temperature_k(altitude_m, sea_level_temperature_k)
    return pressure_pa / (ISA_AIR_GAS_CONSTANT_J_KG_K * temperature_k)
