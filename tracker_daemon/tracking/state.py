"""Per-device tracking loss, owned here from end to end: hold, keep the avatar stable, resume without a jump.

The calibration stage only measures (``valid`` per sensor, NaN where not). Everything a
lost device does is decided here:

0. **Gate**: a measured pose is believed only if it passes :mod:`tracker_daemon.tracking.gate` (finite, a rotation,
   in the room, on the body, humanly fast), kept on the hemisphere of the sensor's previous one.
1. **Hold** (lost for less than ``hold_s``, default 0.5 s): the last motion carried on for ``predict_s``,
   then (policy ``follow``) riding with its anchor as below, else frozen in the world; a lost pelvis rides
   with the headset at once (``hips_follow_head``: carried on, it runs past a user who stops).
2. **Lost** (``age >= hold_s``): said ONCE (a logging warning per loss episode; repeats
   of a flapping device within ``warn_interval_s`` are counted, not logged), and the
   avatar is kept stable. Policy ``follow`` (default): from that moment the joint rides
   rigidly with its anchor (the sensor table's ``anchor``: the pelvis for the feet, hands
   and head, the head for the pelvis), in the anchor's heading frame (position + yaw), so
   a dead hand tracker keeps its place beside the body instead of being left behind when
   the user walks. Policy ``hold``: the joint stays where it was in the world. Policy
   ``freeze``: the whole output pose is frozen (:attr:`TrackingState.freeze_output`).
   When the anchor is lost too, the joint stays where it is.
3. **Resume**: when the device comes back, the difference between what was fed and the
   true pose is faded out (an offset that decays to zero, smoothstep) over
   ``blend_frames`` frames, or longer (up to ``max_blend_frames``) where the difference is
   large, so that the fade never adds more than ``max_blend_speed_m`` /
   ``max_blend_speed_deg`` per frame: nothing jumps.
4. **Steady limbs**: while a sensor is not tracking, the engine's rotations of the joints it drives go
   through a low-pass (:meth:`TrackingState.steady`): a network asked about a guessed sensor may twitch.

A device never seen since start ("missing") sits at its calibrated T-pose place relative to its anchor,
announced once. Nothing here produces NaN: every fed pose passed the gate or is a blend of ones that did.
"""
from __future__ import annotations

import collections
import logging
import time
from dataclasses import dataclass, field

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, LIMB_CHAINS, N_JOINTS
from tracker_daemon.tracking.gate import GateLimits, PlausibilityGate
from tracker_daemon.tracking.predict import carried_on
from tracker_daemon.tracking.sensors import (
    ANCHOR_INDEX,
    HEAD,
    N_SENSORS,
    SENSORS,
    LossPolicy,
    Role,
    TrackingStatus,
)

log = logging.getLogger(__name__)

OK, HELD, LOST, MISSING, RESUMING = (TrackingStatus.OK, TrackingStatus.HELD, TrackingStatus.LOST,
                                     TrackingStatus.MISSING, TrackingStatus.RESUMING)
SHORT_NAMES = tuple(s.short_name for s in SENSORS)
_ANCHORS = np.array(ANCHOR_INDEX)
_ALL_OK = [OK] * N_SENSORS
# Update order: the head first (the pelvis's anchor), then the rest.
_ORDER = (HEAD,) + tuple(k for k in range(N_SENSORS) if k != HEAD)
# The joints whose rotations each sensor drives directly, steadied while it is not tracking.
# The pelvis: the spine's base (the root rotation itself stays the engine's); the head: neck and head.
_STEADIED = tuple(
    np.array([JOINT_INDEX["Spine"]]) if s.role == Role.HIPS
    else np.array([JOINT_INDEX["Neck"], JOINT_INDEX["Head"]]) if s.role == Role.HEAD
    else np.array(LIMB_CHAINS[s.limb])
    for s in SENSORS
)
# The same rows as one list, and the sensor each belongs to (the sets are disjoint): one slerp for all.
_STEADIED_ROWS = np.concatenate(_STEADIED)
_STEADIED_SENSOR = np.concatenate([np.full(len(idx), k) for k, idx in enumerate(_STEADIED)])


