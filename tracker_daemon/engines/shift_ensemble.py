"""Shift ensemble: several estimates of the current frame, averaged (numpy, no torch).

The generator downsamples time with stride-2 convolutions three times, so it is not
shift-invariant: the same motion seen one frame later is sampled on the other
phase of the stride grid, and the window's last frame, the one the daemon shows,
wobbles from frame to frame at up to 30 Hz. That wobble is most of the jitter
(mean jerk) the learned method has beyond the ground truth's (model/README.md).

With ``phases`` K > 1 the current frame t is estimated K times: window k holds
frames t-63+k .. t and then k frames extrapolated at constant velocity (position
and angular), so that t sits at window index 63-k, on another phase of the grid;
nothing from the future is used. The K estimates are blended as dual quaternions
(linear blending, signs aligned to the first; DLB of Kavan et al.). K = 1 is the
paper's plain real-time inference.

**The sign of a window.** A rotation is q or -q; the network was trained on windows whose last frame
has w >= 0, earlier frames following by continuity (``dualquat.canonical_sign``). A hand turned
about 180 degrees from the pelvis sits on that boundary (a wave, a palm turned up overhead): as its
w crosses 0 the whole window of that sensor flips sign, and the network, which is not sign-invariant
there, answered 50-100 degrees apart on the arm from one tick to the next (issue 13: a waving arm's
elbow and both clavicles). So the daemon's windows share one anchor, the current frame, and its sign
holds from tick to tick (``sign_ref``, the last tick's anchor) until w is ``SIGN_BAND`` past the
boundary; only then does it flip, where the network sees the canonical side clearly. Without a
``sign_ref`` (the first tick) the anchor is canonical: w >= 0.
"""
from __future__ import annotations

import numpy as np

from tracker_daemon.kinematics import dualquat, quat

# How far past the hemisphere boundary (in w, the rotation's real part) a sensor's window keeps the sign of
# the tick before (0: every window canonical at its current frame). Chosen on tuning logs of training
# styles (benchmarks/e2e.md): 0.15 and 0.3 scored the same; 0.3 is about 35 degrees past the boundary.
SIGN_BAND = 0.3


def no_anchor(n_sensors: int = 6) -> np.ndarray:
    """(S, 4) the identity rotations: no anchor yet (a ``sign_ref`` of None), each sensor's current
    frame canonical (w >= 0)."""
    return quat.identity((n_sensors,))


def anchor_signs(real: np.ndarray, ref: np.ndarray | None, band: float = SIGN_BAND) -> np.ndarray:
    """The sign (S,) the current frame's root-space rotations ``real`` (S, 4) take: the one that
    agrees with ``ref`` (S, 4), the last tick's anchor (None: the identity, so w >= 0), unless that
    puts w below ``-band``."""
    real = np.asarray(real, dtype=float)
    ref = quat.identity() if ref is None else np.asarray(ref, dtype=float)
    # agreeing with ref unless that puts w below -band: the raw rotation flips where w is below -band
    # (it agrees with ref) or below +band (it does not; the graph's form, export/tick_graph.py)
    return np.where(real[..., 0] < np.sign(np.sum(real * ref, axis=-1)) * -band, -1.0, 1.0)


def anchored_sign(frames: np.ndarray, anchor: int, ref: np.ndarray | None, band: float = SIGN_BAND) -> np.ndarray:
    """Root-space DQs (F, S, 8) with one sign convention: frame ``anchor`` signed by
    :func:`anchor_signs`, every other frame by continuity with it."""
    frames = np.asarray(frames, dtype=float)
    r = frames[..., :4]
    step = np.where(np.sum(r[:-1] * r[1:], axis=-1) < 0, -1.0, 1.0)  # (F-1, S): frame i against i+1
    at = anchor_signs(r[anchor], ref, band)
    back = np.flip(np.cumprod(np.flip(step[:anchor], 0), 0), 0)  # frame i < anchor: the flips i .. anchor-1
    ahead = np.cumprod(step[anchor:], 0)  # frame i > anchor (the extrapolated ones): the flips anchor .. i-1
    sign = np.concatenate([back * at, at[None], ahead * at])
    return frames * sign[..., None]


