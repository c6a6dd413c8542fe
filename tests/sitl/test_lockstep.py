"""The lockstep runner's flight log: compact rows, read back as the series its users read."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml

from sitl.lockstep import FlightLog, fly
from sitl.scenario import scenario_from_dict

FLAT = Path(__file__).resolve().parents[2] / "configs" / "scenarios" / "exp-flat-floor.yaml"


def test_that_the_flight_log_reads_back_every_sample_across_its_chunks() -> None:
    log = FlightLog()
    n = 2 * FlightLog.CHUNK_ROWS + 17
    state = np.arange(n * 20, dtype=np.float64).reshape(n, 20)  # views into it, as Vehicle.truth gives
    for k in range(n):
        log.append(0.04 * k, state[k, 0:3], state[k, 3:6], 1.0 + k, 2.0 + k, 3.0 + k, 4.0 + k, 0.5)
    state[:] = -1.0  # the log copied the rows, it keeps no view
    assert len(log) == n
    assert log.t_s == [0.04 * k for k in range(n)]
    assert isinstance(log.d_m, list) and log.d_m[-1] == float(n)
    assert log.true_pseudo_d_m[5] == 7.0 and log.pseudo_d_m[5] == 8.0 and log.clearance_m[5] == 9.0
    assert log.thrust_norm == [0.5] * n
    expected = np.arange(n * 20, dtype=np.float64).reshape(n, 20)
    np.testing.assert_array_equal(log.p_ned_m, expected[:, 0:3])
    np.testing.assert_array_equal(log.v_ned_m_s, expected[:, 3:6])
    assert log.nbytes == 3 * FlightLog.CHUNK_ROWS * FlightLog.ROW_BYTES


def test_that_an_empty_flight_log_reads_as_empty_series() -> None:
    log = FlightLog()
    assert log.t_s == [] and log.thrust_norm == []
    assert log.p_ned_m.shape == (0, 3)


@pytest.mark.slow
def test_that_a_long_lockstep_flight_keeps_only_its_rows() -> None:
    """An hour at 25 Hz is 90,000 samples: 96 B each (12 float64) is 8.6 MB, not the ~0.7 kB of objects."""
    d = yaml.safe_load(FLAT.read_text())
    d["duration_s"] = 120.0
    scenario = scenario_from_dict(d)
    fly(scenario)  # compiled and cached before measuring
    gc.collect()
    tracemalloc.start()
    try:
        log = fly(scenario).log
        gc.collect()
        with_log = tracemalloc.get_traced_memory()[0]
        n = len(log)
        del log
        gc.collect()
        held = with_log - tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert n == 3000
    # the rows, the last chunk's unused rows, and the chunks' array headers and list
    bound = n * FlightLog.ROW_BYTES + FlightLog.CHUNK_ROWS * FlightLog.ROW_BYTES + 4096
    assert held <= bound, f"{held / n:.0f} B per sample"
    assert held >= n * FlightLog.ROW_BYTES
