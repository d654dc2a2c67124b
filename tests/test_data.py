"""Augmentations, windows, split, normalisation and cache of the training data."""
from __future__ import annotations

import numpy as np
import pytest

from model.data import (
    Augment,
    NormStats,
    WindowSampler,
    list_bvh_files,
    load_motions,
    mirror_motion,
    scale_body,
    split_files,
    split_hash,
    window_starts,
)
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, N_JOINTS
from tracker_daemon.motion.retarget import load_canonical


def test_mirror_twice_is_identity(walk_file):
    m = load_canonical(walk_file)
    mm = mirror_motion(mirror_motion(m))
    assert np.allclose(mm.rotations, m.rotations)
    assert np.allclose(mm.root_positions, m.root_positions)
    assert np.allclose(mm.offsets, m.offsets)


def test_mirror_moves_left_hand_motion_to_right(wave_left_file):
    m = load_canonical(wave_left_file)
    pos, _ = m.world()
    mpos, _ = mirror_motion(m).world()
    L, R = JOINT_INDEX["LeftHand"], JOINT_INDEX["RightHand"]
    # A left-hand wave: the left hand rises well above the right one ...
    assert pos[:, L, 1].max() - pos[:, R, 1].max() > 0.3
    # ... and in the mirror the right hand does exactly what the left one did, at -x.
    assert np.allclose(mpos[:, R], pos[:, L] * [-1, 1, 1], atol=1e-6)
    assert mpos[:, R, 1].max() - mpos[:, L, 1].max() > 0.3


def test_scale_changes_bones_not_rotations(walk_file):
    m = load_canonical(walk_file)
    rng = np.random.default_rng(3)
    offs, root_scale = scale_body(m.offsets, rng)
    ratio = np.linalg.norm(offs[1:], axis=-1) / np.linalg.norm(m.offsets[1:], axis=-1)
    assert ratio.min() >= 0.8 * 0.9 - 1e-9 and ratio.max() <= 1.2 * 1.1 + 1e-9
    assert np.ptp(ratio) > 0.01  # segments change by different amounts
    from tracker_daemon.kinematics import fk
    from tracker_daemon.kinematics.skeleton import PARENTS
    pos, rot = fk.forward_kinematics(m.rotations, m.root_positions * root_scale, offs, PARENTS)
    _, rot0 = m.world()
    assert np.allclose(rot, rot0)  # same local (and world) rotations
    bone = np.linalg.norm(pos[:, 14] - pos[:, 13], axis=-1)
    assert np.allclose(bone, np.linalg.norm(offs[14]))  # positions recomputed with the new bones


def test_split_and_windows_are_deterministic(data_dir):
    files = list_bvh_files(data_dir)
    assert len(files) > 2000
    tr, va = split_files(files)
    tr2, va2 = split_files(list(reversed(files)))
    assert sorted(tr) == sorted(tr2) and sorted(va) == sorted(va2)
    assert not set(tr) & set(va) and 0.05 < len(va) / len(files) < 0.15
    assert split_hash(tr) == split_hash(list(reversed(tr)))
    assert list(window_starts(100, 64, 8)) == [0, 8, 16, 24, 32]
    assert len(window_starts(63, 64, 8)) == 0


def test_sampler_batches_and_norm_stats(bundled_data_dir, tmp_path):
    files = sorted((bundled_data_dir / "dataset-2").glob("dataset-2_walk_normal_00*.bvh.gz"))[:3]
    motions = load_motions(files, cache_dir=tmp_path)
    assert all(m.fps == 60.0 for m in motions)
    again = load_motions(files, cache_dir=tmp_path)  # from the cache
    assert all(np.allclose(a.rotations, b.rotations, atol=1e-6) for a, b in zip(motions, again))
    s1, s2 = WindowSampler(motions, seed=1), WindowSampler(motions, seed=1)
    b1, b2 = s1.batch(8), s2.batch(8)
    for k in b1:
        assert np.array_equal(b1[k], b2[k]), k
    assert b1["q"].shape == (8, 64, N_JOINTS, 8) and b1["q_sparse"].shape == (8, 64, 6, 8)
    fixed = s1.fixed_batches(4, max_windows=8)
    assert np.array_equal(fixed[0]["q"], s2.fixed_batches(4, max_windows=8)[0]["q"])
    stats = NormStats.compute(s1, n_batches=2, batch_size=16)
    stats.save(tmp_path / "norm.npz")
    back = NormStats.load(tmp_path / "norm.npz")
    assert np.allclose(back.q_std, stats.q_std) and (back.q_std > 0).all()


