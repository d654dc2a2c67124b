"""`sparseposer-daemon`: one command, a subcommand per job.

Each subcommand lives in its own module, which offers ``add_<name>_parser`` and
``run_<name>``; this file only wires them (:data:`COMMANDS`) and keeps the one error
convention (:mod:`tracker_daemon.app.errors`): a problem the user can fix is one line
``sparseposer-daemon CMD: error: ...`` on stderr and exit code 2.
"""
from __future__ import annotations

import argparse
import logging
import logging.handlers
import queue
import sys
from dataclasses import dataclass
from typing import Callable

from tracker_daemon.app import bench, calibrate, demo, record, run, view
from tracker_daemon.app.errors import EXIT_INTERRUPTED, EXIT_USER_ERROR, UserError
from tracker_daemon.tools import synth


@dataclass(frozen=True)
class Command:
    add_parser: Callable[[argparse._SubParsersAction], argparse.ArgumentParser]
    run: Callable[[argparse.Namespace], int]


# subcommand -> its parser and what runs it, in the order `--help` lists them
COMMANDS: dict[str, Command] = {
    "demo": Command(demo.add_demo_parser, demo.run_demo),
    "run": Command(run.add_run_parser, run.run_run),
    "bench": Command(bench.add_bench_parser, bench.run_bench),
    "calibrate": Command(calibrate.add_calibrate_parser, calibrate.run_calibrate),
    "record": Command(record.add_record_parser, record.run_record),
    "synth": Command(synth.add_synth_parser, synth.run_synth),
    "view": Command(view.add_view_parser, view.run_view),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="sparseposer-daemon",
        description="Full-body VR tracking from six devices (SparsePoser), streamed over OSC.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS.values():
        command.add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not args.command:
        parser.print_help()
        return EXIT_USER_ERROR
    empty = empty_option(parser, args)
    if empty:
        print(f"sparseposer-daemon {args.command}: error: {empty}", file=sys.stderr)
        return EXIT_USER_ERROR
    listener = _LogWriter()
    try:
        return int(COMMANDS[args.command].run(args) or 0)
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except (UserError, OSError, ValueError) as e:
        # Bad input of the user's, or a file that cannot be read or written: one clear line,
        # no traceback (-vv shows it).
        if args.verbose >= 2:
            raise
        listener.stop()
        print(f"sparseposer-daemon {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_USER_ERROR
    finally:
        listener.stop()


# The options that name a file or a folder (by their metavar): an empty one is refused, not read as the default.
PATH_METAVARS = frozenset({"FILE", "LOG", "OUT", "PATH", "DIR", "FILE.vrm"})


def empty_option(parser: argparse.ArgumentParser, args: argparse.Namespace) -> str | None:
    """The first path option given an empty value, as one line, or None. ``--out ""`` (an unset variable in a
    script) must not mean the default: for ``calibrate`` that is overwriting the user's calibration."""
    subparsers = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    command = getattr(args, "command", None)
    actions = subparsers[0].choices[command]._actions if subparsers and command else parser._actions
    for action in actions:
        if not action.option_strings or action.metavar not in PATH_METAVARS:  # (hosts and the rest: their own checks)
            continue
        value = getattr(args, action.dest, None)
        if value == action.default:
            continue
        for v in value if isinstance(value, list) else [value]:
            if isinstance(v, str) and not v.strip():
                return f"{action.option_strings[-1]} was given an empty path; give one, or leave the option out"
    return None


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and e.filename and e.strerror:  # "IsADirectoryError: [Errno 21] ..." reads badly
        where = f"{e.filename} -> {e.filename2}" if e.filename2 else str(e.filename)
        return f"{where}: {e.strerror}"
    return " ".join(str(e).split("\n"))


class _LogWriter:
    """Log records are written by a background thread: a blocked console (Windows'
    QuickEdit selection) must not stall the 60 Hz loop that logs."""

    def __init__(self) -> None:
        root = logging.getLogger()
        q: queue.SimpleQueue = queue.SimpleQueue()
        self._listener = logging.handlers.QueueListener(q, *root.handlers, respect_handler_level=True)
        self._handlers = root.handlers
        root.handlers = [logging.handlers.QueueHandler(q)]
        self._listener.start()
        self._running = True

    def stop(self) -> None:
        """Flush what is queued and give the console back (idempotent)."""
        if self._running:
            self._running = False
            self._listener.stop()
            logging.getLogger().handlers = self._handlers


if __name__ == "__main__":  # python -m tracker_daemon.app.cli
    sys.exit(main())
