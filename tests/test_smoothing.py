"""The pose smoothing (issue 13: a learned body that jitters no more than IK): the numpy filter
(tracker_daemon/engines/smoothing.py) does what it says; the tick graph's twin (export/tick_graph.py,
``SmoothGraph``) equals it through a real onnxruntime session; the engine feeds the filter its
last output, starts afresh with a new skeleton, and with smoothing 0 gives the network's pose."""
from __future__ import annotations

import numpy as np
import onnx
import pytest
import torch

from export.onnx_export import DEFAULT_OPSET, _to_onnx
from export.tick_graph import SmoothGraph
from tracker_daemon.app.config import ConfigError, DaemonConfig
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine, session_options
from tracker_daemon.engines.smoothing import (
    OPEN_CHORD,
    ROOT_OPEN_CHORD,
    ROOT_POWER,
    min_alpha,
    smooth,
)
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import N_JOINTS, SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical


def _near(q: np.ndarray, deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    turn = quat.from_rotvec(rng.normal(0.0, np.radians(deg), (len(q), 3)))
    return quat.normalize(quat.mul(turn, q))


def _poses(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return quat.normalize(rng.normal(size=(N_JOINTS, 4)))


def test_a_still_joint_moves_min_alpha_of_the_way_and_a_fast_one_is_not_filtered():
    prev = _poses(0)
    slow = _near(prev, 0.2, 1)  # chords ~0.003: alpha ~ 0.53
    out = smooth(prev, slow, 0.5)
    frac = np.linalg.norm(out - prev, axis=1) / np.linalg.norm(slow - prev, axis=1)
    assert np.all((frac[1:] > 0.49) & (frac[1:] < 0.6))
    assert 0.24 < frac[0] < 0.3  # the hips: min alpha 0.5 ** ROOT_POWER, opening at ROOT_OPEN_CHORD
    fast = _near(prev, 30.0, 2)  # chords far above OPEN_CHORD: the network's own rotation
    got = smooth(prev, fast, 0.5)
    np.testing.assert_allclose(np.abs(np.sum(got * fast, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)


def test_the_hips_open_at_their_own_chord_and_stay_off_when_off():
    prev = _poses(9)
    q = np.array(prev)
    # a chord of 0.075: the other joints pass unfiltered from OPEN_CHORD, the hips only from ROOT_OPEN_CHORD
    turn = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), 4.0 * np.arcsin(0.075 / 2.0))
    q = quat.mul(turn, q)
    chord = np.linalg.norm(q - prev, axis=1)
    np.testing.assert_allclose(chord, 0.075, rtol=1e-6)
    out = smooth(prev, q, 0.5)
    np.testing.assert_allclose(out[1:], q[1:], atol=1e-12)
    alpha = 0.25 + 0.75 * 0.075 / ROOT_OPEN_CHORD
    want = quat.normalize(prev[0] + alpha * (q[0] - prev[0]))
    np.testing.assert_allclose(out[0], want, atol=1e-12)
    np.testing.assert_array_equal(smooth(prev, q, 1.0), q)  # off is off for the hips too (1 ** power)


def test_the_other_hemisphere_is_the_same_rotation():
    prev = _poses(3)
    q = _near(prev, 0.5, 4)
    np.testing.assert_allclose(smooth(prev, -q, 0.5), smooth(prev, q, 0.5), atol=1e-12)


def test_off_and_the_first_frame_pass_the_pose_through():
    q = _poses(5)
    np.testing.assert_array_equal(smooth(None, q, 0.5), q)
    np.testing.assert_array_equal(smooth(_poses(6), q, 1.0), q)
    assert min_alpha(0.0) == 1.0 and min_alpha(0.5) == 0.5
    for bad in (-0.1, 1.0, 2.0):
        with pytest.raises(ValueError, match="smoothing must be in"):
            min_alpha(bad)


@pytest.fixture(scope="module")
def smooth_session(tmp_path_factory):
    import onnxruntime as ort

    args = (torch.as_tensor(_poses(7), dtype=torch.float32), torch.as_tensor(_poses(8), dtype=torch.float32),
            torch.full((1,), 0.5))
    path = tmp_path_factory.mktemp("smooth") / "smooth.onnx"
    onnx.save(_to_onnx(SmoothGraph(OPEN_CHORD).eval(), args, ["local", "prev", "alpha"], ["out"], DEFAULT_OPSET),
              str(path))
    s = ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])
    return lambda local, prev, a: s.run(None, {"local": local.astype(np.float32), "prev": prev.astype(np.float32),
                                               "alpha": np.full(1, a, np.float32)})[0]


