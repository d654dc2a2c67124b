"""The reach step: after the network and its learned IK, the hands, feet and head go exactly where
their devices are (issue 13).

The learned IK brings the end effectors close (about 2 cm through the whole chain); a user
sees their own hands miss their controllers by that much. For each tracked limb this step
solves the last few centimetres analytically and touches nothing else:

- **arms and legs**: a two-bone solve (law of cosines, ``analytic_ik.two_bone_ik``) that puts
  the wrist on the controller's joint, or the ankle where the foot tracker's joint (the toes)
  needs it, keeping the network's own swivel (its elbow or knee) as the pole (an arm's with
  ``pole_mix``, 5 cm, of the IK baseline's elbow direction added: a nearly straight arm's own bend is
  a few millimetres, and its swivel flickered with the network's wobble); then the hand takes
  the controller's rotation, and the toes the foot tracker's (the calibration measured the tracker's
  joint at the toes), the foot turned with them by the network's bend of the toes;
- **forearm twist**: of the hand's twist about the forearm (pronation and supination), the forearm
  bone takes ``twist_share`` (half by default) and the wrist keeps the rest, so that a skinned
  forearm turns along its length instead of wrapping like a sweet at the wrist. Turning the forearm
  about its own axis moves neither the hand nor its world rotation. The mocap itself does not agree
  on a split: dataset-1's solver leaves the forearm untwisted (all of it at the wrist, up to 48
  degrees), dataset-2's puts it in the forearm (the wrist steady at about 7 degrees); half is the
  spread of Unity's humanoid default (lower-arm twist 0.5);
- **shoulders**: a controller just beyond the arm's reach (the network's clavicle a little low or
  back, as it holds them in a T-pose) turns that clavicle about the shoulder joint, towards it, by
  just enough for the arm to reach (a closed form: the law of cosines in the shoulder, arm and
  target triangle), at most ``shoulder_turn_deg`` (20 by default); nothing changes while the target
  is within the arm's reach;
- **head**: a few damped passes over spine, chest and neck aim the head at the headset's joint,
  then the head takes the headset's rotation. Each pass measures the three joints' aims from one
  pose and turns each by its share (``SPINE_SHARE``), the neck first, so each turns about the
  pivot it was measured at (Jacobi rather than cyclic coordinate descent: one step for the three
  joints, a third of the graph's nodes; on tuning logs the same head and 1 % less joint error).
  It runs first, so the arms are solved from where the shoulders end up.

A limb whose device is not tracking (held, lost, fading back) is left to the network, and the
step eases in and out over ``ease_frames`` frames when that changes, so it never adds a jump.
Targets out of reach (after the shoulder's turn) are approached with the limb straight.

Two halves: :meth:`ReachStep.update` (the easing weights from the tracking flags: a few numpy
calls, always here) and :meth:`ReachStep.solve` (the geometry). An engine whose tick graph
carries the solve (``export/reach_graph.py``, its torch twin, held to this one by
tests/test_reach_graph.py) is handed the weights instead; :meth:`ReachStep.apply` is both.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracker_daemon.engines.analytic_ik import IKBaselineConfig, two_bone_ik
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.fk import forward_kinematics_frame
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, LIMB_CHAINS, PARENTS
from tracker_daemon.tracking.sensors import HEAD, SENSOR_INDEX, SENSORS, Role

J = JOINT_INDEX
_DOWN = np.array([0.0, -1.0, 0.0])
_FWD = np.array([0.0, 0.0, 1.0])
SPINE = (J["Spine"], J["Chest"], J["Neck"])
# of its aim each takes, per pass (damped: the three turn at once, and a shared aim would overshoot); more
# on the lower spine: chosen on tuning logs of training styles (benchmarks/e2e.md, 21 Dec, fifth session)
SPINE_SHARE = (0.4, 0.3, 0.2)
# three passes: one lands the head 0.3 mm further on the tuning logs of training styles, but 6.0 mm against
# 2.4 (mean of 30 random bent poses) where the spine is far off; each pass is 48 graph nodes (benchmarks/e2e.md)
HEAD_PASSES = 3
HEAD_SOLVE = "jacobi"  # in the settings: a graph exported with the cyclic solve (before 21 Dec) has none
# the shoulder turns until the arm reaches at this much of its length: a straight arm has no elbow to keep
# the network's swivel with, and two_bone_ik solves it bent by a fraction of a millimetre
SHOULDER_REACH = 0.9995
SHOULDER_GAIN = 1.5  # the clavicle's turn per overshoot, at most, in radians per (metre / clavicle length)
# (3 turned a shoulder 4.5 degrees a tick as a hand moved out of reach; 1 and 1.5 scored the same on the
# tuning logs as 3, and 1.5 still puts a hand exactly on a controller a centimetre out)
# the IK baseline's elbow direction in the chest's frame (x left, y up, z forward), the left arm's
# (analytic_ik.IKBaselineConfig: down, back and a little out); its knee direction is the hips' forward
_IK_ELBOW = np.array([IKBaselineConfig.elbow_out, -IKBaselineConfig.elbow_down, -IKBaselineConfig.elbow_back])
POLE_MIX = 0.05
SHOULDER_PLANE = 1e-9  # sin of the angle under which clavicle and target are taken as one line (no turn)


@dataclass
class Limb:
    sensor: int  # index in the sensor table
    upper: int  # UpperArm / UpperLeg
    lower: int  # LowerArm / LowerLeg
    end: int  # Hand / Foot (the solved wrist or ankle)
    toes: int | None  # legs: the toes (the sparse joint)
    fallback_pole: np.ndarray
    shoulder: int | None = None  # arms: the clavicle joint (the upper arm's parent)
    # arms: the analytic IK baseline's elbow direction in the chest's frame, unit, mixed into the pole
    # (ReachStep.pole_mix); legs: none (zero: the knee is the network's alone)
    ik_pole: np.ndarray = field(default_factory=lambda: np.zeros(3))


def limbs() -> list[Limb]:
    """The four limbs in the sensor table's order, each with its joints."""
    out = []
    for s in SENSORS:
        if s.limb is None:
            continue
        chain = LIMB_CHAINS[s.limb]  # shoulder/hip .. end effector
        if s.limb.endswith("arm"):
            side = 1.0 if s.limb.startswith("left") else -1.0
            elbow = _IK_ELBOW * np.array([side, 1.0, 1.0])
            out.append(Limb(SENSOR_INDEX[s.role], chain[1], chain[2], chain[3], None, _DOWN, chain[0],
                            elbow / np.linalg.norm(elbow)))
        else:
            out.append(Limb(SENSOR_INDEX[s.role], chain[0], chain[1], chain[2], chain[3], _FWD))
    return out


