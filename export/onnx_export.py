"""Export a SparsePoser checkpoint to ONNX: a static-encoder graph and the tick graph
(plus, optionally, the network alone with a dynamic batch).

The orchestration: build the graphs (``export/graphs.py``, ``export/tick_graph.py``) from a
checkpoint, run the dynamo exporter, write the metadata (``export/metadata.py``), check and
optimise the files (onnx.checker, onnxruntime's portable offline pass), write them
atomically, then check them against torch eager (``export/parity.py``).
"""
from __future__ import annotations

import logging
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from export.graphs import RealtimeGraph, StaticGraph
from export.metadata import (
    GRAPH_NETWORK,
    GRAPH_REALTIME,
    GRAPH_STATIC,
    metadata_for,
    write_metadata,
)
from export.parity import synthetic_world_windows, verify_parity
from export.reach_graph import ReachGraph
from export.reference import prepare
from export.tick_graph import SmoothGraph, TickGraph
from model.checkpoint import Loaded, load_checkpoint
from model.generator import DQ
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.engines.reach_session import REACH_INPUTS, REACH_OUTPUT, reach_props
from tracker_daemon.engines.smoothing import OPEN_CHORD
from tracker_daemon.files.atomic import AtomicFile, write_atomic
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import (
    N_JOINTS,
    REFERENCE_OFFSETS,
    SPARSE_JOINTS,
)
from tracker_daemon.paths import REACH_GRAPH

log = logging.getLogger(__name__)

DEFAULT_OPSET = 18


@dataclass
class ExportResult:
    """The files one export wrote, and their parity with torch eager (max abs DQ error per graph)."""

    realtime: Path
    static: Path
    batch: Path | None = None
    opset: int = DEFAULT_OPSET
    parity: dict[str, float] = field(default_factory=dict)
    files: list[Path] = field(default_factory=list)


def _example_inputs(cfg, batch: int = 1):
    T, J = cfg.window, N_JOINTS
    g = torch.Generator().manual_seed(0)
    q = torch.randn(batch, T, 6, DQ, generator=g)
    d = torch.randn(batch, T, 3, generator=g) * 0.01
    offsets = torch.as_tensor(REFERENCE_OFFSETS, dtype=torch.float32).reshape(1, J, 3).expand(batch, J, 3).contiguous()
    return q, d, offsets


def static_output_names(n: int) -> list[str]:
    return [f"{mm.STATIC_PREFIX}{i}" for i in range(n)]


def _to_onnx(module: nn.Module, args: tuple, input_names: list[str], output_names: list[str], opset: int,
             dynamic_shapes=None):
    """torch.onnx.export with the dynamo exporter (torch 2.13's default) -> ModelProto."""
    for name in ("torch.onnx", "onnxscript", "onnx_ir"):  # registration chatter (torchvision ops etc.)
        logging.getLogger(name).setLevel(max(logging.getLogger(name).level, logging.ERROR))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prog = torch.onnx.export(module, args, dynamo=True, input_names=input_names, output_names=output_names,
                                 opset_version=opset, external_data=False, optimize=True,
                                 dynamic_shapes=dynamic_shapes, verbose=False)
    return prog.model_proto


def finalize(proto, meta, path: Path, ort_optimize: bool = True) -> Path:
    """:func:`finalized` written atomically to ``path``."""
    path = Path(path)
    write_atomic(path, finalized(proto, meta, ort_optimize))
    return path


def finalized(proto, meta, ort_optimize: bool = True) -> bytes:
    """Metadata in, onnx.checker, onnxruntime's (portable, basic-level) offline graph
    optimisation, checker again: the file's bytes (self-contained: no external data)."""
    import onnx
    import onnxruntime as ort

    write_metadata(proto, meta)
    onnx.checker.check_model(proto, full_check=True)
    with tempfile.TemporaryDirectory() as td:
        raw = Path(td) / "raw.onnx"
        onnx.save(proto, str(raw))
        final = proto
        if ort_optimize:
            # Basic level: constant folding, redundant-node elimination, standard ONNX ops only
            # (portable); the engine applies the hardware-specific 'all' level at load.
            opt = Path(td) / "opt.onnx"
            so = ort.SessionOptions()
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
            so.optimized_model_filepath = str(opt)
            so.intra_op_num_threads = 1
            ort.InferenceSession(str(raw), so, providers=["CPUExecutionProvider"])
            final = onnx.load(str(opt))
            write_metadata(final, meta)  # keep the exact props, whatever the optimiser wrote
            onnx.checker.check_model(final, full_check=True)
        return final.SerializeToString()


