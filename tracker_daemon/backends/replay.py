"""The mock OpenVR: a device backend fed by a pose log.

Real-time mode follows the log's own clock: ``poll()`` answers the latest
frame whose timestamp has come (``log_t0 + speed * elapsed``, elapsed on
``time.perf_counter`` since :meth:`open`), carrying every button event of the frames
it stepped over, so that a trigger press is never lost. Fast mode answers the
next frame on every poll. With ``loop`` the log starts over with its timestamps
shifted so that time keeps increasing; without it, ``poll()`` answers None
once the log has ended.

Time you can trust: a log whose clock jumps (a timestamp far in the future, a step back)
is re-synced: the frame after the jump follows the one before it by one period, and the
rest of the log keeps its own spacing from there. The first jump is reported, the others
counted (``time_resyncs``); no frame is dropped. A damaged file ends the replay where it
stops being readable (``read_error``), as if the log ended there.

Frames are streamed from the file (a 10-minute log is not held in memory);
a :class:`~tracker_daemon.backends.poselog.PoseLog` or a list of frames works too.

Reading ahead: :meth:`prefetch` decodes the frames the next poll will look at (up to
``AHEAD`` of them) between ticks, when the daemon has sent its frame, so that a poll
is what a device's is: take the frame whose time has come. Without it a poll decodes
what it needs itself; either way the frames, their times and their events are the same.
"""
from __future__ import annotations

import collections
import copy
import logging
import time
from pathlib import Path
from typing import Callable, Iterator, Sequence

from tracker_daemon.backends.base import FrameSample
from tracker_daemon.backends.poselog import PoseLog, PoseLogReader

log = logging.getLogger(__name__)

# Frames decoded ahead by prefetch(): the one a poll answers, one more for a late tick to step over, and
# the one after them, which tells the poll where to stop.
AHEAD = 3


