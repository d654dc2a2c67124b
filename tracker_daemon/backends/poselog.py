"""Pose logs: what OpenVR reported, frame by frame, as JSON Lines (see docs/poselog.md).

A log is a header line followed by one line per frame::

    {"format": "sparseposer-poselog", "version": 1, "universe": "Standing", "rate_hz": 60, ...}
    {"t": 0.0, "devices": [{"index": 0, "class": "HMD", "serial": "LHR-1A2B3C4D", "role": null,
      "matrix": [[1,0,0,0],[0,1,0,1.6],[0,0,1,0]], "pose_valid": true, "connected": true,
      "tracking_result": "Running_OK"}, ...], "events": [{"device": 3, "button": "Trigger", "pressed": true}]}

Gzip files are recognised by their magic bytes, whatever their name. Readers
reject a malformed line with the file and line number (``on_error="raise"``),
or skip and count it (``on_error="skip"``). A NaN or infinite number in a
device's matrix never raises: that device's pose counts as invalid.
"""
from __future__ import annotations

import datetime
import gzip
import io
import json
import logging
import math
import struct
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Iterable, Iterator

import numpy as np

from tracker_daemon.backends.base import (
    DEVICE_CLASSES,
    ButtonEvent,
    DeviceSample,
    FrameSample,
)
from tracker_daemon.files.atomic import AtomicFile, DeferSignals

log = logging.getLogger(__name__)

FORMAT = "sparseposer-poselog"
VERSION = 1
GZIP_MAGIC = b"\x1f\x8b"
ON_ERROR = ("raise", "skip")
_FLOAT = {float}


class PoseLogError(ValueError):
    """A pose log that cannot be read; ``str`` is one line naming the file and line."""

    def __init__(self, path: str | Path, line: int | None, message: str):
        self.path = str(path)
        self.line = line
        self.message = message
        where = f"{self.path}:{line}" if line is not None else self.path
        super().__init__(f"{where}: {message}")


@dataclass
class PoseLog:
    """A whole pose log in memory."""

    header: dict[str, Any]
    frames: list[FrameSample]
    path: str = ""
    skipped: int = 0  # malformed lines skipped (on_error="skip")
    skipped_lines: list[int] = field(default_factory=list)  # their line numbers (1-based)
    invalid_poses: int = 0  # device samples with NaN/inf numbers (read as pose_valid=False)

    @property
    def duration(self) -> float:
        return self.frames[-1].t - self.frames[0].t if self.frames else 0.0

    @property
    def rate_hz(self) -> float:
        if len(self.frames) > 1:
            return (len(self.frames) - 1) / max(self.duration, 1e-9)
        return float(self.header.get("rate_hz", 60.0))


def make_header(source: str = "", rate_hz: float | None = None, **extra: Any) -> dict[str, Any]:
    """A version-1 header. ``extra`` keys are kept as they are (JSON-serialisable)."""
    h: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "universe": "Standing",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "source": source,
    }
    if rate_hz is not None:
        h["rate_hz"] = float(rate_hz)
    h.update(extra)
    return h


# ----------------------------------------------------------------------------- reading


def open_text(path: str | Path) -> IO[str]:
    """Open a log for reading as text, gunzipping when the file starts with gzip's magic bytes."""
    path = Path(path)
    with open(path, "rb") as f:
        magic = f.read(2)
    if magic == GZIP_MAGIC:
        return io.TextIOWrapper(gzip.open(path, "rb"), encoding="utf-8")
    return open(path, "r", encoding="utf-8")


class _LineError(Exception):
    pass


def _finite(x: Any, what: str) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise _LineError(f"{what} must be a number, found {x!r}")
    try:
        return float(x)
    except OverflowError:  # an integer beyond any float (JSON allows them)
        raise _LineError(f"{what} is out of range ({str(x)[:12]}... has {len(str(x))} digits)") from None


def parse_header(obj: Any) -> dict[str, Any]:
    if not isinstance(obj, dict) or obj.get("format") != FORMAT:
        raise _LineError(f"not a pose log: the first line must be a header with \"format\": \"{FORMAT}\"")
    v = obj.get("version")
    if not isinstance(v, int) or isinstance(v, bool):
        raise _LineError(f"header has no integer \"version\" (found {v!r})")
    if v > VERSION or v < 1:
        raise _LineError(f"pose log version {v} is not supported (this reader reads version {VERSION})")
    return obj


