"""The runtime engine: metadata refusals with one-line messages, the PoseEngine protocol on
real mocap, single-threaded sessions, and no torch at run time."""
from __future__ import annotations

import json
import shutil
import textwrap
from pathlib import Path

import numpy as np
import onnx
import pytest
from without_torch import run_without_torch

from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines import shift_ensemble
from tracker_daemon.engines.base import PoseEngine
from tracker_daemon.engines.metadata import MetadataError
from tracker_daemon.engines.onnx_engine import EngineError, OnnxPoseEngine
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def walk(walk_file):
    m = resample(load_canonical(walk_file), 60.0)
    pos, rot = m.world()
    return pos[:, SPARSE_JOINTS], rot[:, SPARSE_JOINTS], m.offsets


def _copy_with(onnx_model, tmp_path: Path, which: str = mm.REALTIME_FILE, **changes) -> Path:
    """The model's two files copied to tmp, ``which`` with some metadata fields changed."""
    src = Path(onnx_model["dir"])
    for name in (mm.REALTIME_FILE, mm.STATIC_FILE):
        shutil.copy(src / name, tmp_path / name)
    m = onnx.load(str(tmp_path / which))
    props = {p.key: p.value for p in m.metadata_props}
    props.update({k: (v if isinstance(v, str) else json.dumps(v)) for k, v in changes.items()})
    del m.metadata_props[:]
    for k, v in props.items():
        p = m.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(m, str(tmp_path / which))
    return tmp_path / mm.REALTIME_FILE


def _refusal(path, **kw) -> str:
    with pytest.raises(MetadataError) as e:
        OnnxPoseEngine(path, **kw)
    assert isinstance(e.value, EngineError)  # what the daemon catches
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_refuses_a_wrong_joint_count(onnx_model, tmp_path):
    path = _copy_with(onnx_model, tmp_path, joint_names=list(JOINT_NAMES[:-1]))
    assert _refusal(path) == "sparseposer.onnx: metadata field 'joint_names' expected 21 joints, found 20"


def test_refuses_a_wrong_window(onnx_model, tmp_path):
    path = _copy_with(onnx_model, tmp_path, window="32")
    assert _refusal(path) == "sparseposer.onnx: metadata field 'window' expected 64, found 32"
    # and a runtime that wants another window refuses the right file
    good = Path(onnx_model["dir"])
    assert _refusal(good, window=32) == "sparseposer.onnx: metadata field 'window' expected 32, found 64"


def test_refuses_wrong_sparse_joints_format_and_skeleton(onnx_model, tmp_path):
    path = _copy_with(onnx_model, tmp_path, sparse_joints=[0, 16, 20, 4, 8, 11])
    assert _refusal(path) == ("sparseposer.onnx: metadata field 'sparse_joints' expected [0, 16, 20, 4, 8, 12], "
                              "found [0, 16, 20, 4, 8, 11]")
    path = _copy_with(onnx_model, tmp_path, format_version="7")
    msg = _refusal(path)
    assert msg == ("sparseposer.onnx: metadata field 'format_version' expected one of 2, 3, 4, 5, 6, found 7 "
                   "(unknown format version)")
    path = _copy_with(onnx_model, tmp_path, format_version="1")  # an export from before the tick graph
    assert _refusal(path) == ("sparseposer.onnx: metadata field 'format_version' expected one of 2, 3, 4, 5, 6, found 1 "
                              "(an export of an older version: re-export the checkpoint with sparseposer-export)")
    path = _copy_with(onnx_model, tmp_path, sign_band="1.5")  # the sign anchor's band (format 5)
    assert _refusal(path) == "sparseposer.onnx: metadata field 'sign_band' expected in [0, 1), found 1.5"
    path = _copy_with(onnx_model, tmp_path, sign_band="0.0")  # a graph with sign_ref, metadata saying none
    assert "graph inputs" in _refusal(path) and "sign_ref" in _refusal(path)
    path = _copy_with(onnx_model, tmp_path, pulls=["hold"])  # the steadying and the hold (format 6)
    assert _refusal(path) == "sparseposer.onnx: metadata field 'pulls' expected ['steady', 'hold'], found ['hold']"
    path = _copy_with(onnx_model, tmp_path, pulls=[])  # a graph with the pulls' inputs, metadata saying none
    assert "graph inputs" in _refusal(path) and "steady_weight" in _refusal(path) and "'pulls' []" in _refusal(path)
    path = _copy_with(onnx_model, tmp_path, smoothing={}, pulls=["steady", "hold"])
    assert _refusal(path) == ("sparseposer.onnx: metadata field 'pulls' expected [] (the pulls come only with the "
                              "reach step and the smoothing in the graph), found ['steady', 'hold']")
    path = _copy_with(onnx_model, tmp_path, smoothing={"open_chord": 0.05}, reach={})
    assert _refusal(path) == ("sparseposer.onnx: metadata field 'smoothing' expected {} (the pose smoothing comes "
                              "only with the reach step in the graph), found {'open_chord': 0.05}")
    path = _copy_with(onnx_model, tmp_path, smoothing={"open_chord": "wide"})
    assert _refusal(path) == "sparseposer.onnx: metadata field 'smoothing' expected open_chord in (0, 2], found 'wide'"
    parents = list(range(-1, 20))
    path = _copy_with(onnx_model, tmp_path, parents=parents)
    assert "metadata field 'parents' expected 2 at joint 5, found 4" in _refusal(path)
    path = _copy_with(onnx_model, tmp_path, format="something-else")
    assert "metadata field 'format' expected 'sparseposer-onnx'" in _refusal(path)
    path = _copy_with(onnx_model, tmp_path, window="sixty-four")
    assert "metadata field 'window' unreadable" in _refusal(path)


