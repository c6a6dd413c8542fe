"""The interpreter's heap in flight: what starting left is frozen out of the cyclic garbage collector.

A full collection walks every object the collector tracks, and a started daemon holds a great many
(its modules, pymavlink's message classes, numpy's and OpenCV's): walking them all stops the loop for
several setpoint periods (``benchmarks/bench_daemon.py`` measures it: ``gc_pause_ms_max_50hz``; the
figures are in BENCHMARKS.md). Frozen, they are left out of every later collection, which then walks
only what the flight itself made.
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