@dataclass
class ReachStep:
    offsets: np.ndarray  # (J, 3) the calibrated user's skeleton
    ease_frames: int = 10
    legs: bool = True  # also the legs (False: arms and head only)
    head_passes: int = HEAD_PASSES  # damped Jacobi passes over the spine (more: closer, and dearer)
    twist_share: float = 0.5  # of the hand's twist about the forearm, the forearm's part (0: all at the wrist)
    shoulder_turn_deg: float = 20.0  # the most a clavicle turns for a controller out of the arm's reach (0: never)
    # metres of the IK baseline's elbow direction added to the network's elbow as the arm's pole: where the
    # network's own bend is a few millimetres its swivel flickers with them, and this steadies it (0: the
    # network's alone; chosen on tuning logs of training styles, benchmarks/e2e.md; the knees keep theirs)
    pole_mix: float = POLE_MIX
    _limbs: list[Limb] = field(default_factory=limbs)
    # per sensor, how much of the correction is applied (1 from the start: there is no earlier frame to
    # jump from; it eases out and back in as its device stops and starts tracking)
    _weight: np.ndarray = field(default_factory=lambda: np.ones(len(SENSORS)))

    def settings(self) -> dict:
        """What the solve depends on besides the skeleton (an engine's graph must solve with the same)."""
        return {"legs": bool(self.legs), "head_passes": int(self.head_passes), "head_solve": HEAD_SOLVE,
                "spine_share": [float(x) for x in SPINE_SHARE], "twist_share": float(self.twist_share),
                "shoulder_turn_deg": float(self.shoulder_turn_deg), "pole_mix": float(self.pole_mix)}

    @property
    def weight(self) -> np.ndarray:
        """(6,) per sensor, how much of the correction is applied now."""
        return self._weight

    def update(self, tracking: np.ndarray) -> np.ndarray:
        """One frame of easing: ``tracking`` (6,) which sensors are tracking now -> the weights (6,)."""
        step = 1.0 / max(self.ease_frames, 1)
        self._weight = np.clip(self._weight + np.where(tracking, step, -step), 0.0, 1.0)
        return self._weight

    def apply(self, local: np.ndarray, root: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray,
              tracking: np.ndarray) -> np.ndarray:
        """Local rotations (J, 4) with the tracked limbs and head on their targets (the sensors'
        fed joints (6, 3), (6, 4)); ``tracking`` (6,) which sensors are tracking now."""
        return self.solve(local, root, target_pos, target_rot, self.update(tracking))

    def solve(self, local: np.ndarray, root: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray,
              weight: np.ndarray) -> np.ndarray:
        """The solve alone, with the per-sensor weights (6,) given (0: left to the network, 1: on
        target, between: the slerp from the one to the other)."""
        w = np.asarray(weight, dtype=float)
        if not w.any():
            return local
        out = np.array(local, dtype=float)
        if w[HEAD] > 0:
            self._head(out, root, target_pos[HEAD], target_rot[HEAD])
            if w[HEAD] < 1:  # easing: blend the spine before the arms are solved from its shoulders
                joints = JOINTS_OF_SENSOR[HEAD]
                out[joints] = quat.slerp(np.asarray(local, float)[joints], out[joints], np.full(len(joints), w[HEAD]))
        pos, rot = forward_kinematics_frame(out, root, self.offsets)
        solved = np.array(out)
        for limb in self._limbs:
            if limb.toes is not None and not self.legs:
                continue
            if w[limb.sensor] > 0:
                self._limb(solved, pos, rot, limb, target_pos[limb.sensor], target_rot[limb.sensor])
                if w[limb.sensor] < 1:  # easing in or out: towards what it was before this limb's solve
                    joints = JOINTS_OF_SENSOR[limb.sensor]
                    solved[joints] = quat.slerp(out[joints], solved[joints], np.full(len(joints), w[limb.sensor]))
        return solved

    def _head(self, local: np.ndarray, root: np.ndarray, tp: np.ndarray, tq: np.ndarray) -> None:
        # One FK of the spine; then per pass the three aims from the same pose, applied from the neck
        # down: the neck's turn moves only the head, the chest's the neck and head, so each joint still
        # turns about where its aim was measured, and the bones above it carry all the turns below.
        pos, rot = forward_kinematics_frame(local, root, self.offsets)
        p = pos[list((*SPINE, J["Head"]))]  # (4, 3) Spine, Chest, Neck, Head
        r = rot[list(SPINE)]  # (3, 4) their world rotations
        share = np.asarray(SPINE_SHARE, dtype=float)
        for _ in range(self.head_passes):
            a, b = p[3] - p[:3], tp - p[:3]
            ok = (np.einsum("ij,ij->i", a, a) >= 1e-12) & (np.einsum("ij,ij->i", b, b) >= 1e-12)
            turn = quat.identity((3,))
            if ok.any():
                turn[ok] = quat.slerp(turn[ok], quat.between(a[ok], b[ok]), share[ok])
            t01 = quat.mul(turn[0], turn[1])
            below = np.array([turn[0], t01, quat.mul(t01, turn[2])])  # each bone's turns below it
            p = np.concatenate([p[:1], p[:1] + np.cumsum(quat.rotate(below, np.diff(p, axis=0)), axis=0)])
            r = quat.mul(below, r)
        parent = rot[J["Hips"]]
        for j, g in zip(SPINE, r):  # a world turn about the joint: L = G_parent^-1 G
            local[j] = quat.normalize(quat.mul(quat.conj(parent), g))
            parent = g
        local[J["Head"]] = quat.normalize(quat.mul(quat.conj(r[2]), tq))

    def _limb(self, local: np.ndarray, pos: np.ndarray, rot: np.ndarray, limb: Limb, tp: np.ndarray,
              tq: np.ndarray) -> None:
        o = self.offsets
        if limb.toes is None:
            end_rot = tq  # the hand takes the controller's rotation
            end_target = tp
        else:
            # The toes take the foot tracker's joint rotation, and the foot turns with them, keeping the
            # network's bend of the toes (so the ankle follows the tracker, not the network's guess of the
            # foot: that guess's wobble moved the ankle target, and a nearly straight leg's knee with it);
            # the ankle goes where the toes then land on the tracker's joint.
            end_rot = quat.normalize(quat.mul(tq, quat.conj(local[limb.toes])))
            end_target = tp - quat.rotate(end_rot, o[limb.toes])
            local[limb.toes] = quat.normalize(quat.mul(quat.conj(end_rot), tq))
        l1, l2 = float(np.linalg.norm(o[limb.lower])), float(np.linalg.norm(o[limb.end]))
        a, p_lower, p_end = pos[limb.upper], pos[limb.lower], pos[limb.end]
        r_upper, r_lower = rot[limb.upper], rot[limb.lower]
        parent = rot[PARENTS[limb.upper]]
        bend = p_lower - a  # the pole: the network's elbow or knee
        if self.pole_mix > 0 and limb.ik_pole.any():  # and a little of the IK baseline's (arms: in the chest's frame)
            frame = rot[PARENTS[limb.shoulder if limb.shoulder is not None else limb.upper]]
            bend = bend + self.pole_mix * quat.rotate(frame, limb.ik_pole)
        if limb.shoulder is not None:
            turn = shoulder_turn(pos[limb.shoulder], a, end_target, (l1 + l2) * SHOULDER_REACH,
                                 np.radians(self.shoulder_turn_deg))
            if turn is not None:  # the clavicle and the arm on it turned about the shoulder joint
                s = pos[limb.shoulder]
                a, p_lower, p_end = (s + quat.rotate(turn, p - s) for p in (a, p_lower, p_end))
                bend = quat.rotate(turn, bend)
                r_upper, r_lower, parent = (quat.mul(turn, r) for r in (r_upper, r_lower, parent))
                local[limb.shoulder] = quat.normalize(quat.mul(quat.conj(rot[PARENTS[limb.shoulder]]), parent))
        mid, u1, u2 = two_bone_ik(a, end_target, l1, l2, bend, limb.fallback_pole)
        old_u1 = p_lower - a
        old_u2 = p_end - p_lower
        swing1 = quat.between(old_u1, u1)
        g_upper = quat.normalize(quat.mul(swing1, r_upper))
        carried = quat.mul(swing1, r_lower)
        swing2 = quat.between(quat.rotate(swing1, old_u2), u2)
        g_lower = quat.normalize(quat.mul(swing2, carried))
        local[limb.upper] = quat.normalize(quat.mul(quat.conj(parent), g_upper))
        local[limb.lower] = quat.normalize(quat.mul(quat.conj(g_upper), g_lower))
        local[limb.end] = quat.normalize(quat.mul(quat.conj(g_lower), end_rot))
        if limb.toes is None and self.twist_share > 0:
            _share_twist(local, limb.lower, limb.end, o[limb.end], self.twist_share)