def test_damaged_metadata_names_its_field(onnx_model, tmp_path):
    """Found by the 25 Dec review: a damaged 'config' or 'opset' said only what json or int said, a
    'static_graph' pointing out of the folder said "Invalid name", and an fps of nan was taken."""
    path = _copy_with(onnx_model, tmp_path, config="{not json")
    assert _refusal(path).startswith("sparseposer.onnx: metadata field 'config' unreadable ('{not json'")
    path = _copy_with(onnx_model, tmp_path, opset="abc")
    assert _refusal(path).startswith("sparseposer.onnx: metadata field 'opset' unreadable ('abc'")
    path = _copy_with(onnx_model, tmp_path, static_graph="../../etc/passwd")
    assert _refusal(path) == ("sparseposer.onnx: metadata field 'static_graph' expected a file name beside it, "
                              "found '../../etc/passwd'")
    path = _copy_with(onnx_model, tmp_path, fps="nan")
    assert _refusal(path) == "sparseposer.onnx: metadata field 'fps' expected a positive frame rate, found nan"


def test_refuses_a_static_graph_from_another_export(onnx_model, tmp_path):
    path = _copy_with(onnx_model, tmp_path, which=mm.STATIC_FILE, model_version="step1-000000000000")
    msg = _refusal(path)
    assert msg.startswith("sparseposer_static.onnx: metadata field 'model_version' expected ")
    assert msg.endswith("found 'step1-000000000000'")
    # the static graph given where the real-time graph belongs
    msg = _refusal(Path(onnx_model["dir"]) / mm.STATIC_FILE)
    assert msg == "sparseposer_static.onnx: metadata field 'graph' expected 'realtime', found 'static_encoder'"


def test_refuses_a_reach_field_that_does_not_match_the_graph(onnx_model, tmp_path):
    """Metadata 'reach' and the graph's reach_weight input go together (a file edited or mixed up)."""
    has_reach = bool(OnnxPoseEngine(onnx_model["dir"]).reach_settings)
    settings = {"legs": True, "head_passes": 3, "twist_share": 0.5}
    # (without the reach the smoothing and the pulls go too: they come only with the reach, refusals of their own)
    msg = _refusal(_copy_with(onnx_model, tmp_path, reach={} if has_reach else settings, smoothing={}, pulls=[]))
    assert msg.startswith("sparseposer.onnx: graph inputs [") and msg.endswith("(files from different exports?)")
    assert ("'reach_weight'" in msg.split(" do not match ")[0]) == has_reach  # the input without its metadata
    assert "metadata 'reach' " + ("{}" if has_reach else json.dumps(settings)) in msg


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(EngineError, match="no model file there"):
        OnnxPoseEngine(tmp_path)
    (tmp_path / mm.REALTIME_FILE).write_bytes(b"not an onnx file")
    with pytest.raises(EngineError, match="onnxruntime cannot load it"):
        OnnxPoseEngine(tmp_path)


