"""The automatic retargeting: the Bandai data exactly as through its joint map, joint maps that
only name joints, files that are not humanoids, the warning for skipped joints that turn, and
the commands that read BVH (synth, eval, train) with and without --joint-map."""
from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
from retarget_rigs import Extra, Rig, express, file_world  # noqa: E402
from test_retarget_rigs import CMU_MB, MIXAMO, RIG  # noqa: E402

from tracker_daemon.app.cli import main as daemon_main  # noqa: E402
from tracker_daemon.kinematics.skeleton import JOINT_NAMES  # noqa: E402
from tracker_daemon.motion import retarget as retarget_module  # noqa: E402
from tracker_daemon.motion.bvh import read_bvh, write_bvh  # noqa: E402
from tracker_daemon.motion.humanoid import SkeletonError  # noqa: E402
from tracker_daemon.motion.rest_pose import detect_unit, rest_positions  # noqa: E402
from tracker_daemon.motion.retarget import (  # noqa: E402
    JointMap,
    JointMapError,
    builtin_map,
    load_canonical,
    retarget,
)


@pytest.fixture(autouse=True)
def fresh_warnings(monkeypatch):
    """Each test sees the once-per-process warnings again."""
    monkeypatch.setattr(retarget_module, "_warned", set())


def _same(a, b) -> None:
    assert np.array_equal(a.rotations, b.rotations)
    assert np.array_equal(a.offsets, b.offsets)
    assert np.array_equal(a.root_positions, b.root_positions)
    assert a.fps == b.fps


def test_bandai_automatic_is_the_bandai_map_bit_for_bit(bundled_data_dir):
    files = sorted(bundled_data_dir.rglob("*.bvh.gz"))
    assert len(files) >= 15
    bmap = builtin_map()
    for f in files:
        m = read_bvh(f)
        _same(retarget(m), retarget(m, bmap))


