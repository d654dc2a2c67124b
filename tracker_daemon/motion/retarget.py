"""Retarget any humanoid BVH onto the canonical skeleton.

With ``G_T[j]`` the world rotation of canonical joint ``j``'s source axes when the source
stands in the canonical T-pose, the canonical offsets are the source's seen in that T-pose
and the canonical world rotations are ``G_src[j] @ G_T[j]^-1``: world joint positions are
unchanged, every frame, while the canonical zero-rotation pose becomes the T-pose.

By default (no joint map, or a map that gives no ``axes``) everything is found from the file:
the joints by name and hierarchy (:mod:`tracker_daemon.motion.humanoid`), ``G_T`` from the
skeleton's geometry (:mod:`tracker_daemon.motion.rest_pose`), the unit from the body's size,
the up axis from a standing rest pose or the motion. A joint map may name any joint, the unit and
the up axis; a full map (``joint_maps/bandai.yaml``: every joint with its ``axes``) is used as written
(only a file whose up is not Y is stood up).
Source joints between two canonical ones are folded into the canonical parent; where their
turning makes that inexact, one warning names them and the error in millimetres.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import yaml

from tracker_daemon.files.yaml_loader import error_line, load_yaml, unknown_key
from tracker_daemon.kinematics import fk, quat
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS
from tracker_daemon.motion import axes
from tracker_daemon.motion.bvh import BVHMotion, read_bvh
from tracker_daemon.motion.humanoid import HumanoidMatch, SkeletonError, match_humanoid
from tracker_daemon.motion.rest_pose import (
    Alignment,
    align,
    detect_unit,
    rest_is_a_person,
    rest_positions,
    unit_doubt,
    up_turn,
)

log = logging.getLogger(__name__)

FOLD_WARN_MM = 1.0  # world joints kept to this, or a warning
_warned: set[str] = set()  # warnings already given (once per process, not per file)


class JointMapError(ValueError):
    pass


MAP_KEYS = ("name", "unit_scale", "up", "joints")
JOINT_KEYS = ("source", "axes")
UP_AXES = {f"{s}{a}": v * (1.0 if s != "-" else -1.0) for a, v in zip("XYZ", np.eye(3)) for s in ("", "+", "-")}


def _refuse_unknown(keys, known: tuple[str, ...], where: str) -> None:
    bad = unknown_key(keys, known)
    if bad is not None:
        raise JointMapError(f"{where}: unknown key {bad[0]!r} ({bad[1]})")


@dataclass
class JointMap:
    """``source_names``: canonical -> source joint, for all 21 joints or only those the
    automatic match should not choose; ``tpose_rotations``: canonical -> ``G_T`` when the
    map gives axes (then for all 21), else empty; ``unit_scale`` None: found from the body."""

    name: str
    unit_scale: float | None
    source_names: dict[str, str]
    tpose_rotations: dict[str, np.ndarray]
    source: str = ""
    up: np.ndarray | None = None  # the file's up axis (``up: Z``); None: found from the file

    @property
    def automatic(self) -> bool:
        return not self.tpose_rotations

    @classmethod
    def load(cls, path: str | Path) -> "JointMap":
        path = Path(path)
        try:
            doc = load_yaml(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise JointMapError(f"{path}: no such joint map") from None
        except UnicodeDecodeError as e:
            raise JointMapError(f"{path}: not UTF-8 text (byte {e.start}): save it as UTF-8") from None
        except yaml.YAMLError as e:
            where = f" {error_line(e)}:" if error_line(e) else ""
            raise JointMapError(f"{path}:{where} {getattr(e, 'problem', None) or 'not valid YAML'}") from None
        return cls.from_dict(doc, source=str(path))

    @classmethod
    def from_dict(cls, doc: dict, source: str = "<dict>") -> "JointMap":
        if not isinstance(doc, dict) or not isinstance(doc.get("joints") or {}, dict):
            raise JointMapError(f"{source}: a joint map is a table with a 'joints' table")
        _refuse_unknown(doc, MAP_KEYS, source)
        joints = doc.get("joints") or {}
        unknown = [str(n) for n in joints if n not in JOINT_NAMES]
        if unknown:
            raise JointMapError(f"{source}: unknown joint {unknown[0]!r} (the canonical joints: {', '.join(JOINT_NAMES)})")
        with_axes = [n for n, e in joints.items() if isinstance(e, dict) and e.get("axes") is not None]
        missing = [n for n in JOINT_NAMES if n not in joints]
        if with_axes and missing:
            raise JointMapError(f"{source}: joints missing from the map: {', '.join(missing)} (a map that gives "
                                "axes names every joint; leave axes out to have the rest pose found from the file)")
        names, rots = {}, {}
        for n, entry in joints.items():
            if isinstance(entry, str):
                entry = {"source": entry}
            if isinstance(entry, dict):
                _refuse_unknown(entry, JOINT_KEYS, f"{source}: joint {n}")
            if not isinstance(entry, dict) or not entry.get("source"):
                raise JointMapError(f"{source}: joint {n}: give the source joint's name ('{n}: NAME' or source: NAME)")
            names[n] = str(entry["source"])
            if with_axes:
                rots[n] = _parse_axes(entry.get("axes") or "+X +Y +Z", f"{source}: joint {n}")
        scale = doc.get("unit_scale")
        if scale is not None and not (isinstance(scale, (int, float)) and scale > 0):
            raise JointMapError(f"{source}: unit_scale must be a positive number (metres per file unit), found {scale!r}")
        up = doc.get("up")
        if up is not None and str(up).upper() not in UP_AXES:
            raise JointMapError(f"{source}: up must be an axis such as Y, Z or -Z (the file's up), found {up!r}")
        return cls(
            name=str(doc.get("name", Path(source).stem)),
            unit_scale=float(scale) if scale is not None else (1.0 if with_axes else None),
            source_names=names,
            tpose_rotations=rots,
            source=source,
            up=UP_AXES[str(up).upper()].copy() if up is not None else None,
        )


def _parse_axes(spec: str, where: str) -> np.ndarray:
    why = axes.problem(spec)
    if why:
        raise JointMapError(f"{where}: {why}")
    return axes.rotation(spec)


def builtin_map(name: str = "bandai") -> JointMap:
    ref = resources.files("tracker_daemon.motion") / "joint_maps" / f"{name}.yaml"
    with resources.as_file(ref) as p:
        return JointMap.load(p)


def auto_map() -> JointMap:
    """The automatic mode as a map: nothing given."""
    return JointMap(name="auto", unit_scale=None, source_names={}, tpose_rotations={}, source="automatic match")


@dataclass
class CanonicalMotion:
    """A motion on the canonical skeleton: local rotations, root path, offsets."""

    rotations: np.ndarray  # (T, J, 4) local
    root_positions: np.ndarray  # (T, 3) metres
    offsets: np.ndarray  # (J, 3) metres
    fps: float
    source: str = ""

    @property
    def n_frames(self) -> int:
        return self.rotations.shape[0]

    def world(self) -> tuple[np.ndarray, np.ndarray]:
        return fk.forward_kinematics(self.rotations, self.root_positions, self.offsets, PARENTS)


def retarget(motion: BVHMotion, joint_map: JointMap | None = None) -> CanonicalMotion:
    """``motion`` on the canonical skeleton; no map (or one without axes): automatic."""
    jm = joint_map or auto_map()
    roots = [motion.names[r] for r in np.flatnonzero(motion.parents < 0)]
    if len(roots) > 1:
        raise SkeletonError(f"{motion.source or 'BVH'}: {len(roots)} skeletons in one file (roots "
                            f"{', '.join(roots)}); a humanoid BVH has one")
    if not jm.automatic:
        try:
            src = np.array([motion.index(jm.source_names[n]) for n in JOINT_NAMES])
        except KeyError as e:
            raise JointMapError(f"{jm.source}: {e.args[0]}") from None
        for j, p in enumerate(PARENTS):  # canonical parents must be source ancestors (a map may skip joints)
            if p >= 0 and not _is_ancestor(motion.parents, src[p], src[j]):
                raise JointMapError(
                    f"{jm.source}: {jm.source_names[JOINT_NAMES[j]]} is not below "
                    f"{jm.source_names[JOINT_NAMES[p]]} in {motion.source}"
                )
        g_pos, g_rot = _source_world(motion, src, None, jm.unit_scale)
        g_t = np.stack([jm.tpose_rotations[n] for n in JOINT_NAMES])
        world, g_t = _full_map_up(motion, src, g_pos, g_rot, g_t, jm)
        return _canonical(motion, src, g_pos, g_rot, g_t, world, None)
    match = match_humanoid(motion, jm.source_names, jm.source)
    _check_chain(motion, match.source, match.virtual, jm)
    rest = rest_positions(motion, match)
    if jm.unit_scale is None:
        scale, unit = detect_unit(rest)
        doubt = unit_doubt(rest, scale)
        if doubt:
            log.warning("%s: lengths read as %s, which gives %s: set unit_scale in a joint map if that is wrong",
                        motion.source, unit, doubt)
        else:
            _once(f"unit {unit} {motion.names}", logging.INFO, "%s: lengths read as %s (set unit_scale in a joint map "
                  "to change)", motion.source, unit)
    else:
        scale = jm.unit_scale
    g_pos, g_rot = _source_world(motion, match.source, match.attach, scale)
    al = align(rest, g_pos, g_rot)
    _report(motion, match, al)
    if jm.up is not None:
        world = up_turn(jm.up)
    else:
        world = al.world
        _warn_up(motion, al.up_off_deg)
    out = _canonical(motion, match.source, g_pos, g_rot, al.tpose, world, (al.tpose, rest))
    _warn_mirrored(out)
    return out


def load_canonical(path: str | Path, joint_map: JointMap | None = None) -> CanonicalMotion:
    """Read a BVH file and retarget it (automatically without a map)."""
    return retarget(read_bvh(path), joint_map)


def _full_map_up(motion: BVHMotion, src: np.ndarray, g_pos: np.ndarray, g_rot: np.ndarray, g_t: np.ndarray,
                 jm: JointMap) -> tuple[np.ndarray | None, np.ndarray]:
    """A full map's turn of the file's world onto Y up, and its T-pose rotations in the canonical
    world. The up: the map's ``up``, else a standing rest pose's, else where the head is above the
    hips over the clip. Axes may be written as seen in a Z-up file: then the hips' axes put its up
    along Y, and they are turned with the world."""
    if jm.up is not None:
        world = up_turn(jm.up)
    else:
        rest = rest_positions(motion, HumanoidMatch(source=src, attach=np.zeros((len(JOINT_NAMES), 3))))
        h, hips = JOINT_NAMES.index("Head"), JOINT_NAMES.index("Hips")
        if rest_is_a_person(rest):
            world = up_turn(rest[h] - rest[hips])
        else:  # no standing rest pose to go by: the file's Y, as BVH has it (a clip lying down stays lying)
            world = None
            clip_up = _unit((g_pos[:, h] - g_pos[:, hips]).mean(axis=0))
            off = float(np.degrees(np.arccos(np.clip(clip_up[1], -1.0, 1.0))))
            if off > 45.0:
                log.warning("%s: the head is %.0f deg off the file's Y axis over the clip (lying down, or a file "
                            "whose up is another axis?): kept Y as up; set up: in the joint map if it is not",
                            motion.source, off)
    if world is None:
        return None, g_t
    hips_up = _unit(quat.rotate(g_rot[:, 0], quat.rotate(quat.conj(g_t[0]), np.array([0.0, 1.0, 0.0]))).mean(axis=0))
    if hips_up @ quat.rotate(quat.conj(world), np.array([0.0, 1.0, 0.0])) < np.cos(np.radians(45.0)):
        g_t = quat.mul(world[None], g_t)
    return world, g_t


def _warn_mirrored(m: CanonicalMotion) -> None:
    """A mirrored (left-handed) file keeps left as left and up as up, so the feet end up pointing
    backward: say so (the retargeting cannot tell it from a person walking backward on their heels)."""
    step = max(1, m.n_frames // 64)
    pos, rot = fk.forward_kinematics(m.rotations[::step], m.root_positions[::step], m.offsets, PARENTS)
    toes = [JOINT_NAMES.index(s + "Toes") for s in ("Left", "Right")]
    feet = [JOINT_NAMES.index(s + "Foot") for s in ("Left", "Right")]
    fwd = np.median(quat.rotate(quat.conj(rot[:, :1]), pos[:, toes] - pos[:, feet])[..., 2], axis=0)
    if np.all(fwd < 0):
        log.warning("%s: the toes point backward from the hips: a mirrored (left-handed) file? "
                    "Mirror it in the exporter, or check the joint names' sides", m.source)


def _warn_up(motion: BVHMotion, off_deg: float | None) -> None:
    if off_deg is not None:
        log.warning("%s: the clip's hips are %.0f deg off the rest pose's up on average (lying down, crawling?): "
                    "kept the rest pose's up; set up: in a joint map if the file's up is another axis",
                    motion.source, off_deg)


def _check_chain(motion: BVHMotion, src: np.ndarray, virtual: tuple[str, ...], jm: JointMap) -> None:
    """Each canonical joint's source below its canonical parent's (a joint map may name one off
    its chain); a joint the rig lacks sits on its parent's source."""
    for j, p in enumerate(PARENTS):
        if p < 0 or _is_ancestor(motion.parents, src[p], src[j]) or (src[p] == src[j] and JOINT_NAMES[j] in virtual):
            continue
        mapped = [n for n in (JOINT_NAMES[j], JOINT_NAMES[p]) if n in jm.source_names]
        where = f"{jm.source}: " if mapped else ""
        raise JointMapError(f"{where}{JOINT_NAMES[j]} {motion.names[src[j]]!r} is not below {JOINT_NAMES[p]} "
                            f"{motion.names[src[p]]!r} in {motion.source}")


