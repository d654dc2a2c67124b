"""Re-express a canonical motion as another rig's BVH file (for tests/test_retarget*.py).

A rig renames the joints, adds joints in between (still, twisting about their bone, or
bending), leaves (fingers, end joints), and chooses its zero pose and local axes, unit,
frame rate and up axis. The file is written with ``tracker_daemon.motion.bvh.write_bvh``,
so reading it back and retargeting it must give the canonical motion again.

Each source joint k has a T-pose frame F_k (where its axes point, canonical world, when the
body stands in the canonical T-pose); its world rotation is W C F_k with C the rotation of
the canonical joint it moves with and W the turn from the canonical world to the file's;
its offset is F_parent^-1 (its T-pose position - its parent's).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import (
    JOINT_INDEX,
    JOINT_NAMES,
    PARENTS,
    Skeleton,
)
from tracker_daemon.motion.bvh import write_bvh
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import CanonicalMotion, builtin_map

X, Y, Z = np.eye(3)
LIMBS = {"arm": ("Shoulder", "UpperArm", "LowerArm", "Hand"), "leg": ("UpperLeg", "LowerLeg", "Foot", "Toes")}


@dataclass
class Extra:
    """A joint inserted on the bone into canonical joint ``child``, ``at`` of the way along."""
    name: str
    child: str
    at: float = 0.5
    motion: str = "still"  # still | twist (about its bone) | bend (across it)


@dataclass
class Leaf:
    """A joint below canonical joint ``parent`` that moves with it (a finger, an end joint)."""
    name: str
    parent: str
    offset: tuple[float, float, float]  # metres, canonical T-pose


@dataclass
class Rig:
    name: str
    names: dict[str, str]  # canonical -> name (a canonical joint missing here is not in the file)
    extras: list[Extra] = field(default_factory=list)
    leaves: list[Leaf] = field(default_factory=list)
    rest: str = "tpose"  # tpose | apose | arms_down | arms_down_legs_splayed | bandai_axes | axes
    axes_seed: int = 0
    unit: float = 0.01  # metres per file unit
    fps: float | None = None
    up: str = "Y"  # Y | Z
    order: str = "zxy"
    toes_end_site: bool = False  # no toe joints: the foot's End Site is where the toes are
    pelvis: str | None = None  # a still joint on the hips that both thighs hang from (DAZ Genesis)


def sided(left: dict[str, str], centre: dict[str, str], left_word: str, right_word: str) -> dict[str, str]:
    """Canonical -> name for both sides from the left side's names (``left_word`` replaced)."""
    out = dict(centre)
    for part, n in left.items():
        out["Left" + part] = n
        out["Right" + part] = n.replace(left_word, right_word)
    return out


def _rest_frames(rig: Rig) -> dict[str, np.ndarray]:
    """F per canonical joint (canonical world, Y up), before the file's up axis."""
    F = {n: quat.identity() for n in JOINT_NAMES}
    if rig.rest == "bandai_axes":
        bmap = builtin_map()
        return {n: bmap.tpose_rotations[n].copy() for n in JOINT_NAMES}
    if rig.rest == "axes":
        return _axis_frames(np.random.default_rng(rig.axes_seed))
    for side, sx in (("Left", 1.0), ("Right", -1.0)):
        arm = {"apose": np.array([sx * np.cos(np.radians(45)), -np.sin(np.radians(45)), 0.0]),
               "arms_down": -Y, "arms_down_legs_splayed": -Y}.get(rig.rest)
        if arm is not None:
            r = quat.between(arm, sx * X)  # turns the rest's arm up into the T-pose
            for part in LIMBS["arm"][1:]:
                F[side + part] = r
        if rig.rest == "arms_down_legs_splayed":
            leg = np.array([sx * np.sin(np.radians(20)), -np.cos(np.radians(20)), 0.0])
            r = quat.between(leg, -Y)
            for part in LIMBS["leg"]:
                F[side + part] = r
    return F


