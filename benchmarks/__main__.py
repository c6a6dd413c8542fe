"""``python -m benchmarks [--json FILE]``: run every benchmark in one process and report."""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

from benchmarks import bench_core


def main() -> int:
    """Run the benchmarks, print a table, optionally write the JSON results."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    parser.add_argument("--json", type=Path, help="write the results to this JSON file")
    args = parser.parse_args()
    timings = bench_core.run()
    print(f"{'stage':32s} {'median ms':>10s} {'p99 ms':>10s}")
    for t in timings:
        print(f"{t.name:32s} {t.median_ms:10.3f} {t.p99_ms:10.3f}")
    if args.json:
        result = {
            "machine": platform.platform(),
            "python": sys.version.split()[0],
            "stages": [t.as_dict() for t in timings],
        }
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