def _yaw_frame(q: np.ndarray) -> np.ndarray:
    return quat.from_yaw(quat.yaw_of(q))


@dataclass
class TrackingState:
    """Feeds the model from the calibrated sparse joints, with the loss policy applied."""

    hold_s: float = 0.5
    blend_frames: int = 10
    policy: LossPolicy = LossPolicy.FOLLOW
    warn_interval_s: float = 10.0
    max_blend_speed_m: float = 0.02  # per frame, added by the resume fade (a longer fade when needed)
    max_blend_speed_deg: float = 3.0
    max_blend_frames: int = 60
    rest_positions: np.ndarray | None = None  # (6, 3) calibrated T-pose sparse joints (for missing devices)
    rest_rotations: np.ndarray | None = None  # (6, 4)
    serials: tuple[str, ...] | None = None  # per sparse joint, for messages
    lost_smoothing: float = 0.25  # per frame, the low-pass of a not-tracking sensor's limb (1: none)
    predict_s: float = 0.1  # a gap this short carries the last motion on (bounded), and is taken back at once
    max_predict_speed_m_s: float = 5.0
    steady_release_frames: int = 10
    follow_in_hold: bool = True  # policy follow: a held pose rides with its anchor after predict_s
    snap_m: float = 0.03  # a return this close to what was fed is taken at once; farther ones fade
    snap_deg: float = 5.0
    max_predict_turn_deg: float = 45.0
    hips_follow_head: bool = True  # policy follow: a lost pelvis rides with the headset at once, not predicted
    flicker_window_s: float = 10.0  # this many dropouts of one sensor within the window: reported once
    flicker_count: int = 10
    gate_limits: GateLimits | None = None
    states: list[TrackingStatus] = field(default_factory=lambda: [MISSING] * N_SENSORS)
    losses: np.ndarray = field(default_factory=lambda: np.zeros(6, dtype=int))  # loss episodes, any length
    long_losses: np.ndarray = field(default_factory=lambda: np.zeros(6, dtype=int))  # past hold_s (announced)
    lost_frames: np.ndarray = field(default_factory=lambda: np.zeros(6, dtype=int))  # frames fed not-ok

    def __post_init__(self) -> None:
        try:
            self.policy = LossPolicy(self.policy)
        except ValueError:
            raise ValueError(f"tracking loss policy must be one of {', '.join(p.value for p in LossPolicy)}, "
                             f"got {self.policy!r}") from None
        if self.hold_s < 0:
            raise ValueError(f"hold time must be >= 0, got {self.hold_s}")
        self.blend_frames = max(int(self.blend_frames), 0)
        # how long a held sensor's last motion is carried on before it rides with its anchor (policy follow)
        self._follow_after = [0.0 if self.hips_follow_head and s.role == Role.HIPS else self.predict_s for s in SENSORS]
        self._out_pos = np.zeros((6, 3))
        self._out_rot = np.zeros((6, 4))
        self._out_rot[:, 0] = 1.0
        self._rel_pos = np.zeros((6, 3))  # lost joint in its anchor's heading frame
        self._rel_rot = np.zeros((6, 4))
        self._anchored = np.zeros(6, dtype=bool)
        self._good_rel_pos = np.zeros((6, 3))  # each joint relative to its anchor at its last good frame
        self._good_rel_rot = np.zeros((6, 4))
        self._good_rel = np.zeros(6, dtype=bool)
        # A frame with every sensor tracking keeps the poses (and anchors') its relative ones come from,
        # made when a loss needs them (:meth:`_good_rel_of`).
        self._rel_lazy = np.zeros(6, dtype=bool)
        self._snap_pos, self._snap_rot, self._snap_apos, self._snap_arot = (np.zeros((6, n)) for n in (3, 4, 3, 4))
        self._all_tracking = False  # the last update() took the all-tracking path
        self._blend_dp = np.zeros((6, 3))  # fed - true at the moment of return
        self._blend_dq = np.zeros((6, 4))  # fed * true^-1
        self._blend_dq[:, 0] = 1.0
        self._blend_left = np.zeros(6, dtype=int)
        self._blend_n = np.ones(6, dtype=int)
        self._announced = np.zeros(6, dtype=bool)
        self._last_warn = np.full(6, -np.inf)
        self._suppressed = np.zeros(6, dtype=int)
        self._started = False
        # The last believed pose of each sensor (the calibrated T-pose one before any) and when.
        self._good_pos = np.zeros((6, 3)) if self.rest_positions is None else np.array(self.rest_positions, float)
        self._good_rot = np.tile([1.0, 0.0, 0.0, 0.0], (6, 1)) if self.rest_rotations is None \
            else np.array(self.rest_rotations, float)
        self._good_t = np.full(6, np.nan)
        self._seen = np.zeros(6, dtype=bool)
        self._prev_pos, self._prev_rot = self._good_pos.copy(), self._good_rot.copy()  # the believed pose before
        self._prev_t = np.full(6, np.nan)
        self.gate = PlausibilityGate(self.gate_limits, names=tuple(self._name(k) for k in range(N_SENSORS)))
        self._dropouts: list[collections.deque] = [collections.deque() for _ in range(N_SENSORS)]
        self._flicker_reported = np.zeros(6, dtype=bool)
        self._steady_w = np.ones(6)  # per sensor, the low-pass weight of its limb (1: none)
        self._steady_idle = True  # every sensor tracking and every weight 1: steady() has nothing to do
        self._summary: tuple[tuple, dict[str, str]] | None = None  # (states, summary()) last made

    # -- helpers
    def _name(self, k: int) -> str:
        s = f" {self.serials[k]}" if self.serials and self.serials[k] else ""
        return f"{SENSORS[k].display_name}{s} ({SENSORS[k].joint})"

    def _warn_once(self, k: int, msg: str) -> None:
        now = time.perf_counter()
        if now - self._last_warn[k] >= self.warn_interval_s:
            extra = f" ({self._suppressed[k]} more short losses since the last message)" if self._suppressed[k] else ""
            log.warning("%s%s", msg, extra)
            self._last_warn[k] = now
            self._suppressed[k] = 0
        else:
            self._suppressed[k] += 1
            log.debug("%s", msg)

    @property
    def any_lost(self) -> bool:
        """Some device is past its hold time (policy ``freeze`` freezes the output then)."""
        return any(s in (LOST, MISSING) for s in self.states)

    @property
    def rejected(self) -> np.ndarray:
        """(6,) measured poses the gate refused, per sensor (all reasons)."""
        return sum(self.gate.refused.values())

    @property
    def freeze_output(self) -> bool:
        """Policy ``freeze`` and a device is lost (past its hold time; a device never seen sits at its
        T-pose place instead): the caller resends its last good frame."""
        return self.policy == LossPolicy.FREEZE and any(s == LOST for s in self.states)

    def summary(self) -> dict[str, str]:
        key = tuple(self.states)  # (the status line asks every tick; the states rarely change)
        if self._summary is None or self._summary[0] != key:
            self._summary = (key, {SHORT_NAMES[k]: str(s) for k, s in enumerate(key)})
        return dict(self._summary[1])

    def losses_by_sensor(self) -> dict[str, int]:
        """Loss episodes of each sensor, of any length (one dropped frame is one)."""
        return {SHORT_NAMES[k]: int(v) for k, v in enumerate(self.losses)}

    def statistics(self) -> dict:
        """What the final statistics report of tracking."""
        return {
            "device_states": self.summary(),
            "device_losses": self.losses_by_sensor(),
            "device_long_losses": {SHORT_NAMES[k]: int(v) for k, v in enumerate(self.long_losses)},
            "device_lost_frames": {SHORT_NAMES[k]: int(v) for k, v in enumerate(self.lost_frames)},
            "rejected_poses": self.gate.summary(SHORT_NAMES),
            "flickering_devices": [SHORT_NAMES[k] for k in np.flatnonzero(self._flicker_reported)],
        }

    def may_steady(self, last_local: np.ndarray | None) -> bool:
        """Whether :meth:`steady` may change the engine's pose this tick (False: it returns it as it is)."""
        idle = self._steady_idle and all(s == OK for s in self.states)
        return not idle and last_local is not None and self.lost_smoothing < 1.0

    def steady(self, local: np.ndarray, last_local: np.ndarray | None) -> np.ndarray:
        """The engine's local rotations (J, 4), with the limbs of not-tracking sensors
        (held, lost, missing, fading back in) low-passed towards ``last_local`` (the last
        good frame's), ``lost_smoothing`` per frame. When the sensor is tracking again the
        low-pass is let go over ``steady_release_frames``, not at once: its lag would jump."""
        w = self.steady_weights(last_local)
        return local if w is None else self.apply_steady(local, last_local, w)

    def steady_weights(self, last_local: np.ndarray | None) -> np.ndarray | None:
        """:meth:`steady`'s tick without the pose (for a tick graph that steadies it itself): the weights
        one tick further, and each joint's (J,) as :meth:`apply_steady` takes them (1: the engine's
        rotation), or None where steady returns the pose as it is."""
        all_ok = all(s == OK for s in self.states)
        if all_ok and self._steady_idle and self.lost_smoothing <= 1.0:
            return None  # (every weight stays 1: min(1 + step, 1), step >= 0)
        tracking = np.array([s == OK for s in self.states])
        step = (1.0 - self.lost_smoothing) / max(self.steady_release_frames, 1)
        self._steady_w = np.where(tracking, np.minimum(self._steady_w + step, 1.0), self.lost_smoothing)
        self._steady_idle = all_ok and bool(np.all(self._steady_w >= 1.0))
        if last_local is None or self.lost_smoothing >= 1.0:
            return None
        w = np.ones(N_JOINTS)
        w[_STEADIED_ROWS] = self._steady_w[_STEADIED_SENSOR]
        return w

    @staticmethod
    def apply_steady(local: np.ndarray, last_local: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """``local`` with each joint slerped from ``last_local`` by its ``weight`` (J,) (1: as it is); every
        pulled row in one slerp (row by row the same floats as one per sensor)."""
        pulled = weight < 1.0
        if not pulled.any():
            return local
        idx = np.flatnonzero(pulled)
        out = local.copy()
        out[idx] = quat.slerp(last_local[idx], local[idx], weight[idx])
        return out

    # -- fades (offset decay, speed-limited)
    def _start_fade(self, k: int, fed_p: np.ndarray, fed_q: np.ndarray, target_p: np.ndarray,
                    target_q: np.ndarray) -> None:
        """From now on, feed ``target + offset`` with an offset that starts at ``fed - target``
        and decays to zero: long enough that it adds at most max_blend_speed per frame."""
        self._blend_dp[k] = fed_p - target_p
        dq = quat.mul(fed_q, quat.conj(target_q))
        self._blend_dq[k] = dq if dq[0] >= 0 else -dq
        dist = float(np.linalg.norm(self._blend_dp[k]))
        ang = float(2.0 * np.degrees(np.arccos(np.clip(abs(self._blend_dq[k][0]), 0.0, 1.0))))
        need = 1.5 * max(dist / self.max_blend_speed_m, ang / self.max_blend_speed_deg)  # smoothstep peaks at 1.5x
        self._blend_n[k] = int(min(max(self.blend_frames, np.ceil(need)), self.max_blend_frames))
        self._blend_left[k] = self._blend_n[k] if self.blend_frames > 0 or need > 1 else 0

    def _offset(self, k: int, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``p, q`` with sensor k's current fade offset on top (the fade does not advance)."""
        if self._blend_left[k] <= 0:
            return p, q
        w = self._blend_left[k] / (self._blend_n[k] + 1)
        w = w * w * (3 - 2 * w)  # smoothstep: gentle at both ends
        dq = quat.slerp(np.array([1.0, 0.0, 0.0, 0.0]), self._blend_dq[k], w)
        return p + w * self._blend_dp[k], quat.normalize(quat.mul(dq, q))

    def _faded(self, k: int, p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """``p, q`` with the fade offset on top, and the fade one frame further."""
        if self._blend_left[k] <= 0:
            return p, q, False
        p, q = self._offset(k, p, q)
        self._blend_left[k] -= 1
        return p, q, True

    def _rel(self, p: np.ndarray, q: np.ndarray, ap: np.ndarray, aq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        yi = quat.conj(_yaw_frame(aq))
        return quat.rotate(yi, p - ap), quat.mul(yi, q)

    def _abs(self, k: int, ap: np.ndarray, aq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        y = _yaw_frame(aq)
        return ap + quat.rotate(y, self._rel_pos[k]), quat.normalize(quat.mul(y, self._rel_rot[k]))

    # -- prediction over short gaps
    def _predicted(self, k: int, age: float) -> tuple[np.ndarray, np.ndarray]:
        """The sensor's pose ``age`` s after its last believed one (:func:`carried_on`)."""
        return carried_on(self._good_pos[k], self._good_rot[k], self._prev_pos[k], self._prev_rot[k],
                          self._good_t[k] - self._prev_t[k], age, self.predict_s, self.max_predict_speed_m_s,
                          self.max_predict_turn_deg)

    def _good_rel_of(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Sensor k relative to its anchor at the last frame both were believed."""
        if self._rel_lazy[k]:  # the six of that frame at once, as update() made them (the same floats)
            lazy = self._rel_lazy
            rel_p, rel_q = self._rel(self._snap_pos, self._snap_rot, self._snap_apos, self._snap_arot)
            self._good_rel_pos[lazy], self._good_rel_rot[lazy] = rel_p[lazy], rel_q[lazy]
            lazy[:] = False
        return self._good_rel_pos[k], self._good_rel_rot[k]

    def _update_all_tracking(self, t: float, positions: np.ndarray,
                             rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update` when every sensor is believed and none is coming back or fading: the state that
        :meth:`_update_each` leaves, in whole-array steps (its loop costs ~0.2 ms in numpy's call overhead)."""
        q = np.array(rotations, dtype=float)
        flip = np.sum(q * self._good_rot, axis=-1) < 0
        if flip.any():
            q[flip] *= -1.0
        # The believed poses become the previous ones: the buffers swap (nothing else holds them).
        self._prev_pos, self._good_pos = self._good_pos, self._prev_pos
        self._prev_rot, self._good_rot = self._good_rot, self._prev_rot
        self._prev_t, self._good_t = self._good_t, self._prev_t
        self._good_pos[:] = positions
        self._good_rot[:] = q
        self._good_t.fill(t)
        np.copyto(self._snap_pos, self._good_pos)
        np.copyto(self._snap_rot, q)
        np.take(self._good_pos, _ANCHORS, axis=0, out=self._snap_apos)
        np.take(q, _ANCHORS, axis=0, out=self._snap_arot)
        if not self._all_tracking:  # (after a frame like this one these flags are set already)
            self._seen.fill(True)
            self._rel_lazy.fill(True)
            self._good_rel.fill(True)
            self._announced.fill(False)
            self._anchored.fill(False)
            self._all_tracking = True
        self.states[:] = _ALL_OK
        np.copyto(self._out_pos, self._good_pos)
        np.copyto(self._out_rot, q)
        self._started = True
        return self._out_pos.copy(), self._out_rot.copy()

    def _count_dropout(self, k: int, t: float) -> None:
        """A new loss episode of sensor k: counted; a sensor that drops out often is reported once."""
        self.losses[k] += 1
        recent = self._dropouts[k]
        recent.append(t)
        while recent and t - recent[0] > self.flicker_window_s:
            recent.popleft()
        if len(recent) >= self.flicker_count and not self._flicker_reported[k]:
            self._flicker_reported[k] = True
            log.warning("%s drops out often (%d times in the last %g s): each gap is bridged, but check its "
                        "line of sight to the base stations, its battery and its pairing", self._name(k),
                        len(recent), self.flicker_window_s)

    # -- per frame
    def update(self, t: float, positions: np.ndarray, rotations: np.ndarray, valid: np.ndarray,
               device_rotations: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """This frame's measured sparse joints (6, 3), (6, 4), which the backend marked
        ``valid``, and the devices' own 3x3 blocks (6, 3, 3) when known -> what to feed the
        model (copies). Rows that are not valid may hold anything."""
        ok = self.gate.check(t, positions, rotations, valid, device_rotations)
        if ok.all() and self._blend_left.max() <= 0 and (not self._started or all(s == OK or s == RESUMING
                                                                                     for s in self.states)):
            return self._update_all_tracking(t, positions, rotations)
        return self._update_each(t, positions, rotations, ok)

    def _update_each(self, t: float, positions: np.ndarray, rotations: np.ndarray,
                     ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`update` sensor by sensor, ``ok``: the gate's answer (every case: held, lost, back, fading)."""
        self._all_tracking = False
        # What a held sensor that is back now was predicted to be at this moment (before its new pose
        # replaces the ones the prediction rests on): close to the truth, the truth is taken at once.
        returning = {int(k): self._predicted(int(k), t - self._good_t[k])
                     for k in np.flatnonzero(ok) if self.states[k] == HELD and self._started
                     and not self._anchored[k]}
        if ok.any():
            q = np.asarray(rotations, dtype=float)[ok]
            # each on the hemisphere of its previous one (continuous inputs)
            flip = np.sum(q * self._good_rot[ok], axis=-1) < 0
            q[flip] *= -1.0
            self._prev_pos[ok], self._prev_rot[ok], self._prev_t[ok] = (
                self._good_pos[ok], self._good_rot[ok], self._good_t[ok])
            self._good_pos[ok] = np.asarray(positions, dtype=float)[ok]
            self._good_rot[ok] = q
            self._good_t[ok] = t
            self._seen |= ok
        pos, rot = self._good_pos, self._good_rot
        age = np.where(ok, 0.0, t - self._good_t)
        age = np.where(np.isfinite(age), age, np.inf)
        out_p, out_q = self._out_pos, self._out_rot
        prev_states = list(self.states)
        # Where each tracked joint sits relative to its tracked anchor, all six at once (the
        # steady state's only work: six separate small products cost more than the rest).
        both = ok & ok[_ANCHORS]
        if both.any():
            rel_p, rel_q = self._rel(pos[both], rot[both], pos[_ANCHORS[both]], rot[_ANCHORS[both]])
            self._good_rel_pos[both], self._good_rel_rot[both] = rel_p, rel_q
            self._good_rel[both] = True
            self._rel_lazy[both] = False
        for k in _ORDER:
            prev = prev_states[k]
            a = ANCHOR_INDEX[k]
            if ok[k]:
                if self._started and prev in (HELD, LOST, MISSING):
                    close = False
                    if k in returning:
                        pp, pq = returning[k]
                        close = (float(np.linalg.norm(pp - pos[k])) <= self.snap_m
                                 and float(np.degrees(quat.angle_between(pq, rot[k]))) <= self.snap_deg)
                        fed_p, fed_q = self._offset(k, pp, pq)  # what would be fed now, had it stayed away
                    elif self._anchored[k] and ok[a]:  # where the ride has it now (the last fed pose is a frame old)
                        fed_p, fed_q = self._offset(k, *self._abs(k, pos[a], rot[a]))
                    else:
                        fed_p, fed_q = out_p[k].copy(), out_q[k].copy()
                    if not close:
                        # Fade out the difference between what was fed and the truth.
                        self._start_fade(k, fed_p, fed_q, pos[k], rot[k])
                    # (else back after a short gap that was predicted closely: the truth at once, so that
                    # a device that drops frames at any rate is never left lagging)
                    if self._announced[k]:
                        log.info("%s is tracking again", self._name(k))
                self._announced[k] = False
                self._anchored[k] = False
                p, q, fading = self._faded(k, pos[k], rot[k])
                out_p[k], out_q[k] = p, q
                self.states[k] = RESUMING if fading else OK
                continue

            self.lost_frames[k] += 1
            if prev in (OK, RESUMING) and self._started:
                self._count_dropout(k, t)
            if not self._seen[k]:  # never seen since start
                if not self._announced[k]:
                    log.warning("%s not found: is it switched on and tracked? Using its calibrated T-pose place",
                                self._name(k))
                    self._announced[k] = True
                    self.losses[k] += 1
                    self.long_losses[k] += 1
                self.states[k] = MISSING
                if (self.policy != LossPolicy.HOLD and ok[a] and self.rest_positions is not None
                        and self.rest_rotations is not None):
                    if not self._anchored[k]:
                        self._rel_pos[k], self._rel_rot[k] = self._rel(
                            self.rest_positions[k], self.rest_rotations[k], self.rest_positions[a],
                            self.rest_rotations[a])
                        self._anchored[k] = True
                        if self._started:
                            tp, tq = self._abs(k, pos[a], rot[a])
                            self._start_fade(k, out_p[k].copy(), out_q[k].copy(), tp, tq)
                    tp, tq = self._abs(k, pos[a], rot[a])
                    out_p[k], out_q[k], _ = self._faded(k, tp, tq)
                elif not self._started:
                    out_p[k], out_q[k] = pos[k], rot[k]
                continue

            if float(age[k]) < self.hold_s:
                # Short loss: the last motion carried on briefly; then, with policy follow, the pose
                # rides with its anchor where it last was relative to it (faded in), else it stays
                # frozen in the world, as the model was trained. An unfinished fade keeps decaying on top.
                self.states[k] = HELD
                if self._anchored[k] and not ok[a]:
                    # riding with an anchor that is gone now too: stay exactly where the fed pose is
                    # (re-anchored, faded, when the anchor is back)
                    self._anchored[k] = False
                    self._blend_left[k] = 0
                    continue
                if (self.follow_in_hold and self.policy == LossPolicy.FOLLOW and float(age[k]) > self._follow_after[k]
                        and ok[a] and self._good_rel[k]):
                    if not self._anchored[k]:
                        self._rel_pos[k], self._rel_rot[k] = self._good_rel_of(k)
                        self._anchored[k] = True
                        tp, tq = self._abs(k, pos[a], rot[a])
                        # riding from the very first lost frame continues the last believed pose (an unfinished
                        # fade decays on top); from a carried-on or frozen pose to the ride: faded
                        if self._follow_after[k] > 0 or prev not in (OK, RESUMING):
                            self._start_fade(k, out_p[k].copy(), out_q[k].copy(), tp, tq)
                    tp, tq = self._abs(k, pos[a], rot[a])
                    out_p[k], out_q[k], _ = self._faded(k, tp, tq)
                    continue
                if float(age[k]) > self._follow_after[k] and self.follow_in_hold and self.policy == LossPolicy.FOLLOW \
                        and not ok[a]:
                    continue  # (the anchor is lost too: the fed pose stays where it is)
                bp, bq = self._predicted(k, float(age[k]))
                out_p[k], out_q[k], _ = self._faded(k, bp, bq)
                continue

            # Past the hold time: say so once, keep the avatar stable.
            if not self._announced[k]:
                self.long_losses[k] += 1
                self._announced[k] = True
                how = {LossPolicy.FOLLOW: "keeping it in place with the body",
                       LossPolicy.HOLD: "holding its last pose", LossPolicy.FREEZE: "freezing the avatar"}[self.policy]
                self._warn_once(k, f"{self._name(k)} lost tracking for more than {self.hold_s:g} s: {how}")
            self.states[k] = LOST
            if self.policy == LossPolicy.FOLLOW:
                if ok[a]:
                    if not self._anchored[k]:
                        # ride with the body where the device last was relative to it (not where the
                        # world-frozen pose has been left behind), faded in from the held pose
                        if self._good_rel[k]:
                            self._rel_pos[k], self._rel_rot[k] = self._good_rel_of(k)
                        else:
                            self._rel_pos[k], self._rel_rot[k] = self._rel(out_p[k], out_q[k], pos[a], rot[a])
                        self._anchored[k] = True
                        tp, tq = self._abs(k, pos[a], rot[a])
                        self._start_fade(k, out_p[k].copy(), out_q[k].copy(), tp, tq)
                    tp, tq = self._abs(k, pos[a], rot[a])
                    out_p[k], out_q[k], _ = self._faded(k, tp, tq)
                elif self._anchored[k]:
                    self._anchored[k] = False  # anchor gone too: stay where we are (re-faded when it returns)
                    self._blend_left[k] = 0
            else:
                self._blend_left[k] = 0  # hold / freeze: stay exactly where the fed pose is now
        self._started = True
        return out_p.copy(), out_q.copy()
