"""The body motion of a synthesised log: mocap clips chained with blends, and the calibration
prefix (a still T-pose with the pivot step: the head nods and shakes, the wrists roll)."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, JOINT_NAMES, TPOSE_LOCAL
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import CanonicalMotion

PIVOT_DELAY_S = 0.35  # the pivot step begins this long after the trigger (after the still stretch)
# The pivot step: (joint, axis, amplitude in degrees, frequency in Hz) of each sine; two
# axes per joint so that the turning pins the pivot down in 3D.
PIVOT_SINES: tuple[tuple[str, tuple[float, float, float], float, float], ...] = (
    ("Head", (0.0, 1.0, 0.0), 30.0, 0.55),  # shake
    ("Head", (1.0, 0.0, 0.0), 18.0, 0.85),  # nod
    ("LeftHand", (0.0, 0.0, 1.0), 35.0, 1.1),  # flex up/down
    ("LeftHand", (0.0, 1.0, 0.0), 25.0, 0.7),  # swing forward/back
    ("RightHand", (0.0, 0.0, 1.0), 35.0, 1.0),
    ("RightHand", (0.0, 1.0, 0.0), 25.0, 0.75),
)
# Nobody holds the rest perfectly still meanwhile: the forearms, neck and chest sway a
# little (at other frequencies), so that the pivots are found from an imperfect turn.
PIVOT_SWAY: tuple[tuple[str, tuple[float, float, float], float, float], ...] = (
    ("LeftLowerArm", (0.0, 0.0, 1.0), 2.0, 0.45),  # ~0.8 cm at the wrist
    ("LeftLowerArm", (0.0, 1.0, 0.0), 1.5, 0.6),
    ("RightLowerArm", (0.0, 0.0, 1.0), 2.0, 0.5),
    ("RightLowerArm", (0.0, 1.0, 0.0), 1.5, 0.65),
    ("Neck", (1.0, 0.0, 0.0), 3.0, 0.4),
    ("Neck", (0.0, 1.0, 0.0), 3.0, 0.3),
    ("Chest", (0.0, 0.0, 1.0), 1.0, 0.35),
)


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _leg_length(offsets: np.ndarray) -> float:
    return float(sum(np.linalg.norm(offsets[JOINT_INDEX[n]]) for n in ("LeftUpperLeg", "LeftLowerLeg", "LeftFoot")))


def _blend_in(prev_rot: np.ndarray, prev_root: np.ndarray, rot: np.ndarray, root: np.ndarray, n: int) -> None:
    """Fade the first ``n`` frames of (rot, root) in from the pose (prev_rot, prev_root), in place."""
    n = min(n, rot.shape[0])
    if n <= 0:
        return
    w = smoothstep((np.arange(n) + 1.0) / (n + 1.0))
    J = rot.shape[1]
    rot[:n] = quat.slerp(np.broadcast_to(prev_rot, (n, J, 4)), rot[:n], np.broadcast_to(w[:, None], (n, J)))
    root[:n] = prev_root * (1 - w)[:, None] + root[:n] * w[:, None]


def concatenate(motions: Sequence[CanonicalMotion], blend_s: float = 0.5) -> CanonicalMotion:
    """Chain motions on the first one's skeleton: each next clip is turned and moved to
    start where the previous one ended (heading and ground position), its root path
    scaled by the leg-length ratio, and blended in over ``blend_s``."""
    base = motions[0]
    rot = [base.rotations.copy()]
    root = [base.root_positions.copy()]
    leg0 = _leg_length(base.offsets)
    for m in motions[1:]:
        if not np.isclose(m.fps, base.fps):
            m = resample(m, base.fps)
        r = m.rotations.copy()
        p = m.root_positions * (leg0 / _leg_length(m.offsets))
        last_rot, last_root = rot[-1][-1], root[-1][-1]
        dyaw = quat.yaw_of(last_rot[0]) - quat.yaw_of(r[0, 0])
        dq = quat.from_yaw(np.array(dyaw))
        rel = quat.rotate(dq, p - p[0])
        p = rel + np.array([last_root[0], p[0, 1], last_root[2]])
        r[:, 0] = quat.mul(dq, r[:, 0])
        _blend_in(last_rot, last_root, r, p, int(round(blend_s * base.fps)))
        rot.append(r)
        root.append(p)
    return CanonicalMotion(
        rotations=quat.unroll(np.concatenate(rot)),
        root_positions=np.concatenate(root),
        offsets=base.offsets.copy(),
        fps=base.fps,
        source=" + ".join(m.source for m in motions),
    )


def _pivot_motion(local: np.ndarray, start: int, end: int, fps: float) -> None:
    """Nod/shake the head and roll the wrists in local rotations (T, J, 4), frames start..end,
    easing in and out over 0.3 s; everything else keeps its pose."""
    n = end - start
    t = np.arange(n) / fps
    ease = min(int(0.3 * fps), n // 2)
    env = np.ones(n)
    if ease:
        ramp = smoothstep(np.arange(ease) / ease)
        env[:ease], env[n - ease:] = ramp, ramp[::-1]
    for name, axis, amp, freq in PIVOT_SINES + PIVOT_SWAY:
        j = JOINT_INDEX[name]
        ang = np.radians(amp) * env * np.sin(2 * np.pi * freq * t)
        turn = quat.from_axis_angle(np.broadcast_to(np.array(axis), (n, 3)), ang)
        local[start:end, j] = quat.mul(local[start:end, j], turn)


def calibration_prefix(first_rot: np.ndarray, first_root: np.ndarray, root_y: float, n_pre: int, n_blend: int,
                       pivot: tuple[int, int], fps: float) -> tuple[np.ndarray, np.ndarray]:
    """``n_pre`` frames that come before the motion: the T-pose, standing at the motion's first
    root position (at height ``root_y``) and heading, with the pivot step in frames
    ``pivot`` = [start, end), then the last ``n_blend`` frames blending into the motion's first
    pose (``first_rot`` (J, 4), ``first_root`` (3,)). Returns local rotations (n_pre, J, 4) and
    root positions (n_pre, 3)."""
    J = len(JOINT_NAMES)
    t_rot = TPOSE_LOCAL.copy()  # the calibration's T-pose: the feet flat as the mocap stands
    t_rot[0] = quat.from_yaw(np.array(quat.yaw_of(first_rot[0])))
    t_root = np.array([first_root[0], root_y, first_root[2]])
    pre_rot = np.broadcast_to(t_rot, (n_pre, J, 4)).copy()
    pre_root = np.broadcast_to(t_root, (n_pre, 3)).copy()
    pivot_start, pivot_end = pivot
    if pivot_end > pivot_start:
        _pivot_motion(pre_rot, pivot_start, pivot_end, fps)
    tpose_end = n_pre - n_blend
    if n_blend:
        w = smoothstep((np.arange(n_blend) + 1.0) / (n_blend + 1.0))
        pre_rot[tpose_end:] = quat.slerp(
            np.broadcast_to(t_rot, (n_blend, J, 4)), np.broadcast_to(first_rot, (n_blend, J, 4)),
            np.broadcast_to(w[:, None], (n_blend, J)),
        )
        pre_root[tpose_end:] = t_root * (1 - w)[:, None] + first_root * w[:, None]
    return pre_rot, pre_root