def test_cache_is_read_back_and_invalidated(bundled_data_dir, tmp_path, caplog):
    """The second load comes from the cache (same motions), and a changed file list misses it.
    How much faster that is is a benchmark's business (benchmarks/data_cache.py), not a test's."""
    import logging

    files = sorted((bundled_data_dir / "dataset-2").glob("dataset-2_run_normal_*.bvh.gz"))[:6]
    with caplog.at_level(logging.INFO, logger="model.data"):
        first = load_motions(files, cache_dir=tmp_path)
        caches = list(tmp_path.glob("motions-*.npz"))
        assert len(caches) == 1 and "from cache" not in caplog.text
        mtime = caches[0].stat().st_mtime_ns
        caplog.clear()
        again = load_motions(files, cache_dir=tmp_path)
        assert "from cache" in caplog.text and caches[0].stat().st_mtime_ns == mtime
    assert [m.source for m in again] == [m.source for m in first]
    for a, b in zip(first, again):
        np.testing.assert_allclose(b.rotations, a.rotations, atol=1e-6)  # stored as float32
        np.testing.assert_allclose(b.root_positions, a.root_positions, atol=1e-5)
        np.testing.assert_allclose(b.offsets, a.offsets, atol=1e-6)
    load_motions(files[:5], cache_dir=tmp_path)  # another file list: its own cache entry
    assert len(list(tmp_path.glob("motions-*.npz"))) == 2


# --------------------------------------------------------------------------- the levers (issue 12)


def test_balanced_sampling_weighs_every_cell_alike(bundled_data_dir, tmp_path):
    from model.data import window_probabilities
    from model.split import parse_label

    files = list_bvh_files(bundled_data_dir / "dataset-2")
    motions = load_motions(files, cache_dir=tmp_path)
    uniform = WindowSampler(motions, balance=0.0)
    balanced = WindowSampler(motions, balance=1.0, seed=3)
    cells = [parse_label(motions[i].source) for i in balanced.index[:, 0]]
    assert len(set(cells)) >= 5
    np.testing.assert_allclose(uniform.probabilities, 1.0 / len(uniform))
    per_cell = {c: balanced.probabilities[[k for k, x in enumerate(cells) if x == c]].sum() for c in set(cells)}
    np.testing.assert_allclose(list(per_cell.values()), 1.0 / len(per_cell))
    # the draws follow the probabilities: the rarest cell is drawn about as often as the largest
    draws = [cells[k] for k in balanced.draw(20_000)]
    freq = {c: draws.count(c) / len(draws) for c in per_cell}
    assert max(abs(f - 1.0 / len(per_cell)) for f in freq.values()) < 0.02
    half = window_probabilities(["a", "a", "a", "a", "b"], np.arange(5), 0.5)
    assert half[4] / half[0] == pytest.approx(2.0)  # n^-0.5: 4 windows against 1
    with pytest.raises(ValueError, match="balance"):
        WindowSampler(motions, balance=1.5)


def test_time_warp_plays_the_motion_faster_or_slower(walk_file):
    from model.augment import resample_window, warp_times

    m = load_motions([walk_file], cache_dir=None)[0]
    rot, root = m.rotations.astype(np.float32), m.root_positions.astype(np.float32)
    q, p = resample_window(rot, root, warp_times(m.n_frames, 10, 64, 1.0))
    np.testing.assert_allclose(q, rot[10:74], atol=1e-6)
    np.testing.assert_allclose(p, root[10:74], atol=1e-6)
    q2, p2 = resample_window(rot, root, warp_times(m.n_frames, 10, 64, 2.0))  # every other frame
    np.testing.assert_allclose(p2, root[10:137:2], atol=1e-6)
    t = warp_times(m.n_frames, 10, 64, 1.25)
    assert t[0] == 10 and t[-1] == pytest.approx(10 + 63 * 1.25)
    q3, p3 = resample_window(rot, root, t)
    np.testing.assert_allclose(np.linalg.norm(q3, axis=-1), 1.0, atol=1e-5)
    # the same path in 64 frames instead of 80: 1.25x the speed
    path = lambda pp: np.linalg.norm(np.diff(pp[:, [0, 2]], axis=0), axis=-1).sum()  # noqa: E731
    assert path(p3) == pytest.approx(path(root[10:89]), rel=0.02)  # source frames 10 .. 88.75
    assert path(p3) / 63 > 1.1 * path(root[10:74]) / 63
    end = warp_times(m.n_frames, m.n_frames - 64, 64, 1.25)  # near the end: moved back, still in the motion
    assert end[-1] == pytest.approx(m.n_frames - 1) and end[0] < m.n_frames - 64
    short = warp_times(70, 0, 64, 1.25)  # too short for the speed: slowed to fit
    assert short[-1] == pytest.approx(69) and short[0] == 0
    aug = Augment(False, False, False, 0.0, time_warp=1.25)
    s = WindowSampler([m], augment=aug, seed=0)
    d = [np.linalg.norm(s.batch(0, np.array([20]))["d"][0, 1:], axis=-1).mean() for _ in range(30)]
    d0 = np.linalg.norm(s.batch(0, np.array([20]), augment=False)["d"][0, 1:], axis=-1).mean()
    ratio = np.array(d) / d0
    assert 0.75 < ratio.min() < 0.95 and 1.05 < ratio.max() < 1.3


