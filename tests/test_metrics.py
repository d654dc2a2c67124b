"""The paper's metrics on known inputs (real mocap from dataset-2)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from model import metrics
from model.evaluate import main as eval_main
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, N_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import load_canonical


@pytest.fixture(scope="module")
def walk(walk_file):
    m = resample(load_canonical(walk_file), 60)
    m.rotations = m.rotations[:150]
    m.root_positions = m.root_positions[:150]
    return m


def _eval(m, rot, root):
    return metrics.evaluate_motion(rot, root, m.rotations, m.root_positions, m.offsets, m.fps)


def test_identical_motions_have_zero_error(walk):
    mm = _eval(walk, walk.rotations.copy(), walk.root_positions.copy())
    s = mm.summary()
    for k in ("pos_cm", "rot_deg", "ee_cm", "root_cm", "vel_cm_s"):
        assert s[k]["mean"] == pytest.approx(0.0, abs=1e-6), k
        assert s[k]["std"] == pytest.approx(0.0, abs=1e-6), k
    # Jitter is the prediction's own: identical motions share the ground truth's jitter.
    gw = walk.world()[0]
    assert s["jitter"]["mean"] == pytest.approx(metrics.jerk(gw, walk.fps).mean(), rel=1e-12)
    np.testing.assert_allclose(mm.frames["jitter"], mm.gt_jitter)
    assert s["jitter"]["mean"] > 0.5  # a walk is not still


def test_constant_jerk_gives_known_jitter(walk):
    # Every joint moves with the root on x(t) = c t^3: jerk = 6c m/s^3 exactly.
    T, c = 120, 25.0
    t = np.arange(T) / 60.0
    rot = np.repeat(walk.rotations[:1], T, axis=0)
    root = np.repeat(walk.root_positions[:1], T, axis=0)
    root[:, 0] += c * t**3
    mm = metrics.evaluate_motion(rot, root, rot, root, walk.offsets, 60.0)
    np.testing.assert_allclose(mm.frames["jitter"], 6 * c / 100.0, rtol=1e-6)  # 10^2 m/s^3
    assert len(mm.frames["jitter"]) == T - 3
    # A still body has no jitter.
    still = metrics.evaluate_motion(rot, np.repeat(root[:1], T, axis=0), rot, root, walk.offsets, 60.0)
    assert np.abs(still.frames["jitter"]).max() < 1e-9


def test_known_rotation_offset_on_a_leaf_joint(walk):
    off = quat.from_axis_angle(np.array([0.3, -1.0, 0.5]), np.radians(30.0))
    rot = walk.rotations.copy()
    j = JOINT_INDEX["LeftHand"]  # a leaf: only its own global rotation changes
    rot[:, j] = quat.mul(rot[:, j], off)
    mm = _eval(walk, rot, walk.root_positions)
    np.testing.assert_allclose(mm.frames["rot_deg"], 30.0 / N_JOINTS, rtol=1e-6)
    assert mm.per_joint["rot_deg"][j] == pytest.approx(30.0, rel=1e-6)
    assert np.delete(mm.per_joint["rot_deg"], j).max() < 1e-4
    assert mm.summary()["pos_cm"]["mean"] < 1e-9  # a leaf's rotation moves no joint


def test_rotation_offset_propagates_to_children_and_moves_the_hand(walk):
    theta = 40.0
    j = JOINT_INDEX["LeftLowerArm"]
    hand = JOINT_INDEX["LeftHand"]
    o = walk.offsets[hand]
    axis = np.cross(o, [0.0, 1.0, 0.0])  # perpendicular to the forearm
    off = quat.from_axis_angle(axis, np.radians(theta))
    rot = walk.rotations.copy()
    rot[:, j] = quat.mul(rot[:, j], off)
    mm = _eval(walk, rot, walk.root_positions)
    # Forearm and hand globals both turn by theta.
    np.testing.assert_allclose(mm.frames["rot_deg"], 2 * theta / N_JOINTS, rtol=1e-6)
    # The hand moves by the chord 2 |o| sin(theta / 2); nothing else moves.
    chord_cm = 100 * 2 * np.linalg.norm(o) * np.sin(np.radians(theta) / 2)
    np.testing.assert_allclose(mm.frames["pos_cm"], chord_cm / N_JOINTS, rtol=1e-6)
    np.testing.assert_allclose(mm.frames["ee_cm"], chord_cm / 5, rtol=1e-6)  # toes, head, hands
    assert mm.per_joint["pos_cm"][hand] == pytest.approx(chord_cm, rel=1e-6)


def test_known_position_offset(walk):
    root = walk.root_positions + np.array([0.03, 0.0, -0.04])  # 5 cm
    mm = _eval(walk, walk.rotations, root)
    np.testing.assert_allclose(mm.frames["root_cm"], 5.0, rtol=1e-9)
    s = mm.summary()
    assert s["pos_cm"]["mean"] < 1e-9 and s["ee_cm"]["mean"] < 1e-9  # root aligned
    assert s["vel_cm_s"]["mean"] < 1e-6  # a constant offset has no velocity


def test_known_velocity_offset(walk):
    T = walk.n_frames
    v = np.array([0.0, 0.3, 0.4])  # 0.5 m/s drift
    root = walk.root_positions + v * (np.arange(T) / walk.fps)[:, None]
    mm = _eval(walk, walk.rotations, root)
    np.testing.assert_allclose(mm.frames["vel_cm_s"], 50.0, rtol=1e-6)
    np.testing.assert_allclose(mm.frames["root_cm"], 50.0 * np.arange(T) / walk.fps, rtol=1e-6, atol=1e-9)


def test_aggregate_pools_frames_over_motions(walk):
    a = _eval(walk, walk.rotations, walk.root_positions + [0.01, 0, 0])
    short = walk.rotations[:50], walk.root_positions[:50]
    b = metrics.evaluate_motion(short[0], short[1] + [0.04, 0, 0], short[0], short[1], walk.offsets, walk.fps)
    agg = metrics.aggregate([a, b])["root_cm"]
    vals = np.r_[np.full(walk.n_frames, 1.0), np.full(50, 4.0)]
    assert agg["mean"] == pytest.approx(vals.mean())
    assert agg["std"] == pytest.approx(vals.std())


def test_shape_mismatch_is_an_error(walk):
    with pytest.raises(ValueError, match="shape"):
        _eval(walk, walk.rotations[:-1], walk.root_positions[:-1])


def test_cli_ik_json_has_the_exact_schema(walk_file, wave_left_file, tmp_path, capsys):
    out = tmp_path / "m.json"
    rc = eval_main(["--method", "ik", "--data", str(walk_file), str(wave_left_file), "--json", str(out),
                    "--scale", "1.1", "--report", str(tmp_path / "rep")])
    assert rc == 0
    doc = json.loads(out.read_text())
    assert set(doc) == {"ik"}
    assert set(doc["ik"]) == {"pos_cm", "rot_deg", "ee_cm", "root_cm", "jitter", "vel_cm_s"}
    for v in doc["ik"].values():
        assert set(v) == {"mean", "std"} and np.isfinite(v["mean"]) and np.isfinite(v["std"])
    assert "Positional Error" in capsys.readouterr().out
    for f in ("report.md", "per_joint.png", "frames.png"):
        assert (tmp_path / "rep" / f).stat().st_size > 0
    assert eval_main(["--method", "nope", "--data", str(walk_file)]) == 2


def test_cli_evaluates_a_splits_validation_by_style(bundled_data_dir, tmp_path, capsys):
    rep = tmp_path / "rep"
    rc = eval_main(["--method", "ik", "--data", str(bundled_data_dir), "--split", "style", "--val-styles",
                    "dataset-2_active", "--report", str(rep), "--report-suffix", "held", "--json", str(tmp_path / "m.json")])
    assert rc == 0
    groups = json.loads((rep / "metrics_held_by_style.json").read_text())
    assert set(groups) == {"dataset-2_active"} and groups["dataset-2_active"]["n_files"] == 6
    whole = json.loads((tmp_path / "m.json").read_text())
    assert groups["dataset-2_active"]["summary"]["ik"]["pos_cm"]["mean"] == pytest.approx(whole["ik"]["pos_cm"]["mean"])
    md = (rep / "report_held.md").read_text()
    assert "## By style" in md and "styles held out: dataset-2_active" in md
    for f in ("per_joint_held.png", "frames_held.png", "metrics_held.json"):
        assert (rep / f).stat().st_size > 0
    assert not (rep / "report.md").exists()  # a suffixed report leaves the plain one alone
    assert "dataset-2_active (6 files" in capsys.readouterr().out
    # the random split's validation part of the same files: one file here
    assert eval_main(["--method", "ik", "--data", str(bundled_data_dir), "--split", "random",
                      "--json", str(tmp_path / "r.json")]) == 0
    assert "on 1 files" in capsys.readouterr().err
    assert eval_main(["--method", "ik", "--data", str(bundled_data_dir), "--val-styles", "dataset-2_active"]) == 2
    assert eval_main(["--method", "ik", "--data", str(bundled_data_dir), "--split", "style", "--val-styles", "old"]) == 2


def test_an_export_knows_its_split_and_another_split_is_said_to_overlap_its_training(bundled_data_dir, caplog):
    """An ONNX-only model once got today's default split, and any model's training files were never compared with
    the split evaluated: a model could be scored on its own training files without a word."""
    from model.evaluate import model_training
    from tracker_daemon.paths import DEFAULT_MODEL_DIR

    kind, styles, shash = model_training(DEFAULT_MODEL_DIR)  # the checkpoint
    assert kind == "style" and len(shash) == 16
    assert model_training(DEFAULT_MODEL_DIR / "sparseposer.onnx") == (kind, styles, shash)  # its export alone
    caplog.set_level("WARNING", logger="model.evaluate")
    args = ["--data", str(bundled_data_dir), "--split", "style", "--val-styles", "dataset-2_active", "--max-files", "1"]
    assert eval_main(["--method", "ik", *args]) == 0
    assert "was trained on other files" not in caplog.text  # (the IK baseline was trained on nothing)
    assert eval_main(["--method", "learned", *args]) == 0
    assert f"was trained on other files than this split's training part (split {shash}" in caplog.text


def test_the_ik_baseline_on_a_given_split_does_not_read_the_model(bundled_data_dir, tmp_path):
    """Reading the model for its training files, eval once failed an IK-only run on an unreadable (or old, or
    torch-less) model it never needed."""
    bad = tmp_path / "not_a_model.onnx"
    bad.write_bytes(b"not an onnx file")
    assert eval_main(["--method", "ik", "--data", str(bundled_data_dir), "--split", "random", "--model", str(bad),
                      "--max-files", "1"]) == 0


def test_the_reach_method_is_the_learned_one_with_its_end_effectors_on_the_input(walk_file, tmp_path):
    """``--method reach``: what the daemon streams on mocap input (the shipped model, then the reach step):
    the end effectors land on the sparse input's joints; the paper's ``learned`` leaves them near."""
    out = tmp_path / "m.json"
    assert eval_main(["--method", "learned,reach", "--data", str(walk_file), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["reach"]["ee_cm"]["mean"] < 0.3 < doc["learned"]["ee_cm"]["mean"]  # the head: a damped spine solve
    assert doc["reach"]["pos_cm"]["mean"] < doc["learned"]["pos_cm"]["mean"]
