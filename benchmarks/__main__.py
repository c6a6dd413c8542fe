"""``python -m benchmarks [--json FILE]``: run every benchmark in one process and report.

Figures from one process run, so the ratios between them hold on a noisy machine. Single-threaded
on purpose (OpenCV and BLAS to one thread): the vehicle computer is small.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402

from benchmarks import bench_core, bench_daemon, bench_pipeline, bench_plot, bench_replay, bench_sitl  # noqa: E402


def main() -> int:
    """Run the benchmarks, print a table, optionally write the JSON results."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("--json", type=Path, help="write the results to this JSON file")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print("core stages …", file=sys.stderr, flush=True)
    timings = bench_core.run()
    print(f"{'stage':32s} {'median ms':>10s} {'p99 ms':>10s}")
    for t in timings:
        print(f"{t.name:32s} {t.median_ms:10.3f} {t.p99_ms:10.3f}")
    print("core pipeline: stages and step at three sizes, against bare LK …", file=sys.stderr, flush=True)
    pipeline = bench_pipeline.run()
    bench_pipeline.print_table(pipeline)
    print(f"{'pipeline_ms (640x480)':32s} {pipeline['pipeline_ms']:10.3f} ms (issue: ≤ 5 ms)")
    print(f"{'pipeline_over_bare_lk':32s} {pipeline['pipeline_over_bare_lk']:10.3f}× (issue: ≤ 1.0×)")
    print(f"{'pipeline_over_stage_sum':32s} {pipeline['pipeline_over_stage_sum']:10.3f}×")
    print("SITL real-time factors (lockstep flights) …", file=sys.stderr, flush=True)
    factors = bench_sitl.run()
    for key, value in factors.items():
        print(f"{key:32s} {value:10.1f}×")
    print("companion plot of a 60 s flight log …", file=sys.stderr, flush=True)
    plot = bench_plot.run()
    print(f"{'plot_60s_s':32s} {plot['plot_60s_s']:10.2f} s (issue: < 10 s)")
    print("companion replay of a 60 s flight (recorded in lockstep first) …", file=sys.stderr, flush=True)
    replayed = bench_replay.run()
    print(f"{'replay_60s_s':32s} {replayed['replay_60s_s']:10.2f} s (issue: < 10 s)")
    print("daemon: end-to-end latency, sustained rate, RSS over an hour …", file=sys.stderr, flush=True)
    daemon = bench_daemon.run()
    print(f"{'e2e_ms (50 Hz)':32s} {daemon['e2e_ms']:10.2f} ms (issue: ≤ 3 ms)")
    print(f"{'e2e_ms_p99 (50 Hz)':32s} {daemon['e2e_ms_p99']:10.2f} ms (issue: ≤ 8 ms)")
    for rate, ms in daemon["e2e_ms_by_rate"].items():  # type: ignore[attr-defined]
        print(f"{'e2e_ms at ' + rate + ' Hz':32s} {ms:10.2f} ms")
    print(f"{'max_rate_hz':32s} {daemon['max_rate_hz']:10.0f} Hz (issue: ≥ 100 Hz)")
    print(f"{'rss_growth_1h':32s} {100.0 * daemon['rss_growth_1h']:10.2f} %")  # type: ignore[operator]
    if args.json:
        result = {
            "machine": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": sys.version.split()[0],
            "opencv": cv2.__version__,
            "stages": [t.as_dict() for t in timings],
            **pipeline,
            **factors,
            **plot,
            **replayed,
            **daemon,
        }
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
