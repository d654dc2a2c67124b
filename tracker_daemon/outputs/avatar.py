"""A VRM avatar's skeleton (VRM 0.x and 1.0): its humanoid bone map and rest pose, in Unity's axes.

``--avatar FILE.vrm`` makes the VMC output speak to that model: rotations in the model's own
(raw, non-normalized) bone frames and positions in its own proportions (see
:mod:`tracker_daemon.outputs.vmc_pose`). The file is a glTF binary read with pygltflib
(``pip install 'sparseposer-daemon[avatar]'``); only the node tree and the humanoid extension
are used (meshes, textures and expressions are not read).

Axes. A receiver loads the model the way UniVRM does (EVMC4U, VSeeFace and VNyan are built on
it), which turns the glTF's right-handed axes into Unity's by negating one axis: Z for VRM 0.x
(whose models face -Z in the file) and X for VRM 1.0 (whose models face +Z, the glTF front).
Both then face +Z in Unity with their left on -X. Every rest transform here is already in
those Unity axes: positions ``C t``, rotations ``C R C`` with C the negated axis.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracker_daemon.kinematics import quat

log = logging.getLogger(__name__)

# The VRM humanoid bones the daemon drives: the 21 canonical joints (Unity's names) and UpperChest,
# which the canonical skeleton lacks (it follows the Chest). VRM names are Unity's, lower camel case.
DRIVEN_BONES: tuple[str, ...] = (
    "Hips", "Spine", "Chest", "UpperChest", "Neck", "Head",
    "LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand",
    "RightShoulder", "RightUpperArm", "RightLowerArm", "RightHand",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "LeftToes",
    "RightUpperLeg", "RightLowerLeg", "RightFoot", "RightToes",
)
# Required by VRM 1.0 (VRMC_vrm humanoid; VRM 0.x requires these too, plus chest and neck).
REQUIRED_BONES: tuple[str, ...] = (
    "Hips", "Spine", "Head",
    "LeftUpperArm", "LeftLowerArm", "LeftHand", "RightUpperArm", "RightLowerArm", "RightHand",
    "LeftUpperLeg", "LeftLowerLeg", "LeftFoot", "RightUpperLeg", "RightLowerLeg", "RightFoot",
)

# glTF -> Unity, as UniVRM imports each version: (position sign, quaternion w x y z sign).
_AXES = {
    "0": (np.array([1.0, 1.0, -1.0]), np.array([1.0, -1.0, -1.0, 1.0])),  # negate Z
    "1": (np.array([-1.0, 1.0, 1.0]), np.array([1.0, 1.0, -1.0, -1.0])),  # negate X
}


class AvatarError(ValueError):
    """An avatar file that cannot be used; ``str`` is one line naming the file."""


@dataclass
class Avatar:
    """A VRM model's skeleton in Unity's axes, relative to the model's root object."""

    path: str
    version: str  # "0.x" or "1.0"
    title: str
    bones: dict[str, int]  # Unity humanoid name -> node index (the driven bones the model has)
    parents: np.ndarray  # (N,) node -> parent node, -1 for a scene root
    local_pos: np.ndarray  # (N, 3) rest localPosition
    local_rot: np.ndarray  # (N, 4) rest localRotation, w x y z (Unity axes)
    world_pos: np.ndarray  # (N, 3) rest position, model root frame
    world_rot: np.ndarray  # (N, 4) rest rotation, model root frame

    def node(self, bone: str) -> int:
        return self.bones[bone]

    @property
    def hips_height(self) -> float:
        """The rest Hips' height above the model's root (its feet stand on the root)."""
        return float(self.world_pos[self.bones["Hips"], 1])

    def rotated_rest_bones(self) -> list[str]:
        """The driven bones whose rest rotation is not identity (raw, non-normalized bones)."""
        out = []
        for b, n in self.bones.items():
            if abs(abs(float(self.world_rot[n, 0])) - 1.0) > 1e-6:
                out.append(b)
        return out


def _node_trs(node) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A glTF node's translation, rotation (w x y z) and scale, from TRS or its matrix."""
    if node.matrix is not None and len(node.matrix) == 16:
        m = np.asarray(node.matrix, dtype=float).reshape(4, 4).T  # glTF stores column-major
        t = m[:3, 3].copy()
        basis = m[:3, :3]
        s = np.linalg.norm(basis, axis=0)
        r = basis / np.where(s > 1e-12, s, 1.0)
        if np.linalg.det(r) < 0:  # a mirroring matrix: keep a rotation, flip one scale
            r[:, 0] = -r[:, 0]
            s[0] = -s[0]
        return t, quat.normalize(quat.from_matrix(r)), s
    t = np.asarray(node.translation if node.translation is not None else (0.0, 0.0, 0.0), dtype=float)
    x, y, z, w = node.rotation if node.rotation is not None else (0.0, 0.0, 0.0, 1.0)
    s = np.asarray(node.scale if node.scale is not None else (1.0, 1.0, 1.0), dtype=float)
    return t, quat.normalize(np.array([w, x, y, z], dtype=float)), s


def _human_bones(ext: dict, version: str, n_nodes: int, where: str) -> dict[str, int]:
    humanoid = ext.get("humanoid")
    if not isinstance(humanoid, dict):
        raise AvatarError(f"{where}: the VRM extension has no humanoid")
    raw = humanoid.get("humanBones")
    pairs: list[tuple[str, object]] = []
    if version == "1" and isinstance(raw, dict):
        pairs = [(str(k), (v or {}).get("node") if isinstance(v, dict) else None) for k, v in raw.items()]
    elif version == "0" and isinstance(raw, list):
        pairs = [(str(b.get("bone")), b.get("node")) for b in raw if isinstance(b, dict)]
    else:
        raise AvatarError(f"{where}: humanoid.humanBones is not a VRM {'1.0' if version == '1' else '0.x'} bone map")
    out: dict[str, int] = {}
    for name, node in pairs:
        unity = name[:1].upper() + name[1:]
        if unity not in DRIVEN_BONES:
            continue  # fingers, eyes, jaw: not driven, the receiver keeps their rest pose
        if isinstance(node, bool) or not isinstance(node, int) or not 0 <= node < n_nodes:
            raise AvatarError(f"{where}: humanoid bone {name!r} names node {node!r}, which does not exist")
        out[unity] = node
    return out


