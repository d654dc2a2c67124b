"""The plausibility gate: which measured device poses may be believed.

The tracking state asks it about every sensor's measured pose, every frame. A pose is
believed only when all of these hold (the limits are :class:`GateLimits`, configurable):

1. **finite**: no NaN or inf in the device's pose;
2. **a rotation**: the device's 3x3 block is orthonormal with determinant +1 (within
   ``orthonormal_tol``); a zero, scaled or sheared block is refused, whatever
   ``pose_valid`` says;
3. **in the room**: within ``room_m`` of the tracking-space origin (SteamVR's standing
   universe is centred on the play area; a few tens of metres is generous);
4. **on the body**: a body device (not the headset) within ``body_reach_m`` of the
   headset, when the headset is believed this frame;
5. **humanly possible speed**: no farther from the sensor's last believed position than
   ``max_speed_m_s`` times the time since, plus ``speed_slack_m`` (tracking noise, a
   late frame). A device that keeps answering poses that are consistent among themselves
   but far from the old one (SteamVR re-centred the space) is believed again after
   ``resync_s`` of such poses.

A refused pose is, for the tracking state, a lost one: held, then the loss policy. Each
sensor's refusals are counted by reason; a sensor's first refusal is reported, once.

The finiteness test itself (:func:`finite_rows`) is shared with the daemon's checks of the
engine's answer and of the frame it sends.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from tracker_daemon.tracking.sensors import HEAD, N_SENSORS, SENSORS

log = logging.getLogger(__name__)

# Why a pose was refused (the keys of the statistics).
NOT_FINITE, NOT_A_ROTATION, OUT_OF_ROOM, TOO_FAST, OFF_BODY = (
    "not finite", "not a rotation", "out of the room", "too fast", "off the body")
REASONS = (NOT_FINITE, NOT_A_ROTATION, OUT_OF_ROOM, TOO_FAST, OFF_BODY)
_EYE3 = np.eye(3)


def finite_rows(a: np.ndarray) -> np.ndarray:
    """(..., n) -> (...,) True where the whole row is finite."""
    return np.all(np.isfinite(a), axis=-1)


def rotation_blocks(r: np.ndarray, tol: float) -> np.ndarray:
    """(k, 3, 3) device rotation blocks -> (k,) True where one is a rotation: finite, orthonormal to ``tol``
    (R^T R - I, entry by entry) and not a mirror (det > 0). The gate's test, and the calibration's."""
    r = np.asarray(r, dtype=float)
    fin = np.all(np.isfinite(r), axis=(-2, -1))
    with np.errstate(invalid="ignore", over="ignore"):  # absurd entries (1e308) are refused, not warned about
        r = np.where(fin[:, None, None], r, 0.0)
        rtr = np.einsum("kji,kjl->kil", r, r) - _EYE3
        det = np.linalg.det(r)
        return fin & (np.abs(rtr).max(axis=(-2, -1)) <= tol) & (det > 0)


@dataclass
class GateLimits:
    room_m: float = 30.0
    max_speed_m_s: float = 20.0  # a fast punch or throw stays below; a teleport does not
    speed_slack_m: float = 0.10
    body_reach_m: float = 2.5  # head to a foot or a raised hand of a tall user, with room to spare
    orthonormal_tol: float = 0.05
    resync_s: float = 0.25

    def __post_init__(self) -> None:
        for name in ("room_m", "max_speed_m_s", "body_reach_m", "orthonormal_tol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"gate limit {name} must be a positive number, got {v!r}")
        for name in ("speed_slack_m", "resync_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"gate limit {name} must be >= 0, got {v!r}")


class PlausibilityGate:
    """Per-sensor plausibility of measured poses, with the state the speed test needs."""

    def __init__(self, limits: GateLimits | None = None, names: tuple[str, ...] | None = None) -> None:
        self.limits = limits or GateLimits()
        self.names = names or tuple(s.display_name for s in SENSORS)
        self.refused = {r: np.zeros(N_SENSORS, dtype=int) for r in REASONS}
        self._reported = np.zeros(N_SENSORS, dtype=bool)
        self._last_p = np.full((N_SENSORS, 3), np.nan)  # last believed position and when
        self._last_t = np.full(N_SENSORS, np.nan)
        self._cand_p = np.full((N_SENSORS, 3), np.nan)  # a refused-for-speed track, and since when
        self._cand_t = np.full(N_SENSORS, np.nan)
        self._cand_since = np.full(N_SENSORS, np.nan)

    def check(self, t: float, positions: np.ndarray, rotations: np.ndarray, valid: np.ndarray,
              device_rotations: np.ndarray | None = None) -> np.ndarray:
        """Measured sensor poses (6, 3), quaternions (6, 4), which the backend marked
        ``valid`` and, when known, the devices' own 3x3 blocks (6, 3, 3) -> (6,) believed."""
        p = np.asarray(positions, dtype=float)
        ok = np.asarray(valid, dtype=bool).copy()
        if self._all_believed(t, p, rotations, ok, device_rotations):
            # Every pose passes (nearly every frame): the same state updates as below, in a few calls.
            self._last_p[:] = p
            self._last_t.fill(t)
            self._cand_since.fill(np.nan)
            self._cand_t.fill(np.nan)
            return ok
        lim = self.limits
        why: list[str | None] = [None] * N_SENSORS

        def refuse(mask: np.ndarray, reason: str) -> None:
            for k in np.flatnonzero(mask & ok):
                why[k] = reason
            ok[mask] = False

        fin = finite_rows(p) & finite_rows(rotations)
        if device_rotations is not None:
            r = np.asarray(device_rotations, dtype=float)
            fin &= np.all(np.isfinite(r), axis=(-2, -1))
        refuse(~fin, NOT_FINITE)
        if device_rotations is not None:
            refuse(~rotation_blocks(r, lim.orthonormal_tol) & fin, NOT_A_ROTATION)
        with np.errstate(invalid="ignore", over="ignore"):
            refuse(~(np.linalg.norm(np.where(fin[:, None], p, 0.0), axis=-1) <= lim.room_m), OUT_OF_ROOM)
        # The headset first: the body test measures from it, so a glitching headset must not
        # take the five body devices down with it.
        head = np.zeros(N_SENSORS, dtype=bool)
        head[HEAD] = ok[HEAD]
        self._speed(t, p, head, refuse)
        if ok[HEAD]:
            with np.errstate(invalid="ignore", over="ignore"):
                far = np.linalg.norm(np.where(fin[:, None], p, 0.0) - p[HEAD], axis=-1) > lim.body_reach_m
            far[HEAD] = False
            refuse(far, OFF_BODY)
        body = ok.copy()
        body[HEAD] = False
        self._speed(t, p, body, refuse)
        # What is believed becomes the reference of the speed test, and ends any refused track.
        self._last_p[ok] = p[ok]
        self._last_t[ok] = t
        self._cand_since[ok] = np.nan
        self._cand_t[ok] = np.nan
        for k, reason in enumerate(why):
            if reason is not None:
                self.refused[reason][k] += 1
                if not self._reported[k]:
                    self._reported[k] = True
                    log.warning("%s: a pose %s was refused and counts as lost tracking (reported once; "
                                "every refusal is counted in the statistics, by reason)", self.names[k], _phrase(reason, lim))
        return ok

    def _all_believed(self, t: float, p: np.ndarray, rotations: np.ndarray, valid: np.ndarray,
                      device_rotations: np.ndarray | None) -> bool:
        """True when no test below would refuse any sensor this frame: the frame of a healthy
        setup, screened with a few whole-array calls and plain floats (the tests one by one, as
        :meth:`check` makes them, cost ~30 numpy calls on 6-row arrays). False: let check decide."""
        if p.shape != (N_SENSORS, 3) or not valid.all():
            return False
        # (The positions and blocks need no finiteness test of their own: a NaN or inf fails the room
        # and rotation tests below.)
        if not np.isfinite(rotations).all():
            return False
        lim = self.limits
        if device_rotations is not None:
            r = np.asarray(device_rotations, dtype=float)
            with np.errstate(invalid="ignore", over="ignore"):  # (check itself warns, if it must)
                rtr = np.einsum("kji,kjl->kil", r, r) - _EYE3  # (as check computes it)
                if not (np.abs(rtr).max() <= lim.orthonormal_tol and np.linalg.det(r).min() > 0):
                    return False
        rows = p.tolist()
        last_p = self._last_p.tolist()
        last_t = self._last_t.tolist()
        room, reach = lim.room_m, lim.body_reach_m
        hx, hy, hz = rows[HEAD]
        for k in range(N_SENSORS):
            x, y, z = rows[k]
            # (norms summed in numpy's order: the same floats as np.linalg.norm)
            if not math.sqrt(x * x + y * y + z * z) <= room:
                return False
            if k != HEAD:
                dx, dy, dz = x - hx, y - hy, z - hz
                if math.sqrt(dx * dx + dy * dy + dz * dz) > reach:
                    return False
            lt = last_t[k]
            if math.isfinite(lt):
                lx, ly, lz = last_p[k]
                dx, dy, dz = x - lx, y - ly, z - lz
                if math.sqrt(dx * dx + dy * dy + dz * dz) > lim.max_speed_m_s * max(t - lt, 0.0) + lim.speed_slack_m:
                    return False
        return True

    def _speed(self, t: float, p: np.ndarray, ok: np.ndarray, refuse) -> None:
        lim = self.limits
        known = ok & np.isfinite(self._last_t)
        if not known.any():
            return
        dt = np.maximum(t - self._last_t, 0.0)
        with np.errstate(invalid="ignore", over="ignore"):
            far = known & (np.linalg.norm(p - self._last_p, axis=-1) > lim.max_speed_m_s * dt + lim.speed_slack_m)
        for k in np.flatnonzero(far):
            # Consistent with the track of refused poses? Then, after resync_s, believe it again.
            cdt = max(t - self._cand_t[k], 0.0) if np.isfinite(self._cand_t[k]) else np.inf
            steady = np.isfinite(cdt) and np.linalg.norm(p[k] - self._cand_p[k]) <= lim.max_speed_m_s * cdt + \
                lim.speed_slack_m
            if not steady:
                self._cand_since[k] = t
            self._cand_p[k], self._cand_t[k] = p[k], t
            if steady and t - self._cand_since[k] >= lim.resync_s:
                far[k] = False
                log.warning("%s: believed again at its new place after %.2f s of steady poses %.2f m from "
                            "the last believed one (the tracking space was moved?)", self.names[k],
                            t - self._cand_since[k], float(np.linalg.norm(p[k] - self._last_p[k])))
        refuse(far, TOO_FAST)

    def summary(self, short_names: tuple[str, ...]) -> dict[str, dict[str, int]]:
        """{reason: {sensor: count}} of the reasons that occurred."""
        return {r: {short_names[k]: int(n) for k, n in enumerate(c) if n} for r, c in self.refused.items() if c.any()}


def _phrase(reason: str, lim: GateLimits) -> str:
    return {
        NOT_FINITE: "with NaN or infinite values",
        NOT_A_ROTATION: "whose rotation block is not a rotation (zero, scaled or sheared)",
        OUT_OF_ROOM: f"farther than {lim.room_m:g} m from the tracking-space origin",
        TOO_FAST: f"that moved faster than {lim.max_speed_m_s:g} m/s from the last believed one",
        OFF_BODY: f"farther than {lim.body_reach_m:g} m from the headset",
    }[reason]
