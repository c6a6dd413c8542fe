"""The ``companion`` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from companion import __version__
from companion.errors import CompanionError

if TYPE_CHECKING:
    from companion.config import AutopilotSection


def _check_config(args: argparse.Namespace) -> int:
    import math

    from companion.config import load_config
    from companion.control.terrain import lemma1_gain_bounds, steepest_guaranteed_slope_rad

    cfg = load_config(args.file)
    signing = _check_signing(cfg.autopilot)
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
    print(f"  {signing}")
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


def _check_signing(ap: AutopilotSection) -> str:
    """The link's signing and allowed senders, the key file checked as the daemon checks it."""
    import os

    from companion.io.signing import (
        CREDENTIALS_VARIABLE,
        allowed_senders,
        credential_name,
        load_signing_key,
    )

    senders = ", ".join(str(s) for s in allowed_senders(ap.allowed_senders, ap.system_id))
    path = ap.signing_key_file
    if path is None:
        return f"MAVLink signing off: any sender on the link can pose as the autopilot; senders {senders}"
    name = credential_name(path)
    if name is not None and not os.environ.get(CREDENTIALS_VARIABLE):
        return (
            f"MAVLink signing on, key from the systemd credential {name!r} (checked when the service "
            f"starts); senders {senders}"
        )
    load_signing_key(path)
    return f"MAVLink signing on, key file {path} ok; senders {senders}"


