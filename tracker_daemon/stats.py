"""Live statistics of the daemon, in fixed-size storage.

:class:`TickStats` keeps everything in fixed-size storage, so a daemon that runs
for hours does not grow: latency histograms (0.01 ms bins up to 100 ms, exact
max) of the tick and of the engine's graph for the whole run's percentiles, a ring
of the last few seconds' latencies for the live status line
(:mod:`tracker_daemon.app.status`), and the CPU time per tick, sampled once a
second (:meth:`TickStats.sample_cpu`: ``time.process_time`` is a system call, on some
VMs a tenth of a millisecond, too dear to read every tick).

Resident memory: ``/proc/self/statm`` on Linux, the working set from
``K32GetProcessMemoryInfo`` on Windows (through ctypes: no psutil needed),
``resource.getrusage`` maxrss elsewhere on POSIX (peak, not current). Time stolen by a
hypervisor (:func:`host_steal_seconds`): ``/proc/stat`` on Linux, for the benchmarks.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tracker_daemon.files.atomic import write_atomic

_BIN_MS = 0.01
_N_BINS = 10000  # 0 .. 100 ms; beyond goes to the last bin (the max is exact)


def rss_bytes() -> int | None:
    """Current resident set size in bytes, where the platform tells it cheaply."""
    if sys.platform.startswith("linux"):
        try:
            with open("/proc/self/statm", "rb") as f:
                pages = int(f.read().split()[1])
            return pages * os.sysconf("SC_PAGE_SIZE")
        except (OSError, ValueError, IndexError, AttributeError):
            return None
    if sys.platform == "win32":
        return _windows_working_set()
    try:
        import resource  # POSIX only

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(peak) if sys.platform == "darwin" else int(peak) * 1024
    except (ImportError, OSError, ValueError):
        return None


def host_steal_seconds(stat_path: str | Path = "/proc/stat") -> float | None:
    """CPU time the hypervisor gave to others while this machine's vCPUs wanted to run (all vCPUs,
    seconds since boot): the ``steal`` column of Linux's ``/proc/stat``. None where there is no such file
    or column (Windows, macOS, bare kernels before 2.6.11). On a VM it tells the machine's noise apart
    from the daemon's own cost: a tick that ends late while steal grows lost its core to a neighbour."""
    try:
        with open(stat_path, encoding="ascii", errors="replace") as f:
            fields = f.readline().split()
        if len(fields) < 9 or fields[0] != "cpu":
            return None
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, AttributeError):
        return None


_win_memory_info: tuple | None = None  # (function, process handle, counters struct), made once


def _windows_working_set() -> int | None:
    """The process's working set (Windows' resident memory), or None if the call is unavailable."""
    global _win_memory_info
    try:
        if _win_memory_info is None:
            import ctypes
            from ctypes import wintypes

            class ProcessMemoryCounters(ctypes.Structure):  # PROCESS_MEMORY_COUNTERS, psapi.h
                _fields_ = [("cb", wintypes.DWORD), ("PageFaultCount", wintypes.DWORD)] + [
                    (name, ctypes.c_size_t) for name in (
                        "PeakWorkingSetSize", "WorkingSetSize", "QuotaPeakPagedPoolUsage",
                        "QuotaPagedPoolUsage", "QuotaPeakNonPagedPoolUsage", "QuotaNonPagedPoolUsage",
                        "PagefileUsage", "PeakPagefileUsage")]

            kernel32 = ctypes.WinDLL("kernel32")  # type: ignore[attr-defined]
            kernel32.GetCurrentProcess.restype = wintypes.HANDLE
            fn = kernel32.K32GetProcessMemoryInfo  # kernel32 since Windows 7: no psapi.dll needed
            fn.argtypes = [wintypes.HANDLE, ctypes.POINTER(ProcessMemoryCounters), wintypes.DWORD]
            fn.restype = wintypes.BOOL
            counters = ProcessMemoryCounters()
            counters.cb = ctypes.sizeof(counters)
            _win_memory_info = (fn, kernel32.GetCurrentProcess(), counters)
        fn, handle, counters = _win_memory_info
        if not fn(handle, counters, counters.cb):
            return None
        return int(counters.WorkingSetSize)
    except (OSError, AttributeError, ImportError, ValueError):
        return None


class LatencyHistogram:
    """Fixed-size latency distribution (ms): percentiles to 0.01 ms, exact max and mean."""

    def __init__(self) -> None:
        self.counts = np.zeros(_N_BINS, dtype=np.int64)
        self.n = 0
        self.total = 0.0
        self.max = 0.0

    def add(self, ms: float) -> None:
        b = int(ms / _BIN_MS)
        self.counts[b if b < _N_BINS else _N_BINS - 1] += 1
        self.n += 1
        self.total += ms
        if ms > self.max:
            self.max = ms

    def percentile(self, p: float) -> float:
        if self.n == 0:
            return float("nan")
        rank = max(1, int(np.ceil(p / 100.0 * self.n)))
        b = int(np.searchsorted(np.cumsum(self.counts), rank))
        return min((b + 1) * _BIN_MS, self.max)  # bin's upper edge, never above the true max

    @property
    def mean(self) -> float:
        return self.total / self.n if self.n else float("nan")

    def as_dict(self) -> dict[str, Any]:
        """{p50, p99, max, samples} in ms to 0.001, the values None while it is empty (JSON has no NaN)."""
        if not self.n:
            return {"p50": None, "p99": None, "max": None, "samples": 0}
        return {"p50": round(self.percentile(50), 3), "p99": round(self.percentile(99), 3),
                "max": round(self.max, 3), "samples": self.n}


