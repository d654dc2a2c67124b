"""The automatic rest-pose alignment: where each canonical joint's source axes point when the
source skeleton stands in the canonical T-pose (``G_T`` of :mod:`tracker_daemon.motion.retarget`),
found from the skeleton's own geometry, and the file's unit and up axis.

Every canonical bone has a direction in the T-pose: the spine and neck up (+Y), the arms out
(+X on the left, -X on the right), the legs down (-Y), the feet forward (+Z). A joint's
T-pose rotation turns its bone (its offset to the next canonical joint) onto that direction;
what is left, the turn about the bone, needs a second direction, a twist reference:

- **Hips and chest**: the left-right line through the hip joints / the shoulders (a full frame).
- **Rest pose that is a person** (T-pose, A-pose, arms down, legs splayed: BVH's zero pose is
  the rest pose, every joint's axes the world's): the rest pose itself. Each limb bone turns
  the shortest way from its rest direction onto the T-pose's, so an arm hanging down with the
  palm on the thigh ends horizontal with the palm down; spine, neck, hands, head and toes
  keep their rest pose's relation to their parent. A bone within half a degree of its
  T-pose direction is left as it is.
- **Rest pose that is not a person** (bones along a local axis, the axes of every joint
  chosen by the exporter, as in Bandai's and LAFAN1's files): the motion. The elbow and the
  knee are hinges, so the plane they bend in fixes the turn of the upper arm and thigh (to
  the nearest quarter turn); the spine, neck, clavicles and feet take the quarter turn about
  the bone under which their mean twist over the clip is smallest (people move around
  upright); forearms, shins, hands, head and toes keep their parent's axes.
  A rotation within 5 degrees of a signed axis permutation is snapped onto it (such rigs
  align their axes with the world), which gives the Bandai map's rotations bit for bit.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX as JI
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS
from tracker_daemon.motion import axes
from tracker_daemon.motion.bvh import BVHMotion
from tracker_daemon.motion.humanoid import HumanoidMatch, rest_offsets

log = logging.getLogger(__name__)

X, Y, Z = np.eye(3)
SNAP_DEG = 5.0  # rest pose not a person: rotations and bone axes this close to a signed axis snap onto it
STRAIGHT_DEG = 0.5  # rest pose a person: a bone this close to its T-pose direction is not turned
# Each bone: the canonical joint it points at and its T-pose direction.
BONES: dict[str, tuple[str, np.ndarray]] = {
    "Spine": ("Chest", Y), "Neck": ("Head", Y),
    **{f"{s}{a}": (f"{s}{b}", d) for s, d in (("Left", X), ("Right", -X))
       for a, b in (("Shoulder", "UpperArm"), ("UpperArm", "LowerArm"), ("LowerArm", "Hand"))},
    **{f"{s}{a}": (f"{s}{b}", d) for s in ("Left", "Right")
       for a, b, d in (("UpperLeg", "LowerLeg", -Y), ("LowerLeg", "Foot", -Y), ("Foot", "Toes", Z))},
}
# Hinges (rest pose not a person): the joint, the hinge's far end, and the hinge axis in the
# T-pose (the elbows bend forward, the knees backward).
HINGES = {"LeftUpperArm": ("LeftHand", -Y), "RightUpperArm": ("RightHand", Y),
          "LeftUpperLeg": ("LeftFoot", X), "RightUpperLeg": ("RightFoot", X)}
TWIST_BY_MOTION = ("Spine", "Neck", "LeftShoulder", "RightShoulder", "LeftFoot", "RightFoot")
UNITS = (("metres", 1.0), ("centimetres", 0.01), ("millimetres", 0.001), ("inches", 0.0254),
         ("CMU units (1/0.45 inch)", 0.0254 / 0.45))


@dataclass
class Alignment:
    tpose: np.ndarray  # (21, 4): the source axes of each canonical joint in the T-pose
    world: np.ndarray | None  # turn of the file's world onto Y up (None: already Y up)
    rest_is_pose: bool  # the zero pose is a person: its geometry gave the twists
    doubts: list[str] = field(default_factory=list)  # twists the motion could not settle
    up_off_deg: float | None = None  # a person's rest pose gave the up axis, the clip's hips were this far off


def rest_positions(motion: BVHMotion, match: HumanoidMatch) -> np.ndarray:
    """The canonical joints in the zero pose (file units, the file's axes)."""
    off = rest_offsets(motion)
    x = np.zeros_like(off)
    for k, p in enumerate(motion.parents):
        x[k] = x[p] + off[k] if p >= 0 else 0.0
    return x[match.source] + match.attach


def _size(rest: np.ndarray) -> float:
    """Spine plus leg, file units."""
    j = JI
    spine = sum(np.linalg.norm(rest[j[n]] - rest[PARENTS[j[n]]]) for n in ("Spine", "Chest", "Neck", "Head"))
    leg = sum(np.linalg.norm(rest[j[n]] - rest[PARENTS[j[n]]]) for n in ("LeftLowerLeg", "LeftFoot"))
    return float(spine + leg)


def detect_unit(rest: np.ndarray) -> tuple[float, str]:
    """Metres per file unit from the body's size: spine plus leg about 1.25 m."""
    size = _size(rest)
    if not size > 0:
        return 1.0, "metres"
    name, scale = min(UNITS, key=lambda u: abs(np.log(size * u[1] / 1.25)))
    return scale, name


STATURE_PER_SIZE = 1.70 / 1.25  # a 1.70 m person has spine plus leg about 1.25 m
STATURE_OK_M = (1.2, 2.1)  # a guessed unit giving a stature outside this is doubtful
UNIT_TIE = float(np.log(1.3))  # two units whose sizes miss 1.25 m by factors this close fit about as well


def unit_doubt(rest: np.ndarray, scale: float) -> str | None:
    """Why the unit ``scale`` (from :func:`detect_unit`) may be wrong, or None: the stature it
    gives is outside STATURE_OK_M, or another unit fits about as well (a child in inches
    looks like an adult in CMU units)."""
    size = _size(rest)
    if not size > 0:
        return None
    tall = size * scale * STATURE_PER_SIZE
    why = f"a body {tall:.2f} m tall"
    miss = abs(np.log(size * scale / 1.25))
    rivals = [(n, u) for n, u in UNITS if u != scale and abs(np.log(size * u / 1.25)) - miss < UNIT_TIE]
    if rivals:
        n, u = rivals[0]
        return f"{why}; {n} fit about as well ({size * u * STATURE_PER_SIZE:.2f} m)"
    if not STATURE_OK_M[0] <= tall <= STATURE_OK_M[1]:
        return f"{why}, outside {STATURE_OK_M[0]}-{STATURE_OK_M[1]} m"
    return None


def rest_is_a_person(rest: np.ndarray) -> bool:
    """Legs hang down from the hips, the arms do not point up, left is left."""
    j = JI
    up = _unit(rest[j["Head"]] - rest[j["Hips"]])
    lat = _unit(rest[j["LeftUpperLeg"]] - rest[j["RightUpperLeg"]])
    legs = [_unit(rest[j[s + "Foot"]] - rest[j[s + "UpperLeg"]]) for s in ("Left", "Right")]
    arms = [_unit(rest[j[s + "Hand"]] - rest[j[s + "UpperArm"]]) for s in ("Left", "Right")]
    return (all(leg @ up < -0.7 for leg in legs) and all(a @ up < 0.8 for a in arms) and abs(lat @ up) < 0.5
            and (rest[j["LeftUpperArm"]] - rest[j["RightUpperArm"]]) @ lat > 0)


def align(rest: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> Alignment:
    """``rest`` (21, 3) the zero pose (:func:`rest_positions`); ``pos`` (T, 21, 3) and ``rot``
    (T, 21, 4) the canonical joints' source world positions and rotations over the clip."""
    step = max(1, pos.shape[0] // 64)  # the motion's statistics need some 64 frames across the clip
    pos, rot = np.ascontiguousarray(pos[::step]), np.ascontiguousarray(rot[::step])
    person = rest_is_a_person(rest)
    T: dict[str, np.ndarray] = {}
    doubts: list[str] = []
    j = JI
    for name in JOINT_NAMES:
        p = JOINT_NAMES[PARENTS[j[name]]] if PARENTS[j[name]] >= 0 else None
        if name in ("Hips", "Chest"):
            T[name] = _trunk_frame(rest, name)
            continue
        if name not in BONES:
            T[name] = T[p]  # hands, head, toes: their rest relation to the parent
            continue
        child, a = BONES[name]
        u = rest[j[child]] - rest[j[name]]
        if u @ u < 1e-18:
            T[name] = T[p]
            continue
        u = _unit(u)
        if person:
            # The rest pose: limbs turn the shortest way onto the T-pose, the spine keeps its curve,
            # a bone already (nearly) along its T-pose direction stays (its angle stays in the offsets).
            straight = float(quat.rotate(T[p], u) @ a) >= np.cos(np.radians(STRAIGHT_DEG))
            T[name] = T[p] if name in ("Spine", "Neck") or straight else _swing_onto(T[p], u, a)
            continue
        u = axes.snap_direction(u, SNAP_DEG)
        base = _swing_onto(T[p], u, a)
        if name in HINGES:
            hinged = _hinge_frame(name, u, a, pos, rot)
            q = _nearest_turn(base, a, hinged) if hinged is not None else _quarter_turn(name, p, base, a, rot, T, doubts)
        elif name in TWIST_BY_MOTION:
            q = _quarter_turn(name, p, base, a, rot, T, doubts)
        else:
            q = base  # forearms, shins: their parent's axes
        T[name] = _snapped(q)
    tpose = np.stack([T[n] for n in JOINT_NAMES])
    world, off = world_up(tpose, rot, person)
    return Alignment(tpose=tpose, world=world, rest_is_pose=person, doubts=doubts, up_off_deg=off)


# ---------------------------------------------------------------------------- pieces


# One-vector helpers: the alignment works on a few dozen single vectors per file, where
# numpy's general functions (cross, norm, stack) cost more than the arithmetic.


def _unit(v: np.ndarray) -> np.ndarray:
    if v.ndim > 1:
        n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
        return v / np.where(n > 0, n, 1.0)
    n = float(np.sqrt(v @ v))
    return v / n if n > 0 else v


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _from_frame(u: np.ndarray, a: np.ndarray, r: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation taking direction ``u`` onto ``a`` and ``r`` (its part across ``u``) onto ``b``."""
    u = _unit(u)
    r = _unit(r - (r @ u) * u)
    src = np.array([u, r, _cross(u, r)])  # rows
    dst = np.array([a, b, _cross(a, b)]).T  # columns
    return _quat_of(dst @ src)


def _quat_of(m: np.ndarray) -> np.ndarray:
    """quat.from_matrix of one rotation matrix (Shepperd's method), w >= 0."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    k = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if k == 0:
        q = np.array([1 + tr, m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    elif k == 1:
        q = np.array([m[2, 1] - m[1, 2], 1 + m[0, 0] - m[1, 1] - m[2, 2], m[0, 1] + m[1, 0], m[0, 2] + m[2, 0]])
    elif k == 2:
        q = np.array([m[0, 2] - m[2, 0], m[0, 1] + m[1, 0], 1 + m[1, 1] - m[0, 0] - m[2, 2], m[1, 2] + m[2, 1]])
    else:
        q = np.array([m[1, 0] - m[0, 1], m[0, 2] + m[2, 0], m[1, 2] + m[2, 1], 1 + m[2, 2] - m[0, 0] - m[1, 1]])
    q = q / np.sqrt(q @ q)
    return -q if q[0] < 0 else q


def _between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """quat.between of one pair of directions."""
    u, v = _unit(u), _unit(v)
    d = float(u @ v)
    if d < -1.0 + 1e-9:  # opposite: half a turn about an axis across u
        c = _cross(u, X)
        if c @ c < 1e-12:
            c = _cross(u, Y)
        return np.concatenate([[0.0], _unit(c)])
    q = np.concatenate([[1.0 + d], _cross(u, v)])
    return q / np.sqrt(q @ q)


def _snapped(q: np.ndarray) -> np.ndarray:
    spec = axes.spec_of(_matrix(q), SNAP_DEG)
    return axes.rotation(spec) if spec else q


def _matrix(q: np.ndarray) -> np.ndarray:
    """quat.to_matrix of one quaternion, without its per-call overhead (21 per file)."""
    w, x, y, z = (float(c) for c in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _trunk_frame(rest: np.ndarray, name: str) -> np.ndarray:
    """Hips: up to the spine (to the chest if the spine sits on the hips), left from the right hip
    joint to the left one. Chest: up to the neck (or head), left from shoulder to shoulder (or
    upper arm). A frame within 5 degrees of the rest axes is snapped onto them."""
    j = JI
    if name == "Hips":
        up, far = rest[j["Spine"]] - rest[j["Hips"]], rest[j["Chest"]] - rest[j["Hips"]]
        lat = rest[j["LeftUpperLeg"]] - rest[j["RightUpperLeg"]]
    else:
        up, far = rest[j["Neck"]] - rest[j["Chest"]], rest[j["Head"]] - rest[j["Chest"]]
        lat = rest[j["LeftShoulder"]] - rest[j["RightShoulder"]]
        wide = rest[j["LeftUpperArm"]] - rest[j["RightUpperArm"]]
        if lat @ lat < 0.04 * (wide @ wide):
            lat = wide
    if up @ up < 0.04 * (far @ far):
        up = far
    up, lat = axes.snap_direction(_unit(up), SNAP_DEG), axes.snap_direction(_unit(lat), SNAP_DEG)
    return _snapped(_from_frame(up, Y, lat, X))


def _swing_onto(parent_t: np.ndarray, u: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The parent's T-pose axes, turned the shortest way so that the bone ``u`` points along ``a``."""
    return quat.mul(_between(quat.rotate(parent_t, u), a), parent_t)


def _hinge_frame(name: str, u: np.ndarray, a: np.ndarray, pos: np.ndarray, rot: np.ndarray) -> np.ndarray | None:
    """The upper arm's / thigh's axes from the plane its elbow / knee bends in (None: it never bends)."""
    end, axis = HINGES[name]
    mid = BONES[name][0]
    d = _unit(quat.rotate(quat.conj(rot[:, JI[name]]), pos[:, JI[end]] - pos[:, JI[mid]]))
    n = np.cross(u, d).mean(axis=0)
    if n @ n < 0.02 ** 2:  # straight the whole clip
        return None
    return _from_frame(u, a, n, axis)


def _nearest_turn(base: np.ndarray, a: np.ndarray, found: np.ndarray) -> np.ndarray:
    """Of ``base`` turned about ``a`` by quarter turns, the one within 20 degrees of ``found``
    (axes of such rigs are the world's; feet toe out a little), else ``found`` itself."""
    turns = quat.mul(_quarters(tuple(a)), base)
    cos_half = np.abs(turns @ found)  # cos of half the angle between each turn and found
    k = int(np.argmax(cos_half))
    return turns[k] if cos_half[k] >= np.cos(np.radians(10.0)) else found


@lru_cache(maxsize=16)
def _quarters(axis: tuple[float, float, float]) -> np.ndarray:
    """The four quarter turns (0, 90, 180, 270 degrees) about ``axis``, (4, 4)."""
    return quat.from_axis_angle(np.broadcast_to(np.array(axis), (4, 3)), np.radians(90.0 * np.arange(4)))


def _quarter_turn(name: str, parent: str, base: np.ndarray, a: np.ndarray, rot: np.ndarray,
                  T: dict[str, np.ndarray], doubts: list[str]) -> np.ndarray:
    """``base`` turned about the bone by the quarter turn that leaves the smallest mean twist."""
    local_src = quat.mul(quat.conj(rot[:, JI[parent]]), rot[:, JI[name]])
    local = quat.mul(quat.mul(T[parent], local_src), quat.conj(base))
    phi = 2.0 * np.arctan2(local[:, 1:] @ a, local[:, 0])
    mean = np.degrees(np.arctan2(np.sin(phi).mean(), np.cos(phi).mean()))
    k = int(np.round(mean / 90.0))
    if abs(mean - 90.0 * k) > 30.0:
        doubts.append(f"{name} (twists {mean:.0f} deg on average)")
    return quat.mul(_quarters(tuple(a))[k % 4], base)


UP_WARN_DEG = 45.0  # a person's rest pose: the clip's hips this far off its up get a warning


def world_up(tpose: np.ndarray, rot: np.ndarray, person: bool) -> tuple[np.ndarray | None, float | None]:
    """The turn that stands the file's world up (Y) (None: already Y up), and for a rest pose that
    is a person the angle by which the clip's mean hips' up misses its up when over UP_WARN_DEG.

    A rest pose that is a person stands up in the file's world: its up is trusted (a clip of
    someone lying down, crawling or doing push-ups must not be stood up). Otherwise the up
    comes from where the hips' up points over the clip."""
    up_local = quat.rotate(quat.conj(tpose[JI["Hips"]]), Y)
    m = quat.rotate(rot[:, JI["Hips"]], np.broadcast_to(up_local, rot.shape[:-2] + (3,))).mean(axis=0)
    off = None
    if person:
        if np.linalg.norm(m) >= 0.5:
            angle = float(np.degrees(np.arccos(np.clip(_unit(m) @ _unit(up_local), -1.0, 1.0))))
            off = angle if angle > UP_WARN_DEG else None
        m = up_local  # the zero pose's frames are the file's world
    elif np.linalg.norm(m) < 0.5:
        return None, None
    return up_turn(_unit(m)), off


def up_turn(up: np.ndarray) -> np.ndarray | None:
    """The signed axis permutation turning ``up`` (within 30 degrees of an axis) onto +Y; None
    for +Y or a direction near no axis."""
    axis = axes.snap_direction(_unit(np.asarray(up, dtype=float)), 30.0)
    if np.allclose(axis, Y) or not np.isclose(np.abs(axis).max(), 1.0):
        return None
    return axes.rotation(axes.spec_of(_matrix(_between(axis, Y)), 1.0))
