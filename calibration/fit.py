"""The Walk-In-Avatar fit as pure functions: averaged T-pose device poses in; the user's
dimensions, a scaled skeleton, its placement and every device's offset to its joint out.

The method (docs/calibration.md), in :func:`solve`:

1. **Roles** (calibration/roles.py): which device is which, then the T-pose checks
   (calibration/tpose.py).
2. **Fit.** In the T-pose every joint frame is the avatar's facing frame, so
   each device sits at ``joint + R_yaw . m_role``, ``m_role`` a typical mount
   (the HMD ~10 cm in front of and ~7 cm above the head joint, a controller
   ~8 cm outward of the wrist, a foot tracker on the instep, the pelvis
   tracker on the back of the belt) with a known spread. The joints are those
   of the canonical skeleton scaled by ``s`` (torso), ``a`` (arms) and ``l``
   (legs), rooted at ``r``, all linear, so for each facing the best
   ``(r, s, a, l)`` is one weighted least-squares solve, with priors: feet on
   the floor (y = 0 is the floor in OpenVR's standing universe), limb
   proportions near the canonical ones (and within +-15 %), the facing near
   the HMD's yaw; ``--height`` / ``--arm-span`` add tight terms. The facing
   is found by a 1-D search around the HMD's yaw.
3. **Pivots** (optional, calibration/pivot.py). After the still T-pose the user
   nods and shakes the head and rolls the wrists; the point of the headset and of
   each controller that stays put is its joint, measured. Where a pivot fit is
   good it replaces the typical mount in step 2 (a tight term) and gives that
   device's offset translation directly; where it is not, the typical mount stays.
4. **Offsets.** The avatar's T-pose placed there gives every sparse joint's
   world pose; a device's offset is ``inverse(device pose) x joint pose``. A
   real user's T-pose is never exactly the avatar's; the offset absorbs it.

Errors are :class:`CalibrationError`, one line naming the device or the check.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibration.apply import Calibration, DeviceOffset
from calibration.devices import DevicePose
from calibration.errors import CalibrationError
from calibration.pivot import PIVOT_ROLES, Pivot, fit_pivot
from calibration.roles import (
    CALIBRATION_ORDER,
    assign_roles,
    device_text,
    facing_of_hmd,
)
from calibration.tpose import check_tpose
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX as JI
from tracker_daemon.kinematics.skeleton import REFERENCE_OFFSETS, Skeleton
from tracker_daemon.tracking.sensors import BY_ROLE, Role

# Stature convention (shared with tracker_daemon/tools/synth.py): the top of the head is this far above the Head joint.
HEAD_TOP_M = 0.20
# The canonical skeleton's ankle (Foot joint) height above the floor, per unit of scale.
ANKLE_HEIGHT = 0.117
# Proportions: prior spread (relative) and hard bounds of the arm and leg scales relative to the torso's.
PROPORTION_SIGMA = 0.02
PROPORTION_BOUNDS = (0.85, 1.15)
HEIGHT_RANGE_M = (1.0, 2.5)  # --height: a person's stature
ARM_SPAN_RANGE_M = (0.9, 2.7)  # --arm-span, fingertip to fingertip
SCALE_RANGE = (0.5, 2.0)  # of the avatar's bones: about 1.0-3.2 m tall; outside it the devices are misassigned
FLOOR_SIGMA_M = 0.01
HMD_YAW_SIGMA_DEG = 2.0
FLAG_SIGMA_M = 1e-4  # --height / --arm-span: as good as exact
PIVOT_SIGMA_M = 0.004  # a measured pivot's mount, per axis

# Typical mounts: where a device sits relative to its joint at the T-pose, in the facing frame (+X the avatar's
# left, +Y up, +Z forward), mean and spread (m). Left/right mirror in x. The foot trackers' mean is an instep
# mount (about 9 cm above the floor, the Toes joint being near it in the flat-foot T-pose); trackers strapped
# to the ankle sit some 7 cm higher and farther back, hence the wide vertical and forward spread: the floor,
# the pelvis tracker and the headset, not the foot trackers' height, decide the legs.
MOUNT_MEAN: dict[Role, np.ndarray] = {
    Role.HEAD: np.array([0.0, 0.075, 0.10]),
    Role.LEFT_HAND: np.array([0.075, -0.032, 0.009]),
    Role.RIGHT_HAND: np.array([-0.075, -0.032, 0.009]),
    Role.HIPS: np.array([0.0, 0.01, -0.125]),
    Role.LEFT_FOOT: np.array([0.0, 0.047, -0.056]),
    Role.RIGHT_FOOT: np.array([0.0, 0.047, -0.056]),
}
MOUNT_SIGMA: dict[Role, np.ndarray] = {
    Role.HEAD: np.array([0.005, 0.015, 0.012]),
    Role.LEFT_HAND: np.array([0.019, 0.015, 0.022]),
    Role.RIGHT_HAND: np.array([0.019, 0.015, 0.022]),
    Role.HIPS: np.array([0.012, 0.023, 0.015]),
    Role.LEFT_FOOT: np.array([0.012, 0.035, 0.03]),
    Role.RIGHT_FOOT: np.array([0.012, 0.035, 0.03]),
}

# Which offsets each scale multiplies: arms (upper arm + forearm) by a, legs (thigh + shank) by l, the rest by s.
ARM_BONES = tuple(JI[n] for n in ("LeftLowerArm", "LeftHand", "RightLowerArm", "RightHand"))
LEG_BONES = tuple(JI[n] for n in ("LeftLowerLeg", "LeftFoot", "RightLowerLeg", "RightFoot"))


@dataclass
class CalibrationResult:
    roles: dict[Role, DevicePose]  # role -> device, in CALIBRATION_ORDER
    skeleton: Skeleton
    scales: dict[str, float]  # s (torso), a (arms), l (legs)
    dimensions: dict[str, float]  # height, arm_span, hip_height, eye_height, ...
    root: np.ndarray  # (3,) the placed T-pose root
    yaw: float  # radians, facing (0 = +Z)
    joint_positions: np.ndarray  # (J, 3) placed T-pose
    joint_rotations: np.ndarray  # (J, 4)
    offsets: dict[Role, tuple[np.ndarray, np.ndarray]]  # role -> (translation (3,), rotation (4,)), device-to-joint
    residuals: dict[Role, float]  # role -> |device - predicted device| (m), a mount far from typical
    warnings: list[str] = field(default_factory=list)
    pivots: dict[Role, Pivot] = field(default_factory=dict)  # role -> pivot fit (used where .ok)

    def to_calibration(self, created: str = "") -> Calibration:
        devices = {
            role: DeviceOffset(
                role=role, serial=d.serial, device_class=d.device_class, joint=BY_ROLE[role].joint,
                translation=self.offsets[role][0].copy(), rotation=self.offsets[role][1].copy(),
                pivot=self.pivots[role].summary() if role in self.pivots else None,
            )
            for role, d in self.roles.items()
        }
        dims = dict(self.dimensions)
        dims.update({f"scale_{k}": v for k, v in self.scales.items()})
        return Calibration(
            skeleton=Skeleton(offsets=self.skeleton.offsets.copy()), devices=devices, dimensions=dims,
            root=self.root.copy(), yaw_deg=float(np.degrees(self.yaw)), created=created, warnings=list(self.warnings),
        )


# ----------------------------------------------------------------------------- fit


def scaled_offsets(s: float, a: float, l: float) -> np.ndarray:
    o = REFERENCE_OFFSETS * s
    o[list(ARM_BONES)] = REFERENCE_OFFSETS[list(ARM_BONES)] * a
    o[list(LEG_BONES)] = REFERENCE_OFFSETS[list(LEG_BONES)] * l
    return o


def _basis() -> dict[Role, np.ndarray]:
    """Per role: the joint's T-pose position relative to the root as a (3, 3) matrix whose
    columns multiply (s, a, l)."""
    out = {}
    for role in CALIBRATION_ORDER:
        cols = []
        for scales in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
            o = scaled_offsets(*scales)
            cols.append(Skeleton(offsets=o).tpose_positions()[BY_ROLE[role].joint_index])
        out[role] = np.stack(cols, axis=1)
    return out


_BASIS = _basis()
_HEAD_Y = _BASIS[Role.HEAD][1]  # head joint height above the root per (s, a, l)
_ANKLE_Y = np.array([Skeleton(offsets=scaled_offsets(*c)).tpose_positions()[JI["LeftFoot"], 1]
                     for c in ((1, 0, 0), (0, 1, 0), (0, 0, 1))])
_HAND_X = _BASIS[Role.LEFT_HAND][0]  # left hand joint x per (s, a, l)


@dataclass
class _Fit:
    x: np.ndarray  # r' (3, yaw frame), s, a, l
    cost: float


def _solve(dev_local: dict[Role, np.ndarray], yaw: float, yaw_hmd: float, height: float | None,
           arm_span: float | None, fixed: dict[int, float],
           mounts: dict[Role, tuple[np.ndarray, np.ndarray]] | None = None) -> _Fit:
    """Weighted linear least squares for x = (r'x, r'y, r'z, s, a, l) at one yaw.

    ``dev_local``: device positions rotated into the yaw frame (R_yaw^T p); ``mounts``:
    measured mounts (mean, sigma) in that frame replacing the typical ones, by role."""
    rows, rhs = [], []
    mounts = mounts or {}
    # The floor: y = 0 in the world, and rotating about Y keeps y.
    for role in CALIBRATION_ORDER:
        mean, sig = mounts.get(role, (MOUNT_MEAN[role], MOUNT_SIGMA[role]))
        B = _BASIS[role]
        for k in range(3):
            row = np.zeros(6)
            row[k] = 1.0
            row[3:] = B[k]
            rows.append(row / sig[k])
            rhs.append((dev_local[role][k] - mean[k]) / sig[k])
    # A rough scale for the relative sigmas.
    s0 = max(dev_local[Role.HEAD][1] - MOUNT_MEAN[Role.HEAD][1], 0.5) / (ANKLE_HEIGHT + _HEAD_Y[0] - _ANKLE_Y[0])
    # Feet on the floor: ankle y = ANKLE_HEIGHT * s.
    row = np.zeros(6)
    row[1] = 1.0
    row[3:] = _ANKLE_Y
    row[3] -= ANKLE_HEIGHT
    rows.append(row / FLOOR_SIGMA_M)
    rhs.append(0.0)
    # Proportions near the canonical ones.
    for k in (4, 5):
        row = np.zeros(6)
        row[k], row[3] = 1.0, -1.0
        rows.append(row / (PROPORTION_SIGMA * s0))
        rhs.append(0.0)
    if height is not None:  # head joint at height - HEAD_TOP_M
        row = np.zeros(6)
        row[1] = 1.0
        row[3:] = _HEAD_Y
        rows.append(row / FLAG_SIGMA_M)
        rhs.append((height - HEAD_TOP_M) / FLAG_SIGMA_M)
    if arm_span is not None:  # arm_span - stature goes into the two arm chains (see arm_span_of)
        # 2 * (a - s) * arm_len = span - (head_y_world + HEAD_TOP_M)
        arm_len = _HAND_X[1]
        row = np.zeros(6)
        row[4] = 2 * arm_len
        row[3] = -2 * arm_len
        row[1] += 1.0
        row[3:] += _HEAD_Y
        rows.append(row / FLAG_SIGMA_M)
        rhs.append((arm_span - HEAD_TOP_M) / FLAG_SIGMA_M)
    for k, v in fixed.items():
        row = np.zeros(6)
        row[k] = 1.0
        rows.append(row / 1e-5)
        rhs.append(v / 1e-5)
    A = np.array(rows)
    b = np.array(rhs)
    x, *_ = np.linalg.lstsq(A, b, rcond=None)
    r = A @ x - b
    dyaw = np.degrees(np.angle(np.exp(1j * (yaw - yaw_hmd)))) / HMD_YAW_SIGMA_DEG
    return _Fit(x=x, cost=float(r @ r + dyaw * dyaw))


def _fit_at(devs: dict[Role, DevicePose], yaw: float, yaw_hmd: float, height, arm_span, fixed,
            mounts_world: dict[Role, np.ndarray]) -> _Fit:
    qi = quat.conj(quat.from_yaw(np.array(yaw)))
    local = {r: quat.rotate(qi, d.position) for r, d in devs.items()}
    sig = np.full(3, PIVOT_SIGMA_M)
    mounts = {r: (quat.rotate(qi, m), sig) for r, m in mounts_world.items()}
    return _solve(local, yaw, yaw_hmd, height, arm_span, fixed, mounts)


def fit_body(devs: dict[Role, DevicePose], height: float | None = None, arm_span: float | None = None,
             search_deg: float = 20.0, pivots: dict[Role, Pivot] | None = None,
             ) -> tuple[np.ndarray, float, float, float, float, list[str]]:
    """The T-pose under the user: (root (3,), yaw, s, a, l, warnings). ``pivots``: good
    pivot fits by role; their joints replace the typical mounts."""
    yaw_hmd = facing_of_hmd(devs[Role.HEAD])
    warnings: list[str] = []
    fixed: dict[int, float] = {}
    # A pivot puts the joint at device x pivot: the device sits at joint - R_device . pivot.
    mounts_world = {r: -quat.rotate(devs[r].rotation, p.local) for r, p in (pivots or {}).items() if p.ok}

    def fit_yaw(y: float, fixed: dict[int, float]) -> _Fit:
        return _fit_at(devs, y, yaw_hmd, height, arm_span, fixed, mounts_world)

    def search(fixed: dict[int, float]) -> tuple[float, _Fit]:
        grid = yaw_hmd + np.radians(np.arange(-search_deg, search_deg + 1e-9, 1.0))
        fits = [fit_yaw(y, fixed) for y in grid]
        k = int(np.argmin([f.cost for f in fits]))
        # Golden-section refinement around the best grid point.
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        g = (np.sqrt(5) - 1) / 2
        c, d = hi - g * (hi - lo), lo + g * (hi - lo)
        fc = fit_yaw(c, fixed).cost
        fd = fit_yaw(d, fixed).cost
        for _ in range(30):
            if fc < fd:
                hi, d, fd = d, c, fc
                c = hi - g * (hi - lo)
                fc = fit_yaw(c, fixed).cost
            else:
                lo, c, fc = c, d, fd
                d = lo + g * (hi - lo)
                fd = fit_yaw(d, fixed).cost
        y = 0.5 * (lo + hi)
        return y, fit_yaw(y, fixed)

    yaw, fit = search(fixed)
    # Limb proportions within bounds: clamp and solve again with them fixed.
    lo, hi = PROPORTION_BOUNDS
    for k, name in ((4, "arms"), (5, "legs")):
        s = fit.x[3]
        ratio = fit.x[k] / s
        if not lo <= ratio <= hi:
            clamped = float(np.clip(ratio, lo, hi))
            warnings.append(
                f"{name} measure {ratio * 100 - 100:+.0f}% against the avatar's proportions; "
                f"clamped to {clamped * 100 - 100:+.0f}%"
            )
            fixed[k] = clamped  # relative, resolved below
    if fixed:
        # Fix the clamped scales at ratio * s with s from the first fit, then solve again.
        s = fit.x[3]
        yaw, fit = search({k: v * s for k, v in fixed.items()})
    qy = quat.from_yaw(np.array(yaw))
    root = quat.rotate(qy, fit.x[:3])
    s, a, l = (float(v) for v in fit.x[3:])
    return root, float(yaw), s, a, l, warnings


def stature_of(root_y: float, s: float, a: float, l: float) -> float:
    return float(root_y + _HEAD_Y @ np.array([s, a, l]) + HEAD_TOP_M)


def arm_span_of(stature: float, s: float, a: float) -> float:
    """Fingertip arm span: a person of canonical proportions has an arm span equal to
    their stature; longer or shorter arms add their difference, twice."""
    return float(stature + 2 * _HAND_X[1] * (a - s))


# ----------------------------------------------------------------------------- all of it


def fit_pivots(roles: dict[Role, DevicePose], pivot_frames: dict[str, np.ndarray] | None,
               ) -> tuple[dict[Role, Pivot], list[str]]:
    """Pivot fits of the headset and controllers from their poses (serial -> (N, 3, 4)) during
    the pivot step, and a warning for each that cannot be used."""
    if pivot_frames is None:
        return {}, []
    pivots: dict[Role, Pivot] = {}
    warnings: list[str] = []
    for role in PIVOT_ROLES:
        dev = roles[role]
        piv = fit_pivot(pivot_frames.get(dev.serial, np.zeros((0, 3, 4))), role)
        pivots[role] = piv
        if not piv.ok:
            what = "wrist" if role != Role.HEAD else "head"
            warnings.append(f"{device_text(role)} ({dev.serial}): {what} pivot not used, {piv.problem}; "
                            f"a typical mount is assumed instead")
    return pivots, warnings


def solve(devices: dict[str, DevicePose], overrides: dict[str, str] | None = None, height: float | None = None,
          arm_span: float | None = None, force: bool = False,
          pivot_frames: dict[str, np.ndarray] | None = None) -> CalibrationResult:
    """Calibrate from averaged T-pose device poses (by serial), and optionally the device
    poses of the pivot step (serial -> (N, 3, 4) matrices; see calibration/pivot.py).

    ``force`` turns failed T-pose checks into warnings."""
    roles, warnings = assign_roles(devices, overrides)
    if height is not None and not HEIGHT_RANGE_M[0] <= height <= HEIGHT_RANGE_M[1]:
        raise CalibrationError(f"--height {height} m is outside {HEIGHT_RANGE_M[0]:g}..{HEIGHT_RANGE_M[1]:g} m")
    if arm_span is not None and not ARM_SPAN_RANGE_M[0] <= arm_span <= ARM_SPAN_RANGE_M[1]:
        raise CalibrationError(f"--arm-span {arm_span} m is outside {ARM_SPAN_RANGE_M[0]:g}..{ARM_SPAN_RANGE_M[1]:g} m")
    yaw_hmd = facing_of_hmd(roles[Role.HEAD])
    problems = check_tpose(roles, yaw_hmd)
    if problems:
        if not force:  # (which trackers were left out may be why: say so)
            extra = [w for w in warnings if "trackers: using" in w]
            raise CalibrationError("not a T-pose: " + "; ".join(problems + extra) + " (or --force)")
        warnings.extend(f"not a T-pose: {p}" for p in problems)
    pivots, w = fit_pivots(roles, pivot_frames)
    warnings.extend(w)
    root, yaw, s, a, l, w = fit_body(roles, height=height, arm_span=arm_span, pivots=pivots)
    warnings.extend(w)
    if not all(SCALE_RANGE[0] <= x <= SCALE_RANGE[1] for x in (s, a, l)):  # (--force or not: no such body)
        raise CalibrationError(
            f"the devices do not make a standing body (scales: torso {s:.2f}, arms {a:.2f}, legs {l:.2f} of "
            f"the avatar's; {SCALE_RANGE[0]:g}..{SCALE_RANGE[1]:g} would be a person): check which device is "
            f"which (--roles) and stand in a T-pose")
    skeleton = Skeleton(offsets=scaled_offsets(s, a, l))
    qy = quat.from_yaw(np.array(yaw))
    J = len(skeleton.names)
    tpos, trot = skeleton.tpose()  # the feet flat as the mocap stands (skeleton.TPOSE_LOCAL)
    jpos = quat.rotate(np.broadcast_to(qy, (J, 4)), tpos) + root
    jrot = quat.mul(np.broadcast_to(qy, (J, 4)), trot)
    offsets: dict[Role, tuple[np.ndarray, np.ndarray]] = {}
    residuals: dict[Role, float] = {}
    for role, d in roles.items():
        j = BY_ROLE[role].joint_index
        qd_inv = quat.conj(d.rotation)
        piv = pivots.get(role)
        # A measured pivot is the joint itself; elsewhere the placed skeleton's joint.
        t = piv.local.copy() if piv is not None and piv.ok else quat.rotate(qd_inv, jpos[j] - d.position)
        q = quat.normalize(quat.mul(qd_inv, jrot[j]))
        offsets[role] = (t, q if q[0] >= 0 else -q)
        pred = jpos[j] + quat.rotate(qy, MOUNT_MEAN[role])
        residuals[role] = float(np.linalg.norm(d.position - pred))
    stature = stature_of(root[1], s, a, l)
    dims = {
        "height": stature,
        "arm_span": arm_span_of(stature, s, a),
        "hip_height": float(root[1]),
        "eye_height": float(roles[Role.HEAD].position[1]),
        "wrist_span": float(np.linalg.norm(jpos[JI["LeftHand"]] - jpos[JI["RightHand"]])),
    }
    if not 1.3 <= stature <= 2.2:
        warnings.append(f"measured height {stature:.2f} m looks unusual; pass --height if it is wrong")
    for role, r in residuals.items():
        if r > 0.12:
            warnings.append(
                f"{device_text(role)} ({roles[role].serial}) sits {r * 100:.0f} cm from where it usually is on the body"
            )
    dyaw = np.degrees(np.angle(np.exp(1j * (yaw - yaw_hmd))))
    if abs(dyaw) > 10:
        warnings.append(f"your body faces {dyaw:+.0f} degrees from where the headset looks: look straight ahead")
    return CalibrationResult(
        roles=roles, skeleton=skeleton, scales={"torso": s, "arms": a, "legs": l}, dimensions=dims, root=root,
        yaw=yaw, joint_positions=jpos, joint_rotations=jrot, offsets=offsets, residuals=residuals, warnings=warnings,
        pivots=pivots,
    )
