"""Bundled Bandai clips re-expressed as other rigs (tests/retarget_rigs.py: renamed joints, other
rest poses, rotated local axes, extra joints, other frame rates, units and up axes) come back
from the automatic retargeting as the same canonical motion: world joints to 1 mm, and the
evaluation metrics (model/evaluate.py, the shipped ONNX model and the IK baseline) within 5 %."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from retarget_rigs import Extra, Leaf, Rig, express, sided  # noqa: E402

from model.evaluate import evaluate, load_model_method  # noqa: E402
from tracker_daemon.engines import analytic_ik  # noqa: E402
from tracker_daemon.engines import metadata as mm  # noqa: E402
from tracker_daemon.kinematics import quat  # noqa: E402
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, JOINT_NAMES  # noqa: E402
from tracker_daemon.motion.resample import resample  # noqa: E402
from tracker_daemon.motion.retarget import builtin_map, load_canonical  # noqa: E402

LIMB = ("Shoulder", "UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg", "Foot", "Toes")


def _names(parts: tuple[str, ...], centre: tuple[str, ...], left_word: str = "Left", right_word: str = "Right",
           prefix: str = "") -> dict[str, str]:
    left = {p: n for p, n in zip(LIMB, parts) if n}
    named = sided(left, dict(zip(("Hips", "Spine", "Chest", "Neck", "Head"), centre)), left_word, right_word)
    return {k: prefix + v for k, v in named.items()}


CMU_MB = _names(("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase"),
                ("Hips", "LowerBack", "Spine1", "Neck", "Head"))
CMU_MAX = _names(("LeftCollar", "LeftShoulder", "LeftElbow", "LeftWrist", "LeftHip", "LeftKnee", "LeftAnkle", "LeftToe"),
                 ("Hips", "Chest", "Chest3", "Neck", "Head"))
CMU_ASF = _names(("lclavicle", "lhumerus", "lradius", "lwrist", "lfemur", "ltibia", "lfoot", "ltoes"),
                 ("root", "lowerback", "thorax", "lowerneck", "head"), "l", "r")
MIXAMO = _names(("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase"),
                ("Hips", "Spine", "Spine2", "Neck", "Head"), prefix="mixamorig:")
LAFAN = _names(("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe"),
               ("Hips", "Spine", "Spine2", "Neck", "Head"))
ROKOKO = _names(("LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftThigh", "LeftShin", "LeftFoot", "LeftToe"),
                ("Hips", "Spine1", "Spine4", "Neck", "Head"))
VROID = _names(("J_Bip_L_Shoulder", "J_Bip_L_UpperArm", "J_Bip_L_LowerArm", "J_Bip_L_Hand", "J_Bip_L_UpperLeg",
                "J_Bip_L_LowerLeg", "J_Bip_L_Foot", None),
               ("J_Bip_C_Hips", "J_Bip_C_Spine", "J_Bip_C_UpperChest", "J_Bip_C_Neck", "J_Bip_C_Head"), "_L_", "_R_")
UNITY = _names(tuple("Left" + n for n in ("Shoulder", "UpperArm", "LowerArm", "Hand", "UpperLeg", "LowerLeg", "Foot",
                                          "Toes")), ("Hips", "Spine", "Chest", "Neck", "Head"))
RIGIFY = _names(("shoulder.L", "upper_arm.L", "forearm.L", "hand.L", "thigh.L", "shin.L", "foot.L", "toe.L"),
                ("spine", "spine.001", "spine.003", "spine.004", "spine.006"), ".L", ".R", prefix="DEF-")
BIPED = _names(("L Clavicle", "L UpperArm", "L Forearm", "L Hand", "L Thigh", "L Calf", "L Foot", "L Toe0"),
               ("Pelvis", "Spine", "Spine1", "Neck", "Head"), "L ", "R ", prefix="Bip01 ")
CMU_UNIT = 0.0254 / 0.45  # the CMU conversions' unit

RIGS = [
    # CMU, MotionBuilder-friendly names: arms down, hip joints on the hips, a twisting extra spine
    # joint and a still extra neck joint, fingers; 120 fps, metres.
    Rig("cmu_mb", CMU_MB, [Extra("LHipJoint", "LeftUpperLeg", 0.0), Extra("RHipJoint", "RightUpperLeg", 0.0),
                           Extra("Spine", "Chest", 0.5, "twist"), Extra("Neck1", "Head", 0.5)],
        [Leaf("LeftFingerBase", "LeftHand", (0.0, 0, 0)), Leaf("LeftHandIndex1", "LeftHand", (0.08, 0, 0)),
         Leaf("RightFingerBase", "RightHand", (0.0, 0, 0)), Leaf("RThumb", "RightHand", (-0.03, 0, 0.03))],
        rest="arms_down", unit=1.0, fps=120.0),
    Rig("cmu_3dsmax", CMU_MAX, [Extra("Chest2", "Chest", 0.5)], rest="tpose", unit=0.0254, fps=60.0),
    # The original ASF names, Bandai's own local axes (the zero pose is no person), Z up, CMU units.
    Rig("cmu_asf", CMU_ASF, [Extra("lhipjoint", "LeftUpperLeg", 0.0), Extra("rhipjoint", "RightUpperLeg", 0.0),
                             Extra("upperback", "Chest", 0.5, "twist"), Extra("upperneck", "Head", 0.5)],
        rest="bandai_axes", unit=CMU_UNIT, up="Z", order="zyx"),
    Rig("mixamo", MIXAMO, [Extra("mixamorig:Spine1", "Chest", 0.5)],
        [Leaf("mixamorig:HeadTop_End", "Head", (0, 0.18, 0)), Leaf("mixamorig:LeftToe_End", "LeftToes", (0, 0, 0.05))],
        rest="apose"),
    # LAFAN1 names, rotated local axes (each chain's +Y along its bone, random quarter turns).
    Rig("lafan1", LAFAN, [Extra("Spine1", "Chest", 0.5)], rest="axes", axes_seed=3, order="zyx"),
    Rig("rokoko", ROKOKO, [Extra("Spine2", "Chest", 0.33), Extra("Spine3", "Chest", 0.66)], rest="apose", up="Z",
        unit=0.001),
    # VRoid/VRM: no toe joints, the toes are the feet's End Sites.
    Rig("vroid", VROID, [Extra("J_Bip_C_Chest", "Chest", 0.5, "twist")], rest="tpose", unit=1.0, fps=60.0,
        toes_end_site=True),
    # Rigify deform bones: twist bones in the limbs, extra spine and neck bones, Z up.
    Rig("rigify", RIGIFY, [Extra("DEF-spine.002", "Chest", 0.5), Extra("DEF-spine.005", "Head", 0.5),
                           Extra("DEF-upper_arm.L.001", "LeftLowerArm", 0.5, "twist"),
                           Extra("DEF-upper_arm.R.001", "RightLowerArm", 0.5, "twist"),
                           Extra("DEF-forearm.L.001", "LeftHand", 0.5, "twist"),
                           Extra("DEF-thigh.R.001", "RightLowerLeg", 0.5, "twist")],
        rest="apose", unit=1.0, up="Z"),
    Rig("unity", UNITY, rest="bandai_axes"),
    Rig("biped", BIPED, rest="axes", axes_seed=11, unit=0.0254),
    Rig("legs_splayed", CMU_MB, rest="arms_down_legs_splayed", unit=1.0),
]
RIG = {r.name: r for r in RIGS}


def _original(path: Path):
    return load_canonical(path, builtin_map())


@pytest.mark.parametrize("rig", RIGS, ids=lambda r: r.name)
def test_rig_comes_back_as_the_same_motion(rig, walk_file, varied_file, tmp_path):
    for clip in (walk_file, varied_file):
        orig = _original(clip)
        path = express(orig, rig, tmp_path / f"{rig.name}.bvh")
        got = load_canonical(path)
        ref = resample(orig, rig.fps) if rig.fps else orig
        assert got.fps == ref.fps and got.n_frames == ref.n_frames
        err_mm = np.abs(got.world()[0] - ref.world()[0]).max() * 1000
        assert err_mm < 1.0, f"{rig.name}: world joints moved by {err_mm:.3f} mm"
        ang = np.degrees(quat.angle_between(got.rotations, ref.rotations)).max(axis=0)
        if rig.toes_end_site:  # no toe joints in the file: the toes move with the feet
            for side in ("Left", "Right"):
                toes = JOINT_INDEX[side + "Toes"]
                assert np.degrees(quat.angle(got.rotations[:, toes])).max() < 1e-4
                ang[toes] = 0.0
        # Exact but for the splayed legs: the right thigh of the Bandai skeleton is 0.06 deg off
        # vertical in its T-pose, and a T-pose stands the legs exactly vertical.
        limit = 0.1 if rig.rest == "arms_down_legs_splayed" else 0.01
        assert ang.max() < limit, f"{rig.name}: {JOINT_NAMES[int(np.argmax(ang))]} turned by {ang.max():.3f} deg"


def test_cmu_names_and_rest_pose_are_recognised(tmp_path, walk_file):
    """The matched joints of the CMU-style file, by name (the trunk by the hierarchy)."""
    from tracker_daemon.motion.bvh import read_bvh
    from tracker_daemon.motion.humanoid import match_humanoid
    from tracker_daemon.motion.rest_pose import rest_is_a_person, rest_positions

    path = express(_original(walk_file), RIG["cmu_mb"], tmp_path / "cmu.bvh")
    m = read_bvh(path)
    match = match_humanoid(m)
    got = {n: m.names[match.source[i]] for i, n in enumerate(JOINT_NAMES)}
    assert got == CMU_MB
    assert rest_is_a_person(rest_positions(m, match))
    axes_rig = read_bvh(express(_original(walk_file), RIG["lafan1"], tmp_path / "lafan.bvh"))
    assert not rest_is_a_person(rest_positions(axes_rig, match_humanoid(axes_rig)))


@pytest.fixture(scope="module")
def methods(onnx_model):
    return {"learned": load_model_method(onnx_model["dir"] / mm.REALTIME_FILE, "learned"),
            "ik": analytic_ik.ik_method()}


@pytest.mark.parametrize("rig", ["cmu_mb", "lafan1", "mixamo", "rokoko"])
def test_metrics_match_the_original_clip(rig, methods, wave_left_file, tmp_path):
    """model/evaluate.py's metrics on the re-expressed clip: within 5 % of the original's."""
    orig = evaluate(methods, [wave_left_file])
    path = express(_original(wave_left_file), RIG[rig], tmp_path / f"{rig}.bvh")
    got = evaluate(methods, [path])
    assert got.n_frames == orig.n_frames
    for method, table in orig.summary.items():
        for metric, v in table.items():
            a, b = v["mean"], got.summary[method][metric]["mean"]
            assert abs(b - a) <= 0.05 * abs(a) + 1e-6, f"{rig} {method} {metric}: {b:.4f} vs {a:.4f}"


# OptiTrack Motive: the side glued on as a capital (LUArm, RFArm), Hip/Ab for the trunk.
OPTITRACK = _names(("LShoulder", "LUArm", "LFArm", "LHand", "LThigh", "LShin", "LFoot", "LToe"),
                   ("Hip", "Ab", "Chest", "Neck", "Head"), "L", "R")
# DAZ Genesis 8: each limb segment split into a Bend and a Twist joint (the canonical joint is the
# first), the legs on a pelvis beside the spine (in the pelvis variant).
DAZ = {**dict(zip(("Hips", "Spine", "Chest", "Neck", "Head"), ("hip", "abdomenLower", "chestUpper", "neckLower", "head"))),
       **{S + p: s + n for s, S in (("l", "Left"), ("r", "Right")) for p, n in zip(LIMB, (
           "Collar", "ShldrBend", "ForearmBend", "Hand", "ThighBend", "Shin", "Foot", "Toe"))}}
_DAZ_EXTRAS = [Extra("abdomenUpper", "Chest", 0.33), Extra("chestLower", "Chest", 0.66), Extra("neckUpper", "Head", 0.5)] + [
    Extra(s + n, S + c, at, "twist") for s, S in (("l", "Left"), ("r", "Right"))
    for n, c, at in (("ShldrTwist", "LowerArm", 0.4), ("ForearmTwist", "Hand", 0.4), ("ThighTwist", "LowerLeg", 0.3))]
NAMED_RIGS = [Rig("optitrack", OPTITRACK, unit=1.0, fps=120.0),
              Rig("daz_g8", DAZ, _DAZ_EXTRAS),
              Rig("daz_g8_pelvis", DAZ, _DAZ_EXTRAS, pelvis="pelvis")]


@pytest.mark.parametrize("rig", NAMED_RIGS, ids=lambda r: r.name)
def test_optitrack_and_daz_names_are_recognised(rig, wave_left_file, tmp_path):
    from tracker_daemon.motion.bvh import read_bvh
    from tracker_daemon.motion.humanoid import match_humanoid

    orig = _original(wave_left_file)
    path = express(orig, rig, tmp_path / f"{rig.name}.bvh")
    m = read_bvh(path)
    match = match_humanoid(m)
    assert {n: m.names[match.source[i]] for i, n in enumerate(JOINT_NAMES)} == rig.names
    got = load_canonical(path)
    ref = resample(orig, rig.fps) if rig.fps else orig
    assert np.abs(got.world()[0] - ref.world()[0]).max() < 1e-3


@pytest.mark.parametrize("rig", ["cmu_3dsmax", "mixamo"])
def test_a_clip_lying_down_is_not_stood_up(rig, wave_left_file, tmp_path, caplog):
    """A standing rest pose says where up is, whatever the clip does; the disagreement is warned."""
    import logging

    from tracker_daemon.motion.retarget import CanonicalMotion

    o = _original(wave_left_file)
    rot = o.rotations.copy()
    rot[:, 0] = quat.mul(quat.from_axis_angle(np.array([1.0, 0, 0]), np.radians(90))[None], rot[:, 0])
    root = o.root_positions.copy()
    root[:, 1] = 0.15
    lying = CanonicalMotion(rot, root, o.offsets.copy(), o.fps)
    r = RIG[rig]
    path = express(lying, r, tmp_path / f"lying_{rig}.bvh")
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        got = load_canonical(path)
    ref = resample(lying, r.fps) if r.fps else lying
    assert np.abs(got.world()[0] - ref.world()[0]).max() < 1e-3
    (msg,) = [rec.getMessage() for rec in caplog.records if "off the rest pose's up" in rec.getMessage()]
    assert str(path) in msg and 85 <= int(msg.split(" deg off")[0].split()[-1]) <= 95


def test_a_full_map_stands_a_z_up_file_up_with_up_and_says_so_without(wave_left_file, tmp_path, caplog):
    """A map with axes (as seen in the file) on a Z-up file, whose rest pose is no standing person: ``up: Z``
    stands it up. Without it the file's Y is kept, as BVH has it (a Y-up clip lying down must stay lying,
    and the two cannot be told apart), and a warning says to set ``up:``."""
    import logging

    import yaml

    from tracker_daemon.motion.retarget import JointMap

    orig = _original(wave_left_file)
    r = RIG["cmu_asf"]
    path = express(orig, r, tmp_path / "asf.bvh")
    bandai = yaml.safe_load((Path(__file__).resolve().parents[1] / "tracker_daemon/motion/joint_maps/bandai.yaml").read_text())
    doc = {"unit_scale": CMU_UNIT, "joints": {n: {"source": r.names[n], "axes": bandai["joints"][n]["axes"]}
                                             for n in JOINT_NAMES}}
    got = load_canonical(path, JointMap.from_dict({**doc, "up": "Z"}))
    assert np.abs(got.world()[0] - orig.world()[0]).max() < 1e-3
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        kept = load_canonical(path, JointMap.from_dict(doc))
    head, hips = JOINT_NAMES.index("Head"), JOINT_NAMES.index("Hips")
    assert np.abs(kept.world()[0][:, head, 1] - kept.world()[0][:, hips, 1]).max() < 0.1  # still on its Z
    assert any("off the file's Y axis" in r.getMessage() and "set up:" in r.getMessage() for r in caplog.records)


def test_a_lying_clip_with_a_full_map_stays_lying_and_is_said(tmp_path, caplog):
    """The full-map path took the up from the clip when the rest pose was no person: a Bandai clip lying down
    (its hips turned 90 degrees, 15 cm above the floor) came out standing, silently."""
    import logging

    from tracker_daemon.motion.bvh import read_bvh, write_bvh

    src = Path(__file__).resolve().parent / "fixtures" / "bandai-namco"
    m = read_bvh(sorted(src.rglob("*.bvh.gz"))[0])
    turn = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(90.0))  # onto the back
    rot = m.rotations.copy()
    rot[:, 0] = quat.mul(np.broadcast_to(turn, rot[:, 0].shape), rot[:, 0])
    root = m.positions[:, 0].copy()
    root[:, 1] = 15.0  # (the file is in cm) the hips 15 cm above the floor
    out = tmp_path / "lying.bvh"
    write_bvh(out, m.names, m.parents, m.offsets, rot, root, m.frame_time, end_sites=m.end_sites)
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        got = load_canonical(out, builtin_map("bandai"))
    head, hips = JOINT_NAMES.index("Head"), JOINT_NAMES.index("Hips")
    rise = got.world()[0][:, head, 1] - got.world()[0][:, hips, 1]
    assert np.abs(rise).max() < 0.1  # lying: the head level with the hips
    assert any("off the file's Y axis" in r.getMessage() for r in caplog.records)


def test_a_mirrored_file_is_warned(wave_left_file, tmp_path, caplog):
    import logging

    from tracker_daemon.motion.bvh import read_bvh, write_bvh

    m = read_bvh(express(_original(wave_left_file), RIG["mixamo"], tmp_path / "mx.bvh"))
    M = np.array([-1.0, 1, 1])  # mirror x: a left-handed file
    root = m.positions[:, 0] * M
    write_bvh(tmp_path / "mirror.bvh", m.names, m.parents, m.offsets * M, m.rotations * np.array([1, 1, -1, -1.0]),
              root, m.frame_time, end_sites={k: v * M for k, v in m.end_sites.items()})
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.motion.retarget"):
        load_canonical(tmp_path / "mx.bvh")
        assert not caplog.records
        load_canonical(tmp_path / "mirror.bvh")
    (rec,) = caplog.records
    assert "mirror.bvh" in rec.getMessage() and "toes point backward" in rec.getMessage()
