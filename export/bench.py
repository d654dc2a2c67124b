"""Per-frame inference latency: torch eager vs onnxruntime, side by side, one thread each.

What is timed (one real-time step: one 64-frame window in, the current frame's body out):

* ``torch_eager`` - the trained modules as training runs them (``EagerReference``:
  normalise, ``Generator.dynamic`` on the K phase windows with cached static
  features, de-normalise, ``LearnedIK`` on each window's frame), ``torch.set_num_threads(1)``,
  on phase windows prepared beforehand (numpy), without the blend: less than the tick graph does;
* ``onnxruntime`` - the exported tick graph (``sparseposer.onnx``: the window of world
  transforms -> phase windows, root-space DQs, the network with its last-frames decoder and
  folded masks and normalisation, the learned IK, the blend, local rotations), one intra-op
  thread, the engine's session options: what a tick runs;
* ``onnxruntime_network`` - the network alone on the prepared phase windows (the same
  export without the tick's math around it), to measure what that math costs in the graph;
* ``onnxruntime_full_window`` - the tick graph without the last-frame trimming (every layer
  on all frames), to measure what the trimming buys;
* ``engine_infer`` - ``OnnxPoseEngine.infer`` end to end (the graph and the hemisphere
  alignment around it; ``infer_reach`` with every weight 1 when the graph has the reach step);
* with the reach step in the tick graph (``export/reach_graph.py``): ``onnxruntime_no_reach``,
  the same tick graph exported without it, and ``numpy_reach``, the numpy step
  (``ReachStep.solve``, what the daemon runs otherwise) on the graph's network pose: what the
  reach costs in the graph and out of it.

The variants run interleaved in rounds, so that a busy machine slows all alike.
Multiply-adds are counted on the ONNX graphs (Conv / MatMul / Gemm shapes) and set
against a measured single-thread onnxruntime MatMul rate: the distance to the floor.
"""
from __future__ import annotations

import json
import logging
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from export.onnx_export import export_model, export_network
from export.reference import EagerReference, prepare
from model.checkpoint import Loaded, load_checkpoint
from model.data import DEFAULT_DATA
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines import shift_ensemble
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine, session_options
from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.files.atomic import write_atomic
from tracker_daemon.kinematics import fk, quat
from tracker_daemon.kinematics.skeleton import PARENTS, REFERENCE_OFFSETS, SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical

log = logging.getLogger(__name__)


# --------------------------------------------------------------------------- machine


def machine_description() -> dict:
    model = platform.processor() or ""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        load = os.getloadavg()
    except (AttributeError, OSError):
        load = None
    import onnxruntime as ort

    return {"cpu": model, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "torch": torch.__version__, "onnxruntime": ort.__version__,
            "load_average": [round(x, 2) for x in load] if load else None}


# --------------------------------------------------------------------------- multiply-adds


