"""``--avatar FILE.vrm``: reading VRM 0.x and 1.0 skeletons, and the VMC output driving a model in its own
bone frames, checked by an independent forward kinematics of the model (the glTF node tree walked here
with 4x4 matrices) driven by what a real UDP receiver got.

Models: the bundled VRM 1.0 sample (tests/fixtures/avatars/, rotated rest bones, UpperChest) and VRM
0.x / 1.0 models the tests build (tests/vrm_builder.py), some with rest rotations on every bone.
Motion: real mocap (the bundled Bandai Namco clips) as the daemon's frames.
"""
from __future__ import annotations

import contextlib
import io
import sys
from pathlib import Path

import numpy as np
import pytest

pygltflib = pytest.importorskip("pygltflib", reason="reading a VRM needs the [avatar] extra (pygltflib)")

sys.path.insert(0, str(Path(__file__).parent))
from osc_collector import OSCCollector  # noqa: E402
from output_frames import make_frame, vmc_pose  # noqa: E402
from vrm_builder import build_vrm  # noqa: E402

from tracker_daemon.app.cli import main  # noqa: E402
from tracker_daemon.kinematics import quat  # noqa: E402
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS  # noqa: E402
from tracker_daemon.motion.retarget import load_canonical  # noqa: E402
from tracker_daemon.outputs.avatar import AvatarError, load_avatar  # noqa: E402
from tracker_daemon.outputs.base import BodyFrame  # noqa: E402
from tracker_daemon.outputs.unity import to_unity_position, to_unity_world_quat  # noqa: E402
from tracker_daemon.outputs.vmc import VMCOutput  # noqa: E402

SAMPLE = Path(__file__).parent / "fixtures" / "avatars" / "vrm1-sample.vrm"
CLIPS = ("dataset-2/dataset-2_raise-up-left-hand_normal_019.bvh.gz", "dataset-2/dataset-2_run_normal_001.bvh.gz",
         "dataset-1/dataset-1_punch_normal_001.bvh.gz")
# glTF -> Unity as UniVRM imports each version (written out here, apart from tracker_daemon.outputs.avatar)
FLIP = {"0.x": np.diag([1.0, 1.0, -1.0]), "1.0": np.diag([-1.0, 1.0, 1.0])}


# --------------------------------------------------------------------------- an independent FK

def node_matrix(node) -> np.ndarray:
    if node.matrix is not None:
        return np.asarray(node.matrix, dtype=float).reshape(4, 4).T
    t = node.translation or [0.0, 0.0, 0.0]
    x, y, z, w = node.rotation or [0.0, 0.0, 0.0, 1.0]
    s = node.scale or [1.0, 1.0, 1.0]
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    m = np.eye(4)
    m[:3, :3] = r * np.asarray(s)[None, :]
    m[:3, 3] = t
    return m


def unity_rotation(q_xyzw) -> np.ndarray:
    x, y, z, w = q_xyzw
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def receiver_fk(path: Path, version: str, root, bones: dict) -> tuple[dict, dict, dict]:
    """What a Marionette shows: the model's node tree with each received bone's localRotation (and
    localPosition) set, in Unity's axes. Returns world positions and rotations by humanoid bone name,
    and the rest rotation (world) of each."""
    g = pygltflib.GLTF2().load_binary(str(path))
    ext = g.extensions["VRMC_vrm" if version == "1.0" else "VRM"]["humanoid"]["humanBones"]
    human = {k: v["node"] for k, v in ext.items()} if version == "1.0" else {b["bone"]: b["node"] for b in ext}
    by_node = {n: b[:1].upper() + b[1:] for b, n in human.items()}
    f = np.eye(4)
    f[:3, :3] = FLIP[version]
    parent = {c: i for i, nd in enumerate(g.nodes) for c in (nd.children or [])}
    root_m = np.eye(4)
    root_m[:3, :3], root_m[:3, 3] = unity_rotation(root[3:]), root[:3]
    world, rest = {}, {}

    def walk(i, parent_world, parent_rest):
        local = f @ node_matrix(g.nodes[i]) @ f  # the node in Unity's axes
        rest_w = parent_rest @ local
        name = by_node.get(i)
        if name in bones:
            local = local.copy()
            local[:3, :3] = unity_rotation(bones[name][3:]) * np.linalg.norm(local[:3, :3], axis=0)[None, :]
            local[:3, 3] = bones[name][:3]
        w = parent_world @ local
        if name:
            world[name], rest[name] = w, rest_w
        for c in g.nodes[i].children or []:
            walk(c, w, rest_w)

    for r in [i for i in range(len(g.nodes)) if i not in parent]:
        walk(r, root_m, np.eye(4))
    pos = {n: m[:3, 3] for n, m in world.items()}
    rot = {n: m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)[None, :] for n, m in world.items()}
    rest_rot = {n: m[:3, :3] / np.linalg.norm(m[:3, :3], axis=0)[None, :] for n, m in rest.items()}
    return pos, rot, rest_rot


