"""The interpreter's heap in flight: what starting left is frozen out of the cyclic garbage collector.

A full collection walks every object the collector tracks, and a started daemon holds some 136,000
(its modules, pymavlink's message classes, numpy's and OpenCV's). In the daemon at 50 Hz that walk
took 62–102 ms, once in a 10–20 s flight: three to five setpoint periods without a setpoint
(``benchmarks/bench_daemon.py``, ``gc_pause_ms_max_50hz``). Frozen, they are left out of every later
collection, which then walks only what the flight itself made.
"""

from __future__ import annotations

import gc


def freeze_startup_heap() -> int:
    """Collect what starting left behind, then freeze every object still alive out of later
    collections (``gc.freeze``); how many objects are frozen.

    Frozen objects are still freed when their last reference goes; only garbage cycles among them
    would stay, and the collection just before leaves none.
    """
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()
