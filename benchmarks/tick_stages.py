"""Each stage of the daemon's tick timed, through a ``sparseposer-daemon bench`` run (fast or real time).

    python benchmarks/tick_stages.py --stages-json OUT.json [bench options: --json B.json --realtime --duration 90 ...]

The bench runs as shipped, with its daemon's collaborators wrapped in timers once they are built: the poll,
the calibration, the tracking state (its update and its steadying), the ring buffer, the reach weights, the
calibration hold, the engine's call (``infer_reach``: the one-call tick, network and reach; ``infer``: the
network alone, on ticks whose pose the tracking state or the calibration hold changes before the reach),
the reach after it (the reach graph, or numpy's step), the clean-up, FK, the validation and each output's
encode + send. Prints, per stage, how many ticks called it and its p50 / mean / p99 (us); then the slowest
1 % of ticks (after the bench's warm-up) against the middle fifth, stage by stage; then the tick's p50 / p99
split by path (one call; one call that also steadied or held the pose, format 6; or the network then the reach). What is left of a tick outside the stages is the
step's own code (``rest``). The timers cost a few microseconds a tick, so the tick is a little dearer here
than in the bench alone: compare stages with each other, and runs with runs of this script.
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tracker_daemon import daemon as daemon_module  # noqa: E402
from tracker_daemon.app import bench  # noqa: E402
from tracker_daemon.app.cli import build_parser  # noqa: E402
from tracker_daemon.files.atomic import write_atomic  # noqa: E402

ONE_CALL, TWO_STEPS = "engine.infer_reach", "engine.infer"


class StageTimes:
    """Seconds per stage, each with the tick it ran in."""

    def __init__(self) -> None:
        self.seconds: dict[str, list[float]] = collections.defaultdict(list)
        self.ticks: dict[str, list[int]] = collections.defaultdict(list)
        self.tick = 0
        self.pulled: list[int] = []  # the ticks whose one call also steadied or held the pose

    def wrap(self, name: str, f):
        clock, seconds, ticks = time.perf_counter, self.seconds[name], self.ticks[name]

        if getattr(f, "timed_stage", None) == name:  # (a calibration object set twice: timed once)
            return f

        def timed(*a, **k):
            t0 = clock()
            try:
                return f(*a, **k)
            finally:
                seconds.append(clock() - t0)
                ticks.append(self.tick)
        timed.timed_stage = name
        return timed

    def per_tick(self, n: int) -> dict[str, np.ndarray]:
        """Each stage's seconds summed per tick (ticks 1..n; 0 where it did not run)."""
        out = {}
        for name, s in self.seconds.items():
            a = np.zeros(n + 1)
            np.add.at(a, np.asarray(self.ticks[name], dtype=int), np.asarray(s))
            out[name] = a[1:]
        return out


TIMES = StageTimes()


class TimedDaemon(daemon_module.Daemon):
    """The shipped daemon with its collaborators' calls timed (nothing else differs)."""

    def __init__(self, *a, **k) -> None:
        super().__init__(*a, **k)  # (which calls set_calibration, below)
        w = TIMES.wrap
        self.backend.poll = w("poll", self.backend.poll)
        self.ring.push = w("ring", self.ring.push)
        self.ring.window = w("ring", self.ring.window)
        for name in ("infer", "infer_reach"):
            if hasattr(self.engine, name):
                setattr(self.engine, name, w(f"engine.{name}", getattr(self.engine, name)))
        self._reach_from = w("reach after the engine", self._reach_from)
        self._clean_local = w("clean-up", self._clean_local)
        self.build_frame = w("FK (build_frame)", self.build_frame)
        for out in self.outputs:
            out.send = w(f"{out.name} encode + send", out.send)

    def set_calibration(self, calibration) -> None:
        super().set_calibration(calibration)  # builds the tracking state, the reach weights and the hold anew
        w = TIMES.wrap
        self.calibration.apply = w("calibration", self.calibration.apply)
        self.tracking.update = w("tracking.update", self.tracking.update)
        self.tracking.steady = w("tracking.steady", self.tracking.steady)
        if self.reach is not None:
            self.reach.update = w("reach weights", self.reach.update)
        if self.hold is not None:
            self.hold.update = w("calibration hold", self.hold.update)

    def step(self, t_start=None):
        TIMES.tick += 1
        pulled = getattr(self, "pulled_ticks", 0)
        res = super().step(t_start)
        if getattr(self, "pulled_ticks", 0) > pulled:  # the one call steadied or held the pose too (format 6)
            TIMES.pulled.append(TIMES.tick)
        if res is not None:  # the daemon's own measure: its wake-up (or the last tick's end) to its send
            TIMES.seconds["tick"].append(res.tick_ms / 1000.0)
            TIMES.ticks["tick"].append(TIMES.tick)
        return res


def _stats(a: np.ndarray) -> dict:
    return {"n": int(a.size), "p50_us": round(float(np.median(a)) * 1e6, 1),
            "mean_us": round(float(a.mean()) * 1e6, 1), "p99_us": round(float(np.percentile(a, 99)) * 1e6, 1)}