def _signing_key_new(args: argparse.Namespace) -> int:
    import getpass
    import os

    from companion.io.signing import passphrase_key, write_key_file

    key = None
    if args.passphrase:
        if sys.stdin.isatty():
            phrase = getpass.getpass("passphrase (as given to MAVProxy's signing setup): ")
        else:
            phrase = sys.stdin.readline().removesuffix("\n")
        if not phrase:
            raise CompanionError("signing-key new --passphrase: empty passphrase")
        try:
            key = passphrase_key(phrase)
        except UnicodeEncodeError:
            raise CompanionError("signing-key new --passphrase: the passphrase must be ASCII") from None
    write_key_file(Path(args.path), key)
    how = "from the passphrase (SHA-256)" if key is not None else "random"
    print(
        f"wrote {args.path}: a {how} MAVLink signing key, 64 hex digits, mode 0600, owner uid {os.geteuid()}"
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


def _replay(args: argparse.Namespace) -> int:
    import json

    from companion.replay import replay, stderr_progress

    tty = sys.stderr.isatty()
    summary = replay(
        args.log,
        config_path=args.config,
        settings=args.set or (),
        out_path=args.out,
        progress=stderr_progress() if tty else None,
    )
    if tty:
        print(file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(summary.as_dict(), indent=2) + "\n")
    _emit(summary.format())
    as_recorded = args.config is None and not args.set
    return 1 if as_recorded and not summary.identical else 0


def _emit(text: str) -> None:
    """Print for ``plot`` and ``log``; a reader that went away (``| head``) ends the output quietly."""
    import os

    try:
        print(text, flush=True)
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


def _plot(args: argparse.Namespace) -> int:
    from companion.plot import plot_log

    result = plot_log(args.log, args.out)
    _emit(
        f"wrote {result.path} ({result.width_px}×{result.height_px} px)"
        + "".join(f"\n  note: {note}" for note in result.notes)
    )
    return 0


def _log_info(args: argparse.Namespace) -> int:
    import json

    from companion.logtools import describe, format_report, report_json

    report = describe(args.log, gap_factor=args.gap_factor)
    _emit(json.dumps(report_json(report), indent=2) if args.json else format_report(report))
    return 0


def _log_recover(args: argparse.Namespace) -> int:
    from companion.logtools import recover

    _emit(recover(args.log, args.out).format())
    return 0


def _tune_latency(args: argparse.Namespace) -> int:
    from companion.tune.latency import LatencyError, LatencyOptions, estimate_latency

    lo_ms, hi_ms = args.window_ms
    try:
        options = LatencyOptions(window_s=(lo_ms / 1e3, hi_ms / 1e3))
    except ValueError as exc:
        raise LatencyError(f"--window-ms {lo_ms:g} {hi_ms:g}: {exc}") from None
    tty = sys.stderr.isatty()

    def progress(frames: int, imu_samples: int) -> None:
        print(
            f"\r{args.log}: {frames} frames, {imu_samples} IMU samples", end="", file=sys.stderr, flush=True
        )

    report = estimate_latency(
        args.log,
        camera=args.camera,
        config_path=args.config,
        options=options,
        progress=progress if tty else None,
    )
    if tty:
        print(file=sys.stderr)
    note = f"; log {report.log_note}" if report.log_note else ""
    lines = [
        f"{report.path}: {report.frames} frames, {report.imu_samples} IMU samples "
        f"over {report.duration_s:.1f} s{note}"
    ]
    for result in report.cameras:
        if isinstance(result, LatencyError):
            lines.append(f"  {result}")
        else:
            lines += [f"  {result.summary()}", f"    {result.config_line()}"]
    _emit("\n".join(lines))
    return 0 if report.ok else 2


def _calibrate(args: argparse.Namespace) -> int:
    import asyncio

    from companion.calibrate import (
        Chessboard,
        calibrate,
        images_in_folder,
        views_from_source,
        write_calibration,
    )
    from companion.config import load_config

    board = Chessboard.parse(args.board, args.square_mm)
    cfg = load_config(args.config)
    cameras = {c.name: c for c in cfg.cameras}
    if args.camera not in cameras:
        raise CompanionError(
            f"{args.config}: no camera named {args.camera!r}; the cameras are {list(cameras)}"
        )
    camera = cameras[args.camera]
    if args.images:
        images = list(images_in_folder(args.images))
    else:
        url = args.source or camera.source
        tty = sys.stderr.isatty()

        def progress(taken: int, seen: int) -> None:
            print(f"\r{url}: {taken}/{args.views} views ({seen} frames)", end="", file=sys.stderr, flush=True)

        images = asyncio.run(
            views_from_source(
                url,
                camera,
                board,
                views=args.views,
                min_interval_s=args.interval_s,
                timeout_s=args.timeout_s,
                progress=progress if tty else None,
            )
        )
        if tty:
            print(file=sys.stderr)
    result = calibrate(images, board, fit_k3=args.k3)
    lines = [f"camera {camera.name!r}: {result.summary()}"]
    if args.dry_run:
        lines.append(f"  not written (--dry-run): {result.config_fields()}")
    else:
        backup = write_calibration(args.config, camera.name, result)
        lines.append(f"  wrote {args.config} (the previous one kept as {backup})")
    _emit("\n".join(lines))
    return 0


def _positive_factor(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 1.0:
        raise argparse.ArgumentTypeError(f"must be above 1, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``companion``."""
    parser = argparse.ArgumentParser(
        prog="companion",
        description="Terrain following by average optical flow: the onboard companion and its tools.",
    )
    parser.add_argument("--version", action="version", version=f"companion {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # flies the SITL: sitl's command, found at run time (companion never imports sitl); its own
    # parser reads the rest of the command line, --help included
    demo = sub.add_parser("demo", help="run the demonstration and write its report and plot", add_help=False)
    demo.set_defaults(plugin="demo")
    run = sub.add_parser("run", help="run the companion: connect, engage, follow the terrain, hand back")
    run.add_argument("--config", required=True, help="the companion's YAML configuration")
    run.add_argument("--log", help="the flight log (default: record.directory/flight-DATE.mcap)")
    run.set_defaults(func=_run)
    check = sub.add_parser("check-config", help="validate a configuration and report its guarantees")
    check.add_argument("file", help="the companion's YAML configuration")
    check.set_defaults(func=_check_config)
    keys = sub.add_parser("signing-key", help="MAVLink 2 signing keys: new")
    key_sub = keys.add_subparsers(dest="key_command", metavar="KEY_COMMAND", required=True)
    new_key = key_sub.add_parser(
        "new",
        help="write a new signing key file (64 hex digits, mode 0600; an existing file is not overwritten)",
        description="Write a new MAVLink 2 signing key to PATH as 64 hex digits, mode 0600, owned by\n"
        "the user running this. Random by default; with --passphrase the key is the SHA-256 of a\n"
        "passphrase read from the terminal (or one line of stdin), the key MAVProxy's\n"
        "`signing setup PASSPHRASE` installs on the autopilot.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    new_key.add_argument("path", metavar="PATH", help="the key file to create")
    new_key.add_argument(
        "--passphrase",
        action="store_true",
        help="derive the key from a passphrase, asked for (never on the command line)",
    )
    new_key.set_defaults(func=_signing_key_new)
    rep = sub.add_parser(
        "replay",
        help="feed a flight log's recorded inputs through the core again, with changed settings if asked",
        description="Feed the frames, IMU, barometer and autopilot attitude that each step of the\n"
        "core consumed in a recorded flight through the same core again, and say how far the new\n"
        "run departs from the recorded one (setpoints, flows per aperture, pseudo-distance).\n"
        "With the recorded settings every output is bit for bit the recorded one; a cut log is\n"
        "replayed up to the cut. Exit code 1 if, with the recorded settings, an output differs\n"
        "(2 for a bad log or setting).",
        epilog="examples:\n"
        "  companion replay flight.mcap\n"
        "  companion replay flight.mcap --set law.k_p=30 --set law.d_star_m=2 --out tuned.mcap\n"
        "  companion replay flight.mcap --set cameras[0].latency_s=0.02",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    rep.add_argument("log", metavar="LOG.mcap", help="a flight log recorded by companion run")
    rep.add_argument("--config", help="replay with this configuration instead of the one the log recorded")
    rep.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override one config field (dotted path, VALUE read as YAML), e.g. law.k_p=12; repeatable",
    )
    rep.add_argument(
        "--out",
        metavar="NEW.mcap",
        help="write a new log: every recorded message, and the replay's outputs on /replay/…",
    )
    rep.add_argument("--json", metavar="FILE", help="also write the summary as JSON")
    rep.set_defaults(func=_replay)
    plot = sub.add_parser("plot", help="draw a flight log's figures (speed, flows, distance, β, …) as a PNG")
    plot.add_argument("log", help="the flight log (MCAP)")
    plot.add_argument("--out", help="the PNG to write (default: beside the log, LOG.png)")
    plot.set_defaults(func=_plot)
    logs = sub.add_parser("log", help="flight log tools: info, recover")
    log_sub = logs.add_subparsers(dest="log_command", metavar="LOG_COMMAND", required=True)
    info = log_sub.add_parser("info", help="channels, rates, duration, events, gaps, damage of a log")
    info.add_argument("log", help="the flight log (MCAP)")
    info.add_argument("--json", action="store_true", help="print JSON instead of text")
    info.add_argument(
        "--gap-factor",
        type=_positive_factor,
        default=5.0,
        help="a gap is a silence longer than this many periods of its channel (default 5)",
    )
    info.set_defaults(func=_log_info)
    rec = log_sub.add_parser("recover", help="rewrite everything readable of a cut log into a complete MCAP")
    rec.add_argument("log", help="the damaged flight log (MCAP)")
    rec.add_argument("out", help="the complete MCAP to write")
    rec.set_defaults(func=_log_recover)
    cal = sub.add_parser(
        "calibrate",
        help="a camera's intrinsics and distortion from views of a chessboard, written into the config",
        description="Find a chessboard in views of the camera (a folder of images, or its live source),\n"
        "fit the pinhole camera and its distortion (OpenCV), print the reprojection error and write\n"
        "fx_px, fy_px, cx_px, cy_px, distortion and calibration_rms_px into the camera's entry of the\n"
        "config (the old file kept as CONFIG.bak). Move the board over the whole field, near and far,\n"
        "tilted up to ~45° each way; the whole board in every view, sharp.",
        epilog="examples:\n"
        "  companion calibrate --config vehicle.yaml --camera down --board 9x6 --square-mm 25\n"
        "  companion calibrate --config vehicle.yaml --camera down --board 9x6 --square-mm 25 --images DIR",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    cal.add_argument("--config", required=True, help="the companion's YAML configuration (written)")
    cal.add_argument("--camera", required=True, help="the camera's name in the config")
    cal.add_argument(
        "--board", required=True, metavar="COLSxROWS", help="the chessboard's inner corners, e.g. 9x6"
    )
    cal.add_argument("--square-mm", type=float, required=True, help="the side of one square, in mm")
    cal.add_argument(
        "--images", metavar="DIR", help="calibrate from this folder's images, not the live source"
    )
    cal.add_argument(
        "--source", metavar="URL", help="a camera source other than the config's (v4l2://, gst://, …)"
    )
    cal.add_argument("--views", type=int, default=20, help="live: the views to take (default 20)")
    cal.add_argument(
        "--interval-s", type=float, default=1.0, help="live: at least this long between views (default 1 s)"
    )
    cal.add_argument(
        "--timeout-s",
        type=float,
        default=120.0,
        help="live: give up taking views after this long (default 120)",
    )
    cal.add_argument(
        "--k3", action="store_true", help="also fit k3 (wide-angle lenses; views up to the image's corners)"
    )
    cal.add_argument("--dry-run", action="store_true", help="print the result, do not write the config")
    cal.set_defaults(func=_calibrate)
    tune = sub.add_parser("tune", help="camera latency from a log, gains from SITL campaigns")
    tune_sub = tune.add_subparsers(dest="tune_command", metavar="TUNE_COMMAND", required=True)
    latency = tune_sub.add_parser(
        "latency",
        help="each camera's latency (stamp minus exposure) from the rotation its frames see against the gyro",
        description="Estimate each camera's latency_s from a log recorded while the vehicle was rotated "
        "(a wiggle about each axis, in hand or in flight, a few tens of °/s at 1–3 Hz, in front of "
        "texture) and print the config line to use.",
    )
    latency.add_argument("log", metavar="LOG.mcap", help="the flight log (MCAP) with frames and IMU samples")
    latency.add_argument("--camera", help="calibrate only this camera (its name or index)")
    latency.add_argument(
        "--window-ms",
        nargs=2,
        type=float,
        default=(-50.0, 150.0),
        metavar=("A", "B"),
        help="the latencies searched, in ms (default -50 150)",
    )
    latency.add_argument("--config", help="the cameras' config, when the log holds none (or to override it)")
    latency.set_defaults(func=_tune_latency)
    gains = tune_sub.add_parser(
        "gains",
        help="rank candidate gains over SITL flights of a spec's variations (and fly the held-back set)",
        add_help=False,
    )
    gains.set_defaults(plugin="tune-gains")
    return parser


PLUGIN_GROUP = "companion.commands"
PLUGIN_HINT = "pip install 'flight-companion[sitl]' (in a checkout: make setup)"


def plugin_command(name: str) -> Callable[[Sequence[str]], int]:
    """The command ``name`` of the entry-point group ``companion.commands`` (the SITL's: demo, tune-gains)."""
    from importlib.metadata import entry_points

    command = " ".join(name.split("-"))
    found = entry_points(group=PLUGIN_GROUP, name=name)
    if not found:
        raise CompanionError(f"`companion {command}` flies the SITL, which is not installed: {PLUGIN_HINT}")
    try:
        loaded: Callable[[Sequence[str]], int] = next(iter(found)).load()
    except ImportError as exc:
        raise CompanionError(
            f"`companion {command}` flies the SITL, which is not installed ({exc.name or exc} missing): "
            f"{PLUGIN_HINT}"
        ) from None
    return loaded


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: parse, run, and turn a CompanionError into one clear line and exit code 2."""
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    plugin = getattr(args, "plugin", None)
    if rest and plugin is None:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    try:
        if plugin is not None:
            return int(plugin_command(plugin)(rest))
        return int(args.func(args))
    except CompanionError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
