"""The reach graph that ships with the runtime (tracker_daemon/assets/reach.onnx, issue 15's cheap IK
engine): it is the numpy step of today's code (re-export it after changing engines/reach.py:
``sparseposer-export --reach-graph``), the IK engine hands the daemon its solve through it, and a
missing or foreign file costs speed, never the body."""
from __future__ import annotations

import json
import logging

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper
from test_reach import _pose
from test_reach_graph import ROOT, _error, _replay, _targets

from tracker_daemon.engines.ik_engine import IKPoseEngine
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine
from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.engines.reach_session import (
    ReachGraphError,
    ReachSession,
    open_reach_session,
)
from tracker_daemon.kinematics.skeleton import N_JOINTS, REFERENCE_OFFSETS
from tracker_daemon.paths import DEFAULT_MODEL_DIR, REACH_GRAPH


def test_the_shipped_reach_graph_solves_with_the_numpy_steps_settings():
    assert REACH_GRAPH.is_file(), f"{REACH_GRAPH} missing: sparseposer-export --reach-graph"
    s = ReachSession()
    assert s.settings == ReachStep(REFERENCE_OFFSETS).settings(), \
        "engines/reach.py changed: re-export the reach graph (sparseposer-export --reach-graph)"


def test_the_shipped_reach_graph_is_the_numpy_step():
    """Not only the settings: the arithmetic of today's engines/reach.py, on random poses, weights and
    skeletons (a change to the solve that keeps its settings must re-export the file too)."""
    s = ReachSession()
    rng = np.random.default_rng(3)
    worst_mm = worst_deg = 0.0
    for seed in range(8):
        offsets = REFERENCE_OFFSETS * rng.uniform(0.85, 1.15)
        s.set_offsets(offsets)
        net = _pose(seed)
        tp, tq = _targets(net, 0.1, seed + 50, offsets)
        for w in (np.ones(6), rng.uniform(0.0, 1.0, 6)):
            want = ReachStep(offsets).solve(net, ROOT, tp, tq, w)
            mm_, deg = _error(s.solve(net, tp, tq, w), want, ROOT, offsets)
            worst_mm, worst_deg = max(worst_mm, mm_), max(worst_deg, deg)
    assert worst_mm < 1e-3 and worst_deg < 1e-3, (worst_mm, worst_deg)


def test_the_ik_engine_hands_the_daemon_its_reach_through_the_graph():
    """The bundled varied log: the IK engine's frames with the graph's reach are those of the numpy
    reach, and the graph serves every tick where all devices track."""
    eng = IKPoseEngine()
    assert eng.reach_settings == ReachStep(REFERENCE_OFFSETS).settings() and "reach graph" in eng.describe()
    graph, g_frames = _replay(eng)
    numpy_, n_frames = _replay(IKPoseEngine(reach_graph=None))
    assert graph.reach_in_graph and not numpy_.reach_in_graph and numpy_.reach_graph_ticks == 0
    n = len(g_frames)
    assert n == len(n_frames) and 0.8 * n < graph.reach_graph_ticks < n  # the log's losses: numpy's
    err = max(float(np.abs(a - b).max()) for a, b in zip(g_frames, n_frames) if a is not None)
    assert err < 1e-4  # metres (float32 rotations on the wire)
    assert eng.last_ms > 0


def test_a_missing_or_foreign_reach_graph_falls_back_to_numpy_with_a_warning(tmp_path, caplog):
    missing = tmp_path / "none.onnx"
    with caplog.at_level(logging.WARNING):
        eng = IKPoseEngine(reach_graph=missing)
    assert eng.reach_settings is None and "numpy reach" in eng.describe()
    assert "none.onnx: no reach graph there" in caplog.text
    with pytest.raises(RuntimeError, match="no reach graph"):
        eng.infer_reach(np.zeros((64, 6, 3)), np.zeros((64, 6, 4)), np.ones(6))
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"not onnx at all")
    with pytest.raises(ReachGraphError, match="garbage.onnx: not a readable ONNX file"):
        ReachSession(garbage)
    model = DEFAULT_MODEL_DIR / "sparseposer_static.onnx"  # a real ONNX file, of the model's format
    with pytest.raises(ReachGraphError, match="metadata field 'format' expected 'sparseposer-reach'"):
        ReachSession(model)
    assert open_reach_session(model) is None and open_reach_session(None) is None