def parse_device(d: Any, k: int) -> tuple[DeviceSample, bool]:
    """One device object -> (sample, had_nonfinite). Raises _LineError when malformed."""
    where = f"device {k}"
    if not isinstance(d, dict):
        raise _LineError(f"{where} must be an object")
    try:
        index = d["index"]
        cls = d["class"]
        m = d["matrix"]
    except KeyError as e:
        raise _LineError(f"{where}: missing field {e.args[0]!r}") from None
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise _LineError(f"{where}: 'index' must be a non-negative integer, found {index!r}")
    where = f"device {index}"
    if not isinstance(cls, str):
        raise _LineError(f"{where}: 'class' must be a string, found {cls!r}")
    if cls not in DEVICE_CLASSES:
        cls = "Other"
    serial = d.get("serial", "")
    if not isinstance(serial, str):
        raise _LineError(f"{where}: 'serial' must be a string, found {serial!r}")
    role = d.get("role")
    if role is not None and not isinstance(role, str):
        raise _LineError(f"{where}: 'role' must be a string or null, found {role!r}")
    if not isinstance(m, list) or len(m) != 3 or not all(isinstance(r, list) and len(r) == 4 for r in m):
        raise _LineError(f"{where}: 'matrix' must be 3 rows of 4 numbers")
    vals = m[0] + m[1] + m[2]
    if set(map(type, vals)) != _FLOAT:  # (JSON's floats, as the daemon writes them, need no check)
        vals = [_finite(x, f"{where}: matrix entry") for x in vals]
    matrix = np.array(vals, dtype=float).reshape(3, 4)
    nonfinite = not math.isfinite(sum(vals)) and not all(math.isfinite(x) for x in vals)  # (a finite sum: all are)
    flags = {}
    for key, default in (("pose_valid", True), ("connected", True)):
        v = d.get(key, default)
        if not isinstance(v, bool):
            raise _LineError(f"{where}: {key!r} must be true or false, found {v!r}")
        flags[key] = v
    result = d.get("tracking_result", "Running_OK")
    if not isinstance(result, str):
        raise _LineError(f"{where}: 'tracking_result' must be a string, found {result!r}")
    sample = DeviceSample(
        index=index,
        device_class=cls,
        serial=serial,
        role=role,
        matrix=matrix,
        pose_valid=flags["pose_valid"] and not nonfinite,
        connected=flags["connected"],
        tracking_result=result,
    )
    return sample, nonfinite


def parse_frame(obj: Any) -> tuple[FrameSample, int]:
    """One frame object -> (frame, number of device samples with NaN/inf)."""
    if not isinstance(obj, dict):
        raise _LineError("a frame line must be a JSON object")
    if "t" not in obj:
        raise _LineError("frame has no timestamp 't'")
    t = _finite(obj["t"], "timestamp 't'")
    if not math.isfinite(t):
        raise _LineError(f"timestamp 't' must be finite, found {t}")
    devs = obj.get("devices", [])
    if not isinstance(devs, list):
        raise _LineError("'devices' must be a list")
    devices, bad = [], 0
    for k, d in enumerate(devs):
        s, nonfinite = parse_device(d, k)
        devices.append(s)
        bad += nonfinite
    evs = obj.get("events", [])
    if not isinstance(evs, list):
        raise _LineError("'events' must be a list")
    events = []
    for e in evs:
        if not isinstance(e, dict) or not isinstance(e.get("device"), int) or not isinstance(e.get("button"), str):
            raise _LineError(f"event {e!r} needs an integer 'device' and a string 'button'")
        pressed = e.get("pressed", True)
        if not isinstance(pressed, bool):
            raise _LineError(f"event 'pressed' must be true or false, found {pressed!r}")
        events.append(ButtonEvent(device_index=e["device"], button=e["button"], pressed=pressed))
    return FrameSample(t=t, devices=devices, events=events), bad


MAX_LOGGED_SKIPS = 5  # malformed lines logged one by one; the rest are counted
MAX_LISTED_SKIPS = 1000  # line numbers kept in skipped_lines (bounded memory on a garbage file)