def export_model(checkpoint: str | Path | Loaded, out_dir: str | Path, *, dynamic_batch: bool = False,
                 opset: int = DEFAULT_OPSET, last_only: bool = True, realtime_name: str = mm.REALTIME_FILE,
                 static_name: str = mm.STATIC_FILE, batch_name: str = mm.BATCH_FILE,
                 ort_optimize: bool = True, verify: bool = True, layout: str = "time_major",
                 phases: int | None = None, reach: bool = True, smoothing: bool = True) -> ExportResult:
    """``phases``: shift-ensemble phases of the tick graph (default: the checkpoint's
    ``inference_phases``). ``dynamic_batch``: also the network alone, batch symbolic, in
    groups of K windows of one moment (offline use). ``reach``: the reach step in the tick
    graph (``export/reach_graph.py``, with ``ReachStep``'s default settings); ``smoothing``: the pose
    smoothing before it (``tracker_daemon/engines/smoothing.py``; only with the reach)."""
    loaded = checkpoint if isinstance(checkpoint, Loaded) else load_checkpoint(checkpoint)
    prepare(loaded)
    out_dir = Path(out_dir)
    cfg = loaded.config
    K = int(phases if phases is not None else getattr(cfg, "inference_phases", 1))
    producer = f"torch {torch.__version__} dynamo exporter"

    static = StaticGraph(loaded.generator, loaded.norm).eval()
    network = RealtimeGraph(loaded.generator, loaded.ik, loaded.norm, last_only=last_only, layout=layout,
                            phases=K).eval()
    settings = reach_settings() if reach else {}
    smoothing = bool(smoothing and reach)
    smooth = SmoothGraph(OPEN_CHORD) if smoothing else None
    smooth_settings = smooth.settings() if smooth is not None else {}
    tick = TickGraph(network, ReachGraph(**settings) if reach else None, smooth, pulls=smoothing).eval()
    _, _, offsets = _example_inputs(cfg, batch=1)
    one = offsets[:1].contiguous()  # one skeleton: the static encoder runs once per calibration
    with torch.no_grad():
        feats = static(one)
    s_names = static_output_names(len(feats))

    static_proto = _to_onnx(static, (one,), [mm.IN_OFFSETS], s_names, opset)
    static_bytes = finalized(static_proto, metadata_for(loaded, GRAPH_STATIC, static_outputs=s_names, opset=opset,
                                                        producer=producer, phases=K), ort_optimize)
    wp, wr, _ = synthetic_world_windows(cfg.window, n=1)
    window = (torch.as_tensor(wp[0], dtype=torch.float64), torch.as_tensor(wr[0], dtype=torch.float64))
    inputs, names, outputs = (*window, one), [mm.IN_WINDOW_POS, mm.IN_WINDOW_ROT, mm.IN_OFFSETS], mm.TICK_OUTPUTS
    if reach:
        inputs, names, outputs = (*inputs, torch.full((6,), 0.5, dtype=torch.float64)), names + [mm.IN_REACH_WEIGHT], \
            mm.REACH_TICK_OUTPUTS
    if smoothing:  # an example with the filter on (alpha_min 0.5, from the identity pose)
        prev = torch.zeros(N_JOINTS, 4)
        prev[:, 0] = 1.0
        inputs, names = (*inputs, prev, torch.full((1,), 0.5)), names + [mm.IN_SMOOTH_PREV, mm.IN_SMOOTH_ALPHA]
        # the pulls (with the smoothing): an example with both on, from the identity pose
        pose = torch.zeros(N_JOINTS, 4, dtype=torch.float64)
        pose[:, 0] = 1.0
        half = torch.full((N_JOINTS,), 0.5, dtype=torch.float64)
        inputs, names = (*inputs, pose, half, pose.clone(), half.clone()), names + list(mm.PULL_INPUTS)
    ref = torch.zeros(6, 4, dtype=torch.float64)  # the sign anchor of the tick before: none (the identity)
    ref[:, 0] = 1.0
    inputs, names, outputs = (*inputs, ref), names + [mm.IN_SIGN_REF], (*outputs, mm.OUT_SIGN_ANCHOR)
    rt_proto = _to_onnx(tick, (*inputs, *feats), names + s_names, list(outputs), opset)
    rt_meta = metadata_for(loaded, GRAPH_REALTIME, static_graph=static_name, static_outputs=s_names, opset=opset,
                           producer=producer, phases=K, reach=settings, smoothing=smooth_settings,
                           sign_band=tick.front.sign_band, pulls=mm.PULLS if smoothing else ())
    rt_bytes = finalized(rt_proto, rt_meta, ort_optimize)
    # The pair replaced together, once both are built: an export stopped or failing half-way leaves the folder's
    # pair as it was (a new static encoder beside an old tick graph is a model that does not load).
    static_path, rt_path = write_pair([(out_dir / static_name, static_bytes), (out_dir / realtime_name, rt_bytes)])
    res = ExportResult(rt_path, static_path, opset=opset, files=[static_path, rt_path])
    if dynamic_batch:
        res.batch = export_network(loaded, out_dir / batch_name, phases=K, dynamic_batch=True, opset=opset,
                                   static_name=static_name, ort_optimize=ort_optimize, network=network)
        res.files.append(res.batch)
    if verify:
        res.parity = verify_parity(loaded, res.realtime, res.static, res.batch, K)
    log.info("exported %s", ", ".join(str(p) for p in res.files))
    return res


