"""Applying a calibration every frame: joint pose = device pose x offset.

Devices are found by serial (the HMD also by class, there is only one). This stage only
measures: a device that is absent or not tracking this frame has ``valid`` False and NaN
in its rows. What to feed instead (the last good pose, a pose that follows the body, the
fade back) is the tracking state's job (:mod:`tracker_daemon.tracking.state`), which owns
the loss policy from end to end.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from tracker_daemon.backends.base import TRACKING_OK, FrameSample
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import Skeleton
from tracker_daemon.tracking.sensors import HEAD, N_SENSORS, ROLES, DeviceClass

log = logging.getLogger(__name__)

_NAN_QUAT = (math.nan,) * 4


def quats_from_matrices(m: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """:func:`quat.from_matrix` of a few rotation matrices (k, 3, 3), the same floats, in plain Python
    (on six matrices numpy's ~40 calls cost ~0.1 ms): Shepperd's candidate on the first largest of
    (trace, m00, m11, m22) (a NaN counts as the largest, as numpy's argmax), normalised, w >= 0.
    Rows not ``valid`` are NaN (what a NaN matrix gives)."""
    out = []
    for k, ((m00, m01, m02), (m10, m11, m12), (m20, m21, m22)) in enumerate(m.tolist()):
        if valid is not None and not valid[k]:
            out.append(_NAN_QUAT)
            continue
        tr = m00 + m11 + m22
        pick, best = 0, tr
        if best == best:
            for i, v in enumerate((m00, m11, m22), 1):
                if v != v:
                    pick = i
                    break
                if v > best:
                    pick, best = i, v
        if pick == 0:
            c = (1 + tr, m21 - m12, m02 - m20, m10 - m01)
        elif pick == 1:
            c = (m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20)
        elif pick == 2:
            c = (m02 - m20, m01 + m10, 1 + m11 - m00 - m22, m12 + m21)
        else:
            c = (m10 - m01, m02 + m20, m12 + m21, 1 + m22 - m00 - m11)
        w, x, y, z = c
        n = math.sqrt(w * w + x * x + y * y + z * z)  # (summed in numpy's order)
        if not (n >= 1e-12 or n != n):  # np.maximum(n, 1e-12), NaN kept
            n = 1e-12
        w, x, y, z = w / n, x / n, y / n, z / n
        out.append((-w, -x, -y, -z) if w < 0 else (w, x, y, z))
    return np.array(out, dtype=float).reshape(len(out), 4)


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
    """The six sparse joints measured this frame, in the sensor table's order, world frame."""

    t: float
    positions: np.ndarray  # (6, 3); NaN where not valid
    rotations: np.ndarray  # (6, 4) w x y z, w >= 0; NaN where not valid
    valid: np.ndarray  # (6,) bool: the device was found and reported a tracked pose
    device_rotations: np.ndarray | None = None  # (6, 3, 3) the devices' own rotation blocks (for the gate)

    @property
    def all_valid(self) -> bool:
        return bool(np.all(self.valid))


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
    _offsets: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)  # (6, 3, 3), (6, 3)

    # -- static info
    @property
    def serials(self) -> dict[str, str]:
        return {r: d.serial for r, d in self.devices.items()}

    def tpose_joints(self) -> tuple[np.ndarray, np.ndarray]:
        """World positions (J, 3) and rotations (J, 4) of the calibration T-pose."""
        yaw = np.broadcast_to(quat.from_yaw(np.radians(self.yaw_deg)), (len(self.skeleton.names), 4))
        pos, rot = self.skeleton.tpose()
        return quat.rotate(yaw, pos) + self.root, quat.mul(yaw, rot)

    def reset(self) -> None:
        """Pick up edited offsets."""
        self._offsets = None

    def serials_in_sensor_order(self) -> tuple[str, ...]:
        return tuple(self.devices[r].serial if r in self.devices else "" for r in ROLES)

    # -- per frame
    def apply(self, frame: FrameSample) -> SparseJoints:
        """Sparse joint world transforms from one frame of devices (all six in one product)."""
        if self._offsets is None:
            self._offsets = (np.stack([quat.to_matrix(self.devices[r].rotation) for r in ROLES]),
                             np.stack([np.asarray(self.devices[r].translation, dtype=float) for r in ROLES]))
        r_off, t_off = self._offsets
        by_serial = {d.serial: d for d in frame.devices}
        devs = [by_serial.get(self.devices[r].serial) for r in ROLES]
        if devs[HEAD] is None:
            hmds = [d for d in frame.devices if d.device_class == DeviceClass.HMD]
            if len(hmds) == 1:
                devs[HEAD] = hmds[0]  # a different headset: there is only one HMD
        mats = None
        if all(d is not None and d.connected and d.pose_valid and d.tracking_result in TRACKING_OK for d in devs):
            # All six found and tracking (nearly every frame): one array, one finiteness test (DeviceSample.ok's).
            mats = np.array([d.matrix for d in devs], dtype=float)
            if mats.shape == (N_SENSORS, 3, 4) and np.isfinite(mats).all():
                valid = np.ones(N_SENSORS, dtype=bool)
            else:
                mats = None
        if mats is None:
            mats = np.full((N_SENSORS, 3, 4), np.nan)
            valid = np.zeros(N_SENSORS, dtype=bool)
            for k, dev in enumerate(devs):
                if dev is not None and dev.ok:
                    mats[k] = dev.matrix
                    valid[k] = True
        with np.errstate(invalid="ignore", over="ignore"):  # absurd matrices are the gate's to refuse
            pos = mats[:, :, 3] + np.einsum("kij,kj->ki", mats[:, :, :3], t_off)
            rot = quats_from_matrices(mats[:, :, :3] @ r_off, valid)
        return SparseJoints(t=frame.t, positions=pos, rotations=rot, valid=valid, device_rotations=mats[:, :, :3])