def mocap_frames(bundled_data_dir, per_clip: int = 6) -> list[BodyFrame]:
    out = []
    for clip in CLIPS:
        m = load_canonical(bundled_data_dir / clip)
        pos, rot = m.world()
        for i in np.linspace(0, len(pos) - 1, per_clip).astype(int):
            out.append(BodyFrame(t=i / m.fps, local_rotations=m.rotations[i], root_position=m.root_positions[i],
                                 offsets=m.offsets, world_positions=pos[i], world_rotations=rot[i]))
    return out


def angle_deg(a, b) -> float:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def drive(path: Path, frames, avatar=True, **opts):
    """Send frames to a real receiver; return what it got (root, bones) per frame."""
    with OSCCollector() as rx:
        out = VMCOutput("127.0.0.1", rx.port, avatar=str(path) if avatar else None, **opts)
        for f in frames:
            out.send(f)
        got = [vmc_pose(p) for p in rx.wait_for(len(frames), timeout=5.0)]
        assert len(got) == len(frames) and not rx.errors
    return got


# --------------------------------------------------------------------------- reading

def test_sample_vrm1_skeleton():
    a = load_avatar(SAMPLE)
    assert a.version == "1.0" and len(a.bones) == 22 and "UpperChest" in a.bones
    local_rotated = {b for b, n in a.bones.items() if np.linalg.norm(a.local_rot[n, 1:]) > 0.0}
    assert len(local_rotated) == 12  # as its README says: raw, non-normalized bones
    world_rotated = set(a.rotated_rest_bones())  # 16: the arms and legs point along their bones' local +Y
    assert {"LeftUpperArm", "LeftHand", "RightLowerLeg", "LeftFoot", "RightToes"} <= world_rotated
    # VRM 1.0 faces +Z in the file; in Unity (X negated) its left leg is on -X
    assert a.world_pos[a.bones["LeftUpperLeg"], 0] < 0 < a.world_pos[a.bones["RightUpperLeg"], 0]
    assert a.hips_height == pytest.approx(0.5, abs=1e-6)


@pytest.mark.parametrize("version", ["0", "1"])
def test_built_vrm_reads_the_same_in_both_versions(tmp_path, version):
    a = load_avatar(build_vrm(tmp_path / "m.vrm", version))
    assert a.version == ("0.x" if version == "0" else "1.0")
    assert set(a.bones) == set(JOINT_NAMES) | {"UpperChest"}
    # the T-pose in Unity: left hand on -X, head above the hips, feet near the floor
    wp = a.world_pos
    assert wp[a.bones["LeftHand"], 0] < -0.5 and wp[a.bones["RightHand"], 0] > 0.5
    assert wp[a.bones["Head"], 1] > wp[a.bones["Hips"], 1] > 0.6
    assert abs(wp[a.bones["LeftToes"], 2] - wp[a.bones["LeftFoot"], 2]) > 0.05 and wp[a.bones["LeftToes"], 2] > 0


def test_not_a_vrm_and_missing_bones_are_one_line(tmp_path):
    txt = tmp_path / "notes.vrm"
    txt.write_text("hello")
    plain = build_vrm(tmp_path / "plain.glb", "1", extension=False)
    handless = build_vrm(tmp_path / "handless.vrm", "0", drop=("LeftHand",))
    cases = [(txt, "not a VRM"), (plain, "not a VRM (no VRMC_vrm or VRM extension)"),
             (handless, "lacks required bones: leftHand"), (tmp_path / "missing.vrm", "no such avatar file"),
             (tmp_path, "is a folder, not an avatar file")]
    for path, words in cases:
        with pytest.raises(AvatarError) as e:
            load_avatar(path)
        msg = str(e.value)
        assert str(path) in msg and words in msg and "\n" not in msg, msg
    # and from the command line: one line on stderr, exit code 2
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rc = main(["demo", "--engine", "ik", "--quiet", "--avatar", str(handless), "--duration", "1"])
    lines = [ln for ln in err.getvalue().splitlines() if ln.strip()]
    assert rc == 2 and len(lines) == 1 and "lacks required bones: leftHand" in lines[0], err.getvalue()


# --------------------------------------------------------------------------- driving the model

def _models(tmp_path):
    """(path, version) of: the VRM 1.0 sample, a VRM 0.x export (identity rest), a VRM 0.x and a VRM 1.0
    with rest rotations on every bone (random, fixed seed) and a non-humanoid node before the Spine."""
    rng = np.random.default_rng(5)
    rnd = {n: quat.normalize(rng.normal(size=4)) for n in (*JOINT_NAMES, "UpperChest")}
    return [(SAMPLE, "1.0"), (build_vrm(tmp_path / "plain0.vrm", "0"), "0.x"),
            (build_vrm(tmp_path / "raw0.vrm", "0", rest=rnd), "0.x"),
            (build_vrm(tmp_path / "raw1.vrm", "1", rest=rnd, upper_chest=False), "1.0")]