def _axis_frames(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Rotated local axes: every chain's first joint has its local +Y along its bone and a random
    quarter turn about it; the joints down the chain share their parent's axes (the usual joint
    orient of such rigs). The zero pose is then no person at all."""
    bone = {"Hips": Y, "Spine": Y, "Chest": Y, "Neck": Y, "LeftShoulder": X, "RightShoulder": -X,
            "LeftUpperArm": X, "RightUpperArm": -X, "LeftUpperLeg": -Y, "RightUpperLeg": -Y,
            "LeftFoot": Z, "RightFoot": Z}
    F = {}
    for n in JOINT_NAMES:
        if n in bone:
            base = quat.between(Y, bone[n]) if not np.allclose(Y, -bone[n]) else quat.from_axis_angle(Z, np.pi)
            F[n] = quat.mul(quat.from_axis_angle(bone[n], np.radians(90.0 * rng.integers(4))), base)
        else:
            F[n] = F[JOINT_NAMES[PARENTS[JOINT_INDEX[n]]]]
    return F


def express(motion: CanonicalMotion, rig: Rig, path: Path) -> Path:
    """Write ``motion`` as ``rig``'s BVH file at ``path``; returns ``path``."""
    if rig.fps is not None and not np.isclose(rig.fps, motion.fps):
        motion = resample(motion, rig.fps)
    W = quat.from_axis_angle(X, np.pi / 2) if rig.up == "Z" else quat.identity()  # canonical -> file world
    F0 = _rest_frames(rig)
    # A Z-up rig stands along Z in its zero pose: its axes are the file world's.
    F = {n: quat.mul(quat.conj(W), q) for n, q in F0.items()}
    pos, rot = motion.world()
    tpose = Skeleton(offsets=motion.offsets).rest_positions()  # the zero-rotation pose the BVH's offsets draw
    T = motion.n_frames
    t = np.arange(T) / motion.fps

    names: list[str] = []
    parents: list[int] = []
    frames: list[np.ndarray] = []  # F per source joint
    grot: list[np.ndarray] = []  # world rotation per source joint (T, 4), file world
    tpos: list[np.ndarray] = []  # T-pose position (canonical world, metres)
    index: dict[str, int] = {}

    def add(name: str, parent: int, frame: np.ndarray, g: np.ndarray, p: np.ndarray) -> int:
        names.append(name)
        parents.append(parent)
        frames.append(frame)
        grot.append(g)
        tpos.append(p)
        return len(names) - 1

    for j, cname in enumerate(JOINT_NAMES):
        if cname not in rig.names:
            continue
        p = PARENTS[j]
        parent = index[JOINT_NAMES[p]] if p >= 0 else -1
        if rig.pelvis and cname.endswith("UpperLeg"):
            if rig.pelvis not in index:
                hips = JOINT_INDEX["Hips"]
                index[rig.pelvis] = add(rig.pelvis, parent, F["Hips"], quat.mul(quat.mul(W, rot[:, hips]), F["Hips"]),
                                        tpose[hips])
            parent = index[rig.pelvis]
        for e in (e for e in rig.extras if e.child == cname):
            bone = tpose[j] - tpose[p]
            c_parent = rot[:, p]
            if e.motion == "twist":
                c_parent = quat.mul(c_parent, quat.from_axis_angle(np.broadcast_to(bone, (T, 3)),
                                                                   np.radians(35.0) * np.sin(2 * np.pi * 0.7 * t)))
            elif e.motion == "bend":
                across = np.cross(bone, Z if abs(bone @ Z) < 0.9 * np.linalg.norm(bone) else X)
                c_parent = quat.mul(c_parent, quat.from_axis_angle(np.broadcast_to(across, (T, 3)),
                                                                   np.radians(12.0) * np.sin(2 * np.pi * 0.5 * t)))
            parent = add(e.name, parent, F[JOINT_NAMES[p]], quat.mul(quat.mul(W, c_parent), F[JOINT_NAMES[p]]),
                         tpose[p] + e.at * bone)
        index[cname] = add(rig.names[cname], parent, F[cname], quat.mul(quat.mul(W, rot[:, j]), F[cname]), tpose[j])
    for leaf in rig.leaves:
        j = JOINT_INDEX[leaf.parent]
        add(leaf.name, index[leaf.parent], F[leaf.parent], quat.mul(quat.mul(W, rot[:, j]), F[leaf.parent]),
            tpose[j] + np.array(leaf.offset))

    n = len(names)
    local = np.empty((T, n, 4))
    offsets = np.zeros((n, 3))
    for k in range(n):
        pk = parents[k]
        if pk < 0:
            local[:, k] = grot[k]
        else:
            local[:, k] = quat.mul(quat.conj(grot[pk]), grot[k])
            offsets[k] = quat.rotate(quat.conj(frames[pk]), tpos[k] - tpos[pk]) / rig.unit
    end_sites = {}
    if rig.toes_end_site:
        for side in ("Left", "Right"):
            foot = JOINT_INDEX[side + "Foot"]
            end = quat.rotate(quat.conj(F[side + "Foot"]), tpose[JOINT_INDEX[side + "Toes"]] - tpose[foot])
            end_sites[index[side + "Foot"]] = end / rig.unit
    root = quat.rotate(W, pos[:, 0]) / rig.unit
    write_bvh(path, names, np.array(parents), offsets, local, root, 1.0 / motion.fps, order=rig.order,
              end_sites=end_sites)
    return path


def file_world(path: Path, unit: float, up: str = "Y") -> dict[str, np.ndarray]:
    """World positions (metres, canonical Y up) of every joint of a written file, by name."""
    from tracker_daemon.kinematics import fk
    from tracker_daemon.motion.bvh import read_bvh

    m = read_bvh(path)
    g_pos, _ = fk.forward_kinematics(m.rotations, m.positions[:, 0] * unit, m.positions * unit, m.parents)
    if up == "Z":
        g_pos = quat.rotate(quat.from_axis_angle(X, -np.pi / 2), g_pos)
    return {n: g_pos[:, i] for i, n in enumerate(m.names)}
