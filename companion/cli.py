"""The ``companion`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from companion import __version__
from companion.errors import CompanionError


def _demo(args: argparse.Namespace) -> int:
    from companion.demo import DEMO_SCENARIO, run_demo, run_two_process_demo

    out = Path(args.out)
    if args.lockstep:
        print(
            f"flying {DEMO_SCENARIO} in the SITL, lockstep, one process: the law fed exact flows "
            "from the world's geometry"
        )
        r = run_demo(out)
        print(
            f"  {r['duration_s']:.0f} s flown at {r['realtime_factor']:.0f}× real time, "
            f"{'COLLIDED' if r['collided'] else 'no collision'}, min clearance {r['min_clearance_m']:.3f} m, "
            f"on the ramp d = {r['final_d_m']:.3f} m (Lemma 1: χd* = {r['lemma1_chi_d_star_m']:.3f} m)"
        )
        print(f"wrote {out / 'demo-report.json'} and {out / 'demo-flight.png'}")
        return 1 if r["collided"] else 0
    print(
        f"flying {DEMO_SCENARIO} in real time: companion-sitl serve (vehicle, ArduCopter on MAVLink, cameras)"
    )
    print(
        f"and companion run (the daemon, on the rendered images) as two processes, for {args.seconds:.0f} s"
    )
    r = run_two_process_demo(out, args.seconds, progress=sys.stderr.isatty())
    sent = next((line for line in r["daemon_log_tail"] if "setpoints sent" in line), "")
    print(
        f"  {'COLLIDED' if r['collided'] else 'no collision'}, min clearance {r['min_clearance_m']:.3f} m, "
        f"final clearance {r['final_clearance_m']:.3f} m on the ramp (Lemma 1: χd* = "
        f"{r['lemma1_chi_d_star_m']:.3f} m), daemon exit code {r['daemon_exit_code']}"
    )
    modes = [e["mode"] for e in r["events"] if e.get("kind") == "mode_change"]
    print(f"  autopilot modes: {' → '.join(['ALT_HOLD', *modes])}; {sent.strip()}")
    print(f"wrote {r['log']} (the flight log: open it in Foxglove), {r['plot']}, {out / 'demo-report.json'}")
    return 1 if r["collided"] or r["daemon_exit_code"] != 0 else 0


def _check_config(args: argparse.Namespace) -> int:
    import math

    from companion.config import load_config
    from companion.control.terrain import lemma1_gain_bounds, steepest_guaranteed_slope_rad

    cfg = load_config(args.file)
    law = cfg.law
    print(f"{args.file}: ok")
    print(
        f"  law {law.kind.value}: v* = {law.v_star_m_s} m/s, d* = {law.d_star_m} m, "
        f"ω* = {law.v_star_m_s / law.d_star_m:.3f} 1/s, kD/kP = {law.k_d / law.k_p:.3f}"
    )
    print(
        f"  {cfg.autopilot.flavour.value} on {cfg.autopilot.url}; {len(cfg.cameras)} camera(s), "
        f"{len(cfg.apertures)} aperture(s); engage {cfg.engage.trigger.value}"
    )
    for i, a in enumerate(cfg.apertures):
        theta0 = math.radians(a.theta0_deg)
        steepest = steepest_guaranteed_slope_rad(theta0, law.k_p, law.k_d)
        low, high = lemma1_gain_bounds(steepest, theta0)
        print(
            f"  aperture {i} ({a.direction} on {a.camera}, θ0 = {a.theta0_deg}°): no-collision guarantee "
            f"(Lemma 1, eq 25) for unknown slopes up to {math.degrees(steepest):.1f}° "
            f"(there {low:.4f} < kD/kP < {high:.3f})"
        )
    return 0


def _run(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from companion.config import load_config
    from companion.daemon import Daemon

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    cfg = load_config(args.config)
    daemon = Daemon(cfg, Path(args.config).read_text(), log_path=Path(args.log) if args.log else None)
    code = asyncio.run(daemon.run())
    print(
        f"log: {daemon.log_path}; {daemon.state.setpoints_sent} setpoints sent"
        + (f"; stopped: {daemon.state.exit_reason}" if daemon.state.exit_reason else ""),
        file=sys.stderr,
    )
    return code


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``companion``."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Terrain following by average optical flow: the onboard companion and its tools.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    demo = sub.add_parser("demo", help="run the demonstration and write its report and plot")
    demo.add_argument("--out", default="out", help="directory for the log, report and plot (default: out)")
    demo.add_argument("--seconds", type=float, default=60.0, help="real-time flight length (default 60 s)")
    demo.add_argument(
        "--lockstep",
        action="store_true",
        help="fly in one process on exact flows instead (seconds, not a minute)",
    )
    demo.set_defaults(func=_demo)
    run = sub.add_parser("run", help="run the companion: connect, engage, follow the terrain, hand back")
    run.add_argument("--config", required=True, help="the companion's YAML configuration")
    run.add_argument("--log", help="the flight log (default: record.directory/flight-DATE.mcap)")
    run.set_defaults(func=_run)
    check = sub.add_parser("check-config", help="validate a configuration and report its guarantees")
    check.add_argument("file", help="the companion's YAML configuration")
    check.set_defaults(func=_check_config)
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
