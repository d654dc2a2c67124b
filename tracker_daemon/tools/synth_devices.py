"""The simulated devices of a synthesised log: how each of the six sits on the body, its serial and
OpenVR index, its tracking losses, and the frames OpenVR would report for it.

Everything is drawn from per-seed random streams (``default_rng([seed, k])``, one ``k`` per
purpose), so that a seed gives the same mounts, serials and indices whatever the motion. The
devices follow the sensor table (:mod:`tracker_daemon.tracking.sensors`), in its order.
"""
from __future__ import annotations

import numpy as np

from tracker_daemon.backends.base import ButtonEvent, DeviceSample, FrameSample
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, Skeleton
from tracker_daemon.tracking.sensors import (
    N_SENSORS,
    SENSOR_INDEX,
    SENSORS,
    ControllerHand,
    DeviceClass,
    Role,
)

# Tracking losses per minute of motion, per sensor.
LOSS_RATE_PER_MIN: dict[Role, float] = {Role.HIPS: 1.5, Role.LEFT_FOOT: 1.5, Role.RIGHT_FOOT: 1.5, Role.HEAD: 0.0,
                                        Role.LEFT_HAND: 0.5, Role.RIGHT_HAND: 0.5}

_FLIP_Y = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi)  # device -Z -> joint +Z (forward)
_TOES_TPOSE_INV = quat.conj(Skeleton().tpose()[1][JOINT_INDEX["LeftToes"]])  # the same pitch on both feet


def _euler_deg(rng: np.random.Generator, yaw: float, pitch: float, roll: float) -> np.ndarray:
    """A random turn: yaw about Y, pitch about X, roll about Z, each uniform in +-limit (degrees)."""
    a = rng.uniform(-1, 1, 3) * np.array([yaw, pitch, roll])
    return quat.from_euler(a, "yxz")


