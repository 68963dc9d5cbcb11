"""`andon tracker --port URL`: read a Polhemus FASTRAK and print its records as they arrive.

One line per record on stdout: with ``--json`` a JSON object (`station`, `status`,
`position` in the units asked for, `euler` [az, el, roll] degrees and/or `quaternion`
[w, x, y, z] as the output list gives, `units`, `time` = the client's monotonic clock in
seconds, and `world_pose` {camera: {position, quaternion}} when ``--calibration`` is
given); without it a readable line. Link events (skipped bytes, time-outs, disconnects,
reconnects, command errors) go to stderr. Imports only the tracker modules, numpy and
pyserial.

``--no-init`` sends nothing at all: ``--format``, ``--items`` and ``--units`` then say what
the stream already holds (their defaults become the unit's factory defaults: ascii,
2,4,1, inches).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from andon.cli import CommandError
from andon.client.fastrak import (
    FastrakConfig,
    FastrakConnected,
    FastrakTracker,
    TrackerEvent,
)
from andon.client.fastrak_records import (
    FastrakError,
    FastrakRecord,
    FastrakReply,
    Units,
    parse_items,
    parse_stations,
)
from andon.client.tracking import TrackerCalibration, pose_to_json
from andon.engine.errors import InputError


def configure(parser: argparse.ArgumentParser) -> None:
    """Add the `tracker` subcommand's arguments."""
    parser.add_argument("--port", required=True, help="pyserial URL or device path")
    parser.add_argument("--baud", type=int, default=115200, help="baud rate (default 115200)")
    parser.add_argument("--json", action="store_true", help="print one JSON object per record")
    parser.add_argument("--count", type=int, default=None, help="stop after N records")
    parser.add_argument("--stations", default="1", help="enabled stations, e.g. 1,2")
    parser.add_argument(
        "--units", choices=("cm", "in"), default=None, help="position units (default cm)"
    )
    parser.add_argument(
        "--format", choices=("ascii", "binary"), default="ascii", help="record format"
    )
    parser.add_argument("--items", default=None, help="output list, e.g. 2,4,1 (the default)")
    parser.add_argument(
        "--quaternion", action="store_true", help="output list 2,11,1 (quaternion, not Euler)"
    )
    parser.add_argument(
        "--mode",
        choices=("continuous", "polled"),
        default="continuous",
        help="stream (C) or poll with P (default continuous)",
    )
    parser.add_argument(
        "--rate", type=float, default=None, help="polls per second in polled mode (default: max)"
    )
    parser.add_argument(
        "--hemisphere", default="1,0,0", help="zenith of the working hemisphere (default 1,0,0)"
    )
    parser.add_argument("--no-init", action="store_true", help="listen only, send nothing")
    parser.add_argument("--reset", action="store_true", help="send ^Y first and wait")
    parser.add_argument(
        "--reset-wait", type=float, default=15.0, help="seconds to wait after ^Y (default 15)"
    )
    parser.add_argument(
        "--command-pause",
        type=float,
        default=0.1,
        help="seconds after each configuration command (default 0.1)",
    )
    parser.add_argument(
        "--reply-timeout",
        type=float,
        default=2.0,
        help="seconds to wait for each answer while initialising (default 2)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=2.0,
        help="report a silence longer than this many seconds (default 2)",
    )
    parser.add_argument(
        "--calibration",
        default=None,
        metavar="FILE.json",
        help="TrackerCalibration JSON: adds world_pose per camera",
    )


def _config(args: argparse.Namespace) -> FastrakConfig:
    if args.quaternion and args.items is not None:
        raise CommandError("give either --items or --quaternion, not both")
    items = (2, 11, 1) if args.quaternion else parse_items(args.items or "2,4,1")
    units: Units = "cm"
    if args.units == "in" or (args.units is None and args.no_init):
        units = "in"
    if args.no_init and args.mode == "polled":
        raise CommandError("--mode polled sends P to the tracker; it cannot go with --no-init")
    if args.count is not None and args.count < 1:
        raise CommandError(f"expected --count of at least 1, got {args.count}")
    try:
        hemisphere = tuple(float(v) for v in args.hemisphere.split(","))
    except ValueError:
        raise CommandError(f"expected --hemisphere X,Y,Z, got {args.hemisphere!r}") from None
    if len(hemisphere) != 3:
        raise CommandError(f"expected --hemisphere X,Y,Z, got {args.hemisphere!r}")
    return FastrakConfig(
        port=args.port,
        baudrate=args.baud,
        stations=parse_stations(args.stations),
        units=units,
        items=items,
        binary=args.format == "binary",
        continuous=args.mode == "continuous",
        hemisphere=(hemisphere[0], hemisphere[1], hemisphere[2]),
        initialise=not args.no_init,
        reset=args.reset,
        reset_wait_s=args.reset_wait,
        command_pause_s=args.command_pause,
        reply_timeout_s=args.reply_timeout,
        read_timeout_s=args.timeout,
    )