class ReplayBackend:
    def __init__(
        self,
        source: str | Path | PoseLog | Sequence[FrameSample],
        realtime: bool = True,
        loop: bool = False,
        speed: float = 1.0,
        on_error: str = "skip",
        clock: Callable[[], float] = time.perf_counter,  # (not monotonic: backends/base.py says why)
        max_gap_s: float = 1.0,
    ):
        if speed <= 0:
            raise ValueError("speed must be positive")
        self.source = source
        self.realtime = realtime
        self.loop = loop
        self.speed = float(speed)
        self.on_error = on_error
        self.clock = clock
        self.max_gap_s = float(max_gap_s)  # a longer step forward (or any step back) is a clock jump
        self.time_resyncs = 0
        self.read_error: str | None = None
        self._prev_t: float | None = None  # the last frame's time, as answered
        self.header: dict = {}
        self._skipped_done = 0
        self._invalid_done = 0
        self.loops = 0  # completed passes over the log
        self.frames_returned = 0
        self._it: Iterator[FrameSample] | None = None
        self._reader: PoseLogReader | None = None
        self._ahead: collections.deque[FrameSample] = collections.deque()  # decoded, not yet answered
        self._exhausted = False  # the log (without loop: its last pass) has no frame left to decode
        self._current: FrameSample | None = None
        self._pending_events: list = []
        self._offset = 0.0  # added to log times (grows with each loop)
        self._first_t = 0.0
        self._period = 1.0 / 60.0
        self._t0_wall = 0.0
        self._ended = False
        self._opened = False

    # -- source handling
    def _open_pass(self) -> None:
        if self._reader is not None:
            self.read_error = self.read_error or self._reader.read_error
            self._skipped_done += self._reader.skipped
            self._invalid_done += self._reader.invalid_poses
            self._reader.close()
            self._reader = None
        src = self.source
        if isinstance(src, (str, Path)):
            self._reader = PoseLogReader(src, on_error=self.on_error)
            self.header = self._reader.header
            self._it = iter(self._reader)
        elif isinstance(src, PoseLog):
            self.header = src.header
            self._it = iter(src.frames)
        else:
            self._it = iter(src)

    def _pull(self) -> FrameSample | None:
        """The next frame of the log, on the shifted clock; loops if asked."""
        assert self._it is not None
        f = next(self._it, None)
        if f is None:
            if self._reader is not None and self._reader.read_error:
                self.read_error = self._reader.read_error
            if not self.loop or self.read_error:
                return None
            self.loops += 1
            self._open_pass()
            f = next(self._it, None)
            if f is None:
                return None
            # the new pass starts one period after the last frame answered
            self._offset = (self._prev_t if self._prev_t is not None else f.t) + self._period - f.t
        return self._check_clock(self._shift(f))

    def _shift(self, f: FrameSample) -> FrameSample:
        if self._offset == 0.0:
            return f
        g = copy.copy(f)
        g.t = f.t + self._offset
        return g

    def _check_clock(self, g: FrameSample) -> FrameSample:
        """The frame, or a re-synced copy when its time jumps from the previous one's."""
        if self._prev_t is not None:
            dt = g.t - self._prev_t
            if dt < 0 or dt > self.max_gap_s:
                # (the frame may be the caller's own, from a PoseLog or a list: the caller gets a copy)
                self.time_resyncs += 1
                new_t = self._prev_t + self._period
                self._offset += new_t - g.t
                if self.time_resyncs == 1:
                    log.warning("%s: the log's clock jumps by %+.3f s at t=%.3f s: re-synced to one frame later "
                                "(further jumps are counted in the statistics, not logged)", self.source, dt,
                                self._prev_t)
                g = copy.copy(g)
                g.t = new_t
        self._prev_t = g.t
        return g

    # -- DeviceBackend
    def open(self) -> None:
        self.close()
        self._skipped_done = self._invalid_done = 0
        self._offset = 0.0
        self.loops = 0
        self._ended = False
        self.time_resyncs = 0
        self.read_error = None
        self._prev_t = None
        self._open_pass()
        self._ahead.clear()
        self._exhausted = False
        first = next(self._it, None)  # type: ignore[arg-type]
        if first is None:
            if self._reader is not None and self._reader.read_error:
                raise ValueError(self._reader.read_error)
            raise ValueError(f"{self.source}: the pose log has no frames")
        first = self._check_clock(first)
        self._ahead.append(first)
        self._first_t = first.t
        rate = self.header.get("rate_hz") if isinstance(self.header, dict) else None
        if isinstance(rate, (int, float)) and rate > 0:
            self._period = 1.0 / float(rate)
        self._current = None
        self._pending_events = []
        self._t0_wall = self.clock()
        self._opened = True

    def log_time(self) -> float:
        """Where the log's clock stands now (real-time mode)."""
        return self._first_t + (self.clock() - self._t0_wall) * self.speed

    def _decode_ahead(self, n: int) -> None:
        """Frames decoded until ``n`` wait unanswered, or the log has none left."""
        while len(self._ahead) < n and not self._exhausted:
            f = self._pull()
            if f is None:
                self._exhausted = True
            else:
                self._ahead.append(f)

    def _peek(self) -> FrameSample | None:
        """The next frame not yet answered (decoded now if prefetch has not), or None at the log's end."""
        self._decode_ahead(1)
        return self._ahead[0] if self._ahead else None

    def prefetch(self) -> None:
        """Decode ahead what the next poll will look at (between ticks: the daemon calls it after its send).
        The frames answered are the same with or without it."""
        if self._opened and not self._ended:
            self._decode_ahead(AHEAD)

    def poll(self) -> FrameSample | None:
        if not self._opened:
            self.open()
        if self._ended:
            return None
        if not self.realtime:
            f = self._peek()
            if f is None:
                self._ended = True
                return None
            self._ahead.popleft()
            self.frames_returned += 1
            return f
        now = self.log_time()
        nxt = self._peek()
        while nxt is not None and nxt.t <= now:
            self._current = self._ahead.popleft()
            self._pending_events.extend(self._current.events)
            self.frames_returned += 1
            nxt = self._peek()
        if self._current is None:  # before the first frame (cannot happen after open)
            return None
        if nxt is None and now > self._current.t + self._period:
            self._ended = True
            return None
        out = copy.copy(self._current)
        out.events = self._pending_events  # events of every frame stepped over, once
        self._pending_events = []
        return out

    @property
    def skipped(self) -> int:
        """Malformed lines skipped so far, over all passes."""
        return self._skipped_done + (self._reader.skipped if self._reader else 0)

    @property
    def invalid_poses(self) -> int:
        """Device samples with NaN/inf read so far (reported as pose_valid=False)."""
        return self._invalid_done + (self._reader.invalid_poses if self._reader else 0)

    @property
    def ended(self) -> bool:
        return self._ended

    def close(self) -> None:
        if self._reader is not None:
            self.read_error = self.read_error or self._reader.read_error
            self._skipped_done += self._reader.skipped
            self._invalid_done += self._reader.invalid_poses
            self._reader.close()
            self._reader = None
        self._opened = False

    def __enter__(self) -> "ReplayBackend":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