def report(times: StageTimes, skip: int) -> dict:
    n = times.tick
    per = times.per_tick(n)
    tick = per.pop("tick")
    ran = tick > 0
    per["rest"] = np.where(ran, tick - sum(per.values()), 0.0)  # the step's own code
    after = ran & (np.arange(1, n + 1) > skip)
    t = tick[after]
    slow = after & (tick >= np.percentile(t, 99))
    lo, hi = np.percentile(t, [40, 60])
    mid = after & (tick >= lo) & (tick <= hi)
    stages = {name: _stats(np.asarray(times.seconds[name])) for name in times.seconds
              if name != "tick" and times.seconds[name]}  # (a stage that never ran: none)
    stages["rest"] = _stats(per["rest"][ran])
    per = {name: a for name, a in per.items() if times.seconds.get(name, True)}  # (the stages that ran)
    rows = {name: {"slowest_1pct_mean_us": round(float(a[slow].mean()) * 1e6, 1),
                   "middle_mean_us": round(float(a[mid].mean()) * 1e6, 1),
                   "ticks_in_slowest": int(np.count_nonzero(a[slow]))} for name, a in per.items()}
    paths = {}
    pulled = np.zeros(n, dtype=bool)
    pulled[np.asarray(times.pulled, dtype=int) - 1] = True
    one = per.get(ONE_CALL, np.zeros(n)) > 0
    for sel, label in ((one & ~pulled, "one call (network and reach)"),
                       (one & pulled, "one call, steadied or held in it (network, pulls and reach)"),
                       (per.get(TWO_STEPS, np.zeros(n)) > 0, "the network, then the reach")):
        sel = after & sel
        if sel.any():
            paths[label] = {"ticks": int(sel.sum()), "p50_ms": round(float(np.median(tick[sel])) * 1e3, 3),
                            "p99_ms": round(float(np.percentile(tick[sel], 99)) * 1e3, 3),
                            "in_slowest_1pct": int(np.count_nonzero(slow & sel))}
    return {"ticks": n, "skipped_warmup_ticks": skip, "tick": _stats(tick[ran]),
            "tick_after_warmup": {"p50_ms": round(float(np.median(t)) * 1e3, 3),
                                  "p99_ms": round(float(np.percentile(t, 99)) * 1e3, 3),
                                  "slowest_1pct_ticks": int(slow.sum())},
            "stages": stages, "slowest_1pct_against_middle": rows, "by_path": paths}


def print_report(r: dict) -> None:
    print(f"{r['ticks']} ticks; after the first {r['skipped_warmup_ticks']}: tick p50 "
          f"{r['tick_after_warmup']['p50_ms']} ms, p99 {r['tick_after_warmup']['p99_ms']} ms")
    print(f"{'stage':32s} {'ticks':>6s} {'p50 us':>9s} {'mean us':>9s} {'p99 us':>9s}")
    for name, s in sorted(r["stages"].items(), key=lambda x: -x[1]["mean_us"]):
        print(f"{name:32s} {s['n']:6d} {s['p50_us']:9.1f} {s['mean_us']:9.1f} {s['p99_us']:9.1f}")
    print(f"\nthe slowest 1 % of ticks ({r['tick_after_warmup']['slowest_1pct_ticks']}) against the middle fifth, "
          "mean us a tick (0 where a stage did not run)")
    print(f"{'stage':32s} {'slowest':>9s} {'middle':>9s} {'ran in slowest':>15s}")
    for name, s in sorted(r["slowest_1pct_against_middle"].items(), key=lambda x: -x[1]["slowest_1pct_mean_us"]):
        print(f"{name:32s} {s['slowest_1pct_mean_us']:9.1f} {s['middle_mean_us']:9.1f} {s['ticks_in_slowest']:15d}")
    for label, p in r["by_path"].items():
        print(f"{label}: {p['ticks']} ticks, p50 {p['p50_ms']} ms, p99 {p['p99_ms']} ms, "
              f"{p['in_slowest_1pct']} of the slowest 1 %")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0], add_help=False)
    ap.add_argument("--stages-json", required=True, type=Path, help="write the stages' numbers here")
    ap.add_argument("--skip-s", type=float, default=None,
                    help="seconds of ticks left out of the slowest-1 %% comparison (default: the bench's warm-up)")
    own, rest = ap.parse_known_args(argv)
    args = build_parser().parse_args(["bench", *rest])
    bench.Daemon = TimedDaemon  # the bench builds this one instead
    daemon_module.validate_frame = TIMES.wrap("validation", daemon_module.validate_frame)
    rc = bench.run_bench(args)
    warm = own.skip_s if own.skip_s is not None else (args.warmup if args.warmup is not None else
                                                       (60.0 if args.realtime else 0.0))
    r = report(TIMES, skip=int(round(warm * args.rate)))
    write_atomic(own.stages_json, json.dumps(r, indent=1) + "\n")
    print_report(r)
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