def _reach_graph_with(path, **settings):
    """A copy of the shipped reach graph whose metadata says it solves with ``settings`` changed."""
    m = onnx.load(str(REACH_GRAPH))
    for prop in m.metadata_props:
        if prop.key == "reach":
            prop.value = json.dumps({**json.loads(prop.value), **settings}, sort_keys=True)
    onnx.save(m, str(path))
    return path


def _failing_reach_graph(path):
    """A reach graph file onnxruntime loads (the inputs, the output, the metadata of the shipped one) but that
    fails on every run: it gathers a row past the end of the pose, at an index only known at run time."""
    T = TensorProto.DOUBLE
    inputs = [helper.make_tensor_value_info(n, T, shape) for n, shape in
              (("local", [N_JOINTS, 4]), ("target_pos", [6, 3]), ("target_rot", [6, 4]), ("offsets", [N_JOINTS, 3]),
               ("weight", [6]))]
    nodes = [helper.make_node("ReduceSum", ["weight"], ["total"], keepdims=0),
             helper.make_node("Cast", ["total"], ["whole"], to=TensorProto.INT64),
             helper.make_node("Add", ["whole", "past_the_end"], ["row"]),
             helper.make_node("Gather", ["local", "row"], ["picked"], axis=0),
             helper.make_node("Expand", ["picked", "pose_shape"], ["local_rotations"])]
    graph = helper.make_graph(nodes, "failing_reach", inputs,
                              [helper.make_tensor_value_info("local_rotations", T, [N_JOINTS, 4])],
                              initializer=[numpy_helper.from_array(np.array(1000, dtype=np.int64), "past_the_end"),
                                           numpy_helper.from_array(np.array([N_JOINTS, 4], dtype=np.int64),
                                                                   "pose_shape")])
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    m.ir_version = 9
    for prop in onnx.load(str(REACH_GRAPH)).metadata_props:
        m.metadata_props.add(key=prop.key, value=prop.value)
    onnx.save(m, str(path))
    return path


def _without_pulls(engine: OnnxPoseEngine) -> OnnxPoseEngine:
    """The bundled model as the daemon sees a tick graph of format 5 and older: no steadying or hold in it
    (with their inputs neutral, the graph is that one bit for bit: export/parity.py)."""
    engine.pulls_in_graph = False
    return engine


def test_the_daemon_reaches_from_a_steadied_pose_through_the_reach_graph(tmp_path, caplog):
    """Where the tracking state or the calibration hold changed the engine's pose (the varied log's short
    losses and its T-pose), the reach of an engine graph without the pulls (format 5 and older: from its own
    pose) does not serve: the daemon reaches from the changed pose through the shipped reach graph, one
    session.run, not numpy's step. The same frames as numpy's; a graph with other settings, or none, leaves
    numpy's step."""
    graph, g_frames = _replay(_without_pulls(OnnxPoseEngine()))
    numpy_, n_frames = _replay(_without_pulls(OnnxPoseEngine()), reach_graph=None)
    n = len(g_frames)
    assert graph.reach_after is not None and numpy_.reach_after is None and numpy_.reach_after_ticks == 0
    assert graph.reach_graph_ticks == numpy_.reach_graph_ticks < n
    assert graph.reach_after_ticks == n - graph.reach_graph_ticks > 50  # every other tick: the reach graph
    err = max(float(np.abs(a - b).max()) for a, b in zip(g_frames, n_frames) if a is not None)
    assert err < 1e-6  # metres

    # a reach graph that solves with other settings (exported before the reach step changed): numpy's step
    d, _ = _replay(_without_pulls(OnnxPoseEngine()), reach_graph=_reach_graph_with(tmp_path / "other.onnx",
                                                                                    head_passes=2))
    assert d.reach_after is None and d.reach_after_ticks == 0 and d.reach_graph_ticks == graph.reach_graph_ticks

    # a graph that loads, has the settings, and fails in onnxruntime on every run: numpy's step, the same
    # frames, said once
    with caplog.at_level(logging.WARNING):
        d, f_frames = _replay(_without_pulls(OnnxPoseEngine()),
                              reach_graph=_failing_reach_graph(tmp_path / "failing.onnx"))
    assert d.reach_after is not None and d.reach_after_ticks == 0
    assert max(float(np.abs(a - b).max()) for a, b in zip(f_frames, n_frames) if a is not None) < 1e-9
    said = [r.getMessage() for r in caplog.records if "the reach graph failed" in r.getMessage()]
    assert len(said) == 1 and "failing.onnx: the reach graph failed (" in said[0]
    assert said[0].endswith("); numpy's reach step instead (reported once)") and "\n" not in said[0]
    caplog.clear()
    with caplog.at_level(logging.WARNING):
        d, frames = _replay(_without_pulls(OnnxPoseEngine()), reach_graph=REACH_GRAPH.with_name("none.onnx"))
    assert d.reach_after is None and d.reach_after_ticks == 0 and "none.onnx: no reach graph there" in caplog.text
    assert len(frames) == n
    off, _ = _replay(OnnxPoseEngine(), reach=False)
    assert off.reach is None and off.reach_after is None and off._reach_graph is None  # reach off: nothing opened


