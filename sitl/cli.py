"""The ``companion-sitl`` command: fly scenarios, check them, list them."""

from __future__ import annotations

import argparse
import json
import math
import sys
import textwrap
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sitl.mavlink_autopilot import HomePosition
    from sitl.report import FlightReport
    from sitl.sensors import ImuPreset

from companion import __version__
from companion.cli import silence_closed_stdout, stdout_reader_gone
from companion.errors import CompanionError
from sitl.companion_commands import GAINS_DESCRIPTION, add_demo_arguments, add_gains_arguments, tune_gains
from sitl.companion_commands import demo as run_demo_command
from sitl.extra import require_sitl_extra
from sitl.shipped import SCENARIO_DIR, resolve_scenario, scenario_path


def _write_report(path: str, data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` (making its folder) and say where."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(data, indent=2) + "\n")
    print(f"report: {path}")


class _Progress:
    """One progress line on stderr, rewritten in place while a flight runs."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label = label
        self.enabled = enabled
        self.t0 = time.perf_counter()

    def __call__(self, fraction: float) -> None:
        if self.enabled:
            elapsed = time.perf_counter() - self.t0
            print(
                f"\r{self.label}: {100 * fraction:5.1f} %  ({elapsed:.1f} s)",
                end="",
                file=sys.stderr,
                flush=True,
            )

    def done(self) -> None:
        if self.enabled:
            print(file=sys.stderr)


def _imu_preset(args: argparse.Namespace) -> ImuPreset | None:
    """The IMU preset ``--imu`` names, None without."""
    from sitl.sensors import ImuPreset

    return None if args.imu is None else ImuPreset(args.imu)


def _fly(args: argparse.Namespace) -> int:
    from sitl.lockstep import baseline_controller, fly
    from sitl.plot import plot_flight
    from sitl.scenario import load_scenario, with_imu

    if not args.lockstep:
        raise CompanionError(
            "real-time flight against a daemon is `companion-sitl serve` with the daemon; "
            "use --lockstep to fly in one process as fast as the CPU allows"
        )
    scenario = with_imu(load_scenario(resolve_scenario(args.scenario)), _imu_preset(args))
    progress = _Progress(scenario.name, enabled=not args.quiet and sys.stderr.isatty())
    if args.measurement == "rendered":
        if args.controller == "baseline":
            raise CompanionError("the baseline flies on exact flows only: use --measurement oracle with it")
        from sitl.perception import fly_rendered

        result = fly_rendered(scenario, progress)
    else:
        make = baseline_controller if args.controller == "baseline" else None
        result = fly(
            scenario, make, measurement=args.measurement, progress=progress, controller_name=args.controller
        )
    progress.done()
    r = result.report
    print(
        f"{r['scenario']}: {r['duration_s']:.1f} s flown ({r['realtime_factor']:.0f}× real time), "
        f"{'COLLIDED' if r['collided'] else 'no collision'}, min clearance {r['min_clearance_m']:.3f} m, "
        f"final d {r['final_d_m']:.3f} m (d* {r['d_star_m']:.3f} m), "
        f"pseudo-distance {r['final_pseudo_d_m']:.3f} m (true {r['final_true_pseudo_d_m']:.3f} m), "
        f"RMS error {r['rms_d_err_m']:.3f} m"
    )
    if args.report:
        _write_report(args.report, r)
    if args.plot:
        plot_flight(result, scenario, Path(args.plot))
        print(f"plot: {args.plot}")
    return 1 if r["collided"] else 0


def _address(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _serve_faults(args: argparse.Namespace) -> list[Any]:
    """The faults added on the command line (``--faults`` file first, then each ``--fault``)."""
    from sitl.faults import load_faults, parse_fault

    faults = load_faults(args.faults) if args.faults else []
    return faults + [parse_fault(text) for text in args.fault]


def _fault_line(fault: Any) -> str:
    """One fault as the start-up lines list it: kind and window on serve's clock."""
    end = "permanent" if fault.duration_s is None else f"{fault.start_s + fault.duration_s:g} s"
    return f"{fault.kind} {fault.start_s:g} s → {end}"


def _serve(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from companion.heap import freeze_startup_heap
    from companion.io.frame_stream import FrameStreamServer
    from companion.io.signing import load_signing_key
    from sitl.faults import SpoofHeartbeat
    from sitl.scenario import load_scenario
    from sitl.serve import RealTimeSitl, open_endpoint

    extra = _serve_faults(args)  # a bad spec fails before the scenario loads and the kernels warm up
    scenario = load_scenario(resolve_scenario(args.scenario))
    freeze_startup_heap()  # serve keeps real time: no full collection walks what loading made
    with open_endpoint(scenario, args.companion, args.bind) as endpoint:
        frames = FrameStreamServer("127.0.0.1", args.frames_port) if args.frames_port is not None else None
        key = load_signing_key(Path(args.signing_key_file)) if args.signing_key_file else None
        sitl = RealTimeSitl(scenario, endpoint, frames=frames, signing_key=key, extra_faults=extra)
        host, port = endpoint.local_address
        peer = endpoint.peer or ("?", 0)
        print(
            f"{scenario.name}: {scenario.autopilot.flavour.value} autopilot on udp {host}:{port}, "
            f"sending to {peer[0]}:{peer[1]} until a peer speaks",
            flush=True,
        )
        faults = [*scenario.faults, *extra]
        if faults:
            print("faults (t = 0 s now): " + "; ".join(_fault_line(f) for f in faults), flush=True)
            if frames is None and any(f.kind in _CAMERA_KINDS for f in faults):
                print("note: camera faults act on rendered frames only: add --frames-port", flush=True)
            if key is None and any(isinstance(f, SpoofHeartbeat) and f.signing for f in faults):
                print("note: a signing spoofer is only told apart with --signing-key-file", flush=True)

        async def main() -> None:
            if frames is not None:
                await frames.start()
                names = ", ".join(c.name for c in sitl.rig.cameras) if sitl.rig else ""
                print(f"camera frames ({names}) on tcp 127.0.0.1:{frames.port}", flush=True)
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            status = None if args.quiet else (lambda line: print(line, flush=True))
            try:
                await sitl.run(args.duration, stop, status)
            finally:
                if frames is not None:
                    await frames.close()

        try:
            asyncio.run(main())
        finally:
            sitl.close()
        report = sitl.report()
    print(
        f"{report['duration_s']:.1f} s in real time, {'COLLIDED' if report['collided'] else 'no collision'}, "
        f"min clearance {report['min_clearance_m']:.3f} m, {report['late_steps']} late physics steps"
    )
    if args.report:
        _write_report(args.report, report)
    return 1 if report["collided"] else 0


_CAMERA_KINDS = frozenset(
    {
        "camera_dropout",
        "frozen_frames",
        "black_frames",
        "saturated_frames",
        "textureless_frames",
        "textureless_patch",
    }
)


def _yaml_flow(value: Any) -> str:
    """A default as it is written in ``--fault``: null, true, 0.5, camera, [imu,baro]."""
    if isinstance(value, list | tuple):
        return "[" + ",".join(_yaml_flow(v) for v in value) + "]"
    if value is None or isinstance(value, bool):
        return json.dumps(value)
    return str(value)


def _serve_epilog() -> str:
    """The fault kinds and their parameters (defaults), for ``serve --help``."""
    from sitl.faults import fault_kinds

    lines = [
        "faults: --fault KIND:key=value,... (values in YAML: null, [imu,uplink]); every kind takes",
        "start_s and duration_s (null: permanent), in seconds of serve's clock: t = 0 when serve",
        "announces its UDP port (t0_wall_s in the report, CLOCK_MONOTONIC). Kinds (defaults):",
    ]
    for kind, doc, params in fault_kinds():
        wrapped = textwrap.wrap(doc.replace("``", ""), 76)
        lines.append(f"  {kind:20s} {wrapped[0]}")
        lines += [f"  {'':20s} {more}" for more in wrapped[1:]]
        shown = {
            k: v
            for k, v in params.items()
            if (k, v) not in (("start_s", 2.0), ("duration_s", 2.0))  # the common defaults
        }
        if shown:
            text = ", ".join(f"{k}={_yaml_flow(v)}" for k, v in shown.items())
            lines.append(f"  {'':20s}   {text}")
    lines += [
        "",
        "Live: a dropped IMU sample leaves the autopilot repeating the last one (a companion drops it",
        "as stale); packets are UDP datagrams, each round packed per channel; spoof_heartbeat sends",
        "from a second socket; mode_change goes through the pilot's RC; wrong_hover_throttle divides",
        "the vehicle's true hover throttle by factor (the companion keeps its configured one).",
        "",
        "example: companion-sitl serve exp-ramp-25 --frames-port 5600 \\",
        "           --fault camera_dropout:start_s=20,duration_s=1 --fault packet_loss:rate=0.5,start_s=30",
    ]
    return "\n".join(lines)


def _home(text: str) -> HomePosition:
    from sitl.mavlink_autopilot import HomePosition

    try:
        lat, lon, alt = (float(x) for x in text.split(",")[:3])
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected LAT,LON,ALT in degrees and metres, got {text!r}"
        ) from None
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise argparse.ArgumentTypeError(f"latitude or longitude out of range in {text!r}")
    return HomePosition(lat, lon, alt)


def _cameras(args: argparse.Namespace) -> int:
    import asyncio
    import signal

    from companion.io.frame_stream import FrameStreamServer
    from sitl.external_cameras import (
        ExternalCameras,
        HomeSource,
        load_vehicle_radius_m,
        load_world_and_cameras,
    )

    path = str(resolve_scenario(args.world))
    world, cameras = load_world_and_cameras(path)
    frames = FrameStreamServer("127.0.0.1", args.frames_port)
    source = HomeSource.AUTOPILOT if args.home_from_autopilot else HomeSource.ARGUMENT
    tool = ExternalCameras(
        world,
        cameras,
        args.pose,
        frames,
        home=args.home,
        home_source=source,
        radius_m=load_vehicle_radius_m(path),
    )

    async def main() -> None:
        await frames.start()
        names = ", ".join(c.name for c in tool.rig.cameras)
        print(f"camera frames ({names}) on tcp 127.0.0.1:{frames.port}; pose from {args.pose}", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        try:
            await tool.run(
                args.duration, stop, None if args.quiet else (lambda line: print(line, flush=True))
            )
        finally:
            await frames.close()

    asyncio.run(main())
    report = tool.report()
    print(tool.summary_line())
    if args.report:
        _write_report(args.report, report)
    return 0 if report["poses"] and not report["collided"] else 1


def _check(args: argparse.Namespace) -> int:
    from sitl.scenario import load_scenario

    for name in args.scenarios:
        s = load_scenario(resolve_scenario(name))
        print(
            f"{name}: ok ({s.name}, {s.controller.law.value}, {len(s.controller.apertures)} aperture(s), "
            f"{s.duration_s:.0f} s, {s.autopilot.flavour.value})"
        )
    return 0


def _table(args: argparse.Namespace) -> int:
    from sitl.lockstep import baseline_controller, fly
    from sitl.scenario import load_scenario, with_imu

    paths = sorted(SCENARIO_DIR.glob("*.yaml"))
    groups = ["oracle", "baseline"] + (["rendered"] if args.rendered else [])
    head = "| scenario | law | d* (m) |" + "".join(
        f" {g}: final d (m) | {g}: min clearance (m) | {g}: RMS d − d* (m) |" for g in groups
    )
    rows = [head, "|---|---|---|" + "---|---|---|" * len(groups)]

    def cells(rep: FlightReport) -> str:
        final = "**collided**" if rep["collided"] else f"{rep['final_d_m']:.3f}"
        return f" {final} | {rep['min_clearance_m']:.3f} | {rep['rms_d_err_m']:.3f} |"

    for k, path in enumerate(paths):
        scenario = with_imu(load_scenario(path), _imu_preset(args))
        if not args.quiet and sys.stderr.isatty():
            print(f"\r[{k + 1}/{len(paths)}] {scenario.name:32s}", end="", file=sys.stderr, flush=True)
        reports = {
            "oracle": fly(scenario).report,
            "baseline": fly(scenario, baseline_controller, controller_name="baseline").report,
        }
        if args.rendered:
            from sitl.perception import fly_rendered

            reports["rendered"] = fly_rendered(scenario).report
        if args.reports:
            out = Path(args.reports)
            out.mkdir(parents=True, exist_ok=True)
            for group, rep in reports.items():
                (out / f"{scenario.name}.{group}.json").write_text(json.dumps(rep, indent=2) + "\n")
        r = reports["oracle"]
        rows.append(
            f"| {r['scenario']} | {r['law']} | {r['d_star_m']:.2f} |"
            + "".join(cells(reports[g]) for g in groups)
        )
    if not args.quiet and sys.stderr.isatty():
        print(file=sys.stderr)
    text = "\n".join(rows) + "\n"
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    else:
        print(text, end="")
    return 0


def _fault_matrix(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from sitl.fault_matrix import FLAVOURS, fly_row, rows, summary, table

    try:
        specs = rows(args.faults, args.scenarios, FLAVOURS, _imu_preset(args))
    except KeyError as exc:
        raise CompanionError(str(exc.args[0])) from None
    for name in {s.scenario for s in specs}:
        if not scenario_path(name).exists():
            raise CompanionError(f"no shipped scenario {name!r} in {SCENARIO_DIR}")
    results: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    show = not args.quiet

    def note(r: dict[str, Any]) -> None:
        results.append(r)
        if show:
            mark = (
                "" if r["ok"] else "  <-- " + ("COLLIDED" if r["collided"] else f"expected {r['expected']}")
            )
            print(
                f"[{len(results)}/{len(specs)} {time.perf_counter() - t0:6.1f} s] {r['scenario']} / "
                f"{r['flavour']} / {r['fault']}: {r['outcome']}, min clearance {r['min_clearance_m']:.2f} m"
                + mark,
                file=sys.stderr,
                flush=True,
            )

    if args.jobs <= 1:
        for spec in specs:
            note(fly_row(spec))
    else:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            for r in pool.map(fly_row, specs):
                note(r)
    text = table(results)
    line = summary(results)
    if args.table:
        Path(args.table).parent.mkdir(parents=True, exist_ok=True)
        Path(args.table).write_text(text + "\n" + line + "\n")
        print(f"table: {args.table}")
    else:
        print(text, end="")
    if args.report:
        _write_report(args.report, results)
    print(line)
    return 0 if all(r["ok"] for r in results) else 1


def _positive_seconds(text: str) -> float:
    """An argparse type: a finite, positive number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not (math.isfinite(value) and value > 0.0):
        raise argparse.ArgumentTypeError(f"{text!r}: seconds must be positive")
    return value


def _robustness(args: argparse.Namespace) -> int:
    from sitl.robustness import cells, fly_cells, summary, table

    try:
        todo = cells(args.scenarios, args.conditions)
    except KeyError as exc:
        raise CompanionError(str(exc.args[0])) from None
    for name in {c.scenario for c in todo}:
        if not scenario_path(name).exists():
            raise CompanionError(f"no shipped scenario {name!r} in {SCENARIO_DIR}")
    t0 = time.perf_counter()
    done: list[dict[str, Any]] = []

    def write(results: list[dict[str, Any]], partial: bool) -> None:
        note = f"\n{len(results)} of {len(todo)} cells so far\n" if partial else ""
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(table(results) + "\n" + summary(results) + "\n" + note)
        if args.report:
            Path(args.report).parent.mkdir(parents=True, exist_ok=True)
            Path(args.report).write_text(json.dumps(results, indent=2) + "\n")

    def note(r: dict[str, Any]) -> None:
        done.append(r)
        if len(done) < len(todo):
            write(done, partial=True)  # a long grid: what is flown so far is on disk
        if args.quiet:
            return
        if r["collided"]:
            final = "COLLIDED"
        elif r["final_d_m"] is None:
            final = "no surface under the aperture"
        else:
            final = f"final d {r['final_d_m']:.3f} m ({100 * r['final_d_rel_err']:+.1f} %)"
        what = f"{final}, min clearance {r['min_clearance_m']:.3f} m"
        print(
            f"[{len(done)}/{len(todo)} {time.perf_counter() - t0:6.1f} s] "
            f"{r['scenario']} / {r['condition']}: {what}",
            file=sys.stderr,
            flush=True,
        )

    results = fly_cells(todo, args.jobs, note, args.duration)
    write(results, partial=False)
    if args.out:
        print(f"table: {args.out}")
    else:
        print(table(results), end="")
    if args.report:
        print(f"report: {args.report}")
    print(summary(results))
    return 0  # a measurement, as the paper's table: collisions are in the cells, not the exit status


def _soak(args: argparse.Namespace) -> int:
    import tempfile

    from sitl.scenario import AutopilotFlavour, load_scenario
    from sitl.soak import run_soak, summary_lines

    scenario = load_scenario(resolve_scenario(args.scenario))
    flavour = AutopilotFlavour(args.flavour) if args.flavour else None
    every = (float(args.fault_every[0]), float(args.fault_every[1]))

    def progress(line: str) -> None:
        if not args.quiet:
            print(f"soak: {line}", file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory() as tmp:
        log = args.log or str(Path(tmp) / "soak.mcap")
        try:
            report = run_soak(
                scenario, args.duration, log, args.seed, every, flavour=flavour, progress=progress
            )
        except ValueError as exc:
            raise CompanionError(str(exc)) from None
        if not args.log:
            report["log"]["path"] = None  # checked, then removed with its temporary directory
    for line in summary_lines(report):
        print(line)
    if args.report:
        _write_report(args.report, report)
    missed = [k for k, v in report["targets"].items() if v is False]
    if missed:
        print(f"targets missed: {', '.join(missed)}", file=sys.stderr)
    return 0 if report["ok"] else 1


def _list(_args: argparse.Namespace) -> int:
    from sitl.scenario import load_scenario

    for path in sorted(SCENARIO_DIR.glob("*.yaml")):
        s = load_scenario(path)
        print(f"{path.stem:28s} {s.description}")
    return 0


def _warm_up(args: argparse.Namespace) -> int:
    from sitl.warm_up import warm_up

    done = warm_up()
    print(
        f"warm-up: {len(done.compiled)} numba kernels compiled or loaded from the cache "
        f"in {done.elapsed_s:.1f} s"
    )
    return 0


def _add_imu_option(parser: argparse.ArgumentParser, what: str) -> None:
    """``--imu PRESET``: fly with a named IMU instead of the scenario's own."""
    from sitl.sensors import ImuPreset  # numpy and the sensor models: light

    parser.add_argument(
        "--imu",
        choices=[p.value for p in ImuPreset],
        help=f"fly {what} with this IMU instead of the scenario's (px4_sih: PX4 SIH's vibration and "
        "bias residual, as measured)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``companion-sitl``."""
    parser = argparse.ArgumentParser(
        prog="companion-sitl",
        description="The lightweight physics SITL: fly the companion's laws over textured terrain.",
    )
    parser.add_argument("--version", action="version", version=f"companion-sitl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    fly = sub.add_parser("fly", help="fly one scenario and report how it went")
    fly.add_argument("scenario", help="a scenario YAML file, or the name of one in configs/scenarios/")
    fly.add_argument(
        "--lockstep", action="store_true", help="one process, simulated time, as fast as possible"
    )
    fly.add_argument(
        "--measurement",
        choices=["oracle", "rendered"],
        default="oracle",
        help="oracle: exact flows from the world geometry; rendered: the perception on images",
    )
    fly.add_argument(
        "--controller",
        choices=["law", "baseline"],
        default="law",
        help="law: the paper's nonlinear law; baseline: height ρ = |v|/|w| into a linear PD",
    )
    fly.add_argument("--report", metavar="OUT.json", help="write the JSON report here")
    fly.add_argument("--plot", metavar="OUT.png", help="write a plot of the flight here")
    fly.add_argument("--quiet", action="store_true", help="no progress line")
    _add_imu_option(fly, "the flight")
    fly.set_defaults(func=_fly)
    serve = sub.add_parser(
        "serve",
        help="run a scenario in real time with an emulated autopilot on MAVLink/UDP",
        description="Run a scenario in real time: an emulated autopilot on MAVLink/UDP, the cameras on\n"
        "a TCP frame stream, the scenario's faults (and any added here) on serve's own clock.",
        epilog=_serve_epilog(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    serve.add_argument("scenario", help="a scenario YAML file, or the name of one in configs/scenarios/")
    serve.add_argument(
        "--companion",
        type=_address,
        metavar="HOST:PORT",
        help="where to send MAVLink until a peer speaks (default 127.0.0.1:14540 PX4, :14550 ArduPilot)",
    )
    serve.add_argument(
        "--bind",
        type=_address,
        default=("127.0.0.1", 0),
        metavar="HOST:PORT",
        help="local address of the autopilot's socket (default 127.0.0.1, any port)",
    )
    serve.add_argument(
        "--frames-port",
        type=int,
        metavar="PORT",
        help="render the scenario's cameras and stream them on this TCP port (0: any free port)",
    )
    serve.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGINT)"
    )
    serve.add_argument(
        "--signing-key-file",
        metavar="PATH",
        help="MAVLink 2 signing: sign every frame, drop unsigned ones (the companion's key file format)",
    )
    serve.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="KIND:KEY=VALUE,...",
        help="add a fault to the scenario's (repeatable), e.g. camera_dropout:start_s=20,duration_s=1",
    )
    serve.add_argument(
        "--faults",
        metavar="FILE.yaml",
        help="add the faults listed in this YAML file (a list, as a scenario's faults:)",
    )
    serve.add_argument(
        "--report", metavar="OUT.json", help="write the run's report here (with each fault and what it did)"
    )
    serve.add_argument("--quiet", action="store_true", help="no status line each second")
    serve.set_defaults(func=_serve)
    cams = sub.add_parser(
        "cameras", help="render our cameras of our world from the pose an external autopilot SITL reports"
    )
    cams.add_argument("world", help="a scenario, or a world YAML (shapes/facets, optional cameras)")
    cams.add_argument(
        "--pose",
        required=True,
        metavar="URL",
        help="the simulator's MAVLink: udpin://HOST:PORT, udpout://HOST:PORT or tcp://HOST:PORT",
    )
    origin = cams.add_mutually_exclusive_group(required=True)
    origin.add_argument(
        "--home",
        type=_home,
        metavar="LAT,LON,ALT",
        help="the world's origin: the simulator's home, where its ground is (write --home=... if LAT < 0)",
    )
    origin.add_argument(
        "--home-from-autopilot",
        action="store_true",
        help="take the world's origin from HOME_POSITION (the autopilot's estimate at arming) instead",
    )
    cams.add_argument(
        "--frames-port",
        type=int,
        default=0,
        metavar="PORT",
        help="stream the frames on this TCP port (default: any free port, printed)",
    )
    cams.add_argument(
        "--duration", type=float, metavar="S", help="stop after S seconds (default: until SIGINT)"
    )
    cams.add_argument("--report", metavar="OUT.json", help="write what was seen here")
    cams.add_argument("--quiet", action="store_true", help="no status line each second")
    cams.set_defaults(func=_cameras)
    check = sub.add_parser("check", help="validate scenario files")
    check.add_argument("scenarios", nargs="+", metavar="SCENARIO")
    check.set_defaults(func=_check)
    table = sub.add_parser(
        "table", help="fly every shipped scenario (oracle flows) and print a markdown table"
    )
    table.add_argument("--out", metavar="FILE.md", help="write the table here instead of printing it")
    table.add_argument("--reports", metavar="DIR", help="also write each flight's JSON report into DIR")
    table.add_argument(
        "--rendered",
        action="store_true",
        help="also fly each scenario on rendered images (the product pipeline)",
    )
    table.add_argument("--quiet", action="store_true", help="no progress line")
    _add_imu_option(table, "every flight")
    table.set_defaults(func=_table)
    matrix = sub.add_parser(
        "fault-matrix",
        help="fly every fault on several scenarios, both autopilot flavours, and tabulate the outcomes",
    )
    matrix.add_argument("--report", metavar="OUT.json", help="write the rows as JSON here")
    matrix.add_argument(
        "--table", metavar="OUT.md", help="write the markdown table here instead of printing it"
    )
    matrix.add_argument("--jobs", type=int, default=2, metavar="N", help="flights in parallel (default 2)")
    matrix.add_argument(
        "--faults", nargs="+", metavar="FAULT", help="only these faults (names as in the table)"
    )
    matrix.add_argument("--scenarios", nargs="+", metavar="NAME", help="only these shipped scenarios")
    matrix.add_argument("--quiet", action="store_true", help="no progress lines")
    _add_imu_option(matrix, "every row")
    matrix.set_defaults(func=_fault_matrix)
    robust = sub.add_parser(
        "robustness",
        help="fly the paper's flights in wind, with wrong beliefs, a sagging battery, latency, a steep slope",
        description="The robustness table (sitl/robustness.py): the flat floor, the 25 % ramp, the steps and "
        "the corner climb, each under every condition (truth and the companion's belief stated apart), "
        "flown rendered in lockstep for the scenario's duration. Each cell: the final d against d* "
        "(χ d* over an unknown slope) and the minimum clearance. A measurement: it exits 0 whatever "
        "the cells show.",
    )
    robust.add_argument(
        "--out", metavar="FILE.md", help="write the markdown table here instead of printing it"
    )
    robust.add_argument("--report", metavar="OUT.json", help="write the cells as JSON here")
    robust.add_argument("--jobs", type=int, default=2, metavar="N", help="flights in parallel (default 2)")
    robust.add_argument("--scenarios", nargs="+", metavar="NAME", help="only these shipped scenarios (rows)")
    robust.add_argument(
        "--conditions", nargs="+", metavar="CONDITION", help="only these columns (names as in the table)"
    )
    robust.add_argument(
        "--duration",
        type=_positive_seconds,
        metavar="S",
        help="fly each cell S seconds instead of its scenario's duration (a quick look, not the table)",
    )
    robust.add_argument("--quiet", action="store_true", help="no progress lines")
    robust.set_defaults(func=_robustness)
    soak = sub.add_parser(
        "soak",
        help="a long lockstep flight of the guarded pipeline with faults sprinkled in: memory, timing, log",
    )
    soak.add_argument(
        "scenario", nargs="?", default="exp-flat-floor", help="a flat-floor scenario (default exp-flat-floor)"
    )
    soak.add_argument("--duration", type=float, default=3600.0, metavar="S", help="simulated seconds (3600)")
    soak.add_argument("--report", metavar="OUT.json", help="write the JSON report here")
    soak.add_argument(
        "--log", metavar="OUT.mcap", help="keep the flight's MCAP log here (default: checked, removed)"
    )
    soak.add_argument("--seed", type=int, metavar="N", help="the faults' seed (default: the scenario's)")
    soak.add_argument(
        "--flavour", choices=["px4", "ardupilot"], help="the autopilot (default: the scenario's)"
    )
    soak.add_argument(
        "--fault-every",
        nargs=2,
        type=float,
        default=(60.0, 120.0),
        metavar=("MIN", "MAX"),
        help="a fault starts every MIN to MAX simulated seconds (default 60 120)",
    )
    soak.add_argument("--quiet", action="store_true", help="no progress line each simulated minute")
    soak.set_defaults(func=_soak)
    lst = sub.add_parser("list", help="list the shipped scenarios")
    lst.set_defaults(func=_list)
    warm = sub.add_parser(
        "warm-up", help="compile the numba kernels into their cache, so that the first flight is not slow"
    )
    warm.set_defaults(func=_warm_up)
    demo = sub.add_parser("demo", help="the SITL and the companion daemon fly the 25 % ramp (companion demo)")
    add_demo_arguments(demo)
    demo.set_defaults(func=run_demo_command)
    gains = sub.add_parser(
        "tune-gains",
        help="rank candidate gains over SITL flights (companion tune gains)",
        description=GAINS_DESCRIPTION,
    )
    add_gains_arguments(gains)
    gains.set_defaults(func=tune_gains)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: a ``CompanionError`` becomes one clear line on stderr and exit code 2."""
    args = build_parser().parse_args(argv)
    try:
        require_sitl_extra()
        code = int(args.func(args))
        sys.stdout.flush()  # here, where a closed pipe is caught, not at the interpreter's exit
        return code
    except BrokenPipeError:
        if not stdout_reader_gone():
            raise
        silence_closed_stdout()  # the reader went away (`companion-sitl list | head`)
        return 0
    except CompanionError as exc:
        print(f"companion-sitl: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