def count_macs(path: str | Path) -> dict:
    """Multiply-adds of one inference, from the graph's Conv / MatMul / Gemm shapes.
    ``dense`` counts every weight; ``nonzero`` only the non-zero conv/gemm weights
    (the skeletal masks leave many zeros that a dense kernel still multiplies)."""
    import onnx
    from onnx import numpy_helper, shape_inference

    m = shape_inference.infer_shapes(onnx.load(str(path)))
    graphs = _graphs(m.graph)  # the graph and its subgraphs (the reach step's If)
    nodes = [n for g in graphs for n in g.node]
    shapes: dict[str, list] = {}
    inits = {}
    for g in graphs:
        for vi in list(g.value_info) + list(g.input) + list(g.output):
            dims = [d.dim_value if d.HasField("dim_value") else 1 for d in vi.type.tensor_type.shape.dim]
            shapes[vi.name] = dims
        inits.update({t.name: numpy_helper.to_array(t) for t in g.initializer})
    for k, v in inits.items():
        shapes[k] = list(v.shape)
    by_op: dict[str, int] = {}
    dense = nonzero = 0
    for n in nodes:
        macs = nz = 0
        if n.op_type == "Conv":
            w = shapes.get(n.input[1])
            out = shapes.get(n.output[0])
            if w and out:
                per_out = int(np.prod(w[1:]))
                macs = int(np.prod(out)) * per_out
                if n.input[1] in inits:
                    frac = float(np.count_nonzero(inits[n.input[1]])) / max(inits[n.input[1]].size, 1)
                    nz = int(macs * frac)
                else:
                    nz = macs
        elif n.op_type in ("MatMul", "Gemm"):
            a = shapes.get(n.input[0])
            out = shapes.get(n.output[0])
            if a and out:
                trans_a = any(at.name == "transA" and at.i for at in n.attribute)
                k = a[-2] if trans_a else a[-1]
                macs = int(np.prod(out)) * int(k)
                nz = macs
                for w in n.input[:2]:  # a constant operand's zeros (masked weights, interpolation)
                    if w in inits and inits[w].size > 64:
                        nz = int(nz * float(np.count_nonzero(inits[w])) / inits[w].size)
        if macs:
            by_op[n.op_type] = by_op.get(n.op_type, 0) + macs
            dense += macs
            nonzero += nz
    return {"dense": dense, "nonzero": nonzero, "by_op": by_op, "nodes": len(nodes)}


def _graphs(graph) -> list:
    """``graph`` and every subgraph in it (If branches), depth first."""
    import onnx

    out = [graph]
    for n in graph.node:
        for a in n.attribute:
            if a.type == onnx.AttributeProto.GRAPH:
                out.extend(_graphs(a.g))
    return out


def matmul_rate(n: int = 512, iterations: int = 20) -> float:
    """Single-thread onnxruntime MatMul (n x n) @ (n x n), GMAC/s (best of the runs)."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    a = helper.make_tensor_value_info("a", TensorProto.FLOAT, [n, n])
    b = helper.make_tensor_value_info("b", TensorProto.FLOAT, [n, n])
    c = helper.make_tensor_value_info("c", TensorProto.FLOAT, [n, n])
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "mm", [a, b], [c])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    s = ort.InferenceSession(model.SerializeToString(), session_options(1), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feed = {"a": rng.standard_normal((n, n), dtype=np.float32), "b": rng.standard_normal((n, n), dtype=np.float32)}
    for _ in range(3):
        s.run(None, feed)
    best = np.inf
    for _ in range(iterations):
        t = time.perf_counter()
        s.run(None, feed)
        best = min(best, time.perf_counter() - t)
    return n ** 3 / best / 1e9


# --------------------------------------------------------------------------- inputs


BENCH_CLIP = Path("dataset-2") / "dataset-2_walk_normal_001.bvh.gz"
# the same clip, committed with the tests: the bench's inputs are the same on a clone without the dataset
BUNDLED_DATA = Path(__file__).resolve().parents[1] / "tests" / "fixtures" / "bandai-namco"


def bench_windows(window: int, n: int = 32):
    """World-space sparse windows (n, W, 6, 3/4) and the skeleton: from a walk of the mocap (the dataset's,
    or its copy in the repository's test fixtures), else (an installed copy without either) synthetic motion."""
    f = next((root / BENCH_CLIP for root in (DEFAULT_DATA, BUNDLED_DATA) if (root / BENCH_CLIP).exists()), None)
    if f is not None:
        m = resample(load_canonical(f), 60.0)
        pos, rot = m.world()
        starts = np.linspace(0, m.n_frames - window, n).astype(int)
        sp = np.stack([pos[s : s + window, SPARSE_JOINTS] for s in starts])
        sr = np.stack([rot[s : s + window, SPARSE_JOINTS] for s in starts])
        return sp, sr, m.offsets, f.name
    rng = np.random.default_rng(0)
    t = np.arange(window)[:, None, None] / 60.0
    ang = 0.4 * np.sin(2 * np.pi * rng.uniform(0.3, 2, (n, 1, len(PARENTS), 3)) * t[None])
    local = quat.from_euler(np.degrees(ang), "XYZ")
    root = np.broadcast_to(np.stack([np.zeros(window), np.full(window, 0.95), t[:, 0, 0]], -1), (n, window, 3))
    pos, rot = fk.forward_kinematics(local, root, REFERENCE_OFFSETS, PARENTS)
    return pos[:, :, SPARSE_JOINTS], rot[:, :, SPARSE_JOINTS], np.asarray(REFERENCE_OFFSETS), "synthetic"


# --------------------------------------------------------------------------- timing


def _stats(ts: list[float]) -> dict:
    a = np.asarray(ts) * 1000.0
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p99_ms": round(float(np.percentile(a, 99)), 4),
            "mean_ms": round(float(a.mean()), 4), "min_ms": round(float(a.min()), 4), "n": int(a.size),
            "over_3ms": round(float((a > 3.0).mean()), 4)}