# ---------------------------------------------------------------------------- the core


def _source_world(motion: BVHMotion, src: np.ndarray, attach: np.ndarray | None, s: float):
    g_pos, g_rot = fk.forward_kinematics(motion.rotations, motion.positions[:, 0] * s, motion.positions * s, motion.parents)
    g_pos = g_pos[:, src]
    g_rot = g_rot[:, src]
    virt = np.flatnonzero(np.any(attach != 0, axis=1)) if attach is not None else []
    if len(virt):
        g_pos[:, virt] += quat.rotate(g_rot[:, virt], attach[virt] * s)
    return g_pos, g_rot


def _canonical(motion: BVHMotion, src: np.ndarray, g_pos: np.ndarray, g_rot: np.ndarray, g_t: np.ndarray,
               world: np.ndarray | None, tpose_rest: tuple[np.ndarray, np.ndarray] | None) -> CanonicalMotion:
    """``tpose_rest``: the automatic alignment's T-pose rotations and zero pose, which give the
    direction of a bone that skipped joints bend (else the bone's median direction)."""
    if world is not None:
        g_pos = quat.rotate(world, g_pos)
        g_rot = quat.mul(world, g_rot)
    canon_global = quat.mul(g_rot, quat.conj(g_t)[None])
    n_children = np.bincount(PARENTS[PARENTS >= 0], minlength=len(PARENTS))
    turns = np.ptp(motion.rotations, axis=0).max(axis=-1) > 1e-6  # per source joint
    turning = {j: any(turns[k] for k in _between(motion.parents, src[p], src[j]))
               for j, p in enumerate(PARENTS) if p >= 0}
    for j, p in enumerate(PARENTS):
        if p >= 0 and turning[j] and n_children[p] == 1:
            direction = None
            if tpose_rest is not None:
                tpose, rest = tpose_rest
                direction = _unit(quat.rotate(tpose[p], rest[j] - rest[p]))
            canon_global[:, p] = _fold_into(canon_global[:, p], g_pos[:, j] - g_pos[:, p], direction)
    local = fk.local_from_global(canon_global, PARENTS)
    # Offsets: the child's position in the parent's canonical frame, constant over frames for
    # a rigid source; frame 0 (exact for a chain of rigid bones, and also where the source
    # has joints in between that never turn), the median where they turn.
    offsets = np.zeros((len(JOINT_NAMES), 3))
    for j, p in enumerate(PARENTS):
        if p >= 0:
            rel = g_pos[:, j] - g_pos[:, p]
            local_off = quat.rotate(quat.conj(canon_global[:, p]), rel)
            offsets[j] = np.median(local_off, axis=0) if _skips_moving_joints(motion, src[p], src[j]) else local_off[0]
    out = CanonicalMotion(
        rotations=quat.unroll(local, axis=0),
        root_positions=g_pos[:, 0],
        offsets=offsets,
        fps=motion.fps,
        source=motion.source,
    )
    moving = [j for j, t in turning.items() if t] + _stretching(motion, src)
    if moving:
        _check_exact(motion, src, out, g_pos, sorted(set(moving)))
    return out


