"""``sparseposer-daemon record --out LOG``: record a live SteamVR session to a pose log.

Polls the OpenVR backend at a fixed rate (absolute deadlines, no drift) and
writes every frame; Ctrl-C (or ``--duration``) ends the recording and the log
is moved into place atomically. Until then it is ``NAME.XXXXXXXX.partial`` beside it, flushed every
``FLUSH_S`` seconds: what a crash leaves, readable as far as it got. ``--log FILE`` re-records a replay instead
(to trim, re-rate or clean a log: malformed lines are dropped).
"""
from __future__ import annotations

import argparse
import logging
import math
import threading
from pathlib import Path
from typing import Any, Callable

from tracker_daemon.app.errors import UserError
from tracker_daemon.app.session import SignalStop, open_backend
from tracker_daemon.backends.base import DeviceBackend
from tracker_daemon.backends.factory import make_backend
from tracker_daemon.backends.openvr_backend import DEFAULT_CLASSES
from tracker_daemon.backends.poselog import PoseLogWriter, make_header
from tracker_daemon.files.atomic import check_output_path
from tracker_daemon.pacer import Pacer, WindowsTimer
from tracker_daemon.tracking.sensors import DeviceClass

log = logging.getLogger(__name__)

# The matrix values' decimals a recording may be written with: 3 keeps a position to 0.5 mm and a rotation to
# about 0.05 degrees (2 would be 5 mm and half a degree; 0 rounds the rotations to integers); 17 is all a
# float64 has.
MIN_DECIMALS, MAX_DECIMALS = 3, 17


# How often a recording is flushed to its file (for gzip a sync point): what a crash loses at most.
FLUSH_S = 2.0


def record(
    backend: Any,
    out: str | Path,
    rate_hz: float = 60.0,
    duration_s: float | None = None,
    realtime: bool = True,
    decimals: int | None = 6,
    source: str = "openvr",
    max_frames: int | None = None,
    stop: threading.Event | None = None,
    started: Callable[[Path], None] | None = None,
) -> dict[str, Any]:
    """Poll an opened ``backend`` and write its frames to ``out`` until it ends, ``duration_s``
    passes, ``max_frames`` are written, ``stop`` is set or Ctrl-C. Returns a summary dict.
    Real time: the daemon's own pacer (absolute deadlines, Windows' 1 ms timer).

    The frames go to ``NAME.XXXXXXXX.partial`` beside ``out`` (``started`` is told its name), flushed
    every ``FLUSH_S``, renamed to ``out`` at the end. A write that fails (a full disk) ends the recording,
    and the frames written before it are kept in ``out``: a :class:`UserError` says how many."""
    header = make_header(source=source, rate_hz=rate_hz)
    events = 0
    serials: set[str] = set()
    pacer = Pacer(rate_hz)
    w = PoseLogWriter(out, header=header, decimals=decimals, flush_s=FLUSH_S)  # (OSError: nothing written yet)
    if started is not None:
        started(w.tmp)
    pacer.start()
    try:
        with WindowsTimer():
            while stop is None or not stop.is_set():
                if realtime:
                    pacer.wait()
                f = backend.poll()
                if f is None:
                    break
                w.write(f)
                events += len(f.events)
                serials.update(d.serial for d in f.devices)
                if max_frames is not None and w.frames_written >= max_frames:
                    break
                if duration_s is not None and pacer.clock() - pacer.t0 >= duration_s:
                    break
                if realtime:
                    pacer.finish()  # far behind: the missed deadlines are skipped, the grid kept
    except KeyboardInterrupt:
        pass
    except OSError:
        if w.error is None:  # not the log's: what was recorded is kept all the same (finally)
            raise
    finally:
        _finish(w, out)
    summary = {"frames": w.frames_written, "events": events, "devices": sorted(serials), "overruns": pacer.overruns,
               "seconds": pacer.clock() - pacer.t0, "out": str(out)}
    if w.error is not None:
        raise UserError(f"cannot write {out} ({w.error.strerror or w.error}): the recording stopped there; "
                        f"its first {w.frames_written} frames are kept in {out}")
    return summary


def _finish(w: PoseLogWriter, out: str | Path) -> None:
    try:
        w.close()
    except KeyboardInterrupt:  # a Ctrl+C while the file was finished, held until it was safe: it was stopping anyway
        if not w.committed:
            raise
    except OSError as e:
        why = (w.error or e).strerror or w.error or e
        kept = f"the recording so far is kept in {w.tmp}" if w.tmp.is_file() else "nothing could be kept"
        raise UserError(f"cannot write {out} ({why}): {kept}") from None


def add_record_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "record",
        help="record a live SteamVR session to a pose log",
        description="Record what SteamVR reports (every device's pose, flags and button events) to a pose log "
        "(JSON Lines, gzip when the name ends in .gz). Stop with Ctrl-C or --duration.",
    )
    p.add_argument("--out", required=True, metavar="LOG", help="pose log to write, e.g. session.jsonl.gz")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds")
    p.add_argument("--rate", type=float, default=60.0, metavar="HZ", help="polling rate (default 60)")
    p.add_argument("--decimals", type=int, default=6, help=f"decimals of the matrix values ({MIN_DECIMALS}-{MAX_DECIMALS}, default 6)")
    p.add_argument("--base-stations", action="store_true", help="record base stations (TrackingReference) too")
    p.add_argument("--log", default=None, metavar="FILE", help="re-record a pose log instead of SteamVR (as fast as possible)")
    return p


def run_record(args: argparse.Namespace) -> int:
    if not (math.isfinite(args.rate) and args.rate > 0):
        raise UserError(f"--rate must be a positive number, found {args.rate:g}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        raise UserError(f"--duration must be a positive number of seconds, found {args.duration:g}")
    if not MIN_DECIMALS <= args.decimals <= MAX_DECIMALS:  # fewer rounds the rotations away (0: to integers)
        raise UserError(f"--decimals must be {MIN_DECIMALS} to {MAX_DECIMALS}, found {args.decimals}")
    problem = check_output_path(args.out, "--out")
    if problem:
        raise UserError(problem)
    backend: DeviceBackend
    if args.log:
        backend = make_backend("replay", args.log, realtime=False, loop=False)
        realtime, source = False, f"record --log {Path(args.log).name}"
    else:
        stations = (DeviceClass.TRACKING_REFERENCE.value,) if args.base_stations else ()
        backend = make_backend("openvr", classes=DEFAULT_CLASSES + stations)
        realtime, source = True, "openvr"
    open_backend(backend)  # SteamVR not running, or a log that cannot be read: one line

    def started(tmp: Path) -> None:  # (the name a crash leaves the recording under)
        if realtime:
            print(f"recording to {tmp} (renamed to {args.out} at the end) at {args.rate:g} Hz; Ctrl-C to stop",
                  flush=True)

    stop = threading.Event()
    # Ctrl-C, Ctrl+Break, SIGTERM, SIGHUP (the terminal closed), and on Windows the console window closing:
    # the log is finished and kept
    with SignalStop(stop.set):
        try:
            summary = record(backend, args.out, rate_hz=args.rate, duration_s=args.duration, realtime=realtime,
                             decimals=args.decimals, source=source, stop=stop, started=started)
        except OSError as e:  # a PoseLogError (a ValueError) names its file and line itself
            raise UserError(f"cannot write {args.out} ({e.strerror or e})") from None
        finally:
            backend.close()
    print(f"wrote {summary['out']}: {summary['frames']} frames, {summary['seconds']:.1f} s, "
          f"{len(summary['devices'])} devices, {summary['events']} button events, {summary['overruns']} overruns")
    return 0