class PoseLogReader:
    """Streams the frames of a pose log (the header is read on construction).

    ``on_error="raise"`` stops at the first malformed frame line with a
    :class:`PoseLogError`; ``"skip"`` logs it, counts it in ``skipped`` and goes
    on. A missing or unreadable header always raises.
    """

    def __init__(self, path: str | Path, on_error: str = "raise"):
        if on_error not in ON_ERROR:
            raise ValueError(f"on_error must be one of {ON_ERROR}, not {on_error!r}")
        self.path = Path(path)
        self.on_error = on_error
        self.skipped = 0
        self.skipped_lines: list[int] = []
        self.invalid_poses = 0
        self.frames_read = 0
        self.read_error: str | None = None  # why the rest of a damaged file could not be read
        try:
            self._f = open_text(self.path)
        except OSError as e:
            raise PoseLogError(self.path, None, f"cannot open pose log ({e.strerror or e})") from None
        self._lineno = 0
        self._last_t = -math.inf
        self.header = self._read_header()

    def _next_line(self) -> str | None:
        try:
            line = self._f.readline()
        except (OSError, EOFError, UnicodeDecodeError, gzip.BadGzipFile, zlib.error) as e:
            raise PoseLogError(self.path, self._lineno + 1, f"unreadable ({type(e).__name__}: {e})") from None
        if not line:
            return None
        self._lineno += 1
        return line

    def _read_header(self) -> dict[str, Any]:
        while True:
            line = self._next_line()
            if line is None:
                self.close()
                raise PoseLogError(self.path, None, "empty file: a pose log starts with a header line")
            if line.strip():
                break
        try:
            return parse_header(json.loads(line))
        except json.JSONDecodeError as e:
            self.close()
            raise PoseLogError(self.path, self._lineno, f"header is not valid JSON ({e.msg})") from None
        except _LineError as e:
            self.close()
            raise PoseLogError(self.path, self._lineno, str(e)) from None

    def __iter__(self) -> Iterator[FrameSample]:
        return self

    def __next__(self) -> FrameSample:
        while True:
            try:
                line = self._next_line()
            except PoseLogError as e:
                if self.on_error == "raise":
                    self.close()
                    raise
                # A damaged file (a bad deflate block, a truncated gzip): what was read stands, the
                # rest is lost. Said once; the replay ends there as if the log ended.
                self.read_error = str(e)
                log.warning("%s; the rest of the log cannot be read and is skipped", e)
                line = None
            if line is None:
                self.close()
                raise StopIteration
            if not line.strip():
                continue
            try:
                try:
                    obj = json.loads(line)
                except RecursionError:
                    raise _LineError("nested too deeply to be a frame") from None
                except json.JSONDecodeError as e:
                    # (some of json's messages end in "at": "Unterminated string starting at")
                    raise _LineError(f"not valid JSON ({e.msg.removesuffix(' at')} at column {e.colno})") from None
                frame, bad = parse_frame(obj)
                if frame.t < self._last_t and self.on_error == "raise":
                    # (skipping it would drop the rest of a log whose clock once jumped; the replay
                    # re-syncs its clock instead, see backends/replay.py)
                    raise _LineError(f"timestamp {frame.t} goes back in time (previous {self._last_t})")
            except _LineError as e:
                err = PoseLogError(self.path, self._lineno, str(e))
                if self.on_error == "raise":
                    self.close()
                    raise err from None
                self.skipped += 1
                if len(self.skipped_lines) < MAX_LISTED_SKIPS:
                    self.skipped_lines.append(self._lineno)
                if self.skipped <= MAX_LOGGED_SKIPS:
                    more = "; further malformed lines are counted, not logged" if self.skipped == MAX_LOGGED_SKIPS else ""
                    log.warning("skipping %s%s", err, more)
                else:
                    log.debug("skipping %s", err)
                continue
            if bad:
                self.invalid_poses += bad
                log.debug("%s:%d: %d device pose(s) with NaN/inf read as invalid", self.path, self._lineno, bad)
            self._last_t = frame.t
            self.frames_read += 1
            return frame

    def close(self) -> None:
        f = getattr(self, "_f", None)
        if f is not None:
            f.close()
            self._f = None

    def __enter__(self) -> "PoseLogReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def read_poselog(path: str | Path, on_error: str = "raise") -> PoseLog:
    """Read a whole pose log (plain or gzip) into memory."""
    with PoseLogReader(path, on_error=on_error) as r:
        frames = list(r)
    return PoseLog(
        header=r.header,
        frames=frames,
        path=str(path),
        skipped=r.skipped,
        skipped_lines=r.skipped_lines,
        invalid_poses=r.invalid_poses,
    )


def read_header(path: str | Path) -> dict[str, Any]:
    with PoseLogReader(path) as r:
        return r.header


# ----------------------------------------------------------------------------- writing


def _num(x: float, decimals: int | None) -> float:
    x = float(x)
    if decimals is None or not math.isfinite(x):
        return x
    r = round(x, decimals)
    return 0.0 if r == 0 else r  # no "-0.0"


