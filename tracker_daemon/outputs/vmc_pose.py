"""What the VMC output puts in ``/VMC/Ext/Root/Pos`` and each ``/VMC/Ext/Bone/Pos``, in Unity's axes.

Rotations. A bone's normalized world rotation (relative to a T-pose whose bone frames are all
world-aligned, the canonical skeleton's and a VRM 0.x model's convention) is
``N = S W M`` (:func:`~tracker_daemon.outputs.unity.to_unity_world_quat`). Without an avatar the
daemon sends exactly that convention: Hips ``N``, the others their local ``M L M``. With an avatar
(``--avatar FILE.vrm``) each bone's raw rest rotation G (model root frame) is taken into account:
the posed raw bone is ``N G``, and relative to its parent node ``ap`` (whose nearest driven
ancestor ``a`` carries it rigidly) the local rotation is ``G_ap^-1 N_a^-1 N G``. A model's bone
that the canonical skeleton lacks (UpperChest) follows its canonical parent (N of the Chest).

Positions (``bone_positions``), for a receiver that applies bone positions (EVMC4U's
BonePositionSynchronize, on by default) and one that does not, alike:

- ``none`` (default): every bone position is a rest offset (the avatar's own, or without one
  the calibrated user's), and the root object carries the whole translation: room-scale
  motion and the hips' height change (a crouch). The Hips' rest offset plus the root is the
  hips' true place, so both kinds of receiver see the same body and crouch.
- ``hips``: the root stays on the floor under the hips; the Hips' position carries the hips'
  height. A receiver that ignores bone positions loses the crouch.
- ``all``: as ``hips``, and every other bone carries the user's own bone lengths (the body
  exactly as reconstructed; with an avatar, expressed in its bone frames).

With an avatar, ``none`` and ``hips`` scale the translation by the avatar's hip height over
the user's (a smaller avatar takes smaller steps, so its feet stay planted).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, JOINT_NAMES
from tracker_daemon.outputs.avatar import Avatar
from tracker_daemon.outputs.unity import (
    to_unity_offset,
    to_unity_position,
    to_unity_quat,
    to_unity_world_quat,
)

BONE_POSITIONS = ("none", "hips", "all")
UPPER_CHEST = ("auto", "omit")
# Fallback ankle height (m) for the user's standing hip height when the session gives none: the canonical
# skeleton's Foot joint is the ankle, so the standing Hips stand this much above the leg's length.
ANKLE_HEIGHT_M = 0.07
_LEG = [JOINT_INDEX[n] for n in ("LeftUpperLeg", "LeftLowerLeg", "LeftFoot")]
_HIPS = 0
# to_unity_quat (M R M: x, -y, -z, w) and to_unity_world_quat (S R M: -z, w, -x, y) as a gather and signs
_LOCAL_ORDER, _LOCAL_SIGN = np.array([1, 2, 3, 0]), np.array([1.0, -1.0, -1.0, 1.0])
_WORLD_ORDER, _WORLD_SIGN = np.array([3, 0, 1, 2]), np.array([-1.0, 1.0, -1.0, 1.0])
_BODY = np.array([-1.0, 1.0, 1.0])  # to_unity_offset


def standing_hips_height(offsets: np.ndarray) -> float:
    """The user's standing hip height estimated from the skeleton: leg length plus an ankle."""
    return float(-np.sum(np.asarray(offsets, dtype=float)[_LEG, 1]) + ANKLE_HEIGHT_M)


@dataclass
class VMCPose:
    """One frame for the wire: the root (position, x y z w) and the bones (names, (K, 7) rows)."""

    root_position: np.ndarray
    root_rotation: np.ndarray
    names: tuple[str, ...]
    bones: np.ndarray  # (K, 7): local position (3), local rotation x y z w (4)


