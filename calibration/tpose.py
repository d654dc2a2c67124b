"""Is it a T-pose? Checks of the assigned devices, relative to the headset's height ``h``.

Each hand within 30 degrees of horizontal from the shoulders (about 0.87 h) and at least
0.25 h to the side; feet not crossed, not more than 0.3 h + 10 cm apart, both on the floor
(< 25 cm); the pelvis tracker between 0.35 h and 0.75 h; not crouching (the pelvis at least
CROUCH_RATIO times as far above the feet as the headset is above the pelvis).
"""
from __future__ import annotations

import numpy as np

from calibration.devices import DevicePose
from calibration.roles import PELVIS_BAND, left_axis
from tracker_daemon.tracking.sensors import Role

CROUCH_RATIO = 1.15  # pelvis-to-feet over headset-to-pelvis below this: knees bent
# The hands seen from the headset, in degrees ahead of the side axis (a T-pose: about -8 each, the eyes
# being ahead of the shoulders): both ahead by more than ARMS_FORWARD_DEG on average, the arms are held
# forward; one ahead and one behind by more than HEAD_TURN_DEG each, the head is turned away from them.
# Either shifts the fitted body by tens of centimetres (arms 45 degrees forward: the pelvis offset 20 cm).
ARMS_FORWARD_DEG = 20.0
HEAD_TURN_DEG = 15.0


def check_tpose(roles: dict[Role, DevicePose], yaw: float) -> list[str]:
    """Problems that make this not a T-pose (an empty list when it is one)."""
    problems = []
    hmd = roles[Role.HEAD].position
    h = hmd[1]
    if h < 1.0:
        problems.append(f"the headset is {h:.2f} m above the floor: stand up (or check SteamVR's floor height)")
        return problems
    left = left_axis(yaw)
    ahead = np.array([-left[2], 0.0, left[0]])  # the facing direction: the left axis turned 90 degrees right
    shoulder_y = h * 0.87  # eye height ~0.94 H, shoulders ~0.82 H
    forward = {}
    for r in (Role.LEFT_HAND, Role.RIGHT_HAND):
        p = roles[r].position
        d = p - hmd
        out = abs(float(np.dot(d, left)))
        forward[r] = float(np.degrees(np.arctan2(float(np.dot(d, ahead)), max(out, 1e-6))))
        horiz = float(np.linalg.norm(d[[0, 2]]))
        elev = np.degrees(np.arctan2(p[1] - shoulder_y, max(horiz, 1e-6)))
        word = "left" if r == Role.LEFT_HAND else "right"
        if abs(elev) > 30.0:
            problems.append(
                f"{word} arm is {'raised' if elev > 0 else 'lowered'} {abs(elev):.0f} degrees: hold both arms out "
                f"horizontally"
            )
        elif out < 0.25 * h:
            problems.append(f"{word} hand is only {out:.2f} m to the side: stretch both arms out sideways")
    if not problems:
        both = 0.5 * (forward[Role.LEFT_HAND] + forward[Role.RIGHT_HAND])
        turn = 0.5 * (forward[Role.LEFT_HAND] - forward[Role.RIGHT_HAND])  # > 0: the head looks left of them
        if both > ARMS_FORWARD_DEG:
            problems.append(f"arms held {both:.0f} degrees forward: hold them straight out to the sides")
        elif abs(turn) > HEAD_TURN_DEG:
            problems.append(f"head turned about {abs(turn):.0f} degrees to the {'left' if turn > 0 else 'right'} "
                            f"of your arms: look straight ahead")
    lf, rf = roles[Role.LEFT_FOOT].position, roles[Role.RIGHT_FOOT].position
    sep = float(np.dot(lf - rf, left))
    if sep < -0.02:
        problems.append("feet crossed (the left-foot tracker is right of the right one): stand with feet apart")
    elif sep > 0.30 * h + 0.1:
        problems.append(f"feet {sep:.2f} m apart: stand with your feet about hip-width apart")
    for r, p in (("left", lf), ("right", rf)):
        if p[1] > 0.25:
            problems.append(f"{r} foot is lifted ({p[1]:.2f} m): stand on both feet")
    hip = roles[Role.HIPS].position
    if not PELVIS_BAND[0] * h < hip[1] < PELVIS_BAND[1] * h:
        problems.append(f"pelvis tracker at {hip[1]:.2f} m for a headset at {h:.2f} m: is it on your belt?")
        return problems
    # Standing, the pelvis is about 1.4x (1.35..1.65 over the synthesized bodies) as far above the feet
    # as the headset is above the pelvis; bent knees shorten the first and not the second.
    legs = float(hip[1] - 0.5 * (lf[1] + rf[1]))
    torso = float(h - hip[1])
    if torso > 0 and legs / torso < CROUCH_RATIO:
        problems.append(f"you seem to be crouching (pelvis {legs:.2f} m above the feet, headset {torso:.2f} m "
                        "above the pelvis): stand up straight")
    return problems
