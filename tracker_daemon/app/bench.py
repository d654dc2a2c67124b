"""`sparseposer-daemon bench --json OUT`: end-to-end tick latency (device poll -> UDP send) over a replay.

The whole daemon runs (calibration, engine, VMC + VRChat to local UDP sinks) and every tick is
measured: its latency (``tick_ms``) and the engine's graph alone (``graph_ms``: the onnxruntime
``session.run``; for the IK engine its solve and its reach graph's run); once a second the CPU time (``cpu_ms_per_tick``)
and the resident memory. Fast by default (a tick then runs from the end of the one before,
the loop's own bookkeeping included); ``--realtime`` paces at 60 Hz over a looped replay (a
tick runs from its deadline's wake-up). See benchmarks/ for measured numbers.
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import socket
import time

import numpy as np

from tracker_daemon.app.config import ENGINES, DaemonConfig, OutputConfig
from tracker_daemon.app.errors import UserError
from tracker_daemon.app.session import (
    DEMO_LOG,
    SignalStop,
    calibrate_from_stream,
    check_rate_matches_model,
    load_user_calibration,
    make_engine,
    make_outputs,
    replay_log,
)
from tracker_daemon.app.status import StatusLine
from tracker_daemon.backends.factory import make_backend
from tracker_daemon.daemon import Daemon
from tracker_daemon.engines.smoothing import chain_smoothing
from tracker_daemon.files.atomic import check_output_path
from tracker_daemon.stats import host_steal_seconds, rss_bytes, write_json_atomic


def add_bench_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "bench", help="end-to-end tick latency (device poll -> UDP send) over a replay",
        description="Replays a pose log through the whole daemon (calibration, engine, VMC + VRChat to local "
                    "UDP sinks) and measures each tick. Fast by default; --realtime paces at 60 Hz with a "
                    "looped replay (the 10-minute overrun / memory target: --realtime --duration 600).",
    )
    p.add_argument("--json", metavar="OUT", required=True, help="write the results here")
    p.add_argument("--log", metavar="LOG", help=f"pose log (default: the bundled examples/{DEMO_LOG})")
    p.add_argument("--engine", choices=ENGINES, default="onnx")
    p.add_argument("--model", metavar="PATH")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--calibration", metavar="FILE", help="calibration file (default: calibrate on the log's T-pose)")
    p.add_argument("--duration", type=float, metavar="S", help="seconds of ticks (default: one pass over the log)")
    p.add_argument("--realtime", action="store_true", help="pace at 60 Hz, looped replay (overruns are real)")
    p.add_argument("--rate", type=float, default=60.0, metavar="HZ")
    p.add_argument("--reach", choices=("on", "off"), default="on",
                   help="the reach step after the engine (default on, as in `run`)")
    p.add_argument("--warmup", type=float, default=None, metavar="S",
                   help="memory baseline taken after this many seconds (default: 60 s real time, 10%% fast)")
    p.add_argument("--quiet", action="store_true")
    return p


def _spread(v: np.ndarray) -> dict:
    return {"min": round(float(v.min()), 3), "median": round(float(np.median(v)), 3), "max": round(float(v.max()), 3)}


def _windows(lat: np.ndarray, graph: np.ndarray, size: int, steal_ms: np.ndarray | None = None) -> dict | None:
    """The run cut into windows of ``size`` ticks (5 s): the spread of their p50s and p99s, of the tick and of
    the graph alone, and each window's tick p99, graph p50 and (where the platform tells it) the time the host
    stole from the vCPUs in it. The graph's work is the same every tick, so where its windows spread the machine
    moved; where the slow windows are the ones with steal, a neighbour on the host had the cores."""
    n = len(lat) // size
    if n < 2:
        return None
    out: dict = {"windows": n, "ticks_each": size}
    each: dict = {}
    for name, a in (("tick_ms", lat), ("graph_ms", graph)):
        w = a[: n * size].reshape(n, size)
        for q in (50, 99):
            v = np.percentile(w, q, axis=1)
            out[f"{name}_p{q}"] = _spread(v)
            if (name, q) in (("tick_ms", 99), ("graph_ms", 50)):
                each[f"{name}_p{q}"] = [round(float(x), 3) for x in v]
    if steal_ms is not None and len(steal_ms) >= n:
        out["steal_ms"] = _spread(steal_ms[:n])
        each["steal_ms"] = [round(float(x), 1) for x in steal_ms[:n]]
    out["each"] = each
    return out


def _steal_per_window(cumulative_s: np.ndarray, start_s: float, samples_per_window: int) -> np.ndarray:
    """Steal (ms) in each window, from the cumulative steal sampled once a second (sample j after tick (j+1)*rate)."""
    ends = cumulative_s[samples_per_window - 1 :: samples_per_window]
    starts = np.concatenate([[start_s], ends[:-1]])
    return 1000.0 * (ends - starts)


def _steal_summary(start_s: float | None, end_s: float | None, elapsed_s: float) -> dict | None:
    if start_s is None or end_s is None or elapsed_s <= 0:
        return None
    stolen = max(end_s - start_s, 0.0)
    return {"seconds": round(stolen, 3),
            "percent_of_all_cpus": round(100.0 * stolen / (elapsed_s * (os.cpu_count() or 1)), 2)}


def _cpu_model() -> str:
    """The processor's name where the platform tells it (Linux: /proc/cpuinfo)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _udp_sink() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    return s


