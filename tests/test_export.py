"""ONNX export: graph rewrites equal the trained modules, onnxruntime equals torch eager on
real mocap windows, metadata round trip, the CLI."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export.bench import count_macs
from export.graphs import RealtimeGraph, StaticGraph, VectorIK
from export.metadata import metadata_for, read_metadata
from export.onnx_export import export_model, export_network
from export.parity import synthetic_windows, synthetic_world_windows
from export.reference import EagerReference, prepare
from export.tick_graph import BlendBack, PhaseFront
from export.time_plan import plan_time, time_ops, upsample_matrix
from model.checkpoint import load_checkpoint
from model.config import ModelConfig
from model.data import NormStats
from model.generator import Generator
from model.ik import LearnedIK, fk_root_space
from model.inference import Reconstructor
from model.kinematics import dualquat as tdualquat
from model.kinematics import quat as tquat
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines import shift_ensemble
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine
from tracker_daemon.kinematics import dualquat, fk, quat
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS, SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical
from tracker_daemon.paths import DEFAULT_MODEL_DIR

REPO = Path(__file__).resolve().parents[1]


def _random_model(seed: int = 0, **config):
    torch.manual_seed(seed)
    cfg = ModelConfig(**config)
    gen, ik = Generator(cfg).eval(), LearnedIK(cfg).eval()
    rng = np.random.default_rng(seed)
    J = len(JOINT_NAMES)
    norm = NormStats(rng.normal(0, 0.1, (J, 8)), rng.uniform(0.2, 1.5, (J, 8)), rng.normal(0, 0.01, 3),
                     rng.uniform(0.005, 0.02, 3), rng.normal(0, 0.05, (J, 3)), rng.uniform(0.01, 0.1, (J, 3)))
    gen.set_norm(norm.q_mean, norm.q_std)
    with torch.no_grad():
        for p in ik.parameters():
            p.normal_(0.0, 0.1)

    class L:  # the parts of model.checkpoint.Loaded the graphs use
        pass

    l = L()
    l.config, l.generator, l.ik, l.norm = cfg, gen, ik, norm
    return l


def test_upsample_matrix_is_torch_interpolate():
    x = torch.randn(2, 5, 8)
    want = torch.nn.functional.interpolate(x, scale_factor=2.0, mode="linear", align_corners=False)
    got = x @ torch.as_tensor(upsample_matrix(8).T, dtype=torch.float32)
    assert torch.allclose(want, got, atol=1e-6)


def test_last_frame_plan_is_a_receptive_field():
    ops = plan_time(time_ops(ModelConfig()), last_only=True)
    assert ops[-1].n_out == 1
    # it computes much less than the full window at every decoder layer
    full = plan_time(time_ops(ModelConfig()), last_only=False)
    assert all(l.n_out <= f.n_out for l, f in zip(ops, full))
    assert sum(l.n_out for l in ops) < 0.25 * sum(f.n_out for f in full)


def test_graph_rewrites_equal_the_trained_modules():
    """Folded masks + normalisation, last-frame decoder and the vectorised IK compute what
    Generator + LearnedIK compute (random weights, so the IK really acts)."""
    l = _random_model()
    q, d, offs = synthetic_windows(64, n=3, seed=1)
    ref = EagerReference(l)
    ref.set_skeleton(offs)
    want_dq, want_gen = ref(q, d)
    o = torch.as_tensor(offs)[None].expand(3, -1, -1)
    with torch.no_grad():
        feats = StaticGraph(l.generator, l.norm)(o)
        for last_only in (True, False):
            dq, gen = RealtimeGraph(l.generator, l.ik, l.norm, last_only=last_only)(
                torch.as_tensor(q), torch.as_tensor(d), o, *feats)
            assert (gen - want_gen).abs().max().item() < 1e-5
            assert (dq - want_dq).abs().max().item() < 1e-5
    # the IK moved the limbs: the test sees the IK, not only the generator
    assert (want_dq - want_gen).abs().max().item() > 1e-2
    # shift ensemble: groups of K windows, element k answering for its frame W-1-k
    q6, d6, _ = synthetic_windows(64, n=6, seed=2)
    ref3 = EagerReference(l, phases=3)
    ref3.set_skeleton(offs)
    want_dq, want_gen = ref3(q6, d6)
    o6 = torch.as_tensor(offs)[None].expand(6, -1, -1)
    with torch.no_grad():
        feats = StaticGraph(l.generator, l.norm)(o6[:1])
        for layout in ("time_major", "conv"):
            dq, gen = RealtimeGraph(l.generator, l.ik, l.norm, phases=3, layout=layout)(
                torch.as_tensor(q6), torch.as_tensor(d6), o6, *feats)
            assert (gen - want_gen).abs().max().item() < 1e-5
            assert (dq - want_dq).abs().max().item() < 1e-5
    # element 1 of a group really is window frame 62: the plain reference on that frame agrees
    with torch.no_grad():
        pred = l.generator.dynamic((torch.as_tensor(q6) - ref3.qs_mean) / ref3.qs_std,
                                   (torch.as_tensor(d6) - ref3.d_mean) / ref3.d_std,
                                   [b.expand(6, -1) for b in ref3._biases])
    assert (l.generator.denormalize(pred[1, 62]) - want_gen[1]).abs().max().item() < 1e-5


def test_tick_graph_front_and_back_equal_the_numpy_they_replace(walk_file, varied_file):
    """The graph's phase windows, root-space DQs with the sign anchored at the current frame (and
    held from the tick before's anchor) and the displacement are ``shift_ensemble.phase_inputs``; its blend and local rotations are
    ``shift_ensemble.blend`` and ``dualquat.local_from_root_space`` (real windows, with
    devices' quaternion signs flipped at random, as a tracker's stream may have them)."""
    rng = np.random.default_rng(0)
    wins = _windows([walk_file, varied_file], 64, per_file=6)
    for K in (1, 2, 3):
        front, back = PhaseFront(64, K), BlendBack(K)
        for sp, sr, _, _ in wins:
            sr = sr * np.where(rng.random((64, 6, 1)) < 0.3, -1.0, 1.0)
            # the sign anchor of the tick before: none (the identity), or a random one
            for ref in (None, quat.normalize(rng.normal(size=(6, 4)))):
                want_q, want_d = shift_ensemble.phase_inputs(sp, sr, K, sign_ref=ref)
                graph_ref = np.tile([1.0, 0.0, 0.0, 0.0], (6, 1)) if ref is None else ref
                with torch.no_grad():
                    q, d, anchor = front(torch.as_tensor(sp), torch.as_tensor(sr), torch.as_tensor(graph_ref))
                assert np.abs(q.numpy() - want_q).max() < 1e-12 and np.abs(d.numpy() - want_d).max() < 1e-12
                assert np.abs(anchor.numpy() - want_q[0, -1, :, :4]).max() < 1e-12
        est = dualquat.normalize(rng.normal(size=(K, len(JOINT_NAMES), 8)))
        est[1:] *= np.where(rng.random((K - 1, len(JOINT_NAMES), 1)) < 0.5, -1.0, 1.0)  # estimates' signs differ
        with torch.no_grad():
            dq, local = back(torch.as_tensor(est, dtype=torch.float32))
        want = shift_ensemble.blend(est) if K > 1 else est[0]
        assert np.abs(dq.numpy() - want).max() < 1e-6
        assert np.abs(local.numpy() - dualquat.local_from_root_space(want, np.asarray(PARENTS))).max() < 1e-6


@pytest.mark.parametrize("ik_head", [False, True])
def test_vector_ik_equals_learned_ik(ik_head):
    l = _random_model(3, ik_head=ik_head)
    g = torch.Generator().manual_seed(0)
    rot = torch.nn.functional.normalize(torch.randn(16, 21, 4, generator=g), dim=-1)
    gen_dq = tdualquat.from_rot_trans(rot, 0.3 * torch.randn(16, 21, 3, generator=g))
    sparse = tdualquat.from_rot_trans(torch.nn.functional.normalize(torch.randn(16, 6, 4, generator=g), dim=-1),
                                  0.5 * torch.randn(16, 6, 3, generator=g))
    offs = torch.as_tensor(np.asarray(synthetic_windows(64, 1)[2]))[None].expand(16, -1, -1)
    with torch.no_grad():
        _, ik_rot = l.ik.from_dq(gen_dq, sparse, offs)
        ik_rot = torch.cat([tquat.normalize(sparse[:, :1, :4]), ik_rot[:, 1:]], dim=1)  # the root sensor's
        want = tdualquat.from_rot_trans(ik_rot, fk_root_space(ik_rot, offs))
        got = VectorIK(l.ik).from_dq(gen_dq, sparse, offs)
    assert (got - want).abs().max().item() < 1e-5


# --------------------------------------------------------------------------- the exported files


@pytest.fixture(scope="module")
def loaded(onnx_model):
    return prepare(load_checkpoint(onnx_model["checkpoint"]))


def _windows(files, W, per_file=4):
    """Real 60 Hz windows (world sparse transforms, offsets, full ground truth root) from mocap files."""
    out = []
    for f in files:
        m = resample(load_canonical(f), 60.0)
        pos, rot = m.world()
        for s in np.linspace(0, m.n_frames - W, per_file).astype(int):
            out.append((pos[s : s + W, SPARSE_JOINTS], rot[s : s + W, SPARSE_JOINTS], m.offsets, pos[s + W - 1, 0]))
    return out


def test_parity_onnxruntime_vs_torch_on_real_windows(onnx_model, loaded, walk_file, wave_left_file, varied_file):
    eng = OnnxPoseEngine(onnx_model["dir"], smoothing=0.0)  # the network's pose (the filter: test_smoothing.py)
    K, W = eng.phases, eng.window
    assert K == loaded.config.inference_phases  # the files carry the checkpoint's inference
    ref = EagerReference(loaded, K)
    rec = Reconstructor(loaded)
    assert rec.phases == K
    worst_dq = worst_mm = 0.0
    last_offsets = None
    for sp, sr, offsets, root in _windows([walk_file, wave_left_file, varied_file], W):
        if last_offsets is None or not np.array_equal(offsets, last_offsets):
            eng.set_skeleton(offsets)
            ref.set_skeleton(offsets)
            last_offsets = offsets
        # the engine holds its sign anchor from window to window (shift_ensemble.anchored_sign): the same here
        q, d = shift_ensemble.phase_inputs(sp, sr, K, sign_ref=eng.sign_anchor)
        anchor = q[0, -1, :, :4]
        want = shift_ensemble.blend(ref(q.astype(np.float32), d.astype(np.float32))[0].numpy().astype(float))
        got = eng.infer_dq(sp, sr)  # a look: the anchor held, not moved
        worst_dq = max(worst_dq, float(np.abs(got - want).max()))
        # joint positions of the posed skeleton (local rotations, FK with the user's offsets), against
        # both this reference and the project's torch real-time inference (model/inference.py)
        local = eng.infer(sp, sr)  # a tick: it keeps this window's anchor for the next
        np.testing.assert_allclose(eng.sign_anchor, anchor, atol=1e-6)
        pg = fk.forward_kinematics(local, root, offsets, PARENTS)[0]
        pw, rw = shift_ensemble.phase_windows(sp, sr, K)
        rec_rot = shift_ensemble.blend_rotations(np.stack(
            [rec.infer_windows(pw[k][None], rw[k][None], offsets, frame=W - 1 - k, anchors=anchor[None])[0][0]
             for k in range(K)]))
        np.testing.assert_allclose(np.abs(np.sum(rec_rot * got[:, :4], axis=-1)), 1.0, atol=1e-5)
        for ref_local in (dualquat.local_from_root_space(want, PARENTS),
                          dualquat.local_from_root_space_rot(rec_rot, PARENTS)):
            pw = fk.forward_kinematics(ref_local, root, offsets, PARENTS)[0]
            worst_mm = max(worst_mm, float(np.linalg.norm(pg - pw, axis=-1).max()) * 1000.0)
    print(f"[{onnx_model['source']}] max abs DQ error {worst_dq:.2e}, max joint position error {worst_mm:.4f} mm")
    assert worst_dq <= 1e-4
    assert worst_mm <= 1.0


def test_dynamic_batch_graph(onnx_model, loaded, walk_file):
    import onnxruntime as ort

    path = Path(onnx_model["dir"]) / mm.BATCH_FILE
    meta = read_metadata(path)
    assert meta.batch == "dynamic" and meta.graph == mm.GRAPH_NETWORK
    K = meta.phases
    wins = _windows([walk_file], loaded.config.window, per_file=5)
    q, d = zip(*(shift_ensemble.phase_inputs(sp, sr, K) for sp, sr, _, _ in wins))  # groups of K windows
    q, d = np.concatenate(q).astype(np.float32), np.concatenate(d).astype(np.float32)
    offsets = wins[0][2].astype(np.float32)
    ref = EagerReference(loaded, K)
    ref.set_skeleton(offsets)
    want = ref(q, d)[0].numpy()
    st = ort.InferenceSession(str(Path(onnx_model["dir"]) / mm.STATIC_FILE), providers=["CPUExecutionProvider"])
    feats = st.run(None, {mm.IN_OFFSETS: offsets[None]})
    feed = {mm.IN_Q_SPARSE: q, mm.IN_DISPLACEMENT: d, mm.IN_OFFSETS: np.repeat(offsets[None], len(q), 0)}
    feed.update({o.name: np.repeat(f, len(q), 0) for o, f in zip(st.get_outputs(), feats)})
    got = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run([mm.OUT_DQ], feed)[0]
    assert got.shape == (len(q), len(JOINT_NAMES), 8)
    assert np.abs(got - want).max() <= 1e-4


def test_metadata_round_trip(onnx_model, loaded):
    d = Path(onnx_model["dir"])
    rt, st = read_metadata(d / mm.REALTIME_FILE), read_metadata(d / mm.STATIC_FILE)
    want = metadata_for(loaded, mm.GRAPH_REALTIME)
    for meta in (rt, st):
        assert meta.joint_names == list(JOINT_NAMES)
        assert meta.parents == [int(p) for p in PARENTS]
        assert meta.sparse_joints == [int(j) for j in SPARSE_JOINTS]
        assert meta.window == loaded.config.window == 64
        assert meta.fps == 60.0 and meta.future_frames == 0
        assert meta.format_version == mm.FORMAT_VERSION
        # the files were exported from this very checkpoint (not stale)
        assert meta.model_version == want.model_version
        assert meta.training_split_hash == loaded.split_hash != ""
        np.testing.assert_allclose(meta.reference_offsets, want.reference_offsets, atol=1e-6)
        assert meta.config["window"] == loaded.config.window
    assert rt.graph == mm.GRAPH_REALTIME and st.graph == mm.GRAPH_STATIC
    assert rt.static_graph == mm.STATIC_FILE and rt.batch == "1"
    assert rt.phases == loaded.config.inference_phases
    # the schema's own round trip
    assert mm.ModelMetadata.from_props(rt.to_props(), "x") == rt


def _count_nodes(graph) -> int:
    """Nodes of a graph, those of its subgraphs (an If's branches) included."""
    return sum(1 + sum(_count_nodes(a.g) for a in n.attribute if a.type == onnx.AttributeProto.GRAPH)
               for n in graph.node)


def _count_ops(graph, op_type: str) -> int:
    """Nodes of one type in a graph and its subgraphs."""
    return sum((n.op_type == op_type) + sum(_count_ops(a.g, op_type) for a in n.attribute
                                            if a.type == onnx.AttributeProto.GRAPH) for n in graph.node)


def test_files_pass_the_checker_and_are_self_contained(onnx_model, loaded, tmp_path):
    d = Path(onnx_model["dir"])
    for name in (mm.REALTIME_FILE, mm.STATIC_FILE):
        m = onnx.load(str(d / name))
        onnx.checker.check_model(m, full_check=True)
        assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in m.graph.initializer)
        assert max(o.version for o in m.opset_import if o.domain in ("", "ai.onnx")) == read_metadata(d / name).opset
        # masks folded, nothing but inference: no training-only or random ops
        ops = {n.op_type for n in m.graph.node}
        assert not ops & {"Dropout", "RandomNormal", "RandomUniform"}
    rt, net = onnx.load(str(d / mm.REALTIME_FILE)), onnx.load(str(d / mm.BATCH_FILE))
    reach = bool(read_metadata(d / mm.REALTIME_FILE).reach)
    assert len(net.graph.node) < 250  # a compact network: the IK is vectorised, not unrolled per joint
    # the tick's math around it: few nodes; the reach step (an If: the head's 3 Jacobi passes unrolled, 3 joints
    # a pass in one step, 48 nodes a pass; 850 with the cyclic solve's 3 x 3 steps): < 600, every branch counted,
    # the nodes a usual tick skips in the reach's own Ifs (the shoulder turn, the easing slerps, the swings'
    # opposite directions) too (687 nodes of math around the network at one phase, 22 Dec 2026; 754 before the
    # reach's nodes were trimmed). Counted against the network in the tick graph's own form (one group
    # of K windows): the dynamic-batch file's shape ops differ from it with the network's layout (the head IK: 4
    # Reshapes more).
    K = read_metadata(d / mm.REALTIME_FILE).phases
    fixed = onnx.load(str(export_network(loaded, tmp_path / "network.onnx", phases=K, dynamic_batch=False)))
    # The pulls (format 6: the steadying and the hold before the reach) are an If of their own, whose branch
    # (72 nodes: the normalisation and two slerps) only the ticks they change run: < 80 more.
    pulls = bool(read_metadata(d / mm.REALTIME_FILE).pulls)
    assert _count_nodes(rt.graph) - len(fixed.graph.node) < 120 + (600 if reach else 0) + (80 if pulls else 0)
    if reach:  # the solve's If (every weight 0), and inside it the shoulder turn's, the two easings' and the two
        assert _count_ops(rt.graph, "If") == 6 + pulls  # swings' (directions exactly opposite); the pulls' own
    assert reach == any(n.op_type == "If" for n in rt.graph.node)  # every weight 0: the solve skipped
    assert [i.name for i in rt.graph.input][:3] == [mm.IN_WINDOW_POS, mm.IN_WINDOW_ROT, mm.IN_OFFSETS]
    assert [o.name for o in rt.graph.output] == [*(mm.REACH_TICK_OUTPUTS if reach else mm.TICK_OUTPUTS), mm.OUT_SIGN_ANCHOR]
    own = 3 + (reach and 1) + (2 if read_metadata(d / mm.REALTIME_FILE).smoothing else 0)
    if pulls:  # after the smoothing's, before the sign anchor
        assert [i.name for i in rt.graph.input][own : own + 4] == list(mm.PULL_INPUTS)
    assert [i.name for i in rt.graph.input][own + 4 * pulls] \
        == mm.IN_SIGN_REF  # the last of the tick's own inputs, before the static encoder's
    assert [i.name for i in net.graph.input][:3] == [mm.IN_Q_SPARSE, mm.IN_DISPLACEMENT, mm.IN_OFFSETS]
    assert [o.name for o in net.graph.output] == [mm.OUT_DQ, mm.OUT_GENERATOR_DQ]


