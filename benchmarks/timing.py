"""Repeat-and-summarise timing: median and p99 of many runs of one callable."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Timing:
    """Per-call wall time over ``runs`` calls, in milliseconds."""

    name: str
    runs: int
    median_ms: float
    p99_ms: float

    def as_dict(self) -> dict[str, float | int | str]:
        """JSON-friendly form."""
        return {"name": self.name, "runs": self.runs, "median_ms": self.median_ms, "p99_ms": self.p99_ms}


def time_call(name: str, fn: Callable[[], object], runs: int = 200, warmup: int = 10) -> Timing:
    """Call ``fn`` ``warmup`` times, then ``runs`` times, timing each call."""
    for _ in range(warmup):
        fn()
    samples = np.empty(runs)
    for i in range(runs):
        t0 = time.perf_counter()
        fn()
        samples[i] = time.perf_counter() - t0
    return Timing(name, runs, float(np.median(samples) * 1e3), float(np.percentile(samples, 99) * 1e3))


def bench_parser(doc: str | None, runs: int, runs_help: str) -> argparse.ArgumentParser:
    """A benchmark's command line: ``--json`` (JSON instead of a table) and ``-n`` (timed runs)."""
    parser = argparse.ArgumentParser(description=(doc or "").splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print JSON")
    parser.add_argument("-n", type=int, default=runs, help=runs_help)
    return parser


def show(results: dict[str, object], as_json: bool, print_table: Callable[[dict[str, object]], None]) -> None:
    """Print a benchmark's results: as JSON, or as its table."""
    if as_json:
        print(json.dumps(results, indent=2))
    else:
        print_table(results)