def sample_mounts(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed mounts, sensor order: rotations (6, 4) and translations (6, 3) of each
    device in its joint's frame. Joint frames are world-aligned in the T-pose
    (+Z forward, +Y up, +X the avatar's left), except the toes', pitched with the flat foot."""
    rng = np.random.default_rng([int(seed), 2])
    rots, trans = [], []
    for s in SENSORS:
        if s.role == Role.HEAD:  # HMD: in front of and above the head joint, looking forward
            t = np.array([rng.uniform(-0.005, 0.005), rng.uniform(0.05, 0.10), rng.uniform(0.08, 0.12)])
            q = quat.mul(_euler_deg(rng, 3.0, 8.0, 3.0), _FLIP_Y)
        elif s.role in (Role.LEFT_HAND, Role.RIGHT_HAND):  # held: 5-12 cm off the wrist, turned
            out = 1.0 if s.role == Role.LEFT_HAND else -1.0  # +X is the avatar's left
            d = np.array([out * rng.uniform(0.6, 1.0), -rng.uniform(0.1, 0.6), rng.uniform(-0.3, 0.5)])
            t = d / np.linalg.norm(d) * rng.uniform(0.05, 0.12)
            q = quat.mul(_euler_deg(rng, 30.0, 40.0, 30.0), _FLIP_Y)
        elif s.role in (Role.LEFT_FOOT, Role.RIGHT_FOOT):  # on the instep, 5-10 cm from the toe joint
            d = np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.5, 1.0), -rng.uniform(0.6, 1.2)])
            t = d / np.linalg.norm(d) * rng.uniform(0.05, 0.10)
            q = quat.mul(_euler_deg(rng, 25.0, 15.0, 15.0), quat.from_axis_angle(np.array([1.0, 0, 0]), np.radians(-25.0)))
            # drawn in world axes at the T-pose; the toes joint's own frame is pitched there (the foot
            # stands flat, skeleton.TPOSE_LOCAL), so the mount is that placement seen from it
            q, t = quat.mul(_TOES_TPOSE_INV, q), quat.rotate(_TOES_TPOSE_INV, t)
        else:  # Hips: on the back of the belt
            t = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.03, 0.05), -rng.uniform(0.10, 0.15)])
            q = quat.mul(_euler_deg(rng, 10.0, 10.0, 10.0), _FLIP_Y)
        rots.append(quat.normalize(q))
        trans.append(t)
    return np.array(rots), np.array(trans)


def sample_serials(seed: int) -> tuple[str, ...]:
    """Stable per seed: "LHR-" and 8 hex digits, one per sensor (sensor order)."""
    rng = np.random.default_rng([int(seed), 1])
    out: list[str] = []
    while len(out) < N_SENSORS:
        s = "LHR-" + "".join(f"{x:X}" for x in rng.integers(0, 16, 8))
        if s not in out:
            out.append(s)
    return tuple(out)


def sample_device_indices(seed: int) -> np.ndarray:
    """OpenVR indices per sensor: the HMD is 0, the others a per-seed shuffle of 1..10."""
    rng = np.random.default_rng([int(seed), 3])
    idx = np.empty(N_SENSORS, dtype=int)
    others = rng.choice(np.arange(1, 11), size=N_SENSORS - 1, replace=False)
    k = 0
    for i, s in enumerate(SENSORS):
        if s.role == Role.HEAD:
            idx[i] = 0
        else:
            idx[i] = others[k]
            k += 1
    return idx


def sample_losses(rng: np.random.Generator, start: int, T: int, fps: float, enabled: bool) -> np.ndarray:
    """(N, 3) int rows (sensor index, first frame, end frame exclusive) of short tracking losses,
    all after frame ``start``, sorted by time."""
    rows = []
    n_motion = T - start
    if not enabled or n_motion < fps:  # no losses in logs with (almost) no motion
        return np.zeros((0, 3), dtype=int)
    minutes = n_motion / fps / 60.0
    for k, s in enumerate(SENSORS):
        n = rng.poisson(LOSS_RATE_PER_MIN[s.role] * minutes)
        if s.device_class == DeviceClass.TRACKER and n_motion >= 5 * fps:
            n = max(n, 1)  # every tracker drops out at least once in a log of 5 s or more
        for _ in range(n):
            length = int(rng.integers(3, 13))
            a = int(rng.integers(start + int(fps * 0.5), max(start + int(fps * 0.5) + 1, T - length)))
            rows.append((k, a, min(a + length, T)))
    rows.sort(key=lambda r: (r[1], r[0]))
    return np.array(rows, dtype=int).reshape(-1, 3)


def device_matrices(g_pos: np.ndarray, g_rot: np.ndarray, joints: np.ndarray, mount_q: np.ndarray,
                    mount_t: np.ndarray, valid: np.ndarray, rng: np.random.Generator, jitter_rot_deg: float,
                    jitter_pos_m: float) -> np.ndarray:
    """(T, 6, 3, 4) device-to-world matrices: ``joint x mount`` with jitter; a device that lost
    tracking keeps reporting its last good pose (as OpenVR does), flagged invalid elsewhere."""
    T = g_pos.shape[0]
    dev_q = quat.mul(g_rot[:, joints], mount_q[None])  # (T, 6, 4)
    dev_p = g_pos[:, joints] + quat.rotate(g_rot[:, joints], np.broadcast_to(mount_t, (T, N_SENSORS, 3)))
    noise_q = quat.from_rotvec(rng.normal(0.0, np.radians(jitter_rot_deg), (T, N_SENSORS, 3)))
    dev_q = quat.normalize(quat.mul(dev_q, noise_q))
    dev_p = dev_p + rng.normal(0.0, jitter_pos_m, (T, N_SENSORS, 3))
    mats = np.concatenate([quat.to_matrix(dev_q), dev_p[..., None]], axis=-1)
    for k in range(N_SENSORS):
        for tt in range(1, T):
            if not valid[tt, k]:
                mats[tt, k] = mats[tt - 1, k]
    return mats


def device_frames(mats: np.ndarray, valid: np.ndarray, times: np.ndarray, indices: np.ndarray,
                  serials: tuple[str, ...], trigger_frame: int, release_frame: int,
                  controller_roles: bool = True) -> list[FrameSample]:
    """What OpenVR reports, frame by frame: every device (by index), and the right controller's
    trigger press at ``trigger_frame`` and release at ``release_frame``."""
    right = indices[SENSOR_INDEX[Role.RIGHT_HAND]]
    order = np.argsort(indices)
    hands = {s.role: (ControllerHand(s.role.value).value if s.device_class == DeviceClass.CONTROLLER else None)
             for s in SENSORS}
    frames: list[FrameSample] = []
    for tt in range(mats.shape[0]):
        devs = []
        for k in order:
            s = SENSORS[k]
            devs.append(DeviceSample(
                index=int(indices[k]),
                device_class=s.device_class.value,
                serial=serials[k],
                role=hands[s.role] if controller_roles else None,
                matrix=mats[tt, k],
                pose_valid=bool(valid[tt, k]),
                connected=True,
                tracking_result="Running_OK" if valid[tt, k] else "Running_OutOfRange",
            ))
        events = []
        if tt == trigger_frame:
            events.append(ButtonEvent(device_index=int(right), button="Trigger", pressed=True))
        if tt == release_frame and release_frame != trigger_frame:
            events.append(ButtonEvent(device_index=int(right), button="Trigger", pressed=False))
        frames.append(FrameSample(t=float(times[tt]), devices=devs, events=events))
    return frames
