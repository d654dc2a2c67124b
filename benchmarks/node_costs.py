"""What one onnxruntime node costs on this machine, by kind: a chain of N identical small nodes, timed per call
and divided by N (one intra-op thread, the engine's session options). The reach step's graph is ~400 such
nodes, so this, not its arithmetic, is what it costs (export/reach_graph.py).

    python benchmarks/node_costs.py [--nodes 200] [--calls 400]
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from onnx import TensorProto, helper, numpy_helper

from tracker_daemon.engines.onnx_engine import session_options


def chain(op: str, x: np.ndarray, n: int, extra: dict[str, np.ndarray] | None = None, **attrs):
    """A model of ``n`` ``op`` nodes, each on the last one's output (and ``extra``'s inputs)."""
    extra = extra or {}
    elem = TensorProto.DOUBLE if x.dtype == np.float64 else TensorProto.FLOAT
    nodes, prev = [], "x"
    for i in range(n):
        nodes.append(helper.make_node(op, [prev, *extra], [f"y{i}"], **attrs))
        prev = f"y{i}"
    graph = helper.make_graph(nodes, op, [helper.make_tensor_value_info("x", elem, x.shape)],
                              [helper.make_tensor_value_info(prev, elem, None)],
                              initializer=[numpy_helper.from_array(v, k) for k, v in extra.items()])
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])


def per_node_us(model, x: np.ndarray, n: int, calls: int) -> float:
    import onnxruntime as ort

    s = ort.InferenceSession(model.SerializeToString(), session_options(1), providers=["CPUExecutionProvider"])
    for _ in range(50):
        s.run(None, {"x": x})
    t = []
    for _ in range(calls):
        t0 = time.perf_counter()
        s.run(None, {"x": x})
        t.append(time.perf_counter() - t0)
    return float(np.median(t)) * 1e6 / n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nodes", type=int, default=200)
    ap.add_argument("--calls", type=int, default=400)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    n = args.nodes
    square = rng.normal(size=(4, 4)) * 0.5
    cases = [
        ("MatMul (4, 4) @ (4, 4), float64", "MatMul", square, {"w": square}),
        ("MatMul (4, 16) @ (16, 16), float64", "MatMul", rng.normal(size=(4, 16)), {"w": rng.normal(size=(16, 16)) * 0.25}),
        ("MatMul (4, 3, 3) @ (4, 3, 3), float64 (batched)", "MatMul", rng.normal(size=(4, 3, 3)) * 0.5,
         {"w": rng.normal(size=(4, 3, 3)) * 0.5}),
        ("MatMul (14, 3, 3) @ (14, 3, 3), float64 (batched)", "MatMul", rng.normal(size=(14, 3, 3)) * 0.5,
         {"w": rng.normal(size=(14, 3, 3)) * 0.5}),
        ("Mul (4, 16), float64", "Mul", rng.normal(size=(4, 16)), {"w": np.ones((4, 16))}),
        ("Mul (4, 3), float32", "Mul", rng.normal(size=(4, 3)).astype(np.float32), {"w": np.ones((4, 3), np.float32)}),
        ("Add (4, 3) + (4, 1), float64 (broadcast)", "Add", rng.normal(size=(4, 3)), {"w": np.zeros((4, 1))}),
        ("Sin (4, 1), float64", "Sin", rng.normal(size=(4, 1)), None),
        ("Neg (4, 3), float64", "Neg", rng.normal(size=(4, 3)), None),
    ]
    print(f"one onnxruntime node, median over {args.calls} calls of a chain of {n}:")
    for name, op, x, extra in cases:
        print(f"  {name:52s} {per_node_us(chain(op, x, n, extra), x, n, args.calls):6.2f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
