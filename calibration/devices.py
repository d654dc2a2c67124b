"""The tracked devices as calibration sees them: each one's pose averaged over a still
window (position mean; quaternion mean after aligning signs), and how much it moved."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from calibration.errors import CalibrationError
from tracker_daemon.backends.base import DeviceSample, FrameSample
from tracker_daemon.kinematics import quat
from tracker_daemon.tracking.gate import GateLimits, rotation_blocks
from tracker_daemon.tracking.sensors import SENSORS, DeviceClass

# The device classes that carry a sensor (headset, controllers, trackers); base stations and the rest are not averaged.
TRACKED_CLASSES: tuple[DeviceClass, ...] = tuple(dict.fromkeys(s.device_class for s in SENSORS))
# A pose the daemon's gate would refuse (its rotation block zero, scaled, sheared or mirrored) is not calibrated on.
ROTATION_TOL = GateLimits().orthonormal_tol


def tracked_samples(frames: list[FrameSample], not_rotations: dict[str, int] | None = None,
                    ) -> dict[str, tuple[DeviceSample, list[np.ndarray]]]:
    """Each tracked device over ``frames``, by serial: its last sample and its (3, 4) matrices, of the frames
    where it was tracking with a rotation the daemon believes (the others counted in ``not_rotations``, by
    serial). Two devices with one serial in a frame: :class:`CalibrationError` (the calibration, and the
    daemon after it, tell the devices apart by serial)."""
    last: dict[str, DeviceSample] = {}
    mats_of: dict[str, list[np.ndarray]] = {}
    for f in frames:
        seen: dict[str, DeviceSample] = {}
        tracking = [d for d in f.devices if d.device_class in TRACKED_CLASSES and d.ok]
        for d in tracking:
            other = seen.setdefault(d.serial, d)
            if other is not d:
                which = f"serial {d.serial!r}" if d.serial else "no serial number"
                raise CalibrationError(
                    f"devices {other.index} ({other.device_class}) and {d.index} ({d.device_class}) both report "
                    f"{which}: devices are told apart by their serials (check the driver, or the log's 'serial')")
        if not tracking:
            continue
        mats = np.array([d.matrix for d in tracking], dtype=float)
        good = rotation_blocks(mats[:, :, :3], ROTATION_TOL)
        for d, m, g in zip(tracking, mats, good):
            if g:
                last[d.serial] = d
                mats_of.setdefault(d.serial, []).append(m)
            elif not_rotations is not None:
                not_rotations[d.serial] = not_rotations.get(d.serial, 0) + 1
    return {serial: (last[serial], mats) for serial, mats in mats_of.items()}


@dataclass
class DevicePose:
    serial: str
    device_class: str
    index: int
    openvr_role: str | None
    position: np.ndarray  # (3,)
    rotation: np.ndarray  # (4,) w x y z

    def matrix(self) -> np.ndarray:
        m = np.zeros((3, 4))
        m[:, :3] = quat.to_matrix(self.rotation)
        m[:, 3] = self.position
        return m

    def label(self) -> str:
        return f"{self.device_class} {self.serial}"


@dataclass
class Stillness:
    """How much each device moved over a window: max distance and angle from its mean."""

    position_m: dict[str, float]
    angle_deg: dict[str, float]

    def worst(self) -> tuple[str, float, float]:
        s = max(self.position_m, key=lambda k: (self.position_m[k] / 0.04, self.angle_deg[k] / 10.0))
        return s, self.position_m[s], self.angle_deg[s]

    def is_still(self, max_pos_m: float = 0.04, max_angle_deg: float = 10.0) -> bool:
        return all(p <= max_pos_m for p in self.position_m.values()) and all(
            a <= max_angle_deg for a in self.angle_deg.values()
        )


def _average_quats(qs: np.ndarray) -> np.ndarray:
    qs = np.asarray(qs, dtype=float)
    ref = qs[0]
    signs = np.where(np.sum(qs * ref, axis=-1) < 0, -1.0, 1.0)
    m = quat.normalize(np.sum(qs * signs[:, None], axis=0))
    return m if m[0] >= 0 else -m


def average_devices(frames: list[FrameSample], min_fraction: float = 0.5, not_rotations: dict[str, int] | None = None,
                    ) -> tuple[dict[str, DevicePose], Stillness]:
    """Average each tracked device (HMD, controllers, trackers) over ``frames``.

    A device counts when it was tracking in at least ``min_fraction`` of the
    frames; its invalid samples are left out. Returns the devices by serial and
    how much each moved. Samples whose rotation block is not a rotation are left out too, and counted by
    serial in ``not_rotations`` when given (:func:`tracked_samples`)."""
    samples = tracked_samples(frames, not_rotations)
    out: dict[str, DevicePose] = {}
    pos_dev: dict[str, float] = {}
    ang_dev: dict[str, float] = {}
    n = max(len(frames), 1)
    for serial, (last, mats) in samples.items():
        if len(mats) < min_fraction * n:
            continue
        m = np.stack(mats)
        p = m[:, :, 3]
        q = quat.from_matrix(m[:, :, :3])
        pm = p.mean(axis=0)
        qm = _average_quats(q)
        out[serial] = DevicePose(serial=serial, device_class=last.device_class, index=last.index,
                                 openvr_role=last.role, position=pm, rotation=qm)
        pos_dev[serial] = float(np.max(np.linalg.norm(p - pm, axis=1)))
        ang_dev[serial] = float(np.degrees(np.max(quat.angle_between(q, qm[None]))))
    return out, Stillness(pos_dev, ang_dev)
