"""A short gap carried on: a sensor's last believed motion continued for a moment (bounded)."""
from __future__ import annotations

import numpy as np

from tracker_daemon.kinematics import quat

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


def carried_on(p: np.ndarray, q: np.ndarray, prev_p: np.ndarray, prev_q: np.ndarray, dt: float, age: float,
               predict_s: float, max_speed_m_s: float, max_turn_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The pose ``age`` s after the last believed one (``p``, ``q``; the one before it ``dt`` s earlier):
    its last velocity and turn carried on for up to ``predict_s`` (at most ``max_speed_m_s`` and
    ``max_turn_deg``), then frozen in the world, as the model was trained. Without a usable previous
    pose (``dt`` not in (0, 2 predict_s]), the last pose itself."""
    if not (predict_s > 0 and np.isfinite(dt) and 0 < dt <= 2 * predict_s):
        return p, q
    s = min(age, predict_s) / dt
    v = (p - prev_p) / dt
    speed = float(np.linalg.norm(v))
    if speed > max_speed_m_s:
        v = v * (max_speed_m_s / speed)
    rel = quat.mul(q, quat.conj(prev_q))
    rel = rel if rel[0] >= 0 else -rel
    ang = float(quat.angle(rel))
    turn = min(s * ang, np.radians(max_turn_deg))
    step = quat.slerp(_IDENTITY, rel, turn / ang) if ang > 1e-9 else rel
    return p + v * min(age, predict_s), quat.normalize(quat.mul(step, q))