def run_bench(args: argparse.Namespace) -> int:
    log_path = replay_log(args.log)
    loop = bool(args.realtime or args.duration)
    backend = make_backend("replay", log_path, realtime=bool(args.realtime), loop=loop)
    # The same checks as `run`'s, on the flags bench shares with it.
    DaemonConfig(backend="replay", log=str(log_path), engine=args.engine, rate_hz=args.rate, threads=args.threads,
                 duration_s=args.duration).validate("bench")
    if args.warmup is not None and not (math.isfinite(args.warmup) and args.warmup >= 0):
        raise UserError(f"bench: --warmup must be a number of seconds >= 0, found {args.warmup:g}")
    problem = check_output_path(args.json, "--json")
    if problem:
        raise UserError(problem)
    engine = make_engine(args.engine, args.model, args.threads, chain_smoothing(args.reach == "on"))
    check_rate_matches_model(engine, args.rate)
    backend.open()
    if args.calibration:
        calibration = load_user_calibration(args.calibration)
    else:
        calibration, _ = calibrate_from_stream(backend)
    sinks = [_udp_sink(), _udp_sink()]
    cfg = DaemonConfig(backend="replay", log=str(log_path), realtime=bool(args.realtime), rate_hz=args.rate,
                       reach=args.reach == "on",
                       outputs=[OutputConfig("vmc", "127.0.0.1", sinks[0].getsockname()[1]),
                                OutputConfig("vrchat", "127.0.0.1", sinks[1].getsockname()[1])])
    outputs = make_outputs(cfg)
    warm = args.warmup if args.warmup is not None else (60.0 if args.realtime else None)
    # Per-tick series in preallocated arrays: the bench must not grow the memory it measures.
    max_ticks = None
    if args.duration:
        max_ticks = int(round(args.duration * args.rate))  # fast: seconds of log time; real time: wall
    cap = (max_ticks + 1000) if max_ticks else 200_000
    lat, graph = np.zeros(cap), np.zeros(cap)
    rss_el, rss_mb = np.zeros(cap // 60 + 2), np.zeros(cap // 60 + 2)
    steal_s = np.zeros(cap // 60 + 2)  # the host's steal (Linux), cumulative, sampled with the memory
    steal_start: float | None = None  # read when the ticks start
    state = {"cpu": time.process_time(), "t0": time.perf_counter(), "n": 0, "m": 0, "s": 0}
    every = max(int(args.rate), 1)  # once a second at the tick rate, as the daemon samples its CPU

    def on_tick(r) -> None:
        i = state["n"]
        if i >= cap:
            return
        lat[i] = r.tick_ms
        graph[i] = r.graph_ms
        state["n"] = i + 1
        if (i + 1) % every == 0:
            if steal_start is not None and state["s"] < len(steal_s):
                v = host_steal_seconds()
                if v is not None:
                    steal_s[state["s"]] = v
                    state["s"] += 1
            rss = rss_bytes()
            if rss is not None and state["m"] < len(rss_mb):
                rss_el[state["m"]] = daemon.tick_end - state["t0"]  # the tick's own clock read
                rss_mb[state["m"]] = rss / 2**20
                state["m"] += 1

    status = StatusLine(quiet=args.quiet)
    daemon = Daemon(backend, calibration, engine, outputs, rate_hz=args.rate, paced=bool(args.realtime), reach=cfg.reach,
                    status=status, on_tick=on_tick)
    # one pass over the log by default (fast mode ends with the log); the results written inside the
    # block (a closing console waits for them)
    with SignalStop(daemon.stop):
        try:
            state["t0"] = time.perf_counter()
            state["cpu"] = time.process_time()
            steal_start = host_steal_seconds()
            if args.realtime:
                daemon.run(duration_s=args.duration)
            else:
                daemon.run(max_ticks=max_ticks)
        finally:
            daemon.close()
            for s in sinks:
                s.close()
        cpu_total_ms = (time.process_time() - state["cpu"]) * 1000.0
        steal_end = host_steal_seconds()
        st = daemon.stats
        n = min(state["n"], cap)
        if not n:
            raise UserError("no ticks ran")
        lat_a, graph_a = lat[:n], graph[:n]
        samples = list(zip(rss_el[: state["m"]], rss_mb[: state["m"]]))
        period_ms = 1000.0 / args.rate
        window = int(round(5 * args.rate))  # ticks in 5 s
        window_steal = None  # per window, where the steal samples (one every `every` ticks) tile the windows
        if steal_start is not None and 5 * every == window and state["s"] >= 5:
            window_steal = _steal_per_window(steal_s[: state["s"]], steal_start, 5)
        pct = lambda a, q: round(float(np.percentile(a, q)), 3)  # noqa: E731
        rss = {}
        if samples:
            el = np.array([s[0] for s in samples])
            mb = np.array([s[1] for s in samples])
            warm_s = warm if warm is not None else 0.1 * el[-1]
            after = mb[el >= warm_s] if np.any(el >= warm_s) else mb
            rss = {"after_warmup_mb": round(float(after[0]), 2), "end_mb": round(float(mb[-1]), 2),
                   "max_mb": round(float(mb.max()), 2), "growth_after_warmup_mb": round(float(mb[-1] - after[0]), 2),
                   "warmup_s": round(float(warm_s), 1), "samples": len(mb)}
        result = {
            "tick_ms": {"p50": pct(lat_a, 50), "p99": pct(lat_a, 99), "max": round(float(lat_a.max()), 3),
                        "mean": round(float(lat_a.mean()), 3)},
            "ticks": int(len(lat_a)),
            "overruns": int(st.overruns if args.realtime else int(np.sum(lat_a > period_ms))),
            "overrun_rate": None,
            "missed_deadlines": int(st.missed_deadlines),
            "graph_ms": {"p50": pct(graph_a, 50), "p99": pct(graph_a, 99), "max": round(float(graph_a.max()), 3)},
            "cpu_ms_per_tick": {"mean": round(cpu_total_ms / len(lat_a), 3), **st.cpu.as_dict()},  # sampled once a second
            # how late the pacer woke for the deadlines: what a sensor sample waits beyond its slot
            "wake_late_ms": st.late.as_dict() if args.realtime else None,
            "windows_5s": _windows(lat_a, graph_a, window, window_steal) if args.realtime else None,
            "cpu_percent_of_one_core": round(100.0 * cpu_total_ms / (1000.0 * st.elapsed()), 1)
            if st.elapsed() > 0 else None,
            "tick_over_graph_p50": round(pct(lat_a, 50) / pct(graph_a, 50), 2) if pct(graph_a, 50) > 0 else None,
            "cpu_over_graph_p50": round(cpu_total_ms / len(lat_a) / pct(graph_a, 50), 2) if pct(graph_a, 50) > 0 else None,
            "rss": rss or None,
            "mode": "realtime" if args.realtime else "fast",
            "rate_hz": args.rate,
            "achieved_rate_hz": round(len(lat_a) / st.elapsed(), 2) if st.elapsed() > 0 else None,
            "duration_s": round(st.elapsed(), 2),
            "engine": args.engine,
            "threads": args.threads,
            "log": str(log_path),
            "loops": getattr(backend, "loops", 0),
            "machine": {"cpu": _cpu_model(), "platform": platform.platform(), "python": platform.python_version(),
                        "cpus": os.cpu_count(), "load_avg": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                        # CPU time the hypervisor gave to other guests during the run (Linux's /proc/stat; None elsewhere)
                        "host_steal": _steal_summary(steal_start, steal_end, st.elapsed())},
            "overruns_definition": ("ticks that ended after the next 60 Hz deadline (paced)" if args.realtime
                                    else "ticks whose poll-to-send latency exceeded one 60 Hz period"),
            "cpu_definition": ("process CPU time over the run / ticks (mean); p50/p99/max of the same over each "
                               "second of ticks" + ("; the pacer's waiting included" if args.realtime else "")),
        }
        result["overrun_rate"] = round(result["overruns"] / result["ticks"], 6)
        write_json_atomic(args.json, result)
        if not args.quiet:
            t = result["tick_ms"]
            print(f"{result['ticks']} ticks ({result['mode']}, engine {args.engine}): tick p50 {t['p50']} ms, "
                  f"p99 {t['p99']} ms, max {t['max']} ms; graph p50 {result['graph_ms']['p50']} ms; "
                  f"overruns {result['overruns']}; CPU {result['cpu_ms_per_tick']['mean']} ms/tick"
                  + (f"; RSS {rss['end_mb']} MB (growth after warm-up {rss['growth_after_warmup_mb']} MB)" if rss else ""))
            print(f"wrote {args.json}")
        return 0
