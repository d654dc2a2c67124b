"""Applying a calibration every frame: joint pose = device pose x offset.

Devices are found by serial (the HMD also by class, there is only one). This stage only
measures: a device that is absent or not tracking this frame has ``valid`` False and NaN
in its rows. What to feed instead (the last good pose, a pose that follows the body, the
fade back) is the tracking state's job (:mod:`tracker_daemon.tracking.state`), which owns
the loss policy from end to end.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from tracker_daemon.backends.base import FrameSample
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import Skeleton
from tracker_daemon.tracking.sensors import HEAD, N_SENSORS, ROLES, DeviceClass

log = logging.getLogger(__name__)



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
        hmds = [d for d in frame.devices if d.device_class == DeviceClass.HMD]
        mats = np.full((N_SENSORS, 3, 4), np.nan)
        valid = np.zeros(N_SENSORS, dtype=bool)
        for k, r in enumerate(ROLES):
            dev = by_serial.get(self.devices[r].serial)
            if dev is None and k == HEAD and len(hmds) == 1:
                dev = hmds[0]  # a different headset: there is only one HMD
            if dev is not None and dev.ok:
                mats[k] = dev.matrix
                valid[k] = True
        with np.errstate(invalid="ignore", over="ignore"):  # absurd matrices are the gate's to refuse
            pos = mats[:, :, 3] + np.einsum("kij,kj->ki", mats[:, :, :3], t_off)
            rot = quat.from_matrix(mats[:, :, :3] @ r_off)
        return SparseJoints(t=frame.t, positions=pos, rotations=rot, valid=valid, device_rotations=mats[:, :, :3])
