"""The one-line terminal status and the final summary of a run.

:class:`StatusLine` redraws one terminal line a few times a second (``\\r``,
on a terminal only, cut to its width; elsewhere one line every ``plain_interval_s``), e.g.::

    59.9 Hz  tick p50 1.21 ms p99 2.40 ms  overruns 0  hmd ok  lhand ok  rhand held  hip ok  lfoot ok  rfoot ok  frames 1200
"""
from __future__ import annotations

import io
import os
import shutil
import sys
import threading
import time
from typing import IO, Any

from tracker_daemon.stats import TickStats


def format_status(stats: TickStats, devices: dict[str, str]) -> str:
    rate, p50, p99 = stats.recent()
    dev = "  ".join(f"{k} {v}" for k, v in devices.items())
    # the devices before the frame count: on a narrow terminal the line is cut from the end
    return (f"{rate:5.1f} Hz  tick p50 {p50:5.2f} ms p99 {p99:5.2f} ms  overruns {stats.overruns}  "
            f"{dev}  frames {stats.ticks}")


def _columns(stream: IO[str]) -> int:
    """The terminal's width (``COLUMNS`` first, as :func:`shutil.get_terminal_size`; 80 when unknown)."""
    env = os.environ.get("COLUMNS", "")
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return os.get_terminal_size(stream.fileno()).columns
    except (AttributeError, ValueError, OSError, io.UnsupportedOperation):
        return shutil.get_terminal_size((80, 24)).columns


def format_summary(s: dict[str, Any]) -> str:
    t = s["tick_ms"]
    lines = [
        f"frames {s['ticks']} in {s['duration_s']:.1f} s ({s['rate_hz'] or 0:.1f} Hz, target {s['target_rate_hz']:g} Hz)",
        f"tick latency (poll -> send) p50 {t['p50']} ms, p99 {t['p99']} ms, max {t['max']} ms; "
        f"overruns {s['overruns']}; CPU {s['cpu_ms_per_tick']} ms per tick",
    ]
    rss = s.get("rss_mb") or {}
    if rss.get("end") is not None:
        lines.append(f"memory {rss['end']} MB resident (start {rss['start']} MB, peak {rss['peak']} MB)")
    if s.get("device_losses"):
        lost = ", ".join(f"{k} {v}" for k, v in s["device_losses"].items() if v)
        if lost:
            lines.append(f"tracking losses (every gap counts): {lost}")
    if s.get("flickering_devices"):
        lines.append(f"devices that drop out often: {', '.join(s['flickering_devices'])}")
    for reason, by_sensor in (s.get("rejected_poses") or {}).items():
        lines.append(f"poses refused as {reason}: " + ", ".join(f"{k} {v}" for k, v in by_sensor.items()))
    if s.get("dropped_nonfinite_frames"):
        lines.append(f"frames not sent (not finite): {s['dropped_nonfinite_frames']}")
    if s.get("skipped_log_lines"):
        lines.append(f"pose-log lines skipped (malformed): {s['skipped_log_lines']}")
    if s.get("time_resyncs"):
        lines.append(f"pose-log clock jumps re-synced: {s['time_resyncs']}")
    if s.get("read_error"):
        lines.append(f"pose log damaged, the rest was skipped: {s['read_error']}")
    return "\n".join(lines)


class StatusLine:
    """Redraws one status line on a terminal; quiet does nothing.

    The tick thread only formats the line; a background thread writes it. A
    console write can block (Windows' QuickEdit mode holds every write while the
    user selects text), and that must never stall the 60 Hz loop.
    """

    def __init__(self, stream: IO[str] | None = None, quiet: bool = False, interval_s: float = 0.25,
                 plain_interval_s: float = 5.0) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.quiet = quiet
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self.interval_s = interval_s if self.tty else plain_interval_s
        self._next = 0.0
        self._width = 0
        self._drawn = False
        self._pending: str | None = None
        self._wake = threading.Event()
        self._lock = threading.Lock()  # one writer at a time (the thread, or clear())
        self._writer: threading.Thread | None = None

    def update(self, stats: TickStats, devices: dict[str, str], now: float | None = None) -> None:
        if self.quiet or stats.ticks < 10:
            return
        now = time.perf_counter() if now is None else now
        if now < self._next:
            return
        self._next = now + self.interval_s
        self._pending = format_status(stats, devices)  # newest line wins; older ones are dropped
        if self._writer is None:
            self._writer = threading.Thread(target=self._write_loop, name="status-line", daemon=True)
            self._writer.start()
        self._wake.set()

    def _write_loop(self) -> None:
        while not self.quiet:
            self._wake.wait()
            self._wake.clear()
            self._write_pending()

    def flush(self) -> None:
        """Write the newest pending line now (the background thread normally does)."""
        self._write_pending()

    def _write_pending(self) -> None:
        with self._lock:
            line, self._pending = self._pending, None
            if line is None or self.quiet:
                return
            try:
                if self.tty:
                    # one row less than the terminal is wide: a line that wraps makes "\r" redraw only its
                    # last row, and the status scrolls (Windows' console: 120 columns; macOS Terminal: 80)
                    line = line[: max(_columns(self.stream) - 1, 20)]
                    pad = max(0, self._width - len(line))
                    self.stream.write("\r" + line + " " * pad)
                    self._width = len(line)
                    self._drawn = True
                else:
                    self.stream.write(line + "\n")
                self.stream.flush()
            except (OSError, ValueError):
                self.quiet = True  # terminal gone: keep running silently

    def clear(self) -> None:
        self._write_pending()  # the last line, then end it
        if self._drawn and not self.quiet:
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass
        self._drawn = False
