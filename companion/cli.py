"""The ``companion`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from companion import __version__
from companion.errors import CompanionError


def _demo(args: argparse.Namespace) -> int:
    from companion.demo import run_demo

    out = Path(args.out)
    figures = run_demo(out)
    print("closed-loop model of the laws with ideal flows (no camera, no autopilot): 25 % ramp")
    print(f"  d* = {figures['d_star_m']:.3f} m")
    print(
        f"  known normal (15):   final d = {figures['known_normal_final_d_m']:.3f} m, "
        f"min d = {figures['known_normal_min_d_m']:.3f} m"
    )
    print(
        f"  unknown normal (21): final d = {figures['unknown_normal_final_d_m']:.3f} m, "
        f"min d = {figures['unknown_normal_min_d_m']:.3f} m, "
        f"Lemma 1 χd* = {figures['lemma1_chi_d_star_m']:.3f} m"
    )
    print(
        f"  kD/kP = {figures['kd_over_kp']:.3f} within (25): "
        f"({figures['lemma1_kd_over_kp_low']:.4f}, {figures['lemma1_kd_over_kp_high']:.3f})"
    )
    print(f"wrote {out / 'demo-report.json'} and {out / 'demo-ramp.png'}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``companion``."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Terrain following by average optical flow: the onboard companion and its tools.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    demo = sub.add_parser("demo", help="run the demonstration and write its report and plot")
    demo.add_argument("--out", default="out", help="directory for the report and plot (default: out)")
    demo.set_defaults(func=_demo)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, run, and turn a CompanionError into one clear line and exit code 2."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except CompanionError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
