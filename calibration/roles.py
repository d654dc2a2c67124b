"""Which device is which: every role (:class:`Role`) gets its tracked device.

The HMD is the head. Controllers take their OpenVR hand (``LeftHand``/``RightHand``);
without one, left and right come from their side of the HMD's facing. Of the trackers
the two lowest are the feet (left/right by the HMD's facing), the remaining one the
pelvis. ``--roles SERIAL=ROLE,...`` (:func:`parse_roles`) overrides any of it.
"""
from __future__ import annotations

import re

import numpy as np

from calibration.devices import DevicePose
from calibration.errors import CalibrationError
from tracker_daemon.kinematics import quat
from tracker_daemon.tracking.sensors import BY_ROLE, DeviceClass, Role, role_named

# The order calibration goes through the roles: the calibration file's devices, the report's
# lines and the fit's equations are in it (the sensor table's is the model's sparse order).
CALIBRATION_ORDER: tuple[Role, ...] = (
    Role.HEAD, Role.LEFT_HAND, Role.RIGHT_HAND, Role.HIPS, Role.LEFT_FOOT, Role.RIGHT_FOOT,
)
_HANDS = (Role.LEFT_HAND, Role.RIGHT_HAND)
FOOT_REACH_M = 0.8  # a foot tracker in a T-pose is this close to the headset's vertical line, at most
LOW_BELOW = 0.3  # of the headset's height: a foot tracker is lower
PELVIS_BAND = (0.35, 0.75)  # of the headset's height: where a pelvis tracker is (tpose.py checks it too)
_FEET = (Role.LEFT_FOOT, Role.RIGHT_FOOT)


def device_text(role: Role) -> str:
    """A role's device in calibration's messages: the sensor table's display name with the
    body part spelled out, since calibration is what decides it ("left-hand controller",
    "left-foot tracker", "headset (HMD)", "pelvis tracker")."""
    s = BY_ROLE[Role(role)]
    if s.limb is not None:  # "left controller" -> "left-hand controller"
        side, part = re.findall("[A-Z][a-z]+", s.role.value)
        return f"{side.lower()}-{part.lower()} {s.display_name.split()[-1]}"
    if s.device_class is DeviceClass.HMD:
        return f"{s.display_name} ({s.device_class})"
    return s.display_name


def normalize_role(name: str) -> Role:
    r = role_named(name)
    if r is None:
        raise CalibrationError(f"unknown role {name!r} (roles: {', '.join(CALIBRATION_ORDER)})")
    return r


def parse_roles(spec: str | None) -> dict[str, Role]:
    """``'LHR-1=LeftFoot,LHR-2=Hips'`` -> {serial: role}."""
    out: dict[str, Role] = {}
    if not spec:
        return out
    for item in spec.split(","):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise CalibrationError(f"--roles: {item!r} is not SERIAL=ROLE")
        serial, name = (x.strip() for x in item.split("=", 1))
        if not serial:  # (said before the T-pose, not after it as "no tracked device with serial ''")
            raise CalibrationError(f"--roles: {item!r} has no serial before the '='")
        role = normalize_role(name)
        if serial in out and out[serial] != role:
            raise CalibrationError(f"--roles: {serial} is given two roles ({out[serial]}, {role})")
        out[serial] = role
    by_role: dict[Role, str] = {}
    for serial, role in out.items():
        if role in by_role:
            raise CalibrationError(
                f"two devices fighting for {role}: --roles gives it to both {by_role[role]} and {serial}"
            )
        by_role[role] = serial
    return out


def facing_of_hmd(hmd: DevicePose) -> float:
    """The HMD's yaw (radians, 0 = looking along +Z): OpenVR's HMD looks along its -Z."""
    return float(quat.yaw_of(hmd.rotation, np.array([0.0, 0.0, -1.0])))