def device_to_dict(d: DeviceSample, decimals: int | None = 6) -> dict[str, Any]:
    m = np.asarray(d.matrix, dtype=float).reshape(3, 4)
    return {
        "index": int(d.index),
        "class": d.device_class,
        "serial": d.serial,
        "role": d.role,
        "matrix": [[_num(x, decimals) for x in row] for row in m],
        "pose_valid": bool(d.pose_valid),
        "connected": bool(d.connected),
        "tracking_result": d.tracking_result,
    }


def frame_to_dict(f: FrameSample, decimals: int | None = 6) -> dict[str, Any]:
    out: dict[str, Any] = {"t": _num(f.t, 6), "devices": [device_to_dict(d, decimals) for d in f.devices]}
    if f.events:
        out["events"] = [{"device": int(e.device_index), "button": e.button, "pressed": bool(e.pressed)} for e in f.events]
    return out


def _dumps(obj: Any) -> str:
    # allow_nan: a recorded NaN stays NaN (readers treat it as an invalid pose).
    return json.dumps(obj, separators=(",", ":"), allow_nan=True)


GZIP_END = b"\x03\x00"  # an empty final deflate block: ends a stream that a sync flush left byte-aligned
WRITE_CHUNK = 1 << 16  # bytes gathered before a write to the file


@dataclass
class _Mark:
    """Where the file ends after a sync point or a salvaged frame: a finished log can be cut there."""

    offset: int
    frames: int
    crc: int = 0
    size: int = 0
    z: Any = None  # the compressor as it was there (a sync point's; gzip only)