def _fold_into(parent_rot: np.ndarray, bone: np.ndarray, direction: np.ndarray | None) -> np.ndarray:
    """A single-child canonical joint's rotations, turned every frame so that its bone points
    where the source's child is (the skipped joints' bend folded in); only the bone's length
    can still differ."""
    local = _unit(quat.rotate(quat.conj(parent_rot), bone))
    if direction is None:
        direction = _unit(np.median(local, axis=0))
    turn = quat.between(np.broadcast_to(direction, local.shape), local)
    return quat.mul(parent_rot, turn)


def _check_exact(motion: BVHMotion, src: np.ndarray, m: CanonicalMotion, g_pos: np.ndarray, bones: list[int]) -> None:
    """Warn (once) when skipped joints that turn, or offsets that are animated, move world joints."""
    pos = m.world()[0]
    err = np.linalg.norm(pos - g_pos, axis=-1)
    t, j = np.unravel_index(int(np.argmax(err)), err.shape)
    worst_mm = float(err[t, j]) * 1000.0
    if worst_mm <= FOLD_WARN_MM:
        return
    # Name the bones that do not follow (a bone's error, not the error it passes on down the chain).
    bone_mm = {b: 1000.0 * np.linalg.norm((pos[:, b] - pos[:, PARENTS[b]]) - (g_pos[:, b] - g_pos[:, PARENTS[b]]),
                                          axis=-1).max() for b in bones}
    parts = []
    for b in (b for b in bones if bone_mm[b] > 0.5 * FOLD_WARN_MM):
        p = PARENTS[b]
        between = _between(motion.parents, src[p], src[b])
        if between:
            parts.append(f"{', '.join(motion.names[k] for k in between)} (between {motion.names[src[p]]} and "
                         f"{motion.names[src[b]]}, folded into {JOINT_NAMES[p]})")
        else:
            parts.append(f"the animated offset of {motion.names[src[b]]}")
    what = "; ".join(parts)
    _once(f"fold {what}", logging.WARNING,
          "%s: the canonical skeleton cannot follow %s exactly: world joints move by up to %.1f mm (%s, frame %d); "
          "a joint map can choose other joints (docs/your-own-mocap.md)", motion.source, what, worst_mm,
          JOINT_NAMES[j], t)