def shoulder_turn(shoulder: np.ndarray, upper: np.ndarray, target: np.ndarray, reach: float,
                  most: float) -> np.ndarray | None:
    """The world turn (4,) about the shoulder joint that brings the upper arm's joint to ``reach``
    (metres) of ``target``, turning it towards the target, at most ``most`` radians; None when the
    target is within reach already (or there is no direction to turn in).

    In the triangle shoulder S, upper-arm joint A, target T (clavicle c = |A - S|, t = |T - S|) the
    arm reaches once the angle at S between A and T is psi = arccos((t^2 + c^2 - reach^2) / (2 t c));
    it is phi now, so the clavicle would turn phi - psi about the triangle's normal. That need grows
    without bound where a turn gains little (the arm nearly along the clavicle), so the turn is also
    held under a soft ramp of the overshoot o = |T - A| - reach: most * tanh(g o / (c most)), at most
    g / c radians per metre of overshoot (``SHOULDER_GAIN`` 1.5: 1.6 degrees a millimetre on a 5.3 cm
    clavicle), so a controller jittering at the edge of the reach does not shake the shoulder; a
    centimetre out, across the clavicle, the hand is still exactly on it."""
    u, v = upper - shoulder, target - shoulder
    c, t = float(np.linalg.norm(u)), float(np.linalg.norm(v))
    normal = np.cross(u, v)
    n = float(np.linalg.norm(normal))
    if most <= 0 or n <= SHOULDER_PLANE * c * t:
        return None
    phi = 2.0 * np.arctan(n / (c * t + float(np.dot(u, v))))  # the angle between u and v, robust near 0
    x = (t * t + c * c - reach * reach) / (2.0 * t * c)
    psi = float(np.arccos(np.clip(x, -1.0, 1.0)))
    if phi <= psi:
        return None
    overshoot = float(np.linalg.norm(target - upper)) - reach
    theta = min(phi - psi, most * float(np.tanh(SHOULDER_GAIN * overshoot / (c * most))))
    return quat.from_axis_angle(normal / n, theta)