def run_bench(checkpoint, realtime_path: str | Path, static_path: str | Path, *, iterations: int = 2000,
              warmup: int = 100, rounds: int = 10, full_window: bool = True, engine_iterations: int | None = None) -> dict:
    """The side-by-side benchmark; returns the JSON-able result."""
    import onnxruntime as ort

    torch.set_num_threads(1)
    loaded = checkpoint if isinstance(checkpoint, Loaded) else load_checkpoint(checkpoint)
    prepare(loaded)
    W = loaded.config.window
    sp, sr, offsets, source = bench_windows(W)
    engine = OnnxPoseEngine(realtime_path, threads=1, window=W, static_model=static_path)
    engine.set_skeleton(offsets)
    K = engine.phases
    sp = [np.ascontiguousarray(x) for x in sp]
    sr = [np.ascontiguousarray(x) for x in sr]
    qd = [shift_ensemble.phase_inputs(sp[i], sr[i], K) for i in range(len(sp))]  # numpy: (K, W, ...) each
    q = [x[0].astype(np.float32) for x in qd]
    d = [x[1].astype(np.float32) for x in qd]
    ref = EagerReference(loaded, K)
    ref.set_skeleton(offsets)
    base_feed = dict(engine._feed)
    work = tempfile.TemporaryDirectory()

    def session(path):
        return ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])

    reach = engine.reach_settings is not None
    ones = np.ones(len(SPARSE_JOINTS))

    def tick_fn(s):
        wanted = {x.name for x in s.get_inputs()}  # (a variant without the reach has no smoothing either)
        feed = {k: v for k, v in base_feed.items() if k != mm.IN_REACH_WEIGHT and k in wanted}
        if mm.IN_REACH_WEIGHT in wanted:
            feed[mm.IN_REACH_WEIGHT] = ones  # every sensor on target (the graph's cost does not depend on it)

        def f(i):
            feed[mm.IN_WINDOW_POS] = sp[i]
            feed[mm.IN_WINDOW_ROT] = sr[i]
            return s.run([mm.OUT_LOCAL], feed)[0]

        return f

    net_path = export_network(loaded, Path(work.name) / "network.onnx", phases=K, dynamic_batch=False)
    net = session(net_path)
    net_feed = {k: v for k, v in base_feed.items()
                if k not in (mm.IN_OFFSETS, mm.IN_REACH_WEIGHT, mm.IN_SMOOTH_PREV, mm.IN_SMOOTH_ALPHA, mm.IN_SIGN_REF,
                             *mm.PULL_INPUTS)}
    net_feed[mm.IN_OFFSETS] = np.repeat(base_feed[mm.IN_OFFSETS], K, axis=0)

    def network(i):
        return net.run([mm.OUT_DQ], {**net_feed, mm.IN_Q_SPARSE: q[i], mm.IN_DISPLACEMENT: d[i]})[0]

    variants = {
        "torch_eager": lambda i: ref(q[i], d[i])[0],
        "onnxruntime": tick_fn(session(realtime_path)),
        "onnxruntime_network": network,
    }
    full_path = None
    if full_window:
        res = export_model(loaded, work.name, last_only=False, verify=False, phases=K, reach=reach,
                           realtime_name="full_window.onnx", static_name="full_window_static.onnx")
        full_path = res.realtime
        variants["onnxruntime_full_window"] = tick_fn(session(full_path))
    n_eng = engine_iterations if engine_iterations is not None else max(iterations // 4, 50)
    if reach:
        res = export_model(loaded, work.name, verify=False, phases=K, reach=False,
                           realtime_name="no_reach.onnx", static_name="no_reach_static.onnx")
        variants["onnxruntime_no_reach"] = tick_fn(session(res.realtime))
        step = ReachStep(np.asarray(offsets, dtype=float))
        nets = [engine.infer(sp[i], sr[i]) for i in range(len(sp))]
        variants["numpy_reach"] = lambda i: step.solve(nets[i], sp[i][-1, 0], sp[i][-1], sr[i][-1], ones)
        variants["engine_infer"] = lambda i: engine.infer_reach(sp[i], sr[i], ones)
    else:
        variants["engine_infer"] = lambda i: engine.infer(sp[i], sr[i])
    counts = {k: (n_eng if k in ("engine_infer", "numpy_reach") else iterations) for k in variants}

    # parity on the bench inputs, while we have everything at hand: each phase's estimate of the tick
    # graph (its own preparation of the windows) and of the network alone vs torch eager
    errs = []
    engine.set_skeleton(offsets)  # no sign anchor held from the ticks above: each window canonical, as q's
    for i in range(len(q)):
        want = variants["torch_eager"](i).numpy()
        got = engine.outputs(sp[i], sr[i])[mm.OUT_PHASE_DQ]
        errs.append(max(float(np.abs(got - want).max()), float(np.abs(network(i) - want).max())))

    for name, f in variants.items():
        for i in range(warmup):
            f(i % len(q))
    times: dict[str, list[float]] = {k: [] for k in variants}
    cpu: dict[str, list[float]] = {k: [] for k in variants}  # this thread's CPU time (one thread runs all)
    for r in range(rounds):
        for name, f in variants.items():
            per = counts[name] // rounds
            for k in range(per):
                i = (r * per + k) % len(q)
                c0 = time.thread_time()
                t0 = time.perf_counter()
                f(i)
                times[name].append(time.perf_counter() - t0)
                cpu[name].append(time.thread_time() - c0)
    out = {k: _stats(v) for k, v in times.items()}
    for k, v in cpu.items():
        out[k]["cpu_time"] = {kk: vv for kk, vv in _stats(v).items() if kk in ("p50_ms", "p99_ms", "mean_ms")}
    st_times = []
    for _ in range(50):
        t0 = time.perf_counter()
        engine.set_skeleton(offsets)
        st_times.append(time.perf_counter() - t0)
    out["static_encoder_set_skeleton"] = _stats(st_times)
    out["tick_math_in_graph_p50_ms"] = round(out["onnxruntime"]["p50_ms"] - out["onnxruntime_network"]["p50_ms"], 4)
    out["reach_in_graph"] = reach
    if reach:
        out["reach_in_graph_p50_ms"] = round(out["onnxruntime"]["p50_ms"] - out["onnxruntime_no_reach"]["p50_ms"], 4)
    out["ratio_p50"] = round(out["torch_eager"]["p50_ms"] / out["onnxruntime"]["p50_ms"], 2)
    out["ratio_p99"] = round(out["torch_eager"]["p99_ms"] / out["onnxruntime"]["p99_ms"], 2)
    if full_window:
        out["last_frame_speedup_p50"] = round(out["onnxruntime_full_window"]["p50_ms"] / out["onnxruntime"]["p50_ms"], 2)
    macs = {"realtime": count_macs(realtime_path), "network": count_macs(net_path)}
    if full_path is not None:
        macs["full_window"] = count_macs(full_path)
    floor = matmul_rate()
    out["macs"] = macs
    out["matmul_floor_gmac_s"] = round(floor, 2)
    achieved = macs["realtime"]["dense"] / (out["onnxruntime"]["p50_ms"] / 1000.0) / 1e9
    out["achieved_gmac_s"] = round(achieved, 3)
    out["floor_ms"] = round(macs["realtime"]["dense"] / (floor * 1e9) * 1000.0, 4)
    if full_path is not None:
        out["achieved_gmac_s_full_window"] = round(
            macs["full_window"]["dense"] / (out["onnxruntime_full_window"]["p50_ms"] / 1000.0) / 1e9, 3)
    out["parity_max_abs_dq"] = max(errs)
    out["inputs"] = {"source": source, "windows": len(q), "window": W}
    out["iterations"] = iterations
    out["model_version"] = engine.metadata.model_version
    out["checkpoint_step"] = loaded.step
    out["machine"] = machine_description()
    out["phases"] = K
    out["targets"] = {"onnxruntime_p99_le_3ms": out["onnxruntime"]["p99_ms"] <= 3.0,
                      "ratio_p50_ge_5": out["ratio_p50"] >= 5.0}
    work.cleanup()
    return out


def format_table(res: dict) -> str:
    rows = [("torch eager (1 thread)", "torch_eager"), ("onnxruntime, tick graph", "onnxruntime"),
            ("onnxruntime, the network alone", "onnxruntime_network"),
            ("onnxruntime, full-window tick graph", "onnxruntime_full_window"),
            ("onnxruntime, tick graph without reach", "onnxruntime_no_reach"),
            ("numpy reach step (ReachStep.solve)", "numpy_reach"),
            ("engine.infer (the tick graph + ~0)", "engine_infer")]
    lines = [f"{'variant':34s} {'p50 ms':>8s} {'p99 ms':>8s} {'mean ms':>8s}"]
    for label, k in rows:
        if k in res:
            s = res[k]
            lines.append(f"{label:34s} {s['p50_ms']:8.3f} {s['p99_ms']:8.3f} {s['mean_ms']:8.3f}")
    c = res["onnxruntime"]["cpu_time"]
    lines.append(f"onnxruntime thread CPU time per frame: p50 {c['p50_ms']:.3f} ms, p99 {c['p99_ms']:.3f} ms "
                 "(wall minus CPU = time the thread waited for a core)")
    lines.append(f"share of onnxruntime frames over 3 ms: {res['onnxruntime']['over_3ms'] * 100:.2f} %; "
                 f"static encoder (set_skeleton) p50 {res['static_encoder_set_skeleton']['p50_ms']:.3f} ms")
    lines.append(f"ratio torch/ort p50 {res['ratio_p50']:.2f}x, p99 {res['ratio_p99']:.2f}x; the tick's math "
                 f"around the network costs {res['tick_math_in_graph_p50_ms']:.3f} ms in the graph")
    if res.get("reach_in_graph"):
        lines.append(f"the reach step costs {res['reach_in_graph_p50_ms']:.3f} ms in the graph at p50, "
                     f"{res['numpy_reach']['p50_ms']:.3f} ms in numpy")
    m = res["macs"]["realtime"]
    lines.append(f"tick graph: {m['dense'] / 1e6:.2f} M MACs dense ({m['nonzero'] / 1e6:.2f} M non-zero), "
                 f"{m['nodes']} nodes; achieved {res['achieved_gmac_s']:.2f} GMAC/s vs "
                 f"{res['matmul_floor_gmac_s']:.1f} GMAC/s single-thread MatMul (floor {res['floor_ms']:.3f} ms)")
    if "full_window" in res["macs"]:
        f = res["macs"]["full_window"]
        lines.append(f"full-window graph: {f['dense'] / 1e6:.2f} M MACs dense; last-frame speed-up "
                     f"{res.get('last_frame_speedup_p50', float('nan')):.2f}x at p50")
    lines.append(f"parity (bench inputs): max abs DQ error {res['parity_max_abs_dq']:.2e}")
    lines.append(f"machine: {res['machine']['cpu']}, {res['machine']['cores']} cores, load {res['machine']['load_average']}")
    return "\n".join(lines)


def write_json(res: dict, path: str | Path) -> None:
    write_atomic(path, json.dumps(res, indent=2))
