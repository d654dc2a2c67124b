"""The reach step in the tick graph (issue 15): the graph's twin (export/reach_graph.py) equals the
numpy step (tracker_daemon/engines/reach.py) through real onnxruntime sessions; the exported tick
graph carries it with its weights; the daemon hands it the solve and keeps the numpy one where it
must (an engine without it, a file without it, the ticks where the tracking state steadies a limb)."""
from __future__ import annotations

import logging

import numpy as np
import onnx
import pytest
import torch
from test_reach import (
    _pose,  # (the same plausible bent poses as the numpy step's tests)
)

from export.metadata import read_metadata
from export.onnx_export import export_model, export_reach_graph
from export.reach_graph import ReachGraph
from export.reference import prepare
from model.checkpoint import load_checkpoint
from tracker_daemon.app.session import calibrate_from_stream
from tracker_daemon.backends.replay import ReplayBackend
from tracker_daemon.daemon import Daemon
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines.ik_engine import IKPoseEngine
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine
from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.engines.reach_session import ReachSession
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.fk import forward_kinematics_frame
from tracker_daemon.kinematics.skeleton import (
    JOINT_INDEX,
    N_JOINTS,
    REFERENCE_OFFSETS,
    SPARSE_JOINTS,
)
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical
from tracker_daemon.paths import EXAMPLES_DIR

J = JOINT_INDEX
ROOT = np.array([0.1, 0.95, -0.2])
MM, DEG = 1.0, 0.05  # the bounds: joint positions and local rotations, graph vs numpy


def _targets(local: np.ndarray, nudge: float, seed: int, offsets=REFERENCE_OFFSETS) -> tuple[np.ndarray, np.ndarray]:
    """The sparse joints of a nearby pose (a few cm from the network's), the root where it is."""
    rng = np.random.default_rng(seed)
    other = quat.normalize(quat.mul(quat.from_rotvec(rng.normal(0.0, nudge, (N_JOINTS, 3))), local))
    other[0] = local[0]
    pos, rot = forward_kinematics_frame(other, ROOT, offsets)
    return pos[SPARSE_JOINTS], rot[SPARSE_JOINTS]


