"""`sparseposer-daemon calibrate`: the Walk-In-Avatar T-pose calibration.

Live (SteamVR through OpenVR) by default, or over a recorded pose log with
``--log``. Writes the calibration file only when calibration succeeded.
A problem is raised (:class:`UserError`, :class:`CalibrationError`) for
``tracker_daemon.app.cli`` to print as one line.
"""
from __future__ import annotations

import argparse
import logging
import math
import sys
from pathlib import Path

from calibration.errors import CalibrationError
from calibration.file import CalibrationFileError, default_calibration_path, write_calibration
from calibration.fit import ARM_SPAN_RANGE_M, HEIGHT_RANGE_M
from calibration.roles import parse_roles
from calibration.session import CalibrationSession, SessionConfig, format_report
from tracker_daemon.app.errors import UserError
from tracker_daemon.backends.base import DeviceBackend
from tracker_daemon.backends.factory import make_backend
from tracker_daemon.backends.openvr_backend import SteamVRUnavailable
from tracker_daemon.files.atomic import check_output_path
from tracker_daemon.pacer import WindowsTimer

log = logging.getLogger(__name__)


def _number(text: str, what: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {what}: {text!r}") from None


def _seconds(minimum: float, strict: bool):
    """An argparse type: a finite number of seconds, > minimum (strict) or >= minimum."""
    def parse(text: str) -> float:
        v = _number(text, "a number of seconds")
        if not math.isfinite(v) or (v <= minimum if strict else v < minimum):
            raise argparse.ArgumentTypeError(f"must be {'>' if strict else '>='} {minimum:g} seconds, found {text}")
        return v
    return parse


def _metres(lo: float, hi: float):
    """An argparse type: a length in metres within lo..hi (said before the T-pose, not after it)."""
    def parse(text: str) -> float:
        v = _number(text, "a length in metres")
        if not math.isfinite(v) or not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be a length of {lo:g} to {hi:g} m, found {text}")
        return v
    return parse


def add_calibrate_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "calibrate",
        help="T-pose calibration: device roles, your body size, device-to-joint offsets",
        description="Stand in a T-pose (arms straight out to the sides, feet hip-width apart, looking ahead) "
        "and press a controller's trigger (or Enter, or wait for --countdown). The devices are averaged "
        "over half a second. Then, arms still out, nod and shake your head and roll both wrists for "
        "2.5 s (the pivot step, which measures where your head and wrists are; --no-pivot skips it). "
        "Roles, your dimensions and every device's offset to its joint are written to the calibration "
        "file. An existing file is replaced only when calibration succeeds.",
    )
    p.add_argument("--log", metavar="LOG", default=None, help="calibrate on a recorded pose log instead of live SteamVR")
    p.add_argument("--out", metavar="FILE", default=None,
                   help=f"calibration file to write (default: {default_calibration_path()})")
    p.add_argument("--countdown", type=_seconds(0.0, strict=False), default=None, metavar="N",
                   help="calibrate N seconds after start instead of waiting for a trigger press")
    p.add_argument("--height", type=_metres(*HEIGHT_RANGE_M), default=None, metavar="M",
                   help="your height in metres (overrides the one measured from the headset)")
    p.add_argument("--arm-span", type=_metres(*ARM_SPAN_RANGE_M), default=None, metavar="M",
                   help="your arm span, fingertip to fingertip, in metres (overrides the measured one)")
    p.add_argument("--roles", default=None, metavar="SERIAL=ROLE,...",
                   help="assign roles by device serial: Head, LeftHand, RightHand, Hips, LeftFoot, RightFoot")
    p.add_argument("--force", action="store_true",
                   help="accept a pose that fails the T-pose or stillness checks (warnings instead of errors)")
    p.add_argument("--window", type=_seconds(0.0, strict=True), default=0.5, metavar="S", help="seconds averaged (default 0.5)")
    p.add_argument("--pivot", type=_seconds(0.0, strict=False), default=2.5, metavar="S",
                   help="seconds of the pivot step after the T-pose (default 2.5)")
    p.add_argument("--no-pivot", action="store_true",
                   help="skip the pivot step: typical headset and controller mounts are assumed (less accurate)")
    p.add_argument("--timeout", type=_seconds(0.0, strict=True), default=None, metavar="S",
                   help="give up when no trigger comes within S seconds")
    return p


def _open_backend(log_path: str | None) -> DeviceBackend:
    """Live SteamVR, or the pose log replayed as fast as it reads."""
    if log_path is None:
        backend: DeviceBackend = make_backend("openvr")
        try:
            backend.open()
        except SteamVRUnavailable as e:
            raise UserError(str(e)) from e
        return backend
    backend = make_backend("replay", log_path, realtime=False)
    backend.open()  # a PoseLogError (a ValueError) or an OSError names the file
    return backend


def run_calibrate(args: argparse.Namespace) -> int:
    out = Path(args.out) if args.out else default_calibration_path()

    def say(line: str) -> None:
        print(line, flush=True)

    problem = check_output_path(out, "--out")
    if problem:  # said before the user stands in a T-pose, not after
        raise UserError(problem)
    overrides = parse_roles(args.roles)
    live = args.log is None
    cfg = SessionConfig(
        countdown=args.countdown,
        enter=live,
        window_s=args.window,
        retry=live,
        timeout_s=args.timeout,
        poll_interval_s=1.0 / 90.0 if live else 0.0,
        overrides=overrides,
        height=args.height,
        arm_span=args.arm_span,
        force=args.force,
        pivot_s=0.0 if args.no_pivot else args.pivot,
    )
    backend = _open_backend(args.log)
    try:
        with WindowsTimer():  # its polls every 1/90 s: Windows' default 15.6 ms timer would take 2-3 times that
            res = CalibrationSession(backend, cfg, report=say).run()
    except CalibrationError as e:
        raise CalibrationError(f"{e}; {out} was not changed") from None
    except KeyboardInterrupt:
        print(f"sparseposer-daemon calibrate: interrupted; {out} was not changed", file=sys.stderr)
        return 130
    finally:
        backend.close()
    for line in format_report(res):
        say(line)
    try:
        write_calibration(res.to_calibration(), out)
    except CalibrationFileError as e:  # a body the daemon would refuse to load: keep the old file
        raise CalibrationError(f"the calibration came out unusable ({e}); {out} was not changed") from None
    except OSError as e:
        raise UserError(f"cannot write {out} ({e.strerror or e})") from e
    say(f"wrote {out}")
    return 0