def test_engine_is_a_pose_engine_on_real_mocap(onnx_model, walk):
    sp, sr, offsets = walk
    eng = OnnxPoseEngine(onnx_model["dir"])
    assert isinstance(eng.window, int) and eng.window == 64
    assert isinstance(eng, PoseEngine)  # structural: window, set_skeleton, infer
    from tracker_daemon.engines.ik_engine import IKPoseEngine

    assert isinstance(IKPoseEngine(), PoseEngine) and not isinstance(object(), PoseEngine)
    so = eng._rt.get_session_options()
    assert so.intra_op_num_threads == 1 and so.inter_op_num_threads == 1
    with pytest.raises(RuntimeError, match="set_skeleton"):
        eng.infer(sp[:64], sr[:64])
    eng.set_skeleton(offsets)
    outs = [eng.infer(sp[t - 64 : t], sr[t - 64 : t]) for t in range(64, 64 + 30)]
    for local in outs:
        assert local.shape == (len(JOINT_NAMES), 4)
        np.testing.assert_allclose(np.linalg.norm(local, axis=-1), 1.0, atol=1e-5)
    # a continuous stream: consecutive frames on one hemisphere, small changes at 60 Hz
    for a, b in zip(outs, outs[1:]):
        assert np.all(np.sum(a * b, axis=-1) >= 0)
        assert np.degrees(quat.angle_between(a, b)).max() < 30.0
    # infer is the local-rotation form of infer_dq; the graph prepares the network input as training does
    from tracker_daemon.kinematics import dualquat

    dq = eng.infer_dq(sp[100:164], sr[100:164])
    assert dq.shape == (len(JOINT_NAMES), 8)
    K = eng.phases
    q, d = eng.network_input(sp[100:164], sr[100:164])
    assert q.shape == (K, 64, 6, 8) and d.shape == (K, 64, 3) and q.dtype == np.float32
    # phase 0 is the window itself; every phase is prepared exactly as training prepares a window
    # (float64 in the graph, then float32 as the network sees it), signs included
    q0, d0 = dualquat.sparse_from_world(sp[100:164], sr[100:164])
    np.testing.assert_allclose(q[0], q0, atol=1e-6)
    np.testing.assert_allclose(d[0], d0, atol=1e-8)
    pw, rw = shift_ensemble.phase_windows(sp[100:164], sr[100:164], K)
    q2, d2 = dualquat.sparse_from_world(pw, rw)
    np.testing.assert_allclose(q, q2, atol=1e-6)
    np.testing.assert_allclose(d, d2, atol=1e-8)
    assert np.all(np.sum(q[..., :4] * q2[..., :4], axis=-1) > 0.5)  # the same sign, every frame and joint
    out = eng.outputs(sp[100:164], sr[100:164])
    est = out["phase_dq"]
    assert est.shape == (K, len(JOINT_NAMES), 8) and out["generator_dq"].shape == est.shape
    np.testing.assert_array_equal(out["q_sparse"], q)
    # the graph's blend and local rotations are numpy's
    np.testing.assert_allclose(shift_ensemble.blend(est.astype(float)), dq, atol=1e-6)
    np.testing.assert_allclose(dualquat.local_from_root_space(dq, eng.parents), out["local_rotations"], atol=1e-6)


def test_bad_input_is_a_clear_error(onnx_model, walk):
    sp, sr, offsets = walk
    eng = OnnxPoseEngine(onnx_model["dir"], offsets=offsets)
    with pytest.raises(ValueError, match=r"sparse_pos: expected shape \(64, 6, 3\), found \(32, 6, 3\)"):
        eng.infer(sp[:32], sr[:32])
    bad = sp[:64].copy()
    bad[3, 2, 1] = np.nan
    with pytest.raises(ValueError, match="not finite"):
        eng.infer(bad, sr[:64])
    with pytest.raises(ValueError, match=r"offsets: expected shape \(21, 3\)"):
        eng.set_skeleton(offsets[:20])


def test_more_threads_give_the_same_pose(onnx_model, walk):
    sp, sr, offsets = walk
    one = OnnxPoseEngine(onnx_model["dir"], offsets=offsets)
    two = OnnxPoseEngine(onnx_model["dir"], offsets=offsets, threads=2)
    assert two._rt.get_session_options().intra_op_num_threads == 2
    np.testing.assert_allclose(two.infer_dq(sp[200:264], sr[200:264]), one.infer_dq(sp[200:264], sr[200:264]),
                               atol=1e-6)