@pytest.mark.parametrize("deg", [0.1, 1.0, 3.0, 40.0])
def test_the_graphs_filter_is_the_numpy_one(smooth_session, deg):
    for seed in range(5):
        prev = _poses(seed).astype(np.float32)
        q = _near(prev.astype(float), deg, seed + 10).astype(np.float32)
        q[::3] *= -1.0  # some on the other hemisphere
        want = smooth(prev.astype(float), q.astype(float), 0.5)
        np.testing.assert_allclose(smooth_session(q, prev, 0.5), want, atol=2e-6)
        np.testing.assert_array_equal(smooth_session(q, prev, 1.0), q)  # off: bit for bit


def _walk_windows(walk_file, every: int = 7, n: int = 12):
    m = resample(load_canonical(walk_file), 60.0)
    pos, rot = m.world()
    sp, sr = pos[:, SPARSE_JOINTS], rot[:, SPARSE_JOINTS]
    return m.offsets, [(sp[s : s + 64], sr[s : s + 64]) for s in range(200, 200 + every * n, every)]


def test_the_engine_filters_from_its_last_output_and_starts_afresh(onnx_model, walk_file):
    eng, raw = OnnxPoseEngine(onnx_model["dir"]), OnnxPoseEngine(onnx_model["dir"], smoothing=0.0)
    assert eng.smoothing_settings == {"open_chord": OPEN_CHORD, "root_power": ROOT_POWER,
                                      "root_open_chord": ROOT_OPEN_CHORD} and "smoothing 0.5" in eng.describe()
    offsets, windows = _walk_windows(walk_file, every=1)  # consecutive ticks
    eng.set_skeleton(offsets)
    raw.set_skeleton(offsets)
    prev = None
    moved = 0.0
    for k, (wp, wq) in enumerate(windows):
        net_raw = raw.infer(wp, wq)
        net, reached = eng.infer_reach(wp, wq, np.ones(6)) if k % 2 else (eng.infer(wp, wq), None)
        want = smooth(prev, net_raw, 0.5)
        np.testing.assert_allclose(np.abs(np.sum(net * want, axis=1)), 1.0, atol=1e-6)
        moved = max(moved, float(np.degrees(quat.angle_between(net, net_raw)).max()))
        prev = net
    assert moved > 0.01  # it did filter something on a walk
    # a new skeleton: the filter starts afresh (the first tick is the network's own pose)
    eng.set_skeleton(offsets)
    wp, wq = windows[0]
    np.testing.assert_allclose(eng.infer(wp, wq), OnnxPoseEngine(onnx_model["dir"], offsets=offsets, smoothing=0.0)
                               .infer(wp, wq), atol=0)


def test_outputs_and_infer_dq_run_unfiltered_and_leave_the_filter_alone(onnx_model, walk_file):
    eng = OnnxPoseEngine(onnx_model["dir"])
    assert eng.smoothing_settings is not None  # the shipped model carries it
    raw = OnnxPoseEngine(onnx_model["dir"], smoothing=0.0)
    offsets, windows = _walk_windows(walk_file, every=1, n=3)
    eng.set_skeleton(offsets)
    raw.set_skeleton(offsets)
    eng.infer(*windows[0])
    before = eng._smoothed.copy()
    outs = eng.outputs(*windows[1])  # eng has a filter state now; raw never filters
    np.testing.assert_array_equal(outs[mm.OUT_NETWORK_LOCAL], raw.outputs(*windows[1])[mm.OUT_NETWORK_LOCAL])
    np.testing.assert_array_equal(eng.infer_dq(*windows[1]), raw.infer_dq(*windows[1]))
    np.testing.assert_array_equal(eng._smoothed, before)
    filtered = eng.infer(*windows[1])  # while infer does filter from that state
    assert np.degrees(quat.angle_between(filtered, raw.infer(*windows[1]))).max() > 1e-3