def _error(got: np.ndarray, want: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> tuple[float, float]:
    """Worst joint position (mm) and local rotation (degrees) between two poses."""
    pg = forward_kinematics_frame(got, root, offsets)[0]
    pw = forward_kinematics_frame(want, root, offsets)[0]
    deg = np.degrees(quat.angle_between(quat.normalize(got), quat.normalize(want)))
    return float(np.linalg.norm(pg - pw, axis=-1).max()) * 1000.0, float(deg.max())


@pytest.fixture(scope="module")
def reach_session(tmp_path_factory):
    """The graph's reach alone, exported as the IK engine's is (``export_reach_graph``: the dynamo
    exporter and its optimiser, as the tick graph's), run by onnxruntime with the engine's session
    options (``ReachSession``)."""
    path = export_reach_graph(tmp_path_factory.mktemp("reach") / "reach.onnx")
    session = ReachSession(path)

    def run(local, target_pos, target_rot, weight, offsets=REFERENCE_OFFSETS):
        session.set_offsets(offsets)
        return session.solve(local, target_pos, target_rot, weight)

    return run


def test_the_graphs_reach_is_the_numpy_step_on_random_poses_and_weights(reach_session):
    rng = np.random.default_rng(0)
    worst_mm = worst_deg = 0.0
    for seed in range(12):
        offsets = REFERENCE_OFFSETS * rng.uniform(0.85, 1.15)  # another user's size
        net = _pose(seed)
        tp, tq = _targets(net, 0.1, seed + 100, offsets)
        for w in (np.ones(6), np.full(6, 0.4), rng.uniform(0.0, 1.0, 6), (rng.random(6) < 0.5).astype(float)):
            want = ReachStep(offsets).solve(net, ROOT, tp, tq, w)
            got = reach_session(net, tp, tq, w, offsets)
            mm_, deg = _error(got, want, ROOT, offsets)
            worst_mm, worst_deg = max(worst_mm, mm_), max(worst_deg, deg)
            if w.all() and w.min() == 1.0:  # on target: the limbs exactly, the head by the damped solve
                pos, rot = forward_kinematics_frame(got, ROOT, offsets)
                for k in (1, 2, 4, 5):
                    assert np.linalg.norm(pos[SPARSE_JOINTS[k]] - tp[k]) < 1e-6
                    assert np.degrees(quat.angle_between(rot[SPARSE_JOINTS[k]], tq[k])) < 1e-4
    print(f"graph vs numpy reach: {worst_mm:.2e} mm, {worst_deg:.2e} deg")
    assert worst_mm < MM and worst_deg < DEG
    assert worst_mm < 1e-3 and worst_deg < 1e-3  # float64 but for float32 atan: far inside the bounds


def test_weight_zero_leaves_the_networks_rotations_bit_for_bit(reach_session):
    net = _pose(5).astype(np.float32).astype(float)  # what the tick graph feeds: the network's float32
    tp, tq = _targets(net, 0.1, 6)
    assert np.array_equal(reach_session(net, tp, tq, np.zeros(6)), net)
    w = np.array([1.0, 0.0, 1.0, 0.0, 0.0, 1.0])  # left foot, headset and left controller not tracking
    got = reach_session(net, tp, tq, w)
    untouched = [J["Hips"], J["Spine"], J["Chest"], J["Neck"], J["Head"], J["LeftShoulder"],
                 J["LeftUpperArm"], J["LeftLowerArm"], J["LeftHand"], J["LeftUpperLeg"], J["LeftLowerLeg"],
                 J["LeftFoot"], J["LeftToes"]]
    assert np.array_equal(got[untouched], net[untouched])
    assert np.degrees(quat.angle_between(got[J["RightHand"]], net[J["RightHand"]])) > 1e-3


def test_out_of_reach_and_degenerate_targets_agree_with_numpy(reach_session):
    net = _pose(3)
    tp, tq = _targets(net, 0.05, 4)
    pos, _ = forward_kinematics_frame(net, ROOT, REFERENCE_OFFSETS)
    far = tp.copy()
    far[4] += np.array([0.6, 0.0, 0.0])  # beyond the outstretched left arm
    far[1] += np.array([0.0, -0.8, 0.0])  # the left foot below the floor: the leg straight
    far[3] += np.array([0.0, 0.5, 0.3])  # the headset out of the spine's reach
    on_joints = tp.copy()
    on_joints[5] = pos[J["RightUpperArm"]]  # the controller on the shoulder: no direction to reach in
    on_joints[3] = pos[J["Chest"]]  # the headset's joint on the chest joint: the chest's turn has no aim
    # a controller a centimetre beyond the arm's reach, across the clavicle: the shoulder turns (the
    # headset on the network's own head, so that the spine and the shoulders stay where they are)
    edge, edge_rot = tp.copy(), tq.copy()
    pos_all, rot_all = forward_kinematics_frame(net, ROOT, REFERENCE_OFFSETS)
    edge[3], edge_rot[3] = pos_all[J["Head"]], rot_all[J["Head"]]
    arm = np.linalg.norm(REFERENCE_OFFSETS[J["RightLowerArm"]]) + np.linalg.norm(REFERENCE_OFFSETS[J["RightHand"]])
    direction = np.array([-0.4, 0.3, 0.8]) / np.linalg.norm([-0.4, 0.3, 0.8])
    edge[5] = pos_all[J["RightUpperArm"]] + (arm + 0.01) * direction
    turned = ReachStep(REFERENCE_OFFSETS).solve(net, ROOT, edge, edge_rot, np.ones(6))
    assert np.degrees(quat.angle_between(turned[J["RightShoulder"]], net[J["RightShoulder"]])) > 1.0
    for targets, rots in ((far, tq), (on_joints, tq), (edge, edge_rot)):
        for w in (np.ones(6), np.full(6, 0.4)):
            want = ReachStep(REFERENCE_OFFSETS).solve(net, ROOT, targets, rots, w)
            got = reach_session(net, targets, rots, w)
            assert np.isfinite(got).all()
            mm_, deg = _error(got, want, ROOT, REFERENCE_OFFSETS)
            assert mm_ < 1e-3 and deg < 1e-3, (mm_, deg)
    got = reach_session(net, far, tq, np.ones(6))
    p, _ = forward_kinematics_frame(got, ROOT, REFERENCE_OFFSETS)
    arm = np.linalg.norm(REFERENCE_OFFSETS[J["LeftLowerArm"]]) + np.linalg.norm(REFERENCE_OFFSETS[J["LeftHand"]])
    assert abs(np.linalg.norm(p[J["LeftHand"]] - p[J["LeftUpperArm"]]) - arm) < 1e-6  # straight, 1 nm short


@pytest.mark.parametrize("settings", [{"legs": False}, {"twist_share": 0.0}, {"head_passes": 1},
                                      {"shoulder_turn_deg": 0.0}, {"shoulder_turn_deg": 35.0},
                                      {"pole_mix": 0.0}, {"pole_mix": 0.2}])
def test_other_settings_are_the_numpy_steps_too(settings):
    """The graph's settings (torch eager: the same module as exported)."""
    g = ReachGraph(**settings).eval()
    for seed in range(4):
        net = _pose(seed)
        tp, tq = _targets(net, 0.1, seed + 10)
        w = np.array([1.0, 1.0, 0.7, 1.0, 0.3, 1.0])
        if seed >= 2:  # controllers out of the arms' reach, so that the shoulder turn's settings count too
            pos, rot = forward_kinematics_frame(net, ROOT, REFERENCE_OFFSETS)
            tp[3], tq[3] = pos[J["Head"]], rot[J["Head"]]  # (the spine where the network has it)
            arm = np.linalg.norm(REFERENCE_OFFSETS[J["RightLowerArm"]]) + np.linalg.norm(REFERENCE_OFFSETS[J["RightHand"]])
            tp[5] = pos[J["RightUpperArm"]] + (arm + 0.01) * np.array([-0.4, 0.3, 0.8]) / np.linalg.norm([-0.4, 0.3, 0.8])
            tp[4] = tp[4] + np.array([0.6, 0.0, 0.0])
            turned = ReachStep(REFERENCE_OFFSETS, **settings).solve(net, ROOT, tp, tq, np.ones(6))
            moved = np.degrees(quat.angle_between(turned[J["LeftShoulder"]], net[J["LeftShoulder"]]))
            assert (moved > 1.0) == (settings.get("shoulder_turn_deg", 20.0) > 0), moved
        want = ReachStep(REFERENCE_OFFSETS, **settings).solve(net, ROOT, tp, tq, w)
        with torch.no_grad():
            got = g(*(torch.as_tensor(a) for a in (net, tp, tq, REFERENCE_OFFSETS, w))).numpy()
        mm_, deg = _error(got, want, ROOT, REFERENCE_OFFSETS)
        assert mm_ < 1e-3 and deg < 1e-3


# --------------------------------------------------------------------------- the exported tick graph


@pytest.fixture(scope="module")
def reach_model(onnx_model, tmp_path_factory):
    """The shipped checkpoint exported with the reach in its tick graph (the default), to a tmp dir."""
    out = tmp_path_factory.mktemp("reach_model")
    res = export_model(prepare(load_checkpoint(onnx_model["checkpoint"])), out)
    return out, res


def test_the_export_carries_the_reach_with_its_settings_and_checks_it(reach_model):
    out, res = reach_model
    assert res.parity["reach_mm"] < MM and res.parity["reach_deg"] < DEG  # export_model's own check
    eng = OnnxPoseEngine(out)
    assert eng.reach_settings == ReachStep(REFERENCE_OFFSETS).settings() == eng.metadata.reach
    m = onnx.load(str(out / mm.REALTIME_FILE), load_external_data=False)
    assert [i.name for i in m.graph.input][:4] == [mm.IN_WINDOW_POS, mm.IN_WINDOW_ROT, mm.IN_OFFSETS,
                                                   mm.IN_REACH_WEIGHT]
    assert [o.name for o in m.graph.output] == [*mm.REACH_TICK_OUTPUTS, mm.OUT_SIGN_ANCHOR]
    assert "reach" in eng.describe()


def test_the_engine_gives_the_network_pose_and_the_reached_one_in_one_run(reach_model, walk_file):
    out, _ = reach_model
    eng, plain = OnnxPoseEngine(out, smoothing=0.0), OnnxPoseEngine(out, smoothing=0.0)  # (tests/test_smoothing.py)
    m = resample(load_canonical(walk_file), 60.0)
    pos, rot = m.world()
    sp, sr = pos[:, SPARSE_JOINTS], rot[:, SPARSE_JOINTS]
    eng.set_skeleton(m.offsets)
    plain.set_skeleton(m.offsets)
    step = ReachStep(m.offsets)
    rng = np.random.default_rng(0)
    worst_mm = worst_deg = 0.0
    for s in range(0, m.n_frames - 64, 97):
        wp, wq = sp[s : s + 64], sr[s : s + 64]
        w = rng.uniform(0.0, 1.0, 6) if s % 2 else np.ones(6)
        net, reached = eng.infer_reach(wp, wq, w)
        np.testing.assert_array_equal(net, plain.infer(wp, wq))  # the network's pose, as infer gives it
        want = step.solve(quat.normalize(net), wp[-1, 0], wp[-1], wq[-1], w)  # the daemon's targets
        mm_, deg = _error(reached, want, wp[-1, 0], m.offsets)
        worst_mm, worst_deg = max(worst_mm, mm_), max(worst_deg, deg)
        zero_net, zero = eng.infer_reach(wp, wq, np.zeros(6))
        assert np.array_equal(np.abs(zero), np.abs(zero_net))  # weights 0: the network's pose exactly
    print(f"tick graph vs numpy reach on the walk: {worst_mm:.2e} mm, {worst_deg:.2e} deg")
    assert worst_mm < MM and worst_deg < DEG
    assert eng.last_ms > 0
    with pytest.raises(ValueError, match="reach_weight"):
        eng.infer_reach(wp, wq, np.ones(5))


def _replay(engine, log=EXAMPLES_DIR / "varied.jsonl.gz", reach=True, **daemon_options):
    backend = ReplayBackend(log, realtime=False, on_error="skip")
    backend.open()
    calibration, _ = calibrate_from_stream(backend)
    frames = []
    d = Daemon(backend, calibration, engine, [], paced=False, reach=reach, **daemon_options,
               on_tick=lambda r: frames.append(None if r.frame is None else r.frame.world_positions.copy()))
    d.run()
    d.close()
    return d, frames


class _NetworkOnly:
    """The same ONNX engine offering only the PoseEngine protocol (no reach_settings): what the
    daemon sees of an engine without the reach in its graph."""

    def __init__(self, engine: OnnxPoseEngine) -> None:
        self.engine, self.window = engine, engine.window

    def set_skeleton(self, offsets):
        self.engine.set_skeleton(offsets)

    def infer(self, sparse_pos, sparse_rot):
        return self.engine.infer(sparse_pos, sparse_rot)


def test_the_daemon_hands_the_reach_to_the_graph_and_keeps_numpy_where_a_limb_is_steadied(reach_model):
    """The bundled varied log (short tracker losses in it): the daemon's frames with the reach in the
    graph are those with the numpy reach. The graph's serve every tick (it steadies and holds the pose
    itself); one without the pulls (format 5 and older) every tick where all devices track."""
    out, _ = reach_model
    graph, g_frames = _replay(OnnxPoseEngine(out))
    old = OnnxPoseEngine(out)
    old.pulls_in_graph = False  # (the graph without them: with them neutral, that graph bit for bit)
    older, o_frames = _replay(old)
    numpy_, n_frames = _replay(_NetworkOnly(OnnxPoseEngine(out)))
    assert graph.reach_in_graph and not numpy_.reach_in_graph
    assert numpy_.reach_graph_ticks == 0
    n = len(g_frames)
    assert n == len(n_frames) == len(o_frames) and graph.reach_graph_ticks == n > graph.pulled_ticks > 0
    assert 0.8 * n < older.reach_graph_ticks < n and older.pulled_ticks == 0  # the losses: the reach after
    for frames in (g_frames, o_frames):
        err = max(float(np.abs(a - b).max()) for a, b in zip(frames, n_frames) if a is not None)
        assert err < 1e-4  # metres: the same body (float32 rotations on the wire)
    off, _ = _replay(OnnxPoseEngine(out), reach=False)
    assert not off.reach_in_graph and off.reach_graph_ticks == 0 and off.reach is None


def test_engines_without_the_reach_in_their_graph_keep_the_numpy_solve(reach_model, caplog):
    d, frames = _replay(IKPoseEngine(reach_graph=None))  # (with the shipped one: tests/test_reach_session.py)
    assert not d.reach_in_graph and d.reach_graph_ticks == 0 and d.reach is not None
    assert sum(f is not None for f in frames) > 100
    # settings the graph was not exported with: the daemon does not hand the solve over
    out, _ = reach_model
    eng = OnnxPoseEngine(out)
    eng.reach_settings = {**eng.reach_settings, "head_passes": 2}
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.daemon"):
        d, _ = _replay(eng)
    assert not d.reach_in_graph and d.reach_graph_ticks == 0
    said = [r.getMessage() for r in caplog.records if "reach step has" in r.getMessage()]
    assert len(said) == 1 and said[0].startswith(f"{eng.path}: its graph's reach step has head_passes 2, this "
                                                 "version's 3;") and "re-export it" in said[0]
    # a file exported before the head's Jacobi solve or the shoulder turn (its settings without them): read,
    # and solved in numpy
    for old in ("head_solve", "shoulder_turn_deg"):
        eng.reach_settings = {k: v for k, v in ReachStep(REFERENCE_OFFSETS).settings().items() if k != old}
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="tracker_daemon.daemon"):
            d, _ = _replay(eng)
        assert not d.reach_in_graph and d.reach_graph_ticks == 0
        assert any(f"has {old} None" in r.getMessage() for r in caplog.records)


