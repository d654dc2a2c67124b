"""The canonical skeleton, defined once for the whole project.

Axes: metres, right-handed, Y up (OpenVR's axes). The avatar's zero-rotation
pose is a T-pose facing +Z, with +X on the avatar's left (the Bandai mocap's
own convention, so the mocap needs no rotation, only cm -> m). Unity sees the
same avatar facing +Z with its left on -X (see ``tracker_daemon/outputs``).

Joint names are Unity's humanoid bone names; the VMC protocol speaks them.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracker_daemon.kinematics import quat

JOINT_NAMES: tuple[str, ...] = (
    "Hips", "Spine", "Chest", "Neck", "Head",
    "LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand",
    "RightShoulder", "RightUpperArm", "RightLowerArm", "RightHand",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToes",
    "RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToes",
)
PARENTS = np.array([-1, 0, 1, 2, 3, 2, 5, 6, 7, 2, 9, 10, 11, 0, 13, 14, 15, 0, 17, 18, 19])
N_JOINTS = len(JOINT_NAMES)
JOINT_INDEX = {n: i for i, n in enumerate(JOINT_NAMES)}

# The paper's six sparse joints, in the paper's order: root first.
SPARSE_JOINT_NAMES: tuple[str, ...] = ("Hips", "LeftToes", "RightToes", "Head", "LeftHand", "RightHand")
SPARSE_JOINTS = np.array([JOINT_INDEX[n] for n in SPARSE_JOINT_NAMES])
ROOT = 0

# The four limbs the learned IK owns (root of the chain first, end-effector last).
# The spine (Hips..Head) belongs to no limb: IK never overrides it.
LIMB_CHAINS: dict[str, tuple[int, ...]] = {
    "left_arm": tuple(JOINT_INDEX[n] for n in ("LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand")),
    "right_arm": tuple(JOINT_INDEX[n] for n in ("RightShoulder", "RightUpperArm", "RightLowerArm", "RightHand")),
    "left_leg": tuple(JOINT_INDEX[n] for n in ("LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToes")),
    "right_leg": tuple(JOINT_INDEX[n] for n in ("RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToes")),
}
SPINE_JOINTS = tuple(JOINT_INDEX[n] for n in ("Hips", "Spine", "Chest", "Neck", "Head"))
END_EFFECTORS = tuple(chain[-1] for chain in LIMB_CHAINS.values())


def _mirror_name(n: str) -> str:
    if n.startswith("Left"):
        return "Right" + n[4:]
    if n.startswith("Right"):
        return "Left" + n[5:]
    return n


# MIRROR[j] is the joint that j becomes under a left/right mirror (x -> -x).
MIRROR = np.array([JOINT_INDEX[_mirror_name(n)] for n in JOINT_NAMES])

# Reference T-pose offsets (metres): the mean over the Bandai Namco actors after
# retargeting (tracker_daemon/motion/retarget.py). Each row is the joint's
# translation in its parent's frame; in the T-pose all frames are world-aligned.
REFERENCE_OFFSETS = np.array([
    [0.0, 0.0, 0.0],
    [0.0, 0.157357, 0.0],
    [0.0, 0.089846, -0.004062],
    [0.0, 0.163773, 0.0],
    [0.0, 0.064567, 0.0],
    [0.049804, 0.129942, -0.002427],
    [0.053481, 0.0, 0.0],
    [0.243286, 0.0, 0.0],
    [0.222916, 0.0, 0.0],
    [-0.049804, 0.129945, -0.002427],
    [-0.053481, 0.0, 0.0],
    [-0.243289, 0.0, 0.0],
    [-0.222915, 0.0, 0.0],
    [0.064694, -0.021925, 0.0],
    [0.0, -0.390811, 0.0],
    [0.0, -0.409854, 0.0],
    [0.0, 0.0, 0.117543],
    [-0.064694, -0.021925, 0.0],
    [0.0, -0.390811, 0.0],
    [0.0, -0.409854, 0.0],
    [0.0, 0.0, 0.117543],
])


# The T-pose a user stands in for calibration, as local rotations: the canonical rest (every frame
# world-aligned, above) except the feet, which stand flat the way the mocap stands. In the canonical
# rest the ankle -> toes bone is level, which no standing foot is: on the floor, the Bandai Namco
# frames pitch the foot 40.5 degrees down (ankle above the ball of the foot) and the toes joint 23.4
# (medians over the planted frames, toes still and at their lowest, of 46 feet of `normal`-style
# clips in ../shared; interquartile ranges 39.7-41.6 and 23.0-24.9). The model learned feet like
# that, so the calibration and `synth` stand in them too: a flat T-pose foot then reads as the
# network's flat foot, not as one 23 degrees off.
STANDING_FOOT_PITCH_DEG = 40.5
STANDING_TOES_PITCH_DEG = 23.4


def _pitch(deg: float) -> np.ndarray:
    h = np.radians(deg) / 2.0  # about +X: toes down for positive angles
    return np.array([np.cos(h), np.sin(h), 0.0, 0.0])


TPOSE_LOCAL = np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (N_JOINTS, 1))
for _side in ("Left", "Right"):
    TPOSE_LOCAL[JOINT_INDEX[_side + "Foot"]] = _pitch(STANDING_FOOT_PITCH_DEG)
    TPOSE_LOCAL[JOINT_INDEX[_side + "Toes"]] = _pitch(STANDING_TOES_PITCH_DEG - STANDING_FOOT_PITCH_DEG)


@dataclass
class Skeleton:
    """A canonical-topology skeleton with its own bone offsets (a user, an actor)."""

    offsets: np.ndarray = field(default_factory=lambda: REFERENCE_OFFSETS.copy())
    names: tuple[str, ...] = JOINT_NAMES
    parents: np.ndarray = field(default_factory=lambda: PARENTS.copy())

    def __post_init__(self) -> None:
        self.offsets = np.asarray(self.offsets, dtype=float)
        if self.offsets.shape != (len(self.names), 3):
            raise ValueError(f"skeleton offsets must be ({len(self.names)}, 3), got {self.offsets.shape}")

    def tpose_positions(self) -> np.ndarray:
        """World joint positions (J, 3) of the T-pose (``TPOSE_LOCAL``: the feet flat) with the
        root at the origin."""
        return self.tpose()[0]

    def rest_positions(self) -> np.ndarray:
        """World joint positions (J, 3) of the canonical rest (every local rotation identity, the feet
        level), root at the origin: the offsets summed along each chain."""
        pos = np.zeros((len(self.names), 3))
        for j, p in enumerate(self.parents):
            if p >= 0:
                pos[j] = pos[p] + self.offsets[j]
        return pos

    def tpose(self) -> tuple[np.ndarray, np.ndarray]:
        """World joint positions (J, 3) and rotations (J, 4) of the T-pose, root at the origin
        facing +Z: the pose the calibration takes the user to stand in."""
        n = len(self.names)
        pos, rot = np.zeros((n, 3)), np.zeros((n, 4))
        rot[0] = (1.0, 0.0, 0.0, 0.0)
        for j, p in enumerate(self.parents):
            if p >= 0:
                pos[j] = pos[p] + quat.rotate(rot[p], self.offsets[j])
                rot[j] = quat.mul(rot[p], TPOSE_LOCAL[j])
        return pos, rot

    def bone_lengths(self) -> np.ndarray:
        return np.linalg.norm(self.offsets, axis=-1)

    def height(self) -> float:
        """Standing T-pose height from the lower toe... to the head joint (m)."""
        p = self.tpose_positions()
        return float(p[:, 1].max() - p[:, 1].min())


def canonical_skeleton() -> Skeleton:
    return Skeleton()