class PoseLogWriter:
    """Writes a pose log atomically (:class:`~tracker_daemon.files.atomic.AtomicFile`): to a
    temporary file beside ``path``, renamed over ``path`` on :meth:`close` (also after Ctrl-C
    inside ``with``); :meth:`abort`, or any other exception inside ``with``, discards it.
    ``compress=None`` gzips when the name ends in ``.gz``.

    ``flush_s`` (recordings): the temporary file is visible (``NAME.XXXXXXXX.partial``) and the stream is
    flushed to it every ``flush_s`` seconds (for gzip a Z_SYNC_FLUSH), so that a crash leaves a log that
    reads as far as it got; a write that fails (a full disk) sets :attr:`error`, and :meth:`close` then
    keeps the frames that are whole on disk (a finished gzip stream) instead of raising them away. A
    finish that fails keeps the temporary file (:attr:`tmp`)."""

    def __init__(
        self,
        path: str | Path,
        header: dict[str, Any] | None = None,
        decimals: int | None = 6,
        compress: bool | None = None,
        compresslevel: int = 6,
        flush_s: float | None = None,
    ):
        self.path = Path(path)
        self.decimals = decimals
        self.frames_written = 0
        self.flush_s = flush_s
        self.error: OSError | None = None  # the first write that failed
        self.committed = False  # close() renamed the file into place
        compress = self.path.name.endswith(".gz") if compress is None else compress
        # (gzip written here, not by GzipFile: a sync point must be known to cut a damaged stream back to)
        self._z = zlib.compressobj(compresslevel, zlib.DEFLATED, -zlib.MAX_WBITS) if compress else None
        self._crc = self._size = 0
        self._buf = bytearray()
        self._out: AtomicFile | None = AtomicFile(self.path, partial=flush_s is not None, buffering=0)
        self.tmp = self._out.tmp
        self._raw = self._out.file
        self._mark: _Mark | None = None  # the last sync point (flush_s only)
        self._pending: list[bytes] = []  # the lines written since
        h = dict(header) if header else make_header()
        h["format"], h["version"] = FORMAT, VERSION
        try:
            if compress:  # GzipFile's header with mtime 0: the same bytes as before
                xfl = {9: b"\x02", 1: b"\x04"}.get(compresslevel, b"\x00")
                self._buf += b"\x1f\x8b\x08\x00\x00\x00\x00\x00" + xfl + b"\xff"
            self._put((_dumps(h) + "\n").encode("utf-8"), frame=False)
            if flush_s is not None:
                self.flush()  # a crash from here on leaves at least the header
        except BaseException:
            self.abort()
            raise

    def write(self, frame: FrameSample) -> None:
        if self.error is not None:
            raise self.error
        self._put((_dumps(frame_to_dict(frame, self.decimals)) + "\n").encode("utf-8"))
        self.frames_written += 1
        if self.flush_s is not None and time.monotonic() >= self._next_flush:
            self.flush()

    def write_all(self, frames: Iterable[FrameSample]) -> None:
        for f in frames:
            self.write(f)

    def _put(self, line: bytes, frame: bool = True) -> None:
        if self.flush_s is not None and frame:
            self._pending.append(line)
        if self._z is not None:
            self._crc = zlib.crc32(line, self._crc)
            self._size += len(line)
            line = self._z.compress(line)
        self._buf += line
        if len(self._buf) >= WRITE_CHUNK:
            self._drain()

    def _drain(self) -> None:
        data = bytes(self._buf)
        self._buf.clear()
        try:
            n = 0
            while n < len(data):  # a raw write may take part of it (a disk filling up)
                n += self._raw.write(data[n:] if n else data)
        except OSError as e:
            self.error = self.error or e
            raise

    def flush(self) -> None:
        """Everything written so far to the file (not synced to disk): a sync point a crash or a full disk
        cuts the log back to at worst."""
        if self.error is not None:
            raise self.error
        if self._z is not None:
            self._buf += self._z.flush(zlib.Z_SYNC_FLUSH)
        self._drain()
        self._mark = _Mark(self._raw.tell(), self.frames_written, self._crc, self._size,
                           self._z.copy() if self._z is not None else None)
        self._pending.clear()
        self._next_flush = time.monotonic() + (self.flush_s or 0.0)

    def close(self) -> Path:
        """Finish the file and move it into place; returns its path. After a write error (``flush_s``):
        the frames whole on disk are kept (:attr:`frames_written`) and :attr:`error` says why the rest is
        not. A second Ctrl+C meanwhile waits until it is done."""
        if self._out is None:
            return self.path
        out, self._out = self._out, None
        with DeferSignals(self.path):
            try:
                if self.error is None:
                    try:
                        if self._z is not None:  # (sync, then finish: the bytes GzipFile wrote, examples/ included)
                            self._buf += self._z.flush(zlib.Z_SYNC_FLUSH) + self._z.flush(zlib.Z_FINISH)
                            self._buf += struct.pack("<II", self._crc, self._size & 0xFFFFFFFF)
                        self._drain()
                    except OSError:
                        pass  # (_drain keeps it in self.error: below)
                if self.error is not None:
                    if self._mark is None:
                        raise self.error
                    self._salvage()
            except BaseException:
                out.give_up()
                raise
            path = out.commit()
            self.committed = True  # (a Ctrl+C held meanwhile is delivered when this block ends)
            return path

    def _salvage(self) -> None:
        """After a failed write: cut the file back to the last sync point, write as many of the lines
        since as still fit, and end the stream where the last one that fit ends."""
        assert self._mark is not None
        marks = [self._mark]
        self._raw.truncate(self._mark.offset)
        self._raw.seek(self._mark.offset)
        z = self._mark.z
        self._buf.clear()
        for line in self._pending:
            m = marks[-1]
            self._buf += z.compress(line) + z.flush(zlib.Z_SYNC_FLUSH) if z is not None else line
            try:
                self._drain()
            except OSError:
                break
            marks.append(_Mark(self._raw.tell(), m.frames + 1, zlib.crc32(line, m.crc), m.size + len(line)))
        self._buf.clear()
        while True:  # the end (gzip: 10 bytes) may not fit after the last line: one line fewer then
            m = marks.pop()
            self._raw.truncate(m.offset)
            self._raw.seek(m.offset)
            if z is not None:
                self._buf += GZIP_END + struct.pack("<II", m.crc, m.size & 0xFFFFFFFF)
            try:
                self._drain()
                break
            except OSError:
                self._buf.clear()
                if not marks:
                    raise
        self.frames_written = m.frames
        log.debug("%s: kept %d frames after %s", self.path, m.frames, self.error)

    def abort(self) -> None:
        """Discard what was written; ``path`` is left untouched."""
        if self._out is None:
            return
        out, self._out = self._out, None
        out.discard()

    def __enter__(self) -> "PoseLogWriter":
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None or issubclass(exc_type, KeyboardInterrupt):
            self.close()
        else:
            self.abort()


def write_poselog(
    path: str | Path,
    frames: Iterable[FrameSample],
    header: dict[str, Any] | None = None,
    decimals: int | None = 6,
    compresslevel: int = 6,
) -> int:
    """Write a whole log atomically; returns the number of frames."""
    w = PoseLogWriter(path, header=header, decimals=decimals, compresslevel=compresslevel)
    try:
        w.write_all(frames)
    except BaseException:
        w.abort()
        raise
    w.close()
    return w.frames_written