def test_metadata_reach_field(reach_model):
    out, _ = reach_model
    meta = read_metadata(out / mm.REALTIME_FILE)
    assert meta.reach == ReachStep(REFERENCE_OFFSETS).settings()
    assert mm.ModelMetadata.from_props(meta.to_props(), "x") == meta
    props = meta.to_props()
    del props["reach"]  # a file from before issue 15: no reach in its graph
    assert mm.ModelMetadata.from_props(props, "old").reach == {}
    props["reach"] = '{"legs": true}'
    with pytest.raises(mm.MetadataError, match="reach"):
        mm.ModelMetadata.from_props(props, "bad").validate("bad", graph=mm.GRAPH_REALTIME)
    props["reach"] = "[1]"
    with pytest.raises(mm.MetadataError, match="reach"):
        mm.ModelMetadata.from_props(props, "bad")


class _Counting(OnnxPoseEngine):
    """The ONNX engine, counting the calls that ask the graph for the reach."""

    reach_calls = 0

    def infer_reach(self, sparse_pos, sparse_rot, reach_weight):
        self.reach_calls += 1
        return super().infer_reach(sparse_pos, sparse_rot, reach_weight)


def test_the_graph_is_asked_for_the_reach_only_on_ticks_that_use_it(reach_model):
    """Where the tracking state steadies the network's pose (a device not tracking, or let go after it),
    the numpy solve runs after it: the graph must not have solved the reach for nothing on those ticks."""
    out, _ = reach_model
    eng = _Counting(out)
    d, frames = _replay(eng)
    assert 0 < d.reach_graph_ticks < len(frames)  # the log's short losses take the numpy path
    assert eng.reach_calls == d.reach_graph_ticks
