"""Applying a calibration every frame: joint pose = device pose x offset.

Devices are found by serial (the HMD also by class, there is only one). A
device that is missing or not tracking keeps its last good joint pose (or the
calibrated T-pose one before any), flagged in ``status``; nothing is ever NaN.
How long to trust a held pose is the caller's policy (``age``).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from tracker_daemon.backends.base import FrameSample
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import SPARSE_JOINT_NAMES, Skeleton

log = logging.getLogger(__name__)

# Device roles in the order of the sparse joints (Hips, LeftToes, RightToes, Head, LeftHand, RightHand).
SPARSE_ROLES: tuple[str, ...] = ("Hips", "LeftFoot", "RightFoot", "Head", "LeftHand", "RightHand")
_HEAD = SPARSE_ROLES.index("Head")


def _quats_from_rotmats(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (k, 3, 3) -> unit quaternions (k, 4), vectorised (Shepperd's method)."""
    m00, m11, m22 = m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([
        np.stack([1 + tr, m[:, 2, 1] - m[:, 1, 2], m[:, 0, 2] - m[:, 2, 0], m[:, 1, 0] - m[:, 0, 1]], -1),
        np.stack([m[:, 2, 1] - m[:, 1, 2], 1 + m00 - m11 - m22, m[:, 0, 1] + m[:, 1, 0], m[:, 0, 2] + m[:, 2, 0]], -1),
        np.stack([m[:, 0, 2] - m[:, 2, 0], m[:, 0, 1] + m[:, 1, 0], 1 + m11 - m00 - m22, m[:, 1, 2] + m[:, 2, 1]], -1),
        np.stack([m[:, 1, 0] - m[:, 0, 1], m[:, 0, 2] + m[:, 2, 0], m[:, 1, 2] + m[:, 2, 1], 1 + m22 - m00 - m11], -1),
    ], 1)  # (k, 4 candidates, 4)
    pick = np.argmax(np.stack([tr, m00, m11, m22], -1), axis=-1)
    q = cand[np.arange(m.shape[0]), pick]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q


@dataclass
class DeviceOffset:
    role: str  # Head, LeftHand, RightHand, Hips, LeftFoot, RightFoot
    serial: str
    device_class: str
    joint: str  # the canonical joint it drives
    translation: np.ndarray  # (3,) the joint's position in the device's frame (m)
    rotation: np.ndarray  # (4,) w x y z, the joint's rotation in the device's frame
    # How the pivot step went for this device (head and hands), for the record and for bug
    # reports: {"used": bool, "distance_cm", "rms_mm", "turn_deg", "problem"}; None: no pivot step.
    pivot: dict | None = None

    def matrix(self) -> np.ndarray:
        m = np.eye(4)
        m[:3, :3] = quat.to_matrix(self.rotation)
        m[:3, 3] = self.translation
        return m


@dataclass
class SparseJoints:
    """The six sparse joints in SPARSE_JOINT_NAMES order, world frame."""

    t: float
    positions: np.ndarray  # (6, 3)
    rotations: np.ndarray  # (6, 4) w x y z
    status: list[str]  # per joint: "ok", "held" (device lost, last good pose), "missing" (never seen)
    age: np.ndarray  # (6,) seconds since that device's last good pose (0 when ok)

    @property
    def valid(self) -> np.ndarray:
        return np.array([s == "ok" for s in self.status])

    @property
    def all_ok(self) -> bool:
        return all(s == "ok" for s in self.status)


@dataclass
class Calibration:
    skeleton: Skeleton  # the user's scaled skeleton: pass .offsets to the model
    devices: dict[str, DeviceOffset]  # by role
    dimensions: dict[str, float] = field(default_factory=dict)
    root: np.ndarray = field(default_factory=lambda: np.zeros(3))  # where the T-pose root was placed
    yaw_deg: float = 0.0  # the user's facing at calibration
    created: str = ""
    warnings: list[str] = field(default_factory=list)
    source: str = ""  # file it was loaded from
    _last_pos: np.ndarray | None = field(default=None, repr=False)
    _last_rot: np.ndarray | None = field(default=None, repr=False)
    _last_t: np.ndarray | None = field(default=None, repr=False)
    _seen: np.ndarray | None = field(default=None, repr=False)
    _mats: list | None = field(default=None, repr=False)

    # -- static info
    @property
    def serials(self) -> dict[str, str]:
        return {r: d.serial for r, d in self.devices.items()}

    def tpose_joints(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (J, 3) and rotations (J, 4) of the calibration T-pose."""
        yaw = quat.from_yaw(np.radians(self.yaw_deg))
        p = quat.rotate(np.broadcast_to(yaw, (len(self.skeleton.names), 4)), self.skeleton.tpose_positions())
        return p + self.root, np.broadcast_to(yaw, p.shape[:-1] + (4,)).copy()

    def reset(self) -> None:
        """Forget held poses (and pick up edited offsets)."""
        self._last_pos = None
        self._mats = None

    def _init_state(self) -> None:
        from tracker_daemon.kinematics.skeleton import JOINT_INDEX

        pos, rot = self.tpose_joints()
        idx = [JOINT_INDEX[n] for n in SPARSE_JOINT_NAMES]
        self._last_pos = pos[idx].copy()
        self._last_rot = rot[idx].copy()
        self._last_t = np.full(6, np.nan)
        self._seen = np.zeros(6, dtype=bool)

    # -- per frame
    def apply(self, frame: FrameSample) -> SparseJoints:
        """Sparse joint world transforms from one frame of devices."""
        if self._last_pos is None:
            self._init_state()
        assert self._last_pos is not None and self._last_rot is not None
        assert self._last_t is not None and self._seen is not None
        if self._mats is None:
            self._mats = [(self.devices[r].serial, quat.to_matrix(self.devices[r].rotation),
                           np.asarray(self.devices[r].translation, dtype=float)) for r in SPARSE_ROLES]
        by_serial = {d.serial: d for d in frame.devices}
        hmds = [d for d in frame.devices if d.device_class == "HMD"]
        ok_k, rots = [], []
        for k, (serial, r_off, t_off) in enumerate(self._mats):
            dev = by_serial.get(serial)
            if dev is None and k == _HEAD and len(hmds) == 1:
                dev = hmds[0]  # a different headset: there is only one HMD
            if dev is None or not dev.ok:
                continue
            m = np.asarray(dev.matrix, dtype=float)
            p = m[:, 3] + m[:, :3] @ t_off
            r = m[:, :3] @ r_off
            if np.all(np.isfinite(p)) and np.all(np.isfinite(r)):
                self._last_pos[k] = p
                rots.append(r)
                ok_k.append(k)
        if ok_k:
            q = _quats_from_rotmats(np.stack(rots))
            for i, k in enumerate(ok_k):
                # Keep each joint's quaternion on the hemisphere of its previous one (continuous inputs).
                self._last_rot[k] = q[i] if np.dot(q[i], self._last_rot[k]) >= 0 else -q[i]
                self._last_t[k] = frame.t
                self._seen[k] = True
        status = ["ok" if k in ok_k else ("held" if self._seen[k] else "missing") for k in range(6)]
        age = np.where(np.array(status) == "ok", 0.0, frame.t - self._last_t)
        age = np.where(np.isfinite(age), age, np.inf)
        return SparseJoints(
            t=frame.t, positions=self._last_pos.copy(), rotations=self._last_rot.copy(), status=status, age=age
        )