def left_axis(yaw: float) -> np.ndarray:
    """The user's left (+X of the facing frame) in the world, for a facing ``yaw``."""
    return quat.rotate(quat.from_yaw(np.array(yaw)), np.array([1.0, 0.0, 0.0]))


def _fmt_devices(devs: list[DevicePose]) -> str:
    return ", ".join(f"{d.serial} at {d.position[1]:.2f} m" for d in devs) or "none"


def _missing(roles: list[Role], found: str) -> CalibrationError:
    return CalibrationError(
        "missing device: no " + " and no ".join(device_text(r) for r in roles)
        + f" is tracking ({found}); switch it on, or check that SteamVR sees it"
    )


def assign_roles(devices: dict[str, DevicePose], overrides: dict[str, str] | None = None,
                 ) -> tuple[dict[Role, DevicePose], list[str]]:
    """Give every role its device. Returns (role -> device in CALIBRATION_ORDER, warnings)."""
    overrides = dict(overrides or {})
    warnings: list[str] = []
    roles: dict[Role, DevicePose] = {}
    for serial, role in overrides.items():
        if serial not in devices:
            seen = ", ".join(sorted(devices)) or "none"
            raise CalibrationError(f"--roles: no tracked device with serial {serial} (tracked: {seen})")
        roles[Role(role)] = devices[serial]
    free = [d for s, d in devices.items() if s not in overrides]

    # Head
    if Role.HEAD not in roles:
        hmds = [d for d in free if d.device_class == DeviceClass.HMD]
        if not hmds:
            raise CalibrationError("missing device: no headset (HMD) is tracking; put it on and try again")
        if len(hmds) > 1:
            raise CalibrationError(
                "two devices fighting for Head: " + " and ".join(d.label() for d in hmds) + " (use --roles)"
            )
        roles[Role.HEAD] = hmds[0]
        free.remove(hmds[0])
    hmd = roles[Role.HEAD]
    yaw = facing_of_hmd(hmd)
    left = left_axis(yaw)

    def side(d: DevicePose) -> float:  # + on the user's left
        return float(np.dot(d.position - hmd.position, left))

    # Hands
    need = [r for r in _HANDS if r not in roles]
    ctrls = [d for d in free if d.device_class == DeviceClass.CONTROLLER]
    if need:
        known: dict[Role, list[DevicePose]] = {}
        unknown = []
        for d in ctrls:
            if d.openvr_role in need:
                known.setdefault(Role(d.openvr_role), []).append(d)
            else:
                unknown.append(d)
        for r, ds in known.items():
            if len(ds) > 1:
                raise CalibrationError(
                    f"two devices fighting for {r}: " + " and ".join(d.label() for d in ds)
                    + f" both report the {r} role (use --roles SERIAL={r})"
                )
            roles[r] = ds[0]
        still = [r for r in need if r not in roles]
        if len(unknown) > len(still) and still:
            unknown.sort(key=lambda d: -abs(side(d)))
            warnings.append(f"{len(unknown)} controllers without a hand role; using the two farthest out")
            unknown = unknown[: len(still)]
        if len(still) == 2 and len(unknown) == 2:
            a, b = sorted(unknown, key=side, reverse=True)
            roles[Role.LEFT_HAND], roles[Role.RIGHT_HAND] = a, b
        elif len(still) == 1 and unknown:
            roles[still[0]] = max(unknown, key=lambda d: abs(side(d)))
        missing = [r for r in need if r not in roles]
        if missing:
            raise _missing(missing, f"controllers seen: {len(ctrls)}")
    for r in _HANDS:  # however the hand got its device: a hand on the other side makes a body inside out
        d = roles[r]
        sgn = 1.0 if r == Role.LEFT_HAND else -1.0
        if sgn * side(d) < -0.15:
            other = "right" if r == Role.LEFT_HAND else "left"
            if d.serial in overrides:
                why = f"--roles makes {d.serial} the {device_text(r)}, but it is on your {other} side: check --roles"
            elif d.openvr_role == r:
                why = (f"the {device_text(r)} ({d.serial}) is on your {other} side: arms crossed, or controllers "
                       f"swapped between hands (swap them, or pass --roles)")
            else:
                why = f"both controllers are on your {other} side: hold your arms straight out to the sides"
            raise CalibrationError(f"not a T-pose: {why}")
    for d in list(free):
        if any(d is v for v in roles.values()):
            free.remove(d)

    # Trackers: the feet low down on each side, the pelvis at a pelvis's height.
    trackers = sorted((d for d in free if d.device_class == DeviceClass.TRACKER), key=lambda d: d.position[1])
    need_feet = [r for r in _FEET if r not in roles]
    need_hips = Role.HIPS not in roles
    n_need = len(need_feet) + int(need_hips)
    h = max(hmd.position[1], 0.5)
    low = [d for d in trackers if d.position[1] < LOW_BELOW * h]  # (the feet come from these)
    if len(trackers) < n_need:
        missing = []
        if need_hips and len(low) == len(trackers):
            missing.append(Role.HIPS)
        n_feet_missing = max(0, len(need_feet) - len(low))
        if n_feet_missing == 1 and len(need_feet) == 2 and low:
            missing.append(Role.RIGHT_FOOT if side(low[0]) > 0 else Role.LEFT_FOOT)
        elif n_feet_missing:
            missing.extend(need_feet[len(need_feet) - n_feet_missing:])
        if not missing:
            missing = ([Role.HIPS] if need_hips else []) + need_feet
        raise _missing(missing, f"found {len(trackers)} of {n_need} trackers: {_fmt_devices(trackers)}")

    def off_axis(d: DevicePose) -> float:  # horizontal distance from the headset's vertical line
        return float(np.linalg.norm((d.position - hmd.position)[[0, 2]]))

    # The feet: of the trackers low down (below 0.3 h), those within a step of the body (not a spare
    # lying in the room), and of those the lowest on each side of it (not a shin or knee tracker).
    floor = [d for d in low if off_axis(d) < FOOT_REACH_M] or sorted(low, key=off_axis)
    sides = ([d for d in floor if side(d) > 0], [d for d in floor if side(d) <= 0])
    if len(need_feet) == 2 and all(sides):
        feet = [min(sides[0], key=lambda d: d.position[1]), min(sides[1], key=lambda d: d.position[1])]
    else:
        feet = floor[: len(need_feet)]
    if len(feet) < len(need_feet):  # (too few on the floor: the lowest; the T-pose check says what is wrong)
        feet += [d for d in trackers if d not in feet][: len(need_feet) - len(feet)]
    rest = [d for d in trackers if d not in feet]
    if len(feet) == 2:
        a, b = sorted(feet, key=side, reverse=True)
        roles[Role.LEFT_FOOT], roles[Role.RIGHT_FOOT] = a, b
    elif len(feet) == 1:
        roles[need_feet[0]] = feet[0]
    if need_hips:
        if len(rest) > 1:
            # The pelvis: the one nearest the HMD's vertical line, of those at a pelvis's height
            # (0.35..0.75 h: not a chest or a knee tracker).
            rest.sort(key=lambda d: (not PELVIS_BAND[0] * h < d.position[1] < PELVIS_BAND[1] * h, off_axis(d)))
            warnings.append(
                f"{len(trackers)} trackers: using {rest[0].serial} as the pelvis, ignoring "
                + ", ".join(d.serial for d in rest[1:])
            )
        roles[Role.HIPS] = rest[0]
    for r in CALIBRATION_ORDER:  # the daemon finds each role's device by its serial, every frame
        d = roles[r]
        if not d.serial:
            raise CalibrationError(f"the {device_text(r)} (device {d.index}, {d.device_class}) reports no serial "
                                   f"number: the daemon could not find it again (check its driver, or the log's "
                                   f"'serial')")
    return {r: roles[r] for r in CALIBRATION_ORDER}, warnings
