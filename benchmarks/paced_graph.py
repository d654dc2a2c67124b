"""What a gap between calls does to the tick graph's cost: one ``session.run`` every 1/60 s after a sleep,
every 1/60 s after a busy wait, and back to back, interleaved in rounds (the bench windows, every reach
weight 1). If the busy wait is as slow as the sleep, the thread's own sleeping is not the cause: the caches
go cold in the gap (other processes, or on a VM other guests), and no wait strategy in the pacer can help.
A control that is not onnxruntime at all (numpy products of 32x32 matrices, in the L1 cache) is timed the
same way: if it slows as much, the machine is slow after a gap, whatever the work. ``--tails`` adds waits that
sleep, then spin the last few ms before the call (what a pacer could buy with CPU), with their CPU per period.

    python benchmarks/paced_graph.py [--graph model/default/sparseposer.onnx] [--rounds 6] [--calls 300]
                                     [--tails 2,4]
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from export.bench import bench_windows
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine
from tracker_daemon.paths import DEFAULT_MODEL_DIR


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--graph", default=str(DEFAULT_MODEL_DIR / mm.REALTIME_FILE))
    ap.add_argument("--static", default=str(DEFAULT_MODEL_DIR / mm.STATIC_FILE))
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--calls", type=int, default=300, help="calls per mode in each round")
    ap.add_argument("--rate", type=float, default=60.0)
    ap.add_argument("--tails", default="", metavar="MS,MS",
                    help="also: sleep, then spin the last MS ms before each call (the graph only)")
    args = ap.parse_args(argv)
    tails = [float(x) / 1000.0 for x in args.tails.split(",") if x.strip()]

    engine = OnnxPoseEngine(args.graph, threads=1, window=64, static_model=args.static)
    sp, sr, offsets, _ = bench_windows(engine.window)
    engine.set_skeleton(offsets)
    sp = [np.ascontiguousarray(x) for x in sp]
    sr = [np.ascontiguousarray(x) for x in sr]
    weight = np.ones(len(sp[0][0]))
    period = 1.0 / args.rate

    def call(i: int) -> float:
        t0 = time.perf_counter()
        engine.infer_reach(sp[i % len(sp)], sr[i % len(sp)], weight)
        return time.perf_counter() - t0

    m = np.random.default_rng(0).random((32, 32)) * 0.03

    def control(i: int) -> float:  # ~0.5 ms of arithmetic on 8 KB: nothing for a cache to lose
        t0 = time.perf_counter()
        x = m
        for _ in range(100):
            x = m @ x
        return time.perf_counter() - t0

    def spin(seconds: float) -> None:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            pass

    waits = {"after a sleep": lambda: time.sleep(period), "after a busy wait": lambda: spin(period),
             "back to back": lambda: None}
    for tail in tails:
        waits[f"sleep, spin {tail * 1e3:g} ms"] = lambda tail=tail: (time.sleep(period - tail), spin(tail))
    for i in range(100):
        call(i)
        control(i)
    works = {f"{args.graph}, OnnxPoseEngine.infer_reach": call, "the numpy control (32x32 products)": control}
    times: dict[tuple[str, str], list[float]] = {(w, k): [] for w in works for k in waits}
    cpu: dict[tuple[str, str], float] = {(w, k): 0.0 for w in works for k in waits}
    for _ in range(args.rounds):
        for w, (work, fn) in enumerate(works.items()):
            for mode, wait in waits.items():
                if w and mode.startswith("sleep, spin"):
                    continue  # the spin tails for the graph only
                c0 = time.process_time()
                for i in range(args.calls):
                    wait()
                    times[(work, mode)].append(fn(i))
                cpu[(work, mode)] += time.process_time() - c0
    print(f"{args.rounds} rounds of {args.calls} calls a mode, interleaved:")
    for work in works:
        base = float(np.median(times[(work, "back to back")]))
        print(f"{work}:")
        for mode in waits:
            t = times[(work, mode)]
            if not t:
                continue
            x = np.array(t) * 1e3
            print(f"  {mode:18s} p50 {np.percentile(x, 50):6.3f}  p90 {np.percentile(x, 90):6.3f}  "
                  f"p99 {np.percentile(x, 99):6.3f} ms  ({np.median(t) / base:.2f}x back to back at p50; "
                  f"CPU {cpu[(work, mode)] * 1e3 / len(t):.2f} ms a call, its wait included)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