def test_the_config_checks_smoothing():
    assert DaemonConfig().smoothing == 0.5 and DaemonConfig().engine_smoothing == 0.5
    assert DaemonConfig(reach=False).engine_smoothing == 0.0  # --reach off: the paper's chain, unfiltered
    for bad in (-0.2, 1.0, "lots"):
        with pytest.raises(ConfigError, match="smoothing: must be a number from 0"):
            DaemonConfig(smoothing=bad).validate()


def test_the_evaluations_reach_method_smooths_as_the_daemon_does(walk_file):
    from model.evaluate import reach_method, sparse_input
    from tracker_daemon.engines import analytic_ik
    from tracker_daemon.engines.reach import ReachStep

    m = resample(load_canonical(walk_file), 60.0)
    m.rotations, m.root_positions = m.rotations[:90], m.root_positions[:90]
    base = analytic_ik.ik_method()
    local, _ = base(m)
    sp, sr = sparse_input(m)
    step = ReachStep(np.asarray(m.offsets, dtype=float))
    runs = {}
    for s in (0.0, 0.5):
        runs[s] = got = reach_method(base, smoothing=s)(m)[0]
        prev, want = None, []
        for t in range(len(local)):
            prev = smooth(prev, local[t], min_alpha(s))
            want.append(step.solve(prev, sp[t, 0], sp[t], sr[t], np.ones(6)))
        np.testing.assert_allclose(np.abs(np.sum(got * np.array(want), axis=-1)), 1.0, atol=1e-9)
    assert np.degrees(quat.angle_between(runs[0.0], runs[0.5])).max() > 0.01  # it smooths


def test_a_pose_that_is_not_finite_does_not_stay_in_the_filter(onnx_model, walk_file):
    eng = OnnxPoseEngine(onnx_model["dir"])
    offsets, windows = _walk_windows(walk_file, every=1, n=2)
    eng.set_skeleton(offsets)
    eng.infer(*windows[0])
    eng._keep_smoothed(np.full((N_JOINTS, 4), np.nan, dtype=np.float32))  # as if the graph had answered NaN
    assert eng._smoothed is None
    assert np.isfinite(eng.infer(*windows[1])).all()  # started afresh, not NaN for ever


def test_the_bound_tick_calls_give_the_plain_runs_poses_and_keep_nothing_of_theirs(onnx_model, walk_file):
    # infer and infer_reach run through the engine's own bound buffers; what they return must be the plain
    # feed's (outputs()), filter and sign anchor included, and stay as it was through the next calls
    eng = OnnxPoseEngine(onnx_model["dir"])
    ref = OnnxPoseEngine(onnx_model["dir"], smoothing=0.0)  # the plain runs, filtered here by hand below
    offsets, windows = _walk_windows(walk_file, every=1, n=6)
    eng.set_skeleton(offsets)
    ref.set_skeleton(offsets)
    weight = np.array([0.0, 1.0, 1.0, 0.5, 1.0, 1.0])
    kept, prev_net = [], None
    for k, (sp, sr) in enumerate(windows):
        reach = k % 2 == 1
        got = eng.infer_reach(sp, sr, weight) if reach else (eng.infer(sp, sr), None)
        # the plain run of the same window, from the same filter state and anchor
        feed = dict(ref._window(sp, sr))
        feed[mm.IN_REACH_WEIGHT] = weight if reach else np.zeros(6)
        if prev_net is not None:
            feed[mm.IN_SMOOTH_PREV], feed[mm.IN_SMOOTH_ALPHA] = prev_net, eng._alpha_on
        names = [mm.OUT_NETWORK_LOCAL, mm.OUT_LOCAL, mm.OUT_SIGN_ANCHOR]
        net, reached, anchor = ref._rt.run(names, feed)
        ref._feed[mm.IN_SIGN_REF] = anchor
        prev_net = net
        assert np.abs(np.abs(np.sum(got[0] * net, axis=-1)) - 1.0).max() < 1e-6
        if reach:
            assert np.abs(np.abs(np.sum(got[1] * reached, axis=-1)) - 1.0).max() < 1e-6
        np.testing.assert_array_equal(eng.sign_anchor, anchor)
        kept.append((got[0].copy(), got[0], None if got[1] is None else (got[1].copy(), got[1])))
    for copy, returned, r in kept:  # nothing returned was overwritten by a later call
        np.testing.assert_array_equal(returned, copy)
        if r is not None:
            np.testing.assert_array_equal(r[1], r[0])
