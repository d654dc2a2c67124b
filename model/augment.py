"""Augmentations of training windows (numpy): mirroring, body size, posture, time warp, sensor noise.

``model/data.py``'s ``WindowSampler`` applies them per window; ``Augment`` says which.
Mirroring, body size, posture (a bend of the spine, the neck or the knees held over the window)
and heading change the motion the network sees; time warp plays it
faster or slower; the noise (and the simulated tracking loss in the sampler) perturb only
the sparse input, never the ground truth it is trained towards.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, MIRROR
from tracker_daemon.motion.retarget import CanonicalMotion

_MIRROR_Q = np.array([1.0, 1.0, -1.0, -1.0])  # conjugation by diag(-1, 1, 1)
_MIRROR_V = np.array([-1.0, 1.0, 1.0])


@dataclass
class Augment:
    mirror: bool = True
    scale: bool = True
    yaw: bool = True
    dropout_prob: float = 0.15  # chance a window has a frozen (lost) sensor
    dropout_frames: tuple[int, int] = (3, 30)
    time_warp: float = 1.0  # speed log-uniform in [1/w, w]; 1 = off
    noise_pos_cm: float = 0.0  # per frame and sensor, sd
    noise_rot_deg: float = 0.0
    noise_bias_cm: float = 0.0  # per window and sensor, sd
    noise_bias_deg: float = 0.0
    posture_deg: float = 0.0  # spine and chest bent by a rotation held over the window (sd, deg); 0 = off
    posture_neck_deg: float = 0.0  # the neck bent the same way, the head turned half back (sd, deg)
    posture_knee_deg: float = 0.0  # both knees bent, the hips lowered to keep the feet (half-normal sd, deg)

    @classmethod
    def from_config(cls, cfg) -> "Augment":
        """The training augmentation a ``ModelConfig`` asks for."""
        return cls(dropout_prob=cfg.dropout_prob, time_warp=cfg.time_warp, noise_pos_cm=cfg.noise_pos_cm,
                   noise_rot_deg=cfg.noise_rot_deg, noise_bias_cm=cfg.noise_bias_cm, noise_bias_deg=cfg.noise_bias_deg,
                   posture_deg=cfg.posture_deg, posture_neck_deg=cfg.posture_neck_deg,
                   posture_knee_deg=cfg.posture_knee_deg)

    @property
    def noisy(self) -> bool:
        return any(x > 0 for x in (self.noise_pos_cm, self.noise_rot_deg, self.noise_bias_cm, self.noise_bias_deg))


# --------------------------------------------------------------------------- mirroring


def mirror_rotations(rot: np.ndarray) -> np.ndarray:
    """Local (or world) rotations (..., J, 4) mirrored left/right (x -> -x), joints swapped."""
    return rot[..., MIRROR, :] * _MIRROR_Q


def mirror_motion(m: CanonicalMotion) -> CanonicalMotion:
    return CanonicalMotion(
        rotations=mirror_rotations(m.rotations),
        root_positions=m.root_positions * _MIRROR_V,
        offsets=m.offsets[MIRROR] * _MIRROR_V,
        fps=m.fps,
        source=m.source + "#mirror",
    )


# --------------------------------------------------------------------------- body size

# Segments scaled together (left and right alike: bodies are symmetric).
SEGMENTS: dict[str, tuple[str, ...]] = {
    "spine": ("Spine", "Chest", "Neck"),
    "head": ("Head",),
    "shoulders": ("LeftShoulder", "RightShoulder", "LeftUpperArm", "RightUpperArm"),
    "upper_arm": ("LeftLowerArm", "RightLowerArm"),
    "forearm": ("LeftHand", "RightHand"),
    "hips": ("LeftUpperLeg", "RightUpperLeg"),
    "thigh": ("LeftLowerLeg", "RightLowerLeg"),
    "shin": ("LeftFoot", "RightFoot"),
    "foot": ("LeftToes", "RightToes"),
}
_LEG = [JOINT_INDEX[n] for n in ("LeftUpperLeg", "LeftLowerLeg", "LeftFoot")]


def scale_body(
    offsets: np.ndarray,
    rng: np.random.Generator,
    global_range: tuple[float, float] = (0.8, 1.2),
    segment_range: float = 0.1,
) -> tuple[np.ndarray, float]:
    """A new body: global scale times per-segment factors. Returns (offsets, root scale),
    where the root scale (the new leg height over the old) keeps feet on the floor."""
    g = rng.uniform(*global_range)
    out = offsets * g
    for joints in SEGMENTS.values():
        f = 1.0 + rng.uniform(-segment_range, segment_range)
        for n in joints:
            out[JOINT_INDEX[n]] *= f
    root_scale = -out[_LEG, 1].sum() / max(-offsets[_LEG, 1].sum(), 1e-6)
    return out, float(root_scale)


# --------------------------------------------------------------------------- posture

POSTURE_JOINTS = tuple(JOINT_INDEX[n] for n in ("Spine", "Chest"))
# per axis of the parent's frame (x lateral: a bend forward or back; y: a twist; z: a lean to the side)
POSTURE_AXES = np.array([1.0, 0.3, 0.5])


def bend_posture(rot: np.ndarray, rng: np.random.Generator, sd_deg: float) -> np.ndarray:
    """Local rotations (T, J, 4) with the spine and the chest each turned, in its parent's frame, by
    one random rotation held over the window: a stooped, upright or leaning version of the same
    motion (the feet, hips and limbs' own rotations unchanged; the sensors follow through the FK)."""
    out = rot.copy()
    for j in POSTURE_JOINTS:
        rv = rng.normal(0.0, np.radians(sd_deg), 3) * POSTURE_AXES
        out[:, j] = quat.mul(quat.from_rotvec(rv), rot[:, j]).astype(rot.dtype)
    return out


def bend_neck(rot: np.ndarray, rng: np.random.Generator, sd_deg: float) -> np.ndarray:
    """Local rotations (B, T, J, 4) with each window's neck turned by one random rotation held over
    the window and the head turned half of it back: a forward or upright head, still looking ahead."""
    out = rot.copy()
    rv = rng.normal(0.0, np.radians(sd_deg), (len(rot), 1, 3)) * POSTURE_AXES
    neck, head = JOINT_INDEX["Neck"], JOINT_INDEX["Head"]
    out[:, :, neck] = quat.mul(quat.from_rotvec(rv), rot[:, :, neck])
    out[:, :, head] = quat.mul(quat.from_rotvec(-0.5 * rv), rot[:, :, head])
    return out.astype(rot.dtype)


_KNEE_CHAINS = tuple(tuple(JOINT_INDEX[side + n] for n in ("UpperLeg", "LowerLeg", "Foot", "Toes"))
                     for side in ("Left", "Right"))


def _toe_heights(rot: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Each leg's toe height above the hips (B, T, 2), from the leg chains alone."""
    heights = []
    for chain in _KNEE_CHAINS:
        g, pos = rot[:, :, 0], 0.0
        for j in chain:
            pos = pos + quat.rotate(g, offsets[:, None, j])
            g = quat.mul(g, rot[:, :, j])
        heights.append(pos[..., 1])
    return np.stack(heights, axis=-1)


def bend_knees(rot: np.ndarray, root: np.ndarray, offsets: np.ndarray, rng: np.random.Generator,
               sd_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (B, T, J, 4) and root positions (B, T, 3) of a crouched version of each
    window: both knees bent by one angle held over the window (half-normal, sd ``sd_deg``), the thigh
    forward and the foot back by half of it (the shin and the foot keep their lean), and the hips
    lowered frame by frame by the feet's mean rise, so that the feet stay where they were."""
    out = rot.copy()
    angle = np.abs(rng.normal(0.0, np.radians(sd_deg), (len(rot), 1)))
    for chain in _KNEE_CHAINS:
        for j, k in zip(chain[:3], (-0.5, 1.0, -0.5)):
            turn = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), k * angle)
            out[:, :, j] = quat.mul(turn, rot[:, :, j])
    rise = (_toe_heights(out, offsets) - _toe_heights(rot, offsets)).mean(axis=-1)
    lowered = root.copy()
    lowered[..., 1] -= rise
    return out.astype(rot.dtype), lowered.astype(root.dtype)


# --------------------------------------------------------------------------- time warp


def warp_times(n_frames: int, start: int, length: int, speed: float) -> np.ndarray:
    """``length`` sample times (in source frames) from ``start`` at ``speed`` source frames per
    output frame, moved back (and the speed lowered) where the motion ends too early."""
    span = (length - 1) * speed
    if span > n_frames - 1:
        speed = (n_frames - 1) / max(length - 1, 1)
        span = n_frames - 1
    t0 = min(float(start), n_frames - 1 - span)
    return t0 + np.arange(length) * speed


def resample_window(rot: np.ndarray, root: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (N, J, 4) and root positions (N, 3) at fractional frame ``times``:
    normalised lerp on the nearer hemisphere (frames 1/60 s apart) and linear root."""
    i0 = np.clip(np.floor(times).astype(int), 0, len(rot) - 1)
    i1 = np.minimum(i0 + 1, len(rot) - 1)
    a = (times - i0).astype(rot.dtype)
    q0, q1 = rot[i0], rot[i1]
    q1 = np.where((q0 * q1).sum(-1, keepdims=True) < 0, -q1, q1)
    q = q0 + a[:, None, None] * (q1 - q0)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    p = root[i0] + a[:, None] * (root[i1] - root[i0])
    return q, p


def random_speed(rng: np.random.Generator, warp: float) -> float:
    """A playback speed log-uniform in [1/warp, warp] (1 when warp <= 1)."""
    if warp <= 1.0:
        return 1.0
    return float(np.exp(rng.uniform(-np.log(warp), np.log(warp))))


# --------------------------------------------------------------------------- sensor noise


def add_sensor_noise(pos: np.ndarray, rot: np.ndarray, aug: Augment, rng: np.random.Generator) -> None:
    """In place: Gaussian noise on the sensors' world positions (B, T, S, 3, metres) and
    rotations (B, T, S, 4): white per frame, plus a bias per window and sensor."""
    B, T, S = pos.shape[:3]
    if aug.noise_pos_cm > 0:
        pos += rng.normal(0.0, aug.noise_pos_cm / 100.0, pos.shape).astype(pos.dtype)
    if aug.noise_bias_cm > 0:
        pos += rng.normal(0.0, aug.noise_bias_cm / 100.0, (B, 1, S, 3)).astype(pos.dtype)
    rv = np.zeros((B, T, S, 3))
    if aug.noise_rot_deg > 0:
        rv += rng.normal(0.0, np.radians(aug.noise_rot_deg), rv.shape)
    if aug.noise_bias_deg > 0:
        rv += rng.normal(0.0, np.radians(aug.noise_bias_deg), (B, 1, S, 3))
    if aug.noise_rot_deg > 0 or aug.noise_bias_deg > 0:
        rot[...] = quat.normalize(quat.mul(quat.from_rotvec(rv), rot)).astype(rot.dtype)
