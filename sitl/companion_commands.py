"""The ``companion`` commands that fly the SITL: ``companion demo`` and ``companion tune gains``.

``companion`` (what flies) never imports ``sitl``: it finds these through the entry-point group
``companion.commands`` (declared in pyproject.toml) and hands them the rest of its command line.
``companion-sitl demo`` and ``companion-sitl tune-gains`` are the same commands.
Each checks the SITL extra first, so that a vehicle install says what to install instead of failing
deep in a flight.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from sitl.extra import require_sitl_extra


def add_demo_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``companion demo``."""
    parser.add_argument("--out", default="out", help="directory for the log, report and plot (default: out)")
    parser.add_argument("--seconds", type=float, default=60.0, help="real-time flight length (default 60 s)")
    parser.add_argument(
        "--lockstep",
        action="store_true",
        help="fly in one process on exact flows instead (seconds, not a minute)",
    )


def demo(args: argparse.Namespace) -> int:
    """Fly the demo (two processes in real time, or lockstep) and print what happened."""
    from sitl.demo import DEMO_SCENARIO, run_demo, run_two_process_demo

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
    print(f"wrote {r['log']} (the flight log: open it in Foxglove; companion log info {r['log']})")
    if r["plot"] is not None:
        print(f"  {r['plot']} (companion plot of the flight log), {r['sitl_plot']} (the SITL's side view)")
    else:
        print(f"  no plot: {r.get('plot_error', '')}")
    print(f"  {out / 'demo-report.json'} (the SITL's report)")
    return 1 if r["collided"] or r["daemon_exit_code"] != 0 else 0


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return value


GAINS_DESCRIPTION = (
    "Fly every candidate gain set of SPEC over its variations in lockstep SITL, score and "
    "rank them, mark those outside Lemma 1's bounds, write the ranked table and plots, then fly the "
    "held-back scenarios with the best. Exit code 1 if no candidate flew without collision or a "
    "held-back flight collided."
)


def add_gains_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``companion tune gains``."""
    parser.add_argument(
        "spec", metavar="SPEC.yaml", help="the gain campaign (e.g. configs/tune/ramp-gains.yaml)"
    )
    parser.add_argument("--out", help="output directory (default: out/tune/SPEC_NAME)")
    parser.add_argument(
        "--workers",
        type=_positive_int,
        help="local processes (default: the CPU count; 1 flies in this process)",
    )
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run on the Ray cluster at ADDRESS (e.g. ray://head:10001, auto), or 'local' to start one here",
    )
    parser.add_argument("--no-held-back", action="store_true", help="do not fly the held-back scenarios")


def tune_gains(args: argparse.Namespace) -> int:
    """Plan, fly and rank a gain campaign; write its table and plots."""
    from sitl.gains import (
        Progress,
        iter_summary,
        load_spec,
        make_runner,
        plan_campaign,
        run_campaign,
        write_outputs,
    )

    spec = load_spec(args.spec)
    plan = plan_campaign(spec, Path(args.spec).parent, args.spec)
    runner = make_runner(args.ray, args.workers)
    print(
        f"{spec.name}: {len(plan.candidates)} candidates × {len(plan.variations)} variations = "
        f"{len(plan.jobs)} lockstep flights (oracle flows) on {runner.name}",
        file=sys.stderr,
    )
    progress = Progress(len(plan.jobs), label=spec.name)
    result = run_campaign(plan, runner, progress, held_back=not args.no_held_back)
    paths = write_outputs(result, Path(args.out) if args.out else Path("out") / "tune" / spec.name)
    print("\n".join([*iter_summary(result), f"wrote {', '.join(map(str, paths))}"]))
    held_back_ok = not any(h.metrics.collided for h in result.held_back)
    return 0 if result.best is not None and held_back_ok else 1


def demo_main(argv: Sequence[str]) -> int:
    """``companion demo ARGS``: the entry point ``companion`` finds in the group ``companion.commands``."""
    parser = argparse.ArgumentParser(
        prog="companion demo", description="Run the demonstration and write its report and plot."
    )
    add_demo_arguments(parser)
    args = parser.parse_args(argv)
    require_sitl_extra()
    return demo(args)


def tune_gains_main(argv: Sequence[str]) -> int:
    """``companion tune gains ARGS``: the entry point ``companion`` finds in ``companion.commands``."""
    parser = argparse.ArgumentParser(prog="companion tune gains", description=GAINS_DESCRIPTION)
    add_gains_arguments(parser)
    args = parser.parse_args(argv)
    require_sitl_extra()
    return tune_gains(args)