@dataclass
class TickStats:
    """What the loop measures; everything the status line and the final report show."""

    rate_hz: float = 60.0
    recent_size: int = 300
    ticks: int = 0
    overruns: int = 0  # ticks that ended after the next tick's deadline (paced runs)
    missed_deadlines: int = 0  # whole periods skipped after a long overrun (paced runs)
    over_budget: int = 0  # ticks whose work took longer than one period (any mode)
    dropped_frames: int = 0  # BodyFrames not sent because they were not finite
    frozen_frames: int = 0  # ticks that re-sent the frozen pose (policy freeze)
    started_at: float = field(default_factory=time.perf_counter)
    cpu_started_at: float = field(default_factory=time.process_time)
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.tick = LatencyHistogram()
        self.graph = LatencyHistogram()  # the engine's own call (onnx: session.run), as it times it
        self.cpu = LatencyHistogram()  # CPU ms per tick, one value per sample_cpu() (once a second)
        self.late = LatencyHistogram()  # paced runs: how late the pacer woke for each tick's deadline (ms)
        self._cpu_mark: tuple[float, int] | None = None
        self._recent = np.zeros(self.recent_size)
        self._recent_t = np.zeros(self.recent_size)
        self._ri = 0
        self.rss_start: int | None = None
        self.rss_peak: int | None = None
        self.rss_last: int | None = None

    def start(self) -> None:
        self.started_at = time.perf_counter()
        self.cpu_started_at = time.process_time()
        self._cpu_mark = (self.cpu_started_at, self.ticks)
        self.rss_start = self.rss_last = self.rss_peak = rss_bytes()

    def add_tick(self, tick_ms: float, graph_ms: float, now: float | None = None) -> None:
        self.ticks += 1
        self.tick.add(tick_ms)
        self.graph.add(graph_ms)
        if tick_ms > 1000.0 / self.rate_hz:
            self.over_budget += 1
        i = self._ri % self.recent_size
        self._recent[i] = tick_ms
        self._recent_t[i] = time.perf_counter() if now is None else now
        self._ri += 1

    def sample_memory(self) -> None:
        r = rss_bytes()
        if r is not None:
            self.rss_last = r
            self.rss_peak = r if self.rss_peak is None else max(self.rss_peak, r)

    def sample_cpu(self) -> float | None:
        """The process's CPU time per tick since the last sample (ms), recorded; the loop calls
        it once a second. None on the first call or when no tick ran since."""
        c, n = time.process_time(), self.ticks
        mark, self._cpu_mark = self._cpu_mark, (c, n)
        if mark is None or n <= mark[1]:
            return None
        per_tick = 1000.0 * (c - mark[0]) / (n - mark[1])
        self.cpu.add(per_tick)
        return per_tick

    # -- views
    def recent(self) -> tuple[float, float, float]:
        """(rate Hz, p50 ms, p99 ms) over the last ``recent_size`` ticks."""
        n = min(self._ri, self.recent_size)
        if n < 2:
            return float("nan"), float("nan"), float("nan")
        lat = self._recent[:n] if self._ri <= self.recent_size else self._recent
        ts = self._recent_t[:n]
        span = float(ts.max() - ts.min())
        rate = (n - 1) / span if span > 0 else float("nan")
        p50, p99 = np.percentile(lat, [50, 99])
        return rate, float(p50), float(p99)

    def elapsed(self) -> float:
        return time.perf_counter() - self.started_at

    def summary(self) -> dict[str, Any]:
        el = self.elapsed()
        cpu = time.process_time() - self.cpu_started_at
        self.sample_memory()
        mb = (lambda b: None if b is None else round(b / 2**20, 2))
        out: dict[str, Any] = {
            "ticks": self.ticks,
            "duration_s": round(el, 3),
            "rate_hz": round(self.ticks / el, 3) if el > 0 else None,
            "target_rate_hz": self.rate_hz,
            "tick_ms": {
                "p50": round(self.tick.percentile(50), 3),
                "p99": round(self.tick.percentile(99), 3),
                "max": round(self.tick.max, 3),
                "mean": round(self.tick.mean, 3),
            },
            "graph_ms": {
                "p50": round(self.graph.percentile(50), 3),
                "p99": round(self.graph.percentile(99), 3),
                "max": round(self.graph.max, 3),
            },
            "overruns": self.overruns,
            "missed_deadlines": self.missed_deadlines,
            "over_budget_ticks": self.over_budget,
            "dropped_nonfinite_frames": self.dropped_frames,
            "frozen_frames": self.frozen_frames,
            "cpu_ms_per_tick": round(1000.0 * cpu / self.ticks, 4) if self.ticks else None,
            "cpu_ms_per_tick_each_second": {"p50": round(self.cpu.percentile(50), 3),
                                            "p99": round(self.cpu.percentile(99), 3),
                                            "max": round(self.cpu.max, 3), "samples": self.cpu.n},
            "cpu_percent": round(100.0 * cpu / el, 2) if el > 0 else None,
            "wake_late_ms": self.late.as_dict(),
            "rss_mb": {"start": mb(self.rss_start), "end": mb(self.rss_last), "peak": mb(self.rss_peak)},
        }
        for k, v in out["tick_ms"].items():
            if v != v:  # NaN (no ticks): JSON has no NaN
                out["tick_ms"][k] = None
        for key in ("graph_ms", "cpu_ms_per_tick_each_second"):
            for k, v in out[key].items():
                if v != v:
                    out[key][k] = None
        out.update(self.extra)
        return out


def write_json_atomic(path: str | Path, obj: Any) -> Path:
    return write_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")