def test_mac_count_sees_the_last_frame_trimming(onnx_model, loaded):
    path = Path(onnx_model["dir"]) / mm.REALTIME_FILE
    macs = count_macs(path)
    K = read_metadata(path).phases  # one call runs K phase windows
    last = RealtimeGraph(loaded.generator, loaded.ik, loaded.norm, last_only=True, phases=K).conv_macs()
    full = RealtimeGraph(loaded.generator, loaded.ik, loaded.norm, last_only=False, phases=K).conv_macs()
    # the graph's count = the planned convolutions + the IK MLPs (one multiply-add per weight, one frame)
    # + a little per phase (upsampling, quaternion algebra) + the reach step's and the smoothing's, once a tick
    ik_weights = sum(p.numel() for p in loaded.ik.parameters())
    assert K * (last + 0.5 * ik_weights) <= macs["dense"] < K * (last + ik_weights + 0.4e6) + 0.1e6
    assert full > 3 * last
    assert macs["nonzero"] <= macs["dense"]


def test_plain_inference_export_runs_the_papers_method(loaded, walk_file, tmp_path):
    """``sparseposer-export --phases 1 --no-reach``: the tick graph of the paper's plain inference (one window,
    no extrapolated frames, no blend, no reach step) equals torch real-time inference with one phase
    (model/inference.py)."""
    res = export_model(loaded, tmp_path, phases=1, reach=False)
    assert res.parity["realtime"] <= 1e-4 and "reach_mm" not in res.parity
    eng = OnnxPoseEngine(tmp_path)
    assert eng.phases == 1 and read_metadata(res.realtime).phases == 1
    assert eng.reach_settings is None and read_metadata(res.realtime).reach == {}  # the daemon: numpy's reach
    rec = Reconstructor(loaded, phases=1)
    worst_mm = 0.0
    for sp, sr, offsets, root in _windows([walk_file], eng.window, per_file=6):
        eng.set_skeleton(offsets)
        local = eng.infer(sp, sr)
        want = dualquat.local_from_root_space_rot(rec.infer_windows(sp[None], sr[None], offsets)[0][0], PARENTS)
        pg = fk.forward_kinematics(local, root, offsets, PARENTS)[0]
        pw = fk.forward_kinematics(want, root, offsets, PARENTS)[0]
        worst_mm = max(worst_mm, float(np.linalg.norm(pg - pw, axis=-1).max()) * 1000.0)
    assert worst_mm <= 1.0