def test_sensor_noise_perturbs_the_input_not_the_target(walk_file):
    from tracker_daemon.kinematics import quat

    m = load_motions([walk_file], cache_dir=None)
    clean = WindowSampler(m, augment=Augment(False, False, False, 0.0), seed=0)
    noisy = WindowSampler(m, augment=Augment(False, False, False, 0.0, noise_pos_cm=0.5, noise_rot_deg=2.0), seed=0)
    idx = np.arange(0, len(clean), 2)
    a, b = clean.batch(0, idx), noisy.batch(0, idx)
    np.testing.assert_array_equal(a["q"], b["q"])  # the ground truth is untouched
    assert not np.allclose(a["q_sparse"], b["q_sparse"])
    # the sensors' world positions moved by about sd * sqrt(3) (the root's by that too, in D)
    from model.augment import add_sensor_noise

    rng = np.random.default_rng(0)
    pos = np.zeros((64, 64, 6, 3), np.float32)
    rot = np.tile(np.array([1.0, 0, 0, 0], np.float32), (64, 64, 6, 1))
    add_sensor_noise(pos, rot, Augment(noise_pos_cm=0.5, noise_rot_deg=2.0, noise_bias_cm=1.0), rng)
    assert 100 * pos.std() == pytest.approx(np.hypot(0.5, 1.0), rel=0.05)
    per_window = 100 * pos.mean(axis=1).std()  # the bias is constant over a window
    assert per_window == pytest.approx(1.0, rel=0.1)
    ang = np.degrees(quat.angle(rot.astype(float)))
    assert np.sqrt((ang**2).mean() / 3) == pytest.approx(2.0, rel=0.05)


def _clean_and_bent(path, **posture):
    """The same windows of one clip, without and with a posture augmentation (nothing else on)."""
    m = load_motions([path], cache_dir=None)
    clean = WindowSampler(m, augment=Augment(False, False, False, 0.0), seed=0)
    bent = WindowSampler(m, augment=Augment(False, False, False, 0.0, **posture), seed=0)
    idx = np.arange(0, len(clean), 3)
    return clean.batch(0, idx), bent.batch(0, idx)


def test_posture_bends_the_spine_the_same_over_the_window(walk_file):
    from tracker_daemon.kinematics import quat

    a, b = _clean_and_bent(walk_file, posture_deg=10.0)
    la, lb = a["local_rot"].astype(float), b["local_rot"].astype(float)
    spine, chest = JOINT_INDEX["Spine"], JOINT_INDEX["Chest"]
    others = [j for j in range(N_JOINTS) if j not in (spine, chest)]
    np.testing.assert_allclose(la[:, :, others], lb[:, :, others], atol=1e-6)  # limbs, neck, head as they were
    for j in (spine, chest):
        turn = quat.mul(lb[:, :, j], quat.conj(la[:, :, j]))  # the pre-multiplied bend, per frame
        turn *= np.sign(turn[..., :1])
        np.testing.assert_allclose(turn, np.broadcast_to(turn[:, :1], turn.shape), atol=1e-5)  # held over the window
        deg = np.degrees(quat.angle(turn[:, 0]))
        assert 3.0 < np.median(deg) < 20.0  # about sd * sqrt(sum(axes^2)) ~ 11 deg
    # the hips and feet stay, the head moves with the bend; the target is the bent body itself
    wa, wb = a["world_pos"], b["world_pos"]
    for n in ("Hips", "LeftFoot", "RightToes"):
        np.testing.assert_allclose(wa[:, :, JOINT_INDEX[n]], wb[:, :, JOINT_INDEX[n]], atol=1e-5)
    head_moved = np.linalg.norm(wa[:, :, JOINT_INDEX["Head"]] - wb[:, :, JOINT_INDEX["Head"]], axis=-1)
    assert np.median(head_moved) > 0.03
    assert not np.allclose(a["q"], b["q"]) and not np.allclose(a["q_sparse"], b["q_sparse"])