# Near a half turn the twist's short way round flips side (+180 is -180): the share tapers to nothing
# between 120 and 180 degrees of twist (the forearm turns back at most 1.6 degrees per degree of roll
# there), so it never turns over in one tick. Forearms rarely twist that far: pronation to supination
# spans about 180 degrees in all.
TWIST_TAPER_FROM = np.radians(120.0) / 2.0  # as a half angle


def twist_taper(half: float) -> float:
    """1 up to ``TWIST_TAPER_FROM`` (half the twist angle, radians), smoothstep down to 0 at pi/2."""
    u = min(max((half - TWIST_TAPER_FROM) / (np.pi / 2.0 - TWIST_TAPER_FROM), 0.0), 1.0)
    return 1.0 - u * u * (3.0 - 2.0 * u)


def _share_twist(local: np.ndarray, lower: int, end: int, bone: np.ndarray, share: float) -> None:
    """Move ``share`` of the end joint's twist about the bone (its offset in the lower joint's
    frame) into the lower joint: L_lower T, T^-1 L_end with T that part of the twist about
    the bone, so the end joint's position and world rotation stay as they were."""
    n = float(np.linalg.norm(bone))
    if n < 1e-9:
        return
    axis = bone / n
    q = local[end]
    half = np.arctan2(float(np.dot(q[1:], axis)), float(q[0]))  # half the twist angle, in (-pi, pi]
    if half > np.pi / 2:  # the short way round: the twist in (-180, 180] degrees
        half -= np.pi
    elif half < -np.pi / 2:
        half += np.pi
    part = share * twist_taper(abs(half)) * half
    t = np.array([np.cos(part), *(np.sin(part) * axis)])
    local[lower] = quat.normalize(quat.mul(local[lower], t))
    local[end] = quat.normalize(quat.mul(quat.conj(t), q))


# The joints each sensor's correction touches (for easing).
JOINTS_OF_SENSOR: dict[int, np.ndarray] = {SENSOR_INDEX[Role.HEAD]: np.array([*SPINE, J["Head"]])}
for _limb in limbs():
    JOINTS_OF_SENSOR[_limb.sensor] = np.array([_limb.upper, _limb.lower, _limb.end]
                                               + ([_limb.toes] if _limb.toes is not None else [])
                                               + ([_limb.shoulder] if _limb.shoulder is not None else []))