def test_head_network_exports_at_parity(loaded, tmp_path):
    """``ik_head`` (ours): a fifth IK network, run before the limbs, goes into the graphs at parity with torch."""
    import dataclasses

    from model.ik import LIMB_NAMES, with_head_network

    # the shipped model's four limb networks alone (it has a head network of its own)
    limbs_cfg = dataclasses.replace(loaded.config, ik_head=False)
    limbs_ik = LearnedIK(limbs_cfg, loaded.ik.parents)
    limbs_ik.load_state_dict({k: v for k, v in loaded.ik.state_dict().items()
                              if not k.startswith(f"mlps.{len(LIMB_NAMES)}.")})
    limbs = dataclasses.replace(loaded, config=limbs_cfg, ik=limbs_ik.eval())
    cfg = dataclasses.replace(loaded.config, ik_head=True)
    ik = with_head_network(limbs_ik, cfg).eval()
    with torch.no_grad():
        ik.mlps[4].net[-1].weight.normal_(0.0, 0.02)  # a head network that turns the spine
    head = dataclasses.replace(loaded, config=cfg, ik=ik)
    res = export_model(head, tmp_path, phases=1, reach=False)
    assert res.parity["realtime"] <= 1e-4
    rec, plain = Reconstructor(head, phases=1), Reconstructor(limbs, phases=1)
    sp, sr, offsets = synthetic_world_windows(loaded.config.window, 1)
    eng = OnnxPoseEngine(tmp_path)
    eng.set_skeleton(offsets)
    local = eng.infer(sp[0], sr[0])
    want = rec.infer_windows(sp, sr, offsets)[0][0]
    assert np.abs(dualquat.local_from_root_space_rot(want, PARENTS) - local).max() < 1e-4
    assert np.abs(want - plain.infer_windows(sp, sr, offsets)[0][0]).max() > 1e-3  # the spine did turn