def write_pair(files: list[tuple[Path, bytes]]) -> list[Path]:
    """Each file written beside its target first, then all renamed into place, one after the other (the
    renames take microseconds; the writes before them are where a full disk or a Ctrl+C shows)."""
    pending = []
    try:
        for path, data in files:
            f = AtomicFile(path)
            pending.append(f)
            f.file.write(data)
        for f in pending:
            f.commit()
    finally:
        for f in pending:
            if not f.done:  # (a failure or an interrupt before its rename: its temporary file goes)
                f.discard()
    return [f.path for f in pending]


def export_reach_graph(path: str | Path = REACH_GRAPH, *, opset: int = DEFAULT_OPSET,
                       ort_optimize: bool = True) -> Path:
    """The reach step's graph alone (``tracker_daemon/engines/reach_session.py``: the IK engine's reach),
    with ``ReachStep``'s default settings; it has no weights, so it is exported without a checkpoint."""
    # example inputs (any pose traces the same graph): the T-pose, its sparse joints a little off
    target_pos = np.asarray(REFERENCE_OFFSETS)[SPARSE_JOINTS] + np.random.default_rng(0).normal(0.0, 0.05, (6, 3))
    args = tuple(torch.as_tensor(a, dtype=torch.float64) for a in (
        quat.identity((N_JOINTS,)), target_pos, quat.identity((6,)), REFERENCE_OFFSETS, np.full(6, 0.5)))
    settings = reach_settings()
    proto = _to_onnx(ReachGraph(**settings).eval(), args, list(REACH_INPUTS), [REACH_OUTPUT], opset)
    props = reach_props(settings, opset, f"torch {torch.__version__} dynamo exporter")
    out = finalize(proto, props, Path(path), ort_optimize)
    log.info("exported %s", out)
    return out


def reach_settings() -> dict:
    """The settings the tick graph's reach solves with: the numpy step's defaults (the daemon
    builds ``ReachStep(offsets)``; it hands the solve to the graph only when they agree)."""
    return ReachStep(REFERENCE_OFFSETS).settings()


def export_network(loaded: Loaded, path: str | Path, *, phases: int, dynamic_batch: bool = True,
                   opset: int = DEFAULT_OPSET, static_name: str = mm.STATIC_FILE, ort_optimize: bool = True,
                   network: RealtimeGraph | None = None) -> Path:
    """The network alone (q_sparse, displacement, offsets, static terms -> dq, generator_dq): batch
    symbolic in groups of K windows (``sparseposer_batch.onnx``), or one group of K (the benchmark's
    measure of what the tick graph adds around it)."""
    K, cfg = int(phases), loaded.config
    if network is None:
        network = RealtimeGraph(loaded.generator, loaded.ik, loaded.norm, phases=K).eval()
    B = 2 * K if dynamic_batch else K
    qb, db, ob = _example_inputs(cfg, batch=B)
    with torch.no_grad():
        feats = StaticGraph(loaded.generator, loaded.norm).eval()(ob[:1].contiguous())
    s_names = static_output_names(len(feats))
    shapes = None
    if dynamic_batch:
        feats = tuple(f.expand(B, -1).contiguous() for f in feats)
        batch = torch.export.Dim("batch", min=1, max=4096)
        shapes = ({0: batch}, {0: batch}, {0: batch}, tuple({0: batch} for _ in s_names))  # *static: one tuple
    proto = _to_onnx(network, (qb, db, ob, *feats), [mm.IN_Q_SPARSE, mm.IN_DISPLACEMENT, mm.IN_OFFSETS] + s_names,
                     [mm.OUT_DQ, mm.OUT_GENERATOR_DQ], opset, dynamic_shapes=shapes)
    meta = metadata_for(loaded, GRAPH_NETWORK, batch="dynamic" if dynamic_batch else "1", static_graph=static_name,
                        static_outputs=s_names, opset=opset, producer=f"torch {torch.__version__} dynamo exporter",
                        phases=K)
    return finalize(proto, meta, Path(path), ort_optimize)