def extrapolate(pos: np.ndarray, rot: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` frames after the last of ``pos`` (..., T, S, 3) / ``rot`` (..., T, S, 4), at the
    last frame-to-frame velocity: (..., n, S, 3), (..., n, S, 4). A held sensor stays held."""
    prev = -2 if pos.shape[-3] > 1 else -1
    p1, p0 = pos[..., -1, :, :], pos[..., prev, :, :]
    q1, q0 = rot[..., -1, :, :], rot[..., prev, :, :]
    steps = np.arange(1, n + 1, dtype=float).reshape((n,) + (1,) * (p1.ndim - 1) + (1,))
    ps = p1[..., None, :, :] + np.moveaxis(steps * (p1 - p0), 0, -3)
    turn = quat.mul(q1, quat.conj(q0))  # world-frame turn per frame
    qs, q = [], q1
    for _ in range(n):
        q = quat.mul(turn, q)
        qs.append(q)
    if not n:
        return ps, np.zeros(ps.shape[:-1] + (4,))
    return ps, quat.normalize(np.stack(qs, axis=-3))


def phase_windows(pos: np.ndarray, rot: np.ndarray, phases: int) -> tuple[np.ndarray, np.ndarray]:
    """Windows (..., W, S, 3/4) ending at the current frame -> the K phase windows
    (..., K, W, S, 3/4); window k ends with k extrapolated frames (the current frame at
    index W-1-k). Window 0 is the input itself."""
    pos = np.asarray(pos, dtype=float)
    rot = np.asarray(rot, dtype=float)
    if phases < 1:
        raise ValueError(f"phases must be >= 1, got {phases}")
    W = pos.shape[-3]
    if phases > W // 2:
        raise ValueError(f"phases {phases} is too many for a {W}-frame window")
    ext_p, ext_q = extrapolate(pos, rot, phases - 1)
    all_p = np.concatenate([pos, ext_p], axis=-3)
    all_q = np.concatenate([rot, ext_q], axis=-3)
    ps = [all_p[..., k : k + W, :, :] for k in range(phases)]
    qs = [all_q[..., k : k + W, :, :] for k in range(phases)]
    return np.stack(ps, axis=-4), np.stack(qs, axis=-4)


def phase_inputs(pos: np.ndarray, rot: np.ndarray, phases: int, sign_ref: np.ndarray | None = None,
                 band: float = SIGN_BAND) -> tuple[np.ndarray, np.ndarray]:
    """The network input of the K phase windows of one window (W, S, 3/4): q_sparse
    (K, W, S, 8) and displacement (K, W, 3), ``dualquat.sparse_from_world`` on each of
    :func:`phase_windows` with the per-frame work done once (the daemon's path), the signs
    anchored at the current frame (:func:`anchored_sign`; ``sign_ref`` (S, 4): the last tick's
    anchor, ``q_sparse[0, -1, :, :4]``). Without ``sign_ref``, window 0 is the training's own
    preparation exactly."""
    pos = np.asarray(pos, dtype=float)
    rot = np.asarray(rot, dtype=float)
    W = pos.shape[0]
    ext_p, ext_q = extrapolate(pos, rot, phases - 1)
    all_p = np.concatenate([pos, ext_p])
    all_q = np.concatenate([rot, ext_q])
    frames = anchored_sign(dualquat.root_space_from_world(all_p, all_q), W - 1, sign_ref, band)
    idx = np.arange(phases)[:, None] + np.arange(W)[None, :]  # (K, W)
    q = frames[idx]
    root = all_p[:, 0]
    step = np.zeros_like(root)
    step[1:] = root[1:] - root[:-1]
    d = step[idx]
    d[:, 0] = 0.0  # a window's first frame has no displacement
    return q, d


def blend(dq: np.ndarray, axis: int = 0) -> np.ndarray:
    """Dual-quaternion linear blend (..., 8) of the estimates along ``axis``, each sign
    aligned (per joint) to the first estimate's real part; unit result."""
    dq = np.moveaxis(np.asarray(dq, dtype=float), axis, 0)
    ref = dq[0, ..., :4]
    sign = np.where(np.sum(dq[..., :4] * ref, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return dualquat.normalize((dq * sign).mean(axis=0))


def blend_rotations(rot: np.ndarray, axis: int = 0) -> np.ndarray:
    """The rotation part of :func:`blend` for unit quaternions (..., 4)."""
    rot = np.moveaxis(np.asarray(rot, dtype=float), axis, 0)
    sign = np.where(np.sum(rot * rot[0], axis=-1, keepdims=True) < 0, -1.0, 1.0)
    return quat.normalize((rot * sign).mean(axis=0))