def test_cli_refuses_a_missing_checkpoint(tmp_path):
    r = subprocess.run([sys.executable, "-m", "export.cli", "--checkpoint", str(tmp_path / "none.pt"),
                        "--out", str(tmp_path)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "none.pt: no checkpoint there" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_cli_bench_writes_the_json(onnx_model, loaded, tmp_path):
    """A short run of the benchmark through the CLI (the numbers themselves: benchmarks/inference.md)."""
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "export.cli", "--checkpoint", str(onnx_model["checkpoint"]),
                        "--out", str(onnx_model["dir"]), "--no-export", "--bench", "--json", str(out),
                        "--iterations", "20", "--warmup", "2"], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    # the walk clip, with or without the dataset (its copy in tests/fixtures), never the synthetic fallback
    assert res["inputs"]["source"] == "dataset-2_walk_normal_001.bvh.gz"
    for k in ("torch_eager", "onnxruntime", "onnxruntime_network", "onnxruntime_full_window", "engine_infer"):
        assert res[k]["p50_ms"] > 0 and res[k]["p99_ms"] >= res[k]["p50_ms"]
    # the tick graph is the network and the tick's math around it: more MACs, and timed apart
    assert res["macs"]["network"]["dense"] < res["macs"]["realtime"]["dense"]
    assert res["tick_math_in_graph_p50_ms"] == pytest.approx(
        res["onnxruntime"]["p50_ms"] - res["onnxruntime_network"]["p50_ms"], abs=1e-3)
    assert res["ratio_p50"] == pytest.approx(res["torch_eager"]["p50_ms"] / res["onnxruntime"]["p50_ms"], rel=0.02)
    assert res["macs"]["realtime"]["dense"] < res["macs"]["full_window"]["dense"]
    assert res["matmul_floor_gmac_s"] > 0 and res["achieved_gmac_s"] > 0
    assert res["parity_max_abs_dq"] <= 1e-4
    if res["reach_in_graph"]:  # the reach's cost, in the graph and in numpy
        for k in ("onnxruntime_no_reach", "numpy_reach"):
            assert res[k]["p50_ms"] > 0
        assert res["reach_in_graph_p50_ms"] == pytest.approx(
            res["onnxruntime"]["p50_ms"] - res["onnxruntime_no_reach"]["p50_ms"], abs=1e-3)
    assert res["machine"]["cores"] >= 1
    assert "ratio torch/ort p50" in r.stdout


@pytest.mark.skipif(sys.platform == "win32", reason="SIGINT to a child is POSIX-only here")
def test_an_interrupted_export_leaves_the_folders_pair_as_it_was(tmp_path):
    """The static encoder and the tick graph are one model: an export stopped half-way (Ctrl+C, a full
    disk) must not leave a new one beside an old other (a model that no longer loads). Both are built first,
    then renamed into place together."""
    import hashlib
    import shutil
    import signal
    import time

    out = tmp_path / "model"
    out.mkdir()
    for name in ("sparseposer.onnx", "sparseposer_static.onnx"):
        shutil.copy(DEFAULT_MODEL_DIR / name, out / name)
    before = {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in out.iterdir()}
    p = subprocess.Popen([sys.executable, "-m", "export.cli", "--out", str(out)], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(5.0)  # tracing the graphs (the whole export takes ~20 s here; the renames come last)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert err.strip().splitlines()[-1] == f"sparseposer-export: interrupted; {out} was not changed"
    assert {q.name: hashlib.sha256(q.read_bytes()).hexdigest() for q in out.iterdir()} == before  # no .tmp left