def test_engine_runs_with_torch_unimportable(onnx_model, walk_file, walk):
    sp, sr, offsets = walk
    want = OnnxPoseEngine(onnx_model["dir"], offsets=offsets).infer_dq(sp[300:364], sr[300:364])
    code = textwrap.dedent(
        f"""
        import sys, json
        from tracker_daemon.engines.onnx_engine import OnnxPoseEngine
        from tracker_daemon.motion.retarget import load_canonical
        from tracker_daemon.motion.resample import resample
        from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS
        m = resample(load_canonical({str(walk_file)!r}), 60.0)
        pos, rot = m.world()
        eng = OnnxPoseEngine({str(onnx_model["dir"])!r}, offsets=m.offsets)
        dq = eng.infer_dq(pos[300:364, SPARSE_JOINTS], rot[300:364, SPARSE_JOINTS])
        eng.infer(pos[300:364, SPARSE_JOINTS], rot[300:364, SPARSE_JOINTS])
        assert "torch" not in sys.modules
        print(json.dumps(dq.tolist()))
        """
    )
    r = run_without_torch(code)
    assert r.returncode == 0, r.stderr
    got = np.array(json.loads(r.stdout.strip().splitlines()[-1]))
    np.testing.assert_allclose(got, want, atol=1e-6)


@pytest.mark.parametrize("engine", ["onnx", "ik"])
def test_daemon_bench_reports_the_graph_beside_the_tick(engine, tmp_path):
    """``sparseposer-daemon bench --json``: the tick, the engine's graph alone (session.run; the IK's
    solve) and the CPU per tick sampled once a second (not per tick), from a real run over the bundled log."""
    import subprocess
    import sys

    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "tracker_daemon.app.cli", "bench", "--json", str(out), "--quiet",
                        "--engine", engine, "--duration", "5"], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["ticks"] == 300 and res["engine"] == engine and res["mode"] == "fast"
    t, g, c = res["tick_ms"], res["graph_ms"], res["cpu_ms_per_tick"]
    assert 0 < g["p50"] <= g["p99"] <= g["max"] and 0 < t["p50"] <= t["p99"] <= t["max"]
    assert g["p50"] < t["p50"]  # the graph is part of the tick
    assert c["samples"] == 300 // 60  # once a second of ticks, from the start of the run
    assert 0 < c["p50"] <= c["max"] and c["mean"] > 0
    assert res["tick_over_graph_p50"] == pytest.approx(t["p50"] / g["p50"], abs=0.01)
    assert res["machine"]["cpu"] and res["rss"]["samples"] == 5
    assert "engine_ms" not in res and "cpu_ms_per_period" not in res
    assert res["wake_late_ms"] is None and res["windows_5s"] is None  # a fast run has no deadlines


def test_realtime_bench_reports_the_wake_ups_and_the_windows_spread(tmp_path):
    """``bench --realtime``: how late the pacer woke for each deadline, and the run in 5-second windows (the
    spread of their p50s and p99s, of the tick and of the graph alone), from 11 s of real 60 Hz ticks."""
    import subprocess
    import sys

    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "tracker_daemon.app.cli", "bench", "--json", str(out), "--quiet",
                        "--engine", "ik", "--realtime", "--duration", "11", "--warmup", "1"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["mode"] == "realtime" and 600 <= res["ticks"] <= 662
    late = res["wake_late_ms"]
    assert late["samples"] == res["ticks"]  # one per tick, each tick waited for its deadline
    assert 0 <= late["p50"] <= late["p99"] <= late["max"] and late["p50"] < 1000 / 60
    w = res["windows_5s"]
    assert w["windows"] == res["ticks"] // 300 == 2 and w["ticks_each"] == 300
    for key in ("tick_ms_p50", "tick_ms_p99", "graph_ms_p50", "graph_ms_p99"):
        assert 0 < w[key]["min"] <= w[key]["median"] <= w[key]["max"], key
    assert w["tick_ms_p99"]["max"] <= res["tick_ms"]["max"] and w["graph_ms_p50"]["max"] <= w["tick_ms_p50"]["max"]
    # each window's own numbers, for finding the slow ones: the spread above is theirs
    assert len(w["each"]["tick_ms_p99"]) == len(w["each"]["graph_ms_p50"]) == 2
    assert max(w["each"]["tick_ms_p99"]) == w["tick_ms_p99"]["max"]
    steal = res["machine"]["host_steal"]
    if sys.platform.startswith("linux"):  # /proc/stat: the time the hypervisor gave to other guests
        assert 0 <= steal["seconds"] <= res["duration_s"] * res["machine"]["cpus"] + 0.5
        assert 0 <= steal["percent_of_all_cpus"] <= 100
        assert len(w["each"]["steal_ms"]) == 2 and min(w["each"]["steal_ms"]) >= 0
        assert sum(w["each"]["steal_ms"]) <= 1000 * steal["seconds"] + 1e-6
    else:
        assert steal is None and "steal_ms" not in w
