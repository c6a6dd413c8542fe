"""The ISA troposphere against the ICAO table."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from companion.atmosphere import isa_altitude_m, isa_pressure_pa, isa_temperature_k


@given(st.floats(min_value=-500.0, max_value=11_000.0))
def test_that_altitude_and_pressure_round_trip_through_the_isa(altitude_m: float) -> None:
    p = isa_pressure_pa(altitude_m)
    assert isa_altitude_m(p) == pytest.approx(altitude_m, abs=1e-6)


@pytest.mark.parametrize(
    ("altitude_m", "pressure_pa", "temperature_k"),
    # ICAO standard atmosphere table (geopotential altitude).
    [
        (0.0, 101_325.0, 288.15),
        (1000.0, 89_874.6, 281.65),
        (5000.0, 54_019.9, 255.65),
        (11_000.0, 22_632.1, 216.65),
    ],
)
def test_that_the_isa_matches_the_standard_table(
    altitude_m: float, pressure_pa: float, temperature_k: float
) -> None:
    assert isa_pressure_pa(altitude_m) == pytest.approx(pressure_pa, rel=2e-5)
    assert isa_temperature_k(altitude_m) == pytest.approx(temperature_k, abs=1e-9)


def test_that_the_isa_rejects_what_it_cannot_model() -> None:
    with pytest.raises(ValueError, match="troposphere"):
        isa_pressure_pa(50_000.0)
    with pytest.raises(ValueError, match="positive"):
        isa_altitude_m(0.0)
