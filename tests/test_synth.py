"""Pose-log synthesis from real mocap: mounts, T-pose prefix, trigger, serials, losses, ground truth."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tracker_daemon.app.cli import main
from tracker_daemon.backends.poselog import make_header, read_header, read_poselog
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, TPOSE_LOCAL
from tracker_daemon.tools import synth as synth_module
from tracker_daemon.tools.ground_truth import (
    SENSOR_JOINTS,
    GroundTruth,
    GroundTruthError,
    ground_truth_path,
    joint_from_device,
    load_ground_truth,
)
from tracker_daemon.tools.synth import HEAD_TOP_M, SynthError, synth

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "fixtures" / "bandai-namco"  # the bundled clips (conftest.py)
WALK = DATA / "dataset-1/dataset-1_walk_normal_001.bvh.gz"
WAVE = DATA / "dataset-2/dataset-2_wave-both-hands_active_001.bvh.gz"
EXAMPLES = ROOT / "examples"


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "walk.jsonl.gz"
    gt = synth([WALK, WAVE], out, seed=7, height=1.80)
    return out, gt, read_poselog(out)


def _device_series(log, index: int) -> tuple[np.ndarray, np.ndarray]:
    mats, valid = [], []
    for f in log.frames:
        d = next(d for d in f.devices if d.index == index)
        mats.append(d.matrix)
        valid.append(d.pose_valid)
    return np.array(mats), np.array(valid)


def test_devices_sit_where_the_mounts_say(made):
    out, gt, log = made
    assert len(log.frames) == gt.n_frames
    for k, role in enumerate(SENSOR_JOINTS):
        mats, valid = _device_series(log, gt.device_indices[k])
        np.testing.assert_array_equal(valid, gt.valid_mask()[:, k])
        p, q = joint_from_device(mats, *gt.mount(role))
        j = gt.mount_joints[k]
        err = np.linalg.norm(p - gt.positions[:, j], axis=-1)[valid]
        ang = np.degrees(quat.angle_between(q, gt.rotations[:, j]))[valid]
        assert err.max() < 0.002, role  # jitter only
        assert 1e-5 < np.median(err) < 0.001, role  # there is jitter, sub-mm
        assert ang.max() < 1.0 and np.median(ang) > 0.01, role


def test_mount_ranges(made):
    _, gt, _ = made
    d = {r: np.linalg.norm(gt.mount_translations[k]) for k, r in enumerate(SENSOR_JOINTS)}
    t = {r: gt.mount_translations[k] for k, r in enumerate(SENSOR_JOINTS)}
    assert 0.08 <= t["Head"][2] <= 0.12 and 0.05 <= t["Head"][1] <= 0.10  # in front of and above the head
    assert 0.05 <= d["LeftHand"] <= 0.12 and 0.05 <= d["RightHand"] <= 0.12
    assert 0.05 <= d["LeftToes"] <= 0.10 and 0.05 <= d["RightToes"] <= 0.10
    assert t["LeftToes"][1] > 0 and t["LeftToes"][2] < 0  # on the instep: above, behind the toe joint
    assert -0.15 <= t["Hips"][2] <= -0.10  # back of the belt
    # The HMD looks along its -Z, which is the head's forward (+Z).
    fwd = quat.rotate(gt.mount_rotations[SENSOR_JOINTS.index("Head")], np.array([0.0, 0, -1]))
    assert fwd[2] > 0.95


def test_tpose_prefix_and_trigger(made):
    out, gt, log = made
    # Still T-pose, the press at 1.5 s, the pivot step from 1.85 s for 3 s, 0.1 s of T-pose, 1 s of blend.
    assert log.header["synth"]["pivot"] == [111, 291]
    assert gt.tpose_end == 297 and gt.motion_start == 357
    still = gt.local_rotations[:111, 1:]
    # the calibration's T-pose: the canonical rest with the feet flat as the mocap stands
    np.testing.assert_allclose(np.abs(np.sum(still * TPOSE_LOCAL[1:], axis=-1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(gt.positions[:111], gt.positions[[0]].repeat(111, 0), atol=1e-6)
    # The pivot step turns the head and the wrists (and sways forearms, neck and chest a little); the hips,
    # legs and feet keep the T-pose.
    turned = np.degrees(quat.angle_between(gt.local_rotations[111:291], TPOSE_LOCAL)).max(axis=0)
    for name in ("Head", "LeftHand", "RightHand"):
        assert turned[JOINT_INDEX[name]] > 20.0, name
    for name in ("LeftLowerArm", "RightLowerArm", "Neck", "Chest"):
        assert 0.5 < turned[JOINT_INDEX[name]] < 5.0, name
    for name in ("Spine", "LeftUpperLeg", "LeftLowerLeg", "RightFoot", "LeftToes"):
        assert turned[JOINT_INDEX[name]] < 1e-6, name
    np.testing.assert_allclose(np.abs(np.sum(gt.local_rotations[291:gt.tpose_end, 1:] * TPOSE_LOCAL[1:], axis=-1)),
                               1.0, atol=1e-6)
    # Arms horizontal, spread; the first motion root position and heading.
    p = gt.positions[0]
    assert abs(p[JOINT_INDEX["LeftHand"], 1] - p[JOINT_INDEX["LeftUpperArm"], 1]) < 1e-6
    np.testing.assert_allclose(gt.root_positions[0, [0, 2]], gt.root_positions[gt.motion_start, [0, 2]], atol=1e-9)
    assert abs(quat.yaw_of(gt.rotations[0, 0]) - quat.yaw_of(gt.rotations[gt.motion_start, 0])) < 1e-6
    # No jump anywhere (blends): joints move less than 12 cm per frame.
    assert np.linalg.norm(np.diff(gt.positions, axis=0), axis=-1).max() < 0.12
    # The trigger: right controller, 1.5 s in, within the still T-pose; then released.
    ev = [(k, e) for k, f in enumerate(log.frames) for e in f.events]
    right = gt.device_indices[SENSOR_JOINTS.index("RightHand")]
    assert [(k, e.device_index, e.button, e.pressed) for k, e in ev] == [
        (90, right, "Trigger", True), (102, right, "Trigger", False)]
    assert gt.trigger_frame == 90 and abs(gt.trigger_time - 1.5) < 0.002
    # No tracking loss during calibration.
    assert np.all(gt.valid_mask()[: gt.motion_start])


def test_roles_classes_timestamps(made):
    _, gt, log = made
    f = log.frames[0]
    by = {d.serial: d for d in f.devices}
    rs = gt.role_serial()
    assert by[rs["Head"]].device_class == "HMD" and by[rs["Head"]].index == 0
    assert by[rs["LeftHand"]].role == "LeftHand" and by[rs["RightHand"]].role == "RightHand"
    for r in ("Hips", "LeftToes", "RightToes"):
        assert by[rs[r]].device_class == "GenericTracker" and by[rs[r]].role is None
    dt = np.diff([fr.t for fr in log.frames])
    assert abs(np.mean(dt) - 1 / 60) < 1e-4 and 1e-5 < np.std(dt) < 1e-3 and dt.min() > 0
    np.testing.assert_allclose([fr.t for fr in log.frames], gt.t, atol=1e-6)


def test_losses_present_and_short(made):
    _, gt, log = made
    assert len(gt.losses) >= 3  # every tracker drops out at least once
    trackers = {SENSOR_JOINTS.index(r) for r in ("Hips", "LeftToes", "RightToes")}
    assert trackers <= set(gt.losses[:, 0].tolist())
    assert np.all((gt.losses[:, 2] - gt.losses[:, 1] >= 3) & (gt.losses[:, 2] - gt.losses[:, 1] <= 12))
    k, a, b = gt.losses[0]
    d = [next(x for x in log.frames[t].devices if x.index == gt.device_indices[k]) for t in range(a, b)]
    assert all(not x.pose_valid and x.tracking_result == "Running_OutOfRange" for x in d)


def test_height_scaling(made):
    _, gt, _ = made
    assert gt.height == pytest.approx(1.80, abs=1e-6)
    head_y = gt.positions[0, JOINT_INDEX["Head"], 1]
    assert head_y + HEAD_TOP_M == pytest.approx(1.80, abs=1e-4)
    assert gt.scale > 1.0


def test_serials_stable_per_seed_and_ground_truth_round_trip(made, tmp_path):
    out, gt, _ = made
    gt2 = synth(WAVE, tmp_path / "a.jsonl", seed=7)
    gt3 = synth(WAVE, tmp_path / "b.jsonl", seed=8)
    assert gt2.serials == gt.serials and gt3.serials != gt.serials
    np.testing.assert_array_equal(gt2.mount_translations, gt.mount_translations)
    assert all(s.startswith("LHR-") and len(s) == 12 for s in gt.serials)
    loaded = load_ground_truth(ground_truth_path(out))
    assert isinstance(loaded, GroundTruth) and loaded.roles == SENSOR_JOINTS and loaded.serials == gt.serials
    np.testing.assert_allclose(loaded.positions, gt.positions, atol=1e-5)
    np.testing.assert_array_equal(loaded.losses, gt.losses)
    assert load_ground_truth(out).motion_start == gt.motion_start  # the log's path works too
    damaged = bytearray(ground_truth_path(out).read_bytes())
    damaged[len(damaged) // 2] ^= 0xFF
    bad = tmp_path / "damaged.gt.npz"
    bad.write_bytes(bytes(damaged))
    with pytest.raises(GroundTruthError, match=r"damaged.gt.npz: (damaged|cannot read) ground truth"):
        load_ground_truth(bad)
    assert loaded.positions.shape == (gt.n_frames, 21, 3) and loaded.rotations.shape == (gt.n_frames, 21, 4)


def test_cli_and_errors(tmp_path, capsys):
    assert main(["synth", "--bvh", str(tmp_path / "missing.bvh"), "--out", str(tmp_path / "x.jsonl.gz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("sparseposer-daemon synth: error: ") and "missing.bvh" in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.jsonl.gz").exists()
    with pytest.raises(SynthError, match="height"):
        synth(WAVE, tmp_path / "y.jsonl", height=5.0)


@pytest.mark.parametrize("name", ["walk", "varied"])
def test_examples_are_shipped(name):
    log_path = EXAMPLES / f"{name}.jsonl.gz"
    assert log_path.stat().st_size < 2_000_000
    gt = load_ground_truth(log_path)
    log = read_poselog(log_path)
    assert len(log.frames) == gt.n_frames and gt.n_frames / 60 > 20
    assert log.header["ground_truth"] == f"{name}.gt.npz"
    assert gt.roles == ("Hips", "LeftToes", "RightToes", "Head", "LeftHand", "RightHand")  # the format's names
    assert gt.device_classes == ("GenericTracker",) * 3 + ("HMD", "Controller", "Controller")


def test_examples_regenerate_byte_for_byte(data_dir, tmp_path, monkeypatch):
    """The command in examples/README.md gives the shipped walk log again, byte for byte (its header's
    `created` time set to the shipped one), and the shipped ground truth."""
    d2 = data_dir / "dataset-2"
    clips = [d2 / f"dataset-2_{take}.bvh.gz" for take in
             ("walk_active_001", "walk-turn-left_active_001", "walk_active_002", "walk-turn-right_active_001")]
    created = read_header(EXAMPLES / "walk.jsonl.gz")["created"]
    monkeypatch.setattr(synth_module, "make_header", lambda **kw: {**make_header(**kw), "created": created})
    out = tmp_path / "walk.jsonl.gz"
    gt = synth(clips, out, seed=1)
    assert out.read_bytes() == (EXAMPLES / "walk.jsonl.gz").read_bytes()
    shipped = load_ground_truth(EXAMPLES / "walk.gt.npz")
    new = load_ground_truth(tmp_path / "walk.gt.npz")
    assert new.n_frames == shipped.n_frames == gt.n_frames
    for name in GroundTruth.__dataclass_fields__:
        if name == "path":
            continue
        a, b = getattr(new, name), getattr(shipped, name)
        if isinstance(a, np.ndarray) and a.dtype.kind == "f":
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-9, err_msg=name)
        else:
            np.testing.assert_array_equal(a, b, err_msg=name)