def test_neck_posture_turns_the_neck_and_half_back_the_head(walk_file):
    from tracker_daemon.kinematics import quat

    a, b = _clean_and_bent(walk_file, posture_neck_deg=10.0)
    la, lb = a["local_rot"].astype(float), b["local_rot"].astype(float)
    neck, head = JOINT_INDEX["Neck"], JOINT_INDEX["Head"]
    others = [j for j in range(N_JOINTS) if j not in (neck, head)]
    np.testing.assert_allclose(la[:, :, others], lb[:, :, others], atol=1e-6)
    turns = []
    for j in (neck, head):
        turn = quat.mul(lb[:, :, j], quat.conj(la[:, :, j]))
        turn *= np.sign(turn[..., :1])
        np.testing.assert_allclose(turn, np.broadcast_to(turn[:, :1], turn.shape), atol=1e-5)  # held
        t = turn[:, 0]
        axis = t[:, 1:] / np.maximum(np.linalg.norm(t[:, 1:], axis=-1, keepdims=True), 1e-12)
        turns.append(axis * quat.angle(t)[:, None])
    np.testing.assert_allclose(turns[1], -0.5 * turns[0], atol=1e-5)  # the head turned half back
    assert 3.0 < np.median(np.degrees(np.linalg.norm(turns[0], axis=-1))) < 20.0
    wa, wb = a["world_pos"], b["world_pos"]
    np.testing.assert_allclose(wa[:, :, JOINT_INDEX["Chest"]], wb[:, :, JOINT_INDEX["Chest"]], atol=1e-5)
    assert np.median(np.linalg.norm(wa[:, :, head] - wb[:, :, head], axis=-1)) > 0.01


def test_knee_posture_crouches_with_the_feet_kept(walk_file):
    a, b = _clean_and_bent(walk_file, posture_knee_deg=15.0)
    wa, wb = a["world_pos"].astype(float), b["world_pos"].astype(float)
    drop = wa[:, :, 0, 1] - wb[:, :, 0, 1]  # the hips lowered ...
    assert np.all(drop >= -1e-6) and np.median(drop) > 0.002
    np.testing.assert_allclose(wa[:, :, 0, [0, 2]], wb[:, :, 0, [0, 2]], atol=1e-6)  # ... straight down
    for n in ("LeftToes", "RightToes"):  # the feet stay close (the mean of both rises exactly cancelled)
        j = JOINT_INDEX[n]
        moved = np.linalg.norm(wa[:, :, j] - wb[:, :, j], axis=-1)
        assert np.median(moved) < 0.02
    toes = [JOINT_INDEX["LeftToes"], JOINT_INDEX["RightToes"]]
    np.testing.assert_allclose(wa[:, :, toes, 1].mean(-1), wb[:, :, toes, 1].mean(-1), atol=1e-5)
    for n in ("LeftLowerLeg", "RightLowerLeg"):  # the knees go forward (the avatar faces +Z in root space)
        j = JOINT_INDEX[n]
        fwd = quat_forward_shift(a, b, j)
        assert np.median(fwd) > 0.015  # (and further than the feet moved)
    for n in ("Head", "LeftHand"):  # the upper body rides down with the hips
        j = JOINT_INDEX[n]
        np.testing.assert_allclose(wa[:, :, j, 1] - wb[:, :, j, 1], drop, atol=1e-5)


def quat_forward_shift(a, b, j):
    """How far joint j moved along the hips' forward (heading) axis between batches a and b."""
    from tracker_daemon.kinematics import quat

    hips = a["local_rot"][:, :, 0].astype(float)  # the root's local rotation is its world rotation
    fwd = quat.rotate(hips, np.array([0.0, 0.0, 1.0]))
    d = b["world_pos"][:, :, j].astype(float) - a["world_pos"][:, :, j].astype(float)
    return (d * fwd).sum(-1)


def test_bvh_files_are_found_whatever_the_case_of_their_suffix(tmp_path, walk_file):
    """A folder of TAKE.BVH (Windows exporters) gave 'no BVH files under ...' though the file-name pattern
    of the split is case-insensitive."""
    import gzip

    (tmp_path / "sub").mkdir()
    (tmp_path / "dataset-2_walk_normal_001.BVH").write_bytes(gzip.decompress(walk_file.read_bytes()))
    (tmp_path / "sub" / "dataset-2_walk_normal_002.Bvh.GZ").write_bytes(walk_file.read_bytes())
    (tmp_path / "notes.txt").write_text("not mocap")
    found = list_bvh_files(tmp_path)
    assert [f.name for f in found] == ["dataset-2_walk_normal_001.BVH", "dataset-2_walk_normal_002.Bvh.GZ"]
    assert list_bvh_files(str(tmp_path / "**" / "*")) == found
    a, b = load_motions(found, cache_dir=None)  # plain and gzip both read (gzip is told by its bytes)
    np.testing.assert_array_equal(a.rotations, b.rotations)