def test_independent_fk_of_the_model_reproduces_the_body(tmp_path, bundled_data_dir):
    """Every driven bone's world rotation in the model, relative to its rest, is the reconstructed one
    (to 1e-3 rad), and every bone whose T-pose direction is the canonical one points the same way as the
    reconstructed bone (within 5 degrees), for models with rotated rest bones too."""
    frames = mocap_frames(bundled_data_dir)
    for path, version in _models(tmp_path):
        worst_dir, worst_rot, checked = 0.0, 0.0, set()
        tpose = receiver_fk(path, version, np.array([0, 0, 0, 0, 0, 0, 1.0]), {})[0]  # the model at rest
        for frame, (root, bones) in zip(frames, drive(path, frames)):
            pos, rot, rest_rot = receiver_fk(path, version, np.array(root), {n: np.array(b) for n, b in bones.items()})
            for j, n in enumerate(JOINT_NAMES):
                if n not in rot:
                    continue
                expected = unity_rotation(to_unity_world_quat(frame.world_rotations[j]))
                got = rot[n] @ rest_rot[n].T  # the bone's rotation away from its rest, in the world
                worst_rot = max(worst_rot, float(np.linalg.norm(got - expected)))
                p = JOINT_NAMES[PARENTS[j]] if PARENTS[j] >= 0 else None
                # bone directions: where the model's T-pose bone points as the canonical one does
                if p is None or p not in pos or angle_deg(tpose[n] - tpose[p], frame.offsets[j] * [-1, 1, 1]) > 3.0:
                    continue
                want = to_unity_position(frame.world_positions[j]) - to_unity_position(frame.world_positions[PARENTS[j]])
                worst_dir = max(worst_dir, angle_deg(pos[n] - pos[p], want))
                checked.add(n)
        print(f"{path.name}: worst rotation gap {worst_rot:.2e}, worst bone direction {worst_dir:.3f} deg, "
              f"{len(checked)} bones compared")
        assert worst_rot < 1e-3, (path.name, worst_rot)
        assert worst_dir < 5.0, (path.name, worst_dir)
        assert {"LeftLowerArm", "LeftHand", "RightLowerLeg", "RightFoot", "Head"} <= checked, (path.name, checked)


def test_normalized_rotations_would_twist_a_raw_model(tmp_path, bundled_data_dir):
    """The control: the same stream without --avatar (normalized bones) on the rotated-rest sample twists
    its limbs by tens of degrees, which is what --avatar fixes."""
    frames = mocap_frames(bundled_data_dir, per_clip=3)
    worst = 0.0
    for frame, (root, bones) in zip(frames, drive(SAMPLE, frames, avatar=False)):
        got = {n: np.array(b) for n, b in bones.items()}
        got.update({n: np.concatenate([load_avatar(SAMPLE).local_pos[load_avatar(SAMPLE).bones[n]], b[3:]])
                    for n, b in got.items() if n != "Hips"})
        pos, _, _ = receiver_fk(SAMPLE, "1.0", np.array(root), got)
        for n, p in (("LeftLowerArm", "LeftUpperArm"), ("RightLowerLeg", "RightUpperLeg")):
            j, k = JOINT_NAMES.index(n), JOINT_NAMES.index(p)
            want = to_unity_position(frame.world_positions[j]) - to_unity_position(frame.world_positions[k])
            worst = max(worst, angle_deg(pos[n] - pos[p], want))
    assert worst > 30.0, worst


def test_default_positions_keep_the_models_proportions_and_scale_the_motion(tmp_path):
    """bone_positions none + avatar: every bone position is the model's own rest offset (a receiver that
    applies them keeps the model's proportions and head height); the root moves the hips, scaled by the
    model's hip height over the user's, so a 30 cm crouch of the user lowers the model's hips s x 30 cm."""
    path = build_vrm(tmp_path / "small.vrm", "0", scale=0.6)
    a = load_avatar(path)
    user_hips = 0.95
    got = []
    with OSCCollector() as rx:
        out = VMCOutput("127.0.0.1", rx.port, avatar=a, hips_height=user_hips)
        for depth in (0.0, 0.3):
            out.send(make_frame(root=(0.4, user_hips - depth, -0.2)))
        got = [vmc_pose(p) for p in rx.wait_for(2)]
    s = a.hips_height / user_hips
    for (root, bones), depth in zip(got, (0.0, 0.3)):
        for n, b in bones.items():
            np.testing.assert_allclose(b[:3], a.local_pos[a.bones[n]], atol=1e-5)
        pos, _, _ = receiver_fk(path, "0.x", np.array(root), {n: np.array(b) for n, b in bones.items()})
        np.testing.assert_allclose(pos["Hips"], s * np.array([0.4, user_hips - depth, 0.2]), atol=1e-5)
    assert got[0][0][1] == pytest.approx(0.0, abs=1e-5)  # standing: the model's root on the floor
    assert "UpperChest" in got[0][1]
    omit = VMCOutput("127.0.0.1", 9, avatar=a, upper_chest="omit")
    assert "UpperChest" not in omit.poser.names and "UpperChest" in a.bones