def record_json(record: FastrakRecord, calibration: TrackerCalibration | None) -> dict[str, Any]:
    """The JSON object printed for one record."""
    out = record.to_json()
    if calibration is not None and record.station == calibration.station:
        out["world_pose"] = {
            cam: pose_to_json(pose) for cam, pose in calibration.world_poses(record).items()
        }
    return out


def _fmt(values: tuple[float, ...] | None, width: int, decimals: int) -> str:
    assert values is not None
    return " ".join(f"{v:{width}.{decimals}f}" for v in values)


def record_text(record: FastrakRecord, calibration: TrackerCalibration | None) -> str:
    """The readable line printed for one record."""
    status = "ok" if record.status_ok else f"status {record.status!r} ({record.status_message})"
    parts = [f"station {record.station}  {status}"]
    if record.position is not None:
        parts.append(f"pos {record.units} {_fmt(record.position, 8, 2)}")
    if record.euler is not None:
        parts.append(f"az/el/roll {_fmt(record.euler, 8, 2)}")
    if record.quaternion is not None:
        parts.append(f"q {_fmt(record.quaternion, 7, 4)}")
    parts.append(f"t {record.received_time:.4f}")
    if calibration is not None and record.station == calibration.station:
        for cam, pose in calibration.world_poses(record).items():
            parts.append(f"{cam} at {_fmt(tuple(float(v) for v in pose.position), 7, 4)} m")
    return "  ".join(parts)


def _report(event: TrackerEvent) -> None:
    if isinstance(event, FastrakConnected):
        if event.attempt:
            print(f"andon tracker: reconnected to {event.port}", file=sys.stderr, flush=True)
    elif isinstance(event, FastrakError):
        print(f"andon tracker: warning: {event.message}", file=sys.stderr, flush=True)
    elif isinstance(event, FastrakReply):
        text = event.raw.decode("latin-1").rstrip()
        print(f"andon tracker: reply {text!r}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Open the tracker, print records until --count is reached (or Ctrl-C)."""
    try:
        config = _config(args)
    except InputError as exc:
        raise CommandError(str(exc)) from None
    calibration = TrackerCalibration.load(args.calibration) if args.calibration else None
    if calibration is not None and calibration.station not in config.stations:
        raise CommandError(
            f"the calibration is for station {calibration.station}, which is not among "
            f"--stations {args.stations}"
        )
    fmt = config.record_format
    if calibration is not None and not (fmt.has_position and (fmt.has_euler or fmt.has_quaternion)):
        raise CommandError(
            "--calibration needs position (item 2) and Euler angles (4) or a quaternion (11) "
            f"in the output list, got {list(config.items)}"
        )
    tracker = FastrakTracker(config)
    try:
        tracker.open()
    except OSError as exc:  # serial.SerialException is an OSError
        raise CommandError(f"could not open {args.port}: {exc}") from None
    except FastrakError as exc:
        raise CommandError(f"could not initialise the tracker on {args.port}: {exc}") from None
    printed = 0

    def done() -> bool:
        return args.count is not None and printed >= args.count

    try:
        next_poll = time.monotonic()
        while not done():
            if not config.continuous:
                if args.rate:
                    time.sleep(max(0.0, next_poll - time.monotonic()))
                    next_poll = max(time.monotonic(), next_poll) + 1.0 / args.rate
                try:
                    tracker.poll(timeout=config.read_timeout_s)
                except FastrakError as exc:
                    _report(exc)
                    time.sleep(0.05)  # the port may be reconnecting: do not spin
            event = tracker.get(timeout=0.1 if config.continuous else 0.0)
            while event is not None and not done():
                if isinstance(event, FastrakRecord):
                    line = (
                        json.dumps(record_json(event, calibration))
                        if args.json
                        else record_text(event, calibration)
                    )
                    print(line, flush=True)
                    printed += 1
                else:
                    _report(event)
                event = tracker.get(timeout=0.0)
    finally:
        tracker.close()
    return 0