def _report(motion: BVHMotion, match, al: Alignment) -> None:
    key = " ".join(motion.names)
    if log.isEnabledFor(logging.DEBUG):
        virt = f"; made up from their parents: {', '.join(match.virtual)}" if match.virtual else ""
        log.debug("%s: %s%s; %s", motion.source,
                  "a person's rest pose" if al.rest_is_pose else "a zero pose that is not a person (twists from the "
                  "motion)", virt, ", ".join(f"{n}={match.describe(motion, i)}" for i, n in enumerate(JOINT_NAMES)))
    if al.doubts:
        _once(f"doubt {key}", logging.WARNING, "%s: the zero pose is not a person and the motion leaves the twist of "
              "%s uncertain; give axes in a joint map if the result looks twisted", motion.source, ", ".join(al.doubts))


def _once(key: str, level: int, msg: str, *args) -> None:
    if key in _warned:
        log.debug(msg, *args)
        return
    _warned.add(key)
    log.log(level, msg, *args)


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _is_ancestor(parents: np.ndarray, a: int, b: int) -> bool:
    while b >= 0:
        b = parents[b]
        if b == a:
            return True
    return False


def _between(parents: np.ndarray, a: int, b: int) -> list[int]:
    """Source joints strictly between ``a`` and its descendant ``b`` (empty when a == b)."""
    out = []
    b = parents[b] if a != b else a
    while b != a and b >= 0:
        out.append(int(b))
        b = parents[b]
    return out[::-1]


def _skips_moving_joints(motion: BVHMotion, a: int, b: int) -> bool:
    b = motion.parents[b]
    while b != a:
        if b < 0:
            return False
        if np.ptp(motion.rotations[:, b], axis=0).max() > 1e-6:
            return True
        b = motion.parents[b]
    return False


def _stretching(motion: BVHMotion, src: np.ndarray) -> list[int]:
    """Canonical joints whose bone has an animated offset (position channels that move)."""
    tol = 1e-5 * float(np.sqrt(np.sum(motion.offsets ** 2, axis=1)).max() or 1.0)
    moves = np.ptp(motion.positions, axis=0).max(axis=-1) > tol
    moves[motion.parents < 0] = False  # the root's path is the motion
    if not moves.any():
        return []
    return [j for j, p in enumerate(PARENTS) if p >= 0 and src[p] != src[j]
            and any(moves[k] for k in _between(motion.parents, src[p], src[j]) + [int(src[j])])]