def load_avatar(path: str | Path) -> Avatar:
    """Read a VRM 0.x or 1.0 file. Raises :class:`AvatarError` (one line) for a file that is not a
    VRM, lacks required humanoid bones, or whose rest pose does not face +Z."""
    p = Path(path)
    where = str(p)
    try:
        from pygltflib import GLTF2
    except ImportError:
        raise AvatarError(f"{where}: reading a VRM needs pygltflib: pip install 'sparseposer-daemon[avatar]'") from None
    if p.is_dir():
        raise AvatarError(f"{where}: is a folder, not an avatar file (give the .vrm file itself)")
    if not p.is_file():
        raise AvatarError(f"{where}: no such avatar file")
    with open(p, "rb") as f:
        magic = f.read(4)
    if magic != b"glTF":
        raise AvatarError(f"{where}: not a VRM (a VRM is a glTF binary, which starts with 'glTF')")
    try:
        g = GLTF2().load_binary(str(p))
    except Exception as e:  # pygltflib raises whatever its parser meets; the user gets one line
        raise AvatarError(f"{where}: not a readable glTF binary ({type(e).__name__}: {e})") from None
    exts = g.extensions or {}
    if "VRMC_vrm" in exts:
        version, ext = "1", exts["VRMC_vrm"]
    elif "VRM" in exts:
        version, ext = "0", exts["VRM"]
    else:
        raise AvatarError(f"{where}: a glTF file but not a VRM (no VRMC_vrm or VRM extension)")
    if not isinstance(ext, dict):
        raise AvatarError(f"{where}: the VRM extension is not an object")
    nodes = g.nodes or []
    bones = _human_bones(ext, version, len(nodes), where)
    missing = [b for b in REQUIRED_BONES if b not in bones]
    if missing:
        names = ", ".join(b[:1].lower() + b[1:] for b in missing)
        raise AvatarError(f"{where}: the VRM humanoid lacks required bones: {names}")

    n = len(nodes)
    parents = np.full(n, -1, dtype=int)
    for i, node in enumerate(nodes):
        for c in node.children or []:
            if 0 <= c < n:
                parents[c] = i
    pos_sign, quat_sign = _AXES[version]
    local_pos, local_rot, local_scale = np.zeros((n, 3)), np.zeros((n, 4)), np.ones((n, 3))
    for i, node in enumerate(nodes):
        t, r, s = _node_trs(node)
        local_pos[i], local_rot[i], local_scale[i] = t * pos_sign, r * quat_sign, np.abs(s)
    world_pos, world_rot = _rest_world(parents, local_pos, local_rot, local_scale, where)

    avatar = Avatar(path=where, version="1.0" if version == "1" else "0.x", title=_title(ext, version) or p.stem,
                    bones=bones, parents=parents, local_pos=local_pos, local_rot=local_rot,
                    world_pos=world_pos, world_rot=world_rot)
    _check_rest(avatar, where)
    log.info("avatar %s: VRM %s, %d driven bones (%d with rotated rest), hips %.2f m", where, avatar.version,
             len(bones), len(avatar.rotated_rest_bones()), avatar.hips_height)
    return avatar


def _title(ext: dict, version: str) -> str:
    meta = ext.get("meta")
    if not isinstance(meta, dict):
        return ""
    return str(meta.get("name" if version == "1" else "title") or "")


def _rest_world(parents: np.ndarray, lp: np.ndarray, lr: np.ndarray, ls: np.ndarray,
                where: str) -> tuple[np.ndarray, np.ndarray]:
    """Rest world transforms (model root frame) by walking the node tree (scale carried on positions)."""
    n = len(parents)
    wp, wr, ws = np.zeros((n, 3)), np.zeros((n, 4)), np.ones((n, 3))
    done = np.zeros(n, dtype=bool)
    for i in range(n):
        chain = []
        k = i
        while k >= 0 and not done[k]:
            chain.append(k)
            k = int(parents[k])
            if len(chain) > n:
                raise AvatarError(f"{where}: the node tree has a cycle")
        for k in reversed(chain):
            p = int(parents[k])
            if p < 0:
                wp[k], wr[k], ws[k] = lp[k], lr[k], ls[k]
            else:
                wp[k] = wp[p] + quat.rotate(wr[p], ws[p] * lp[k])
                wr[k] = quat.normalize(quat.mul(wr[p], lr[k]))
                ws[k] = ws[p] * ls[k]
            done[k] = True
    return wp, wr


def _check_rest(a: Avatar, where: str) -> None:
    """A VRM's rest pose is a T-pose facing +Z (in Unity): left leg and arm on -X, head above the hips."""
    wp = a.world_pos
    b = a.bones
    if not wp[b["Head"], 1] > wp[b["Hips"], 1] > 0.0:
        raise AvatarError(f"{where}: the rest pose is not standing (the head must be above the hips, the hips "
                          f"above the floor)")
    if not (wp[b["LeftUpperLeg"], 0] < wp[b["RightUpperLeg"], 0] and wp[b["LeftHand"], 0] < wp[b["RightHand"], 0]):
        raise AvatarError(f"{where}: the rest pose does not face +Z with the model's left on -X, as VRM "
                          f"{a.version} requires")
