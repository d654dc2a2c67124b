"""Two or more tick graphs timed side by side, interleaved in one process (so that a busy machine slows
them alike): each with the reach on (every weight 1) and with every weight 0 (the reach's If skipped),
on the bench windows of ``sparseposer-export --bench`` (the bundled walk clip, the calibrated skeleton).

    git show HEAD~1:model/default/sparseposer.onnx > /tmp/before.onnx
    python benchmarks/graph_ab.py /tmp/before.onnx model/default/sparseposer.onnx [--rounds 20] [--json OUT]

Every graph must take the static features of ``--static`` (default: the shipped model's, which serve any
tick graph exported from the same checkpoint). Prints p50 / p90 / p99 (ms) per graph and setting, and the
reach's own p50 (weights 1 less weights 0).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from export.bench import bench_windows
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine, session_options
from tracker_daemon.paths import DEFAULT_MODEL_DIR


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("graphs", nargs="+", help="tick graph files (sparseposer.onnx) to compare")
    ap.add_argument("--static", default=str(DEFAULT_MODEL_DIR / mm.STATIC_FILE), help="the static graph feeding them")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--calls", type=int, default=200, help="calls per graph and setting in each round")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)

    first = OnnxPoseEngine(args.graphs[0], threads=1, window=64, static_model=args.static)
    sp, sr, offsets, _ = bench_windows(first.window)
    first.set_skeleton(offsets)
    base = dict(first._feed)  # offsets, static features, smoothing off, no sign anchor
    sp = [np.ascontiguousarray(x) for x in sp]
    sr = [np.ascontiguousarray(x) for x in sr]

    def runner(path: str, weight: float):
        session = ort.InferenceSession(path, session_options(1), providers=["CPUExecutionProvider"])
        feed = {k: v for k, v in base.items() if k in {x.name for x in session.get_inputs()}}
        feed[mm.IN_REACH_WEIGHT] = np.full(len(sp[0][0]), weight)

        def call(i: int) -> None:
            feed[mm.IN_WINDOW_POS] = sp[i]
            feed[mm.IN_WINDOW_ROT] = sr[i]
            session.run([mm.OUT_LOCAL], feed)

        return call

    variants = {(g, w): runner(g, w) for g in args.graphs for w in (1.0, 0.0)}
    for call in variants.values():  # warm-up
        for i in range(50):
            call(i % len(sp))
    times: dict[tuple[str, float], list[float]] = {k: [] for k in variants}
    for r in range(args.rounds):
        for key, call in variants.items():
            for j in range(args.calls):
                i = (r * args.calls + j) % len(sp)
                t0 = time.perf_counter()
                call(i)
                times[key].append(time.perf_counter() - t0)
    out = {}
    for g in args.graphs:
        row = {}
        for w, name in ((1.0, "reach"), (0.0, "weights_0")):
            x = np.array(times[(g, w)]) * 1e3
            row[name] = {f"p{q}_ms": round(float(np.percentile(x, q)), 4) for q in (50, 90, 99)}
        row["reach_p50_ms"] = round(row["reach"]["p50_ms"] - row["weights_0"]["p50_ms"], 4)
        out[g] = row
        print(f"{g}: reach on p50 {row['reach']['p50_ms']:.3f} p90 {row['reach']['p90_ms']:.3f} "
              f"p99 {row['reach']['p99_ms']:.3f} ms; weights 0 p50 {row['weights_0']['p50_ms']:.3f} "
              f"p99 {row['weights_0']['p99_ms']:.3f} ms; the reach {row['reach_p50_ms']:.3f} ms at p50")
    if args.json:
        Path(args.json).write_text(json.dumps({"graphs": out, "rounds": args.rounds, "calls": args.calls}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