class VMCPoser:
    """Turns frames into VMC bones for one receiver's model (the canonical T-pose, or an avatar)."""

    def __init__(self, avatar: Avatar | None = None, bone_positions: str = "none", upper_chest: str = "auto",
                 root: str = "floor", hips_height: float | None = None) -> None:
        if bone_positions not in BONE_POSITIONS:
            raise ValueError(f"vmc: bone_positions must be one of {', '.join(BONE_POSITIONS)}, got {bone_positions!r}")
        if upper_chest not in UPPER_CHEST:
            raise ValueError(f"vmc: upper_chest must be one of {', '.join(UPPER_CHEST)}, got {upper_chest!r}")
        if root not in ("floor", "origin"):
            raise ValueError(f"vmc: root must be one of floor, origin, got {root!r}")
        if root == "origin" and bone_positions == "none":
            raise ValueError("vmc: root 'origin' puts the translation in the Hips: use bone_positions hips or all")
        if hips_height is not None and not (np.isfinite(hips_height) and 0.2 < float(hips_height) < 3.0):
            raise ValueError(f"vmc: hips_height must be a standing hip height in metres, got {hips_height!r}")
        self.avatar = avatar
        self.mode = bone_positions
        self.root_mode = root
        self.hips_height = None if hips_height is None else float(hips_height)
        self._standing: tuple[tuple, float] | None = None  # (offsets, standing_hips_height of them)
        if avatar is None:
            self.names = JOINT_NAMES
            self._joint = np.arange(len(JOINT_NAMES))
        else:
            self._plan_avatar(avatar, upper_chest)

    # -- the avatar's bones, once
    def _plan_avatar(self, a: Avatar, upper_chest: str) -> None:
        driven = [b for b in ("Hips", "Spine", "Chest", "UpperChest", "Neck", "Head") + JOINT_NAMES[5:]
                  if b in a.bones and (b != "UpperChest" or upper_chest == "auto")]
        node_to_bone = {a.bones[b]: k for k, b in enumerate(driven)}
        self.names = tuple(driven)
        self._joint = np.array([JOINT_INDEX["Chest" if b == "UpperChest" else b] for b in driven])
        anc = np.full(len(driven), -1, dtype=int)
        g_ap_inv = np.tile([1.0, 0.0, 0.0, 0.0], (len(driven), 1))
        ap_pos = np.zeros((len(driven), 3))
        for k, b in enumerate(driven):
            n = a.bones[b]
            ap = int(a.parents[n])
            if ap >= 0:
                g_ap_inv[k] = quat.conj(a.world_rot[ap])
                ap_pos[k] = a.world_pos[ap]
            up = ap
            while up >= 0 and up not in node_to_bone:
                up = int(a.parents[up])
            anc[k] = node_to_bone.get(up, -1)
        self._anc = anc
        self._g_ap_inv = g_ap_inv
        self._ap_pos = ap_pos
        self._g = np.stack([a.world_rot[a.bones[b]] for b in driven])
        self._rest_pos = np.stack([a.local_pos[a.bones[b]] for b in driven])
        self._hips_rest_world = a.world_pos[a.bones["Hips"]].copy()

    def user_hips_height(self, offsets: np.ndarray) -> float:
        if self.hips_height is not None:
            return self.hips_height
        a = np.asarray(offsets, dtype=float)
        key = (a.shape, a.tobytes())  # (the same skeleton every frame: estimated once)
        if self._standing is None or self._standing[0] != key:
            self._standing = (key, standing_hips_height(offsets))
        return self._standing[1]

    # -- per frame
    def pose(self, local: np.ndarray, world_rot: np.ndarray, hips_pos: np.ndarray, offsets: np.ndarray,
             world_pos: np.ndarray) -> VMCPose:
        if self.avatar is None and self.mode == "none":
            return self._canonical_pose(local, world_rot, hips_pos, offsets)
        hips_u = to_unity_position(hips_pos)
        h_user = self.user_hips_height(offsets)
        if self.avatar is None:
            rot = to_unity_quat(local)
            rot[_HIPS] = to_unity_world_quat(world_rot[_HIPS])
            pos = to_unity_offset(offsets)
            rest_hips = np.array([0.0, h_user, 0.0])
            root, pos[_HIPS] = self._split_hips(hips_u, 1.0, rest_hips, np.zeros(3), np.array([1.0, 0, 0, 0]))
            return VMCPose(root, np.array([0.0, 0.0, 0.0, 1.0]), self.names, np.concatenate([pos, rot], axis=-1))

        n = to_unity_world_quat(world_rot[self._joint])[..., [3, 0, 1, 2]]  # normalized world, w x y z (Unity)
        n_anc = np.where((self._anc >= 0)[:, None], n[np.maximum(self._anc, 0)], np.array([1.0, 0.0, 0.0, 0.0]))
        local_raw = quat.mul(self._g_ap_inv, quat.mul(quat.conj(n_anc), quat.mul(n, self._g)))
        rot = local_raw[..., [1, 2, 3, 0]]
        if self.mode == "all":
            # the user's bone vectors, world (Unity), into each bone's parent frame (posed: N_a G_ap)
            wp_u = to_unity_position(world_pos[self._joint])
            anc_p = np.where((self._anc >= 0)[:, None], wp_u[np.maximum(self._anc, 0)], wp_u)
            frame = quat.conj(quat.mul(n_anc, quat.conj(self._g_ap_inv)))
            pos = quat.rotate(frame, wp_u - anc_p)
            scale = 1.0
        else:
            pos = self._rest_pos.copy()
            scale = self.avatar.hips_height / h_user
        hips_k = 0  # Hips is always the first driven bone
        root, pos[hips_k] = self._split_hips(hips_u, scale, self._hips_rest_world, self._ap_pos[hips_k],
                                             quat.conj(self._g_ap_inv[hips_k]))
        return VMCPose(root, np.array([0.0, 0.0, 0.0, 1.0]), self.names, np.concatenate([pos, rot], axis=-1))

    def _canonical_pose(self, local: np.ndarray, world_rot: np.ndarray, hips_pos: np.ndarray,
                        offsets: np.ndarray) -> VMCPose:
        """:meth:`pose` without an avatar, bone positions ``none`` (the default), in a few whole-array
        steps: the same floats (sign flips and gathers are exact; x - 0.0 is x)."""
        h_user = self.user_hips_height(offsets)
        bones = np.empty((len(self.names), 7))
        np.multiply(offsets, _BODY, out=bones[:, :3])
        np.multiply(local[:, _LOCAL_ORDER], _LOCAL_SIGN, out=bones[:, 3:])
        np.multiply(world_rot[_HIPS, _WORLD_ORDER], _WORLD_SIGN, out=bones[_HIPS, 3:])
        bones[_HIPS, :3] = (0.0, h_user, 0.0)  # the Hips' rest offset; the root carries the rest
        x, y, z = np.asarray(hips_pos, dtype=float).reshape(3).tolist()
        root = np.array([x, y - h_user, -z])  # to_unity_position(hips) - rest hips
        return VMCPose(root, np.array([0.0, 0.0, 0.0, 1.0]), self.names, bones)

    def _split_hips(self, hips_u: np.ndarray, scale: float, rest_hips_world: np.ndarray, ap_pos: np.ndarray,
                    ap_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(root position, Hips local position) so that the Hips land at ``scale * hips_u``."""
        target = scale * hips_u
        if self.mode == "none":  # the Hips keep their rest offset; the root moves
            return target - rest_hips_world, (rest_hips_world - ap_pos if self.avatar is None
                                              else self.avatar.local_pos[self.avatar.bones["Hips"]].copy())
        root = np.zeros(3) if self.root_mode == "origin" else np.array([target[0], 0.0, target[2]])
        return root, quat.rotate(quat.conj(ap_rot), target - root - ap_pos)