def test_the_reach_session_answers_a_new_array_each_solve_and_names_a_wrong_shape(tmp_path):
    s = ReachSession()
    s.set_offsets(REFERENCE_OFFSETS)
    first_net, second_net = _pose(1), _pose(2)
    tp, tq = _targets(first_net, 0.1, 51, REFERENCE_OFFSETS)
    first = s.solve(first_net, tp, tq, np.ones(6))
    kept = first.copy()
    second = s.solve(second_net, tp, tq, np.ones(6))  # (the bound output buffer is written again)
    np.testing.assert_array_equal(first, kept)
    assert not np.array_equal(first, second)
    np.testing.assert_array_equal(s.solve(first_net, tp, tq, np.ones(6)), kept)  # the same inputs, the same pose
    with pytest.raises(ValueError, match=r"reach graph: weight expected shape \(6,\), found \(5,\)"):
        s.solve(first_net, tp, tq, np.ones(5))
    with pytest.raises(ValueError, match=r"reach graph: offsets expected shape \(21, 3\)"):
        s.set_offsets(np.zeros((20, 3)))
    # a graph whose output is not the reached pose is refused at load, by name
    m = onnx.load(str(REACH_GRAPH))
    m.graph.output[0].name = "something_else"
    for node in m.graph.node:
        node.output[:] = ["something_else" if o == "local_rotations" else o for o in node.output]
    bad = tmp_path / "renamed.onnx"
    onnx.save(m, str(bad))
    with pytest.raises(ReachGraphError, match="renamed.onnx: outputs something_else, expected local_rotations"):
        ReachSession(bad)


def test_the_bundled_model_steadies_and_holds_in_its_own_graph_every_tick_one_call():
    """The bundled model's tick graph (format 6) also does the tracking state's steadying and the calibration
    hold before its reach: on the varied log (its T-pose, its short losses) every tick is one call, and the
    frames are those of the daemon's own steps then the reach graph (to well under a micrometre)."""
    eng = OnnxPoseEngine()
    assert eng.pulls_in_graph and eng.metadata.format_version == 6
    one, o_frames = _replay(eng)
    two, t_frames = _replay(_without_pulls(OnnxPoseEngine()))
    n = len(o_frames)
    assert one.pulls_in_graph and not two.pulls_in_graph
    assert one.reach_after_ticks == 0 and one.reach_graph_ticks == n  # every tick: the engine's one call
    assert one.pulled_ticks == two.reach_after_ticks > 50  # the ticks the daemon had steadied or held
    err = max(float(np.abs(a - b).max()) for a, b in zip(o_frames, t_frames) if a is not None)
    assert err < 1e-6, err  # metres


class _NaNRowOnPulls(OnnxPoseEngine):
    """The bundled model answering one NaN row in the network's pose on every other tick it is asked to
    steady or hold: what the daemon must then do itself (the pulls and the reach graph, from the pose
    cleaned with the last good rows; every other one, so that there is a last good pose from the start)."""

    spoiled = pulled = 0

    def infer_reach(self, sparse_pos, sparse_rot, reach_weight, steady=None, hold=None):
        net, reached = super().infer_reach(sparse_pos, sparse_rot, reach_weight, steady, hold)
        if steady is not None or hold is not None:
            self.pulled += 1
            if self.pulled % 2 == 0:
                net = net.copy()
                net[7] = np.nan
                self.spoiled += 1
        return net, reached


def test_a_pulled_tick_whose_network_pose_had_rows_replaced_is_reached_by_the_daemon():
    eng = _NaNRowOnPulls()
    d, frames = _replay(eng)
    assert eng.spoiled > 50  # the graph's answer from a pose with a NaN row is not sent:
    assert d.reach_after_ticks == eng.spoiled  # the daemon's own steps, then the reach graph, instead
    assert d.pulled_ticks == eng.pulled - eng.spoiled
    assert all(f is not None and np.isfinite(f).all() for f in frames)