def test_bandai_automatic_on_the_dataset(data_dir):
    """A spread of the whole dataset (both parts, every actor and style): still bit for bit."""
    files = sorted(data_dir.rglob("*.bvh*"))
    bmap = builtin_map()
    for f in files[:: max(1, len(files) // 60)]:
        m = read_bvh(f)
        _same(retarget(m), retarget(m, bmap))


def test_unroll_flips_like_the_frame_loop(walk_file):
    """quat.unroll (vectorised for the retargeting's speed) gives the frame-by-frame loop's result."""
    from tracker_daemon.kinematics import quat

    q = read_bvh(walk_file).rotations.copy()
    q[1::3] *= -1.0  # sign flips every few frames, as Euler conversions give
    q[40:45, 3] = 0.0  # and a run of zero dots (the loop's special case)
    q[40:45, 3, 0] = 1.0
    q[41, 3] = [0.0, 1.0, 0.0, 0.0]
    ref = q.copy()
    for t in range(1, len(ref)):
        flip = np.sum(ref[t] * ref[t - 1], axis=-1) < 0
        ref[t][flip] *= -1.0
    assert np.array_equal(quat.unroll(q), ref)
    assert np.array_equal(quat.unroll(q[:40]), ref[:40])  # the vectorised path (no zero dot)
    assert np.array_equal(quat.unroll(np.moveaxis(q[:40], 0, 1), axis=1), np.moveaxis(ref[:40], 0, 1))


def test_unit_is_found_from_the_body(walk_file, tmp_path):
    m = read_bvh(walk_file)
    from tracker_daemon.motion.humanoid import match_humanoid

    assert detect_unit(rest_positions(m, match_humanoid(m))) == (0.01, "centimetres")
    orig = load_canonical(walk_file, builtin_map())
    for unit, name in ((1.0, "metres"), (0.001, "millimetres"), (0.0254, "inches"), (0.0254 / 0.45, "CMU")):
        rig = Rig("u", RIG["unity"].names, rest="tpose", unit=unit)
        b = read_bvh(express(orig, rig, tmp_path / "u.bvh"))
        scale, said = detect_unit(rest_positions(b, match_humanoid(b)))
        assert scale == pytest.approx(unit) and said.startswith(name)


# ---------------------------------------------------------------------------- joint maps


def test_a_map_may_name_only_some_joints(walk_file, tmp_path, caplog):
    """A map that only names joints (no axes) overrides the match there and keeps the rest
    automatic; one that names a missing joint says so."""
    orig = load_canonical(walk_file, builtin_map())
    path = express(orig, RIG["cmu_mb"], tmp_path / "cmu.bvh")
    m = read_bvh(path)
    auto = retarget(m)
    same = JointMap.from_dict({"unit_scale": 1.0, "joints": {"Neck": "Neck", "LeftHand": {"source": "LeftHand"}}})
    _same(retarget(m, same), auto)
    # Another neck: the extra joint above it. The rig's own neck joint, which turns, is skipped
    # then, between the chest and the new neck: it cannot be folded into the chest, so it warns.
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        other = retarget(m, JointMap.from_dict({"joints": {"Neck": "Neck1"}}))
    assert other.offsets[JOINT_NAMES.index("Neck"), 1] > auto.offsets[JOINT_NAMES.index("Neck"), 1]
    (rec,) = caplog.records
    assert "cannot follow Neck (between Spine1 and Neck1, folded into Chest) exactly" in rec.getMessage()
    truth = file_world(path, 1.0)
    names = dict(CMU_MB, Neck="Neck1")
    moved_mm = 1000 * max(np.linalg.norm(other.world()[0][:, j] - truth[names[n]], axis=-1).max()
                          for j, n in enumerate(JOINT_NAMES))
    assert moved_mm > 1.0 and abs(_reported_mm(rec.getMessage()) - moved_mm) < 0.06
    bad = tmp_path / "bad.yaml"
    bad.write_text("joints:\n  Neck: Nek\n")
    with pytest.raises(SkeletonError, match=r"bad.yaml: Neck is 'Nek', and .*cmu.bvh has no joint named 'Nek'"):
        retarget(m, JointMap.load(bad))
    bad.write_text("joints:\n  Nek: Neck\n")
    with pytest.raises(JointMapError, match=r"bad.yaml: unknown joint 'Nek' \(the canonical joints: Hips, Spine"):
        JointMap.load(bad)
    bad.write_text("unit_scale: -2\n")
    with pytest.raises(JointMapError, match="unit_scale must be a positive number"):
        JointMap.load(bad)
    with pytest.raises(JointMapError, match="no such joint map"):
        JointMap.load(tmp_path / "none.yaml")



def test_a_map_refuses_unknown_keys_and_joints_off_their_chain(walk_file, tmp_path):
    """A misspelt key would silently do nothing; a partial map's joint must sit on its chain."""
    for doc, what in (({"unit": 0.01, "joint": {"Neck": "X"}}, "unknown key 'unit' (did you mean 'unit_scale'?)"),
                      ({"joint": {"Neck": "X"}}, "unknown key 'joint' (did you mean 'joints'?)"),
                      ({"joints": {"Neck": {"sorce": "X"}}}, "joint Neck: unknown key 'sorce' (did you mean 'source'?)"),
                      ({"up": "W"}, "up must be an axis")):
        with pytest.raises(JointMapError) as e:
            JointMap.from_dict(doc, "m.yaml")
        assert str(e.value).startswith("m.yaml: ") and what in str(e.value) and "\n" not in str(e.value)
    m = read_bvh(express(load_canonical(walk_file, builtin_map()), RIG["cmu_mb"], tmp_path / "cmu.bvh"))
    with pytest.raises(JointMapError, match=r"^m.yaml: LeftLowerArm 'LeftForeArm' is not below LeftUpperArm "
                                            r"'RightArm' in .*cmu.bvh$"):
        retarget(m, JointMap.from_dict({"joints": {"LeftUpperArm": "RightArm"}}, "m.yaml"))


def test_a_doubtful_unit_is_warned(wave_left_file, tmp_path, caplog):
    """A child in inches looks like an adult in CMU units: the guess is warned, with the stature."""
    from tracker_daemon.motion.retarget import CanonicalMotion

    o = load_canonical(wave_left_file, builtin_map())
    for s, unit, warned in ((1.0, 0.01, None), (0.64, 0.0254, "CMU units"), (0.62, 0.01, "centimetres")):
        caplog.clear()
        child = CanonicalMotion(o.rotations, o.root_positions * s, o.offsets * s, o.fps)
        rig = Rig("u", MIXAMO, rest="apose", unit=unit)
        path = express(child, rig, tmp_path / "child.bvh")
        with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
            load_canonical(path)
        msgs = [r.getMessage() for r in caplog.records]
        if warned is None:
            assert not msgs
        else:
            (msg,) = msgs
            assert msg.startswith(f"{path}: lengths read as {warned}") and " m tall" in msg, msg


def _reported_mm(msg: str) -> float:
    return float(msg.split("world joints move by up to ")[1].split(" mm")[0])


def test_the_bandai_map_file_still_reads_bandai(walk_file):
    jm = builtin_map()
    assert not jm.automatic and jm.unit_scale == 0.01 and len(jm.tpose_rotations) == len(JOINT_NAMES)


# ---------------------------------------------------------------------------- not a humanoid


def _write_subset(src: Path, keep, out: Path, second_root: bool = False) -> Path:
    m = read_bvh(src)
    idx = [i for i, n in enumerate(m.names) if keep(n)]
    remap = {o: k for k, o in enumerate(idx)}
    parents = np.array([remap.get(int(m.parents[i]), -1) for i in idx])
    names = [m.names[i] for i in idx]
    rot, off = m.rotations[:, idx], m.offsets[idx]
    if second_root:  # a prop beside the actor: a second skeleton
        names, parents = names + ["Prop", "PropTip"], np.concatenate([parents, [-1, len(idx)]])
        rot = np.concatenate([rot, rot[:, :2]], axis=1)
        off = np.concatenate([off, [[0, 0, 0], [0, 10, 0]]])
    write_bvh(out, names, parents, off, rot, m.positions[:, 0], m.frame_time)
    return out


@pytest.mark.parametrize("keep, what", [
    (lambda n: not any(k in n for k in ("Leg", "Foot", "Toes")), "not a humanoid: no left foot"),
    (lambda n: not any(k in n for k in ("Arm", "Hand")) , "not a humanoid: no left hand"),
    (lambda n: not n.startswith("Hand_R"), "not a humanoid: no right hand"),
    (lambda n: n != "Head", "not a humanoid: no head above the chest Chest"),
    (lambda n: True, "2 skeletons in one file (roots joint_Root, Prop); a humanoid BVH has one"),
])
def test_files_that_are_no_humanoid_get_one_line(keep, what, walk_file, tmp_path, capsys):
    two = what.startswith("2 skeletons")
    path = _write_subset(walk_file, keep, tmp_path / "odd.bvh", second_root=two)
    with pytest.raises(SkeletonError) as e:
        load_canonical(path)
    assert str(e.value).startswith(f"{path}: {what}")
    assert "\n" not in str(e.value)
    # The commands say it in one line and exit 2.
    out = tmp_path / "odd.jsonl.gz"
    assert daemon_main(["synth", "--bvh", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sparseposer-daemon synth: error: ") and what in err[0]
    assert not out.exists()


def test_a_bvh_with_two_roots_still_parses(walk_file, tmp_path):
    path = _write_subset(walk_file, lambda n: True, tmp_path / "two.bvh", second_root=True)
    m = read_bvh(path)
    assert list(m.parents).count(-1) == 2 and m.names[-2:] == ["Prop", "PropTip"]


# ---------------------------------------------------------------------------- skipped joints that turn


def test_skipped_joints_are_folded_exactly_or_named_with_the_error(walk_file, tmp_path, caplog):
    orig = load_canonical(walk_file, builtin_map())
    # An extra spine joint that bends: folded into the canonical spine, which then points at the
    # chest every frame; only the bone's length can change (well under a millimetre here).
    rig = Rig("bend", MIXAMO, [Extra("mixamorig:Spine1", "Chest", 0.5, "bend")], rest="apose")
    path = express(orig, rig, tmp_path / "bend.bvh")
    truth = file_world(path, rig.unit)
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        got = load_canonical(path)
    pos = got.world()[0]
    err = max(np.abs(pos[:, j] - truth[rig.names[n]]).max() for j, n in enumerate(JOINT_NAMES))
    assert err < 1e-3 and not caplog.records
    # A joint that bends between the chest and a clavicle cannot be folded into the chest (the
    # neck and the other arm hang there too): one warning names it and gives the error in mm.
    rig = Rig("clav", MIXAMO, [Extra("mixamorig:LeftClavicleRoot", "LeftShoulder", 0.5, "bend")], rest="apose")
    path = express(orig, rig, tmp_path / "clav.bvh")
    truth = file_world(path, rig.unit)
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        got = load_canonical(path)
        load_canonical(path)  # once per process, not per file
    assert len(caplog.records) == 1
    msg = caplog.records[0].getMessage()
    assert "mixamorig:LeftClavicleRoot (between mixamorig:Spine2 and mixamorig:LeftShoulder" in msg
    pos = got.world()[0]
    err_mm = 1000 * max(np.linalg.norm(pos[:, j] - truth[rig.names[n]], axis=-1).max() for j, n in enumerate(JOINT_NAMES))
    assert err_mm > 1.0 and abs(_reported_mm(msg) - err_mm) < 0.06


def test_cmu_lowerback_is_kept_and_a_map_that_skips_it_is_warned(walk_file, tmp_path, caplog):
    """CMU's lowerback sits on the hips and turns. The automatic match makes it the spine and
    folds the rig's next spine joint into it (only the bone's length changes: a small error, and
    said); the issue's hand-written map skipped the lowerback, which moved joints by centimetres
    without a word and now warns, naming it."""
    orig = load_canonical(walk_file, builtin_map())
    names = dict(CMU_MB, Spine="Spine")
    rig = Rig("cmu_back", names, [Extra("LowerBack", "Spine", 0.0, "bend")], rest="arms_down", unit=1.0)
    path = express(orig, rig, tmp_path / "cmu_back.bvh")
    truth = file_world(path, 1.0)

    def moved_mm(m, mapping) -> float:
        return 1000 * max(np.linalg.norm(m.world()[0][:, j] - truth[mapping[n]], axis=-1).max()
                          for j, n in enumerate(JOINT_NAMES))

    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        auto = load_canonical(path)
        skipped = load_canonical(path, JointMap.from_dict({"joints": {"Spine": "Spine"}}, source="my_map.yaml"))
    m = read_bvh(path)
    assert m.names[retarget_module.match_humanoid(m).source[1]] == "LowerBack"
    first, second = (r.getMessage() for r in caplog.records)
    assert "cannot follow Spine (between LowerBack and Spine1, folded into Spine)" in first
    assert abs(_reported_mm(first) - moved_mm(auto, dict(names, Spine="LowerBack"))) < 0.06
    assert "cannot follow LowerBack (between Hips and Spine, folded into Hips)" in second
    assert abs(_reported_mm(second) - moved_mm(skipped, names)) < 0.06
    assert _reported_mm(second) > 5 * _reported_mm(first) and _reported_mm(first) < 3.0


# ---------------------------------------------------------------------------- the commands


@pytest.fixture(scope="module")
def cmu_file(tmp_path_factory, walk_file):
    """The issue's CMU-style file: CMU names, arms down and legs splayed, 120 fps, metres."""
    out = tmp_path_factory.mktemp("cmu") / "cmu_walk.bvh"
    rig = Rig("cmu", CMU_MB, RIG["cmu_mb"].extras, RIG["cmu_mb"].leaves, rest="arms_down_legs_splayed", unit=1.0,
              fps=120.0)
    return express(load_canonical(walk_file, builtin_map()), rig, out)


def test_synth_reads_a_cmu_file_without_a_map(cmu_file, walk_file, tmp_path, capsys):
    from tracker_daemon.tools.ground_truth import load_ground_truth
    from tracker_daemon.tools.synth import synth

    out = tmp_path / "cmu.jsonl.gz"
    assert daemon_main(["synth", "--bvh", str(cmu_file), "--out", str(out), "--seed", "3"]) == 0
    gt = load_ground_truth(out)
    ref = synth(walk_file, tmp_path / "ref.jsonl.gz", seed=3)
    assert gt.n_frames == ref.n_frames
    assert np.abs(gt.positions - ref.positions).max() < 1e-3  # the T-pose stretch and the motion
    # The synthesized T-pose is a T-pose: feet under the hips, not 0.8 m apart.
    t0 = gt.positions[10]
    feet = np.linalg.norm(t0[JOINT_NAMES.index("LeftFoot")] - t0[JOINT_NAMES.index("RightFoot")])
    assert feet < 0.3
    # --joint-map: a names-only map, and a broken one (one line, exit 2).
    jmap = tmp_path / "cmu.yaml"
    jmap.write_text(yaml.safe_dump({"unit_scale": 1.0, "joints": {"Spine": "LowerBack"}}))
    assert daemon_main(["synth", "--bvh", str(cmu_file), "--out", str(out), "--joint-map", str(jmap)]) == 0
    capsys.readouterr()
    jmap.write_text("joints: {Hips: {source: Hips, axes: '+Y +Y +Z'}\n")
    assert daemon_main(["synth", "--bvh", str(cmu_file), "--out", str(out), "--joint-map", str(jmap)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_eval_reads_a_cmu_file_without_a_map(cmu_file, tmp_path, capsys):
    from model.evaluate import main as eval_main

    out = tmp_path / "m.json"
    assert eval_main(["--data", str(cmu_file), "--method", "ik", "--json", str(out)]) == 0
    ik = json.loads(out.read_text())["ik"]
    # the CMU rig read as the canonical body: the IK baseline's usual errors, not a body read wrongly
    # (0.69 cm and 7.6 deg when written; a mis-mapped joint or axis is tens of cm and degrees)
    assert 0.0 < ik["pos_cm"]["mean"] < 2.0 and 0.0 < ik["rot_deg"]["mean"] < 15.0 and ik["ee_cm"]["mean"] < 0.5
    bad = _write_subset(cmu_file, lambda n: "Hand" not in n and "Finger" not in n and "Thumb" not in n,
                        tmp_path / "handless.bvh")
    capsys.readouterr()
    assert eval_main(["--data", str(bad), "--method", "ik"]) == 2
    assert "not a humanoid: no left hand" in capsys.readouterr().err


def test_train_reads_cmu_files_without_a_map(bundled_data_dir, tmp_path):
    from model.data import load_motions
    from model.train import main as train_main

    data = tmp_path / "cmu"
    data.mkdir()
    clips = sorted((bundled_data_dir / "dataset-2").glob("*walk*")) + sorted((bundled_data_dir / "dataset-2").glob("*run*"))
    for c in clips[:5]:
        express(load_canonical(c, builtin_map()), RIG["cmu_mb"], data / (c.name.split(".")[0] + ".bvh"))
    files = sorted(data.glob("*.bvh"))
    motions = load_motions(files, cache_dir=None)
    assert len(files) == 5 and len(motions) == 5
    for f, m in zip(files, motions):
        assert m.fps == 60.0 and m.n_frames > 16
    assert train_main(["--data", str(data), "--out", str(tmp_path / "run"), "--max-steps", "2", "--batch-size", "16",
                       "--cache-dir", str(tmp_path / "cache"), "--val-windows", "16"]) == 0
    from model.checkpoint import load_checkpoint

    assert load_checkpoint(tmp_path / "run").step == 2  # it trained on them, not merely made the folder



def test_an_all_capitals_side_word_is_still_a_side():
    """The glued-side rule for OptiTrack (LUArm) once read LEFTArm as side L, base 'eftarm': no left foot."""
    from tracker_daemon.motion.names import side_and_base

    assert side_and_base("LEFTArm") == ("L", "arm") and side_and_base("RIGHTHand") == ("R", "hand")
    assert side_and_base("LUArm") == ("L", "uarm") and side_and_base("RFArm") == ("R", "farm")
    assert side_and_base("LThigh") == ("L", "thigh") and side_and_base("LUMBAR") == (None, "lumbar")
