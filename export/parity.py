"""Parity of exported ONNX files with the torch eager pipeline, on synthetic windows.

``export_model`` runs :func:`verify_parity` before it reports success; windows come from
:func:`synthetic_world_windows` (smooth random motion of the reference skeleton, no mocap
needed). The tick graph is held against numpy's preparation of the phase windows
(``shift_ensemble.phase_inputs``), torch eager on them and numpy's blend, and its reach step
(when it has one) against the numpy step (``ReachStep.solve``) on the graph's own network pose.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from export.reference import EagerReference
from model.checkpoint import Loaded
from tracker_daemon.engines import metadata as mm
from tracker_daemon.engines import shift_ensemble
from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.engines.smoothing import OPEN_CHORD, smooth
from tracker_daemon.kinematics import dualquat, fk, quat
from tracker_daemon.kinematics.skeleton import (
    N_JOINTS,
    PARENTS,
    REFERENCE_OFFSETS,
    SPARSE_JOINTS,
)

TOLERANCE = 1e-4  # max abs DQ error, onnxruntime vs torch eager
REACH_TOLERANCE_MM = 1.0  # the graph's reach vs the numpy step: joint positions
REACH_TOLERANCE_DEG = 0.05  # and local rotations


def synthetic_world_windows(window: int, n: int = 4, seed: int = 0):
    """Plausible sparse windows without the mocap: smooth random motion of the reference
    skeleton, as world transforms (n, W, 6, 3), (n, W, 6, 4), and the offsets (J, 3)."""
    rng = np.random.default_rng(seed)
    t = np.arange(window)[:, None, None] / 60.0
    freq = rng.uniform(0.3, 2.0, size=(n, 1, N_JOINTS, 3))
    amp = rng.uniform(0.0, 0.6, size=(n, 1, N_JOINTS, 3))
    ang = amp * np.sin(2 * np.pi * freq * t[None] + rng.uniform(0, 6.28, size=(n, 1, N_JOINTS, 3)))
    local = quat.from_euler(np.degrees(ang), "XYZ")
    root = np.stack([np.zeros(window), 0.95 + 0.02 * np.sin(t[:, 0, 0] * 3), t[:, 0, 0] * 1.2], -1)
    root = np.broadcast_to(root, (n, window, 3))
    pos, rot = fk.forward_kinematics(local, root, REFERENCE_OFFSETS, PARENTS)
    sp = np.asarray(SPARSE_JOINTS)
    return pos[:, :, sp], rot[:, :, sp], np.asarray(REFERENCE_OFFSETS, np.float32)


def synthetic_windows(window: int, n: int = 4, seed: int = 0):
    """:func:`synthetic_world_windows` prepared as the network's input: q_sparse (n, W, 6, 8),
    displacement (n, W, 3) float32, and the offsets."""
    pos, rot, offsets = synthetic_world_windows(window, n, seed)
    q_sparse, dd = dualquat.sparse_from_world(pos, rot)
    return q_sparse.astype(np.float32), dd.astype(np.float32), offsets


def _session(path: Path):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def verify_parity(loaded: Loaded, realtime: Path, static: Path, batch: Path | None = None,
                  phases: int = 1) -> dict[str, float]:
    """onnxruntime vs torch eager on synthetic windows: the max abs DQ error of the tick graph
    (its blend, and each phase's estimate; ``realtime_input``: its prepared network input
    against numpy's) and of the dynamic-batch network graph, when given; raises when a DQ
    error exceeds 1e-4. A tick graph with the reach step: ``reach_mm`` / ``reach_deg``, its
    worst joint position and local rotation against the numpy step (raises past 1 mm / 0.05 deg)."""
    K = phases
    pos, rot, offs = synthetic_world_windows(loaded.config.window, n=4)
    ref = EagerReference(loaded, K)
    ref.set_skeleton(offs)
    prepared = [shift_ensemble.phase_inputs(p, r, K) for p, r in zip(pos, rot)]
    q = np.concatenate([a for a, _ in prepared]).astype(np.float32)  # groups of K windows
    d = np.concatenate([b for _, b in prepared]).astype(np.float32)
    want = ref(q, d)[0].numpy()
    st = _session(static)
    feats = st.run(None, {mm.IN_OFFSETS: offs[None]})
    names = [o.name for o in st.get_outputs()]
    out: dict[str, float] = {}
    s = _session(realtime)
    graph_inputs = {i.name for i in s.get_inputs()}
    reach = mm.IN_REACH_WEIGHT in graph_inputs
    smoothing = mm.IN_SMOOTH_PREV in graph_inputs
    err = err_phase = err_in = 0.0
    for i in range(len(pos)):
        feed = {mm.IN_WINDOW_POS: pos[i], mm.IN_WINDOW_ROT: rot[i], mm.IN_OFFSETS: offs[None],
                **dict(zip(names, feats)), **no_sign_anchor(s), **no_pulls(s)}
        if reach:
            feed[mm.IN_REACH_WEIGHT] = np.zeros(6)
        if smoothing:
            feed.update(_smoothing_off())
        dq, est, qs = s.run([mm.OUT_DQ, mm.OUT_PHASE_DQ, mm.OUT_Q_SPARSE], feed)
        w = want[i * K : (i + 1) * K]
        blended = shift_ensemble.blend(w.astype(float)) if K > 1 else w[0]
        err = max(err, float(np.abs(dq - blended).max()))
        err_phase = max(err_phase, float(np.abs(est - w).max()))
        err_in = max(err_in, float(np.abs(qs - prepared[i][0]).max()))
    out["realtime"], out["realtime_phases"], out["realtime_input"] = err, err_phase, err_in
    reach_err = reach_parity(s, pos, rot, offs, feats, names) if reach else {}
    if smoothing:
        reach_err.update(smoothing_parity(s, pos, rot, offs, feats, names))
    if mm.IN_STEADY_WEIGHT in graph_inputs:
        reach_err.update(pull_parity(s, pos, rot, offs, feats, names))
    if batch is not None:
        b = _session(batch)
        B = len(q)
        feed = {mm.IN_Q_SPARSE: q, mm.IN_DISPLACEMENT: d, mm.IN_OFFSETS: np.repeat(offs[None], B, 0)}
        feed.update({n: np.repeat(f, B, 0) for n, f in zip(names, feats)})
        out["batch"] = float(np.abs(b.run([mm.OUT_DQ], feed)[0] - want).max())
    for label, e in out.items():
        if not e <= TOLERANCE:
            path = batch if label == "batch" else realtime
            raise RuntimeError(f"{Path(path).name}: onnxruntime vs torch eager max abs {label} error {e:.3g} > 1e-4")
    if reach_err.get("smoothing", 0.0) > TOLERANCE:
        raise RuntimeError(f"{Path(realtime).name}: the graph's pose smoothing vs the numpy one: max abs "
                           f"{reach_err['smoothing']:.3g} > {TOLERANCE}")
    if reach_err and not (reach_err["reach_mm"] <= REACH_TOLERANCE_MM and reach_err["reach_deg"] <= REACH_TOLERANCE_DEG):
        raise RuntimeError(f"{Path(realtime).name}: the graph's reach step vs the numpy one: {reach_err['reach_mm']:.3g} mm, "
                           f"{reach_err['reach_deg']:.3g} deg (more than {REACH_TOLERANCE_MM} mm / {REACH_TOLERANCE_DEG} deg)")
    if "pull_mm" in reach_err and not (reach_err["pull_mm"] <= REACH_TOLERANCE_MM
                                       and reach_err["pull_deg"] <= REACH_TOLERANCE_DEG):
        raise RuntimeError(f"{Path(realtime).name}: the graph's steadying and hold, then its reach, vs numpy's: "
                           f"{reach_err['pull_mm']:.3g} mm, {reach_err['pull_deg']:.3g} deg (more than "
                           f"{REACH_TOLERANCE_MM} mm / {REACH_TOLERANCE_DEG} deg)")
    out.update(reach_err)
    return out


def no_sign_anchor(session) -> dict[str, np.ndarray]:
    """The feed's sign anchor when the graph holds one (format 5): none, the identity (each window as
    ``shift_ensemble.phase_inputs`` without a ``sign_ref`` prepares it)."""
    if mm.IN_SIGN_REF not in {i.name for i in session.get_inputs()}:
        return {}
    return {mm.IN_SIGN_REF: shift_ensemble.no_anchor()}


def no_pulls(session) -> dict[str, np.ndarray]:
    """The feed's pulls when the graph has them (format 6): none (no steadying, no hold)."""
    if mm.IN_STEADY_WEIGHT not in {i.name for i in session.get_inputs()}:
        return {}
    identity = quat.identity((N_JOINTS,))
    return {mm.IN_STEADY_FROM: identity, mm.IN_STEADY_WEIGHT: np.ones(N_JOINTS), mm.IN_HOLD_POSE: identity.copy(),
            mm.IN_HOLD_WEIGHT: np.zeros(N_JOINTS)}


def pull_parity(session, pos: np.ndarray, rot: np.ndarray, offsets: np.ndarray, feats, names) -> dict[str, float]:
    """The tick graph's reach from the pose it steadied and held (format 6) against the daemon's numpy:
    ``TrackingState.apply_steady`` and ``CalibrationHold.apply`` on the graph's own network pose, normalised,
    then ``ReachStep.solve``: the worst joint position (mm) and local rotation (deg), over random
    weights (steady only, hold only, both; a hold weight of 1 too)."""
    from tracker_daemon.tracking.calibration_hold import HELD, held_pose
    from tracker_daemon.tracking.state import TrackingState

    rng = np.random.default_rng(1)
    step = ReachStep(np.asarray(offsets, dtype=float))
    o = np.asarray(offsets, dtype=float)
    worst_mm = worst_deg = 0.0
    for i in range(len(pos)):
        base = {mm.IN_WINDOW_POS: pos[i], mm.IN_WINDOW_ROT: rot[i], mm.IN_OFFSETS: np.asarray(offsets, np.float32)[None],
                **no_sign_anchor(session), **dict(zip(names, feats)), **_smoothing_off(),
                mm.IN_REACH_WEIGHT: rng.uniform(0.3, 1.0, 6)}
        for case in ("steady", "hold", "both", "held"):
            last = quat.normalize(rng.normal(size=(N_JOINTS, 4)))
            rest = quat.normalize(rng.normal(size=(N_JOINTS, 4)))
            sw = np.ones(N_JOINTS)
            if case in ("steady", "both"):
                rows = rng.choice(N_JOINTS, 8, replace=False)
                sw[rows] = rng.uniform(0.25, 0.95, 8)
            hw = np.zeros(N_JOINTS)
            if case in ("hold", "both", "held"):
                hw[HELD] = 1.0 if case == "held" else rng.uniform(0.1, 0.9)
            feed = {**base, mm.IN_STEADY_FROM: last, mm.IN_STEADY_WEIGHT: sw, mm.IN_HOLD_POSE: rest,
                    mm.IN_HOLD_WEIGHT: hw}
            got, net = session.run([mm.OUT_LOCAL, mm.OUT_NETWORK_LOCAL], feed)
            q = net.astype(float)
            q = q / np.sqrt(np.add.reduce(q * q, axis=-1))[:, None]  # (Daemon._clean_local)
            q = held_pose(TrackingState.apply_steady(q, last, sw), rest, hw[HELD][0])
            want = step.solve(q, pos[i][-1, 0], pos[i][-1], rot[i][-1], feed[mm.IN_REACH_WEIGHT])
            mm_, deg = _pose_error(got, want, pos[i][-1, 0], o)
            worst_mm, worst_deg = max(worst_mm, mm_), max(worst_deg, deg)
    return {"pull_mm": worst_mm, "pull_deg": worst_deg}


def _pose_error(got: np.ndarray, want: np.ndarray, root: np.ndarray, offsets: np.ndarray) -> tuple[float, float]:
    """The graph's pose (normalised here) against numpy's: the worst joint position (mm, FK from ``root``)
    and local rotation (degrees)."""
    got = quat.normalize(got.astype(float))
    pg = fk.forward_kinematics(got, root, offsets, PARENTS)[0]
    pw = fk.forward_kinematics(want, root, offsets, PARENTS)[0]
    return (float(np.linalg.norm(pg - pw, axis=-1).max()) * 1000.0,
            float(np.degrees(quat.angle_between(got, want)).max()))


def _smoothing_off() -> dict[str, np.ndarray]:
    prev = np.zeros((N_JOINTS, 4), dtype=np.float32)
    prev[:, 0] = 1.0
    return {mm.IN_SMOOTH_PREV: prev, mm.IN_SMOOTH_ALPHA: np.ones(1, dtype=np.float32)}


def smoothing_parity(session, pos: np.ndarray, rot: np.ndarray, offsets: np.ndarray, feats, names) -> dict[str, float]:
    """The tick graph's pose smoothing against ``smoothing.smooth``: each window's network pose
    filtered from the previous window's (alpha_min 0.5), compared on ``network_local_rotations``
    (max abs); alpha_min 1 must give the unfiltered pose bit for bit (raises otherwise)."""
    worst, prev = 0.0, None
    for i in range(len(pos)):
        feed = {mm.IN_WINDOW_POS: pos[i], mm.IN_WINDOW_ROT: rot[i], mm.IN_OFFSETS: np.asarray(offsets, np.float32)[None],
                **no_sign_anchor(session), **no_pulls(session),
                mm.IN_REACH_WEIGHT: np.zeros(6), **dict(zip(names, feats)), **_smoothing_off()}
        raw = session.run([mm.OUT_NETWORK_LOCAL], feed)[0]
        other = dict(feed)
        other[mm.IN_SMOOTH_PREV] = quat.normalize(np.roll(raw, 1, axis=0).astype(float)).astype(np.float32)
        if not np.array_equal(session.run([mm.OUT_NETWORK_LOCAL], other)[0], raw):  # the past ignored when off
            raise RuntimeError("smoothing off (alpha_min 1) does not give the network's pose bit for bit")
        if prev is not None:
            feed[mm.IN_SMOOTH_PREV] = prev
            feed[mm.IN_SMOOTH_ALPHA] = np.full(1, 0.5, dtype=np.float32)
            got = session.run([mm.OUT_NETWORK_LOCAL], feed)[0]
            want = smooth(prev, raw, 0.5, OPEN_CHORD)
            worst = max(worst, float(np.abs(got - want).max()))
            prev = got
        else:
            prev = raw
    return {"smoothing": worst}


def reach_parity(session, pos: np.ndarray, rot: np.ndarray, offsets: np.ndarray, feats, names,
                 weights=(1.0, 0.4, None)) -> dict[str, float]:
    """The tick graph's reach (``local_rotations``) against ``ReachStep.solve`` on the graph's own
    ``network_local_rotations``, the targets the window's last frame: the worst joint position
    (mm, FK with ``offsets``) and local rotation (deg) over the windows and the weights (each a
    constant for all sensors, None: random per sensor); weights 0 must give the network's pose
    bit for bit (raises otherwise)."""
    rng = np.random.default_rng(0)
    step = ReachStep(np.asarray(offsets, dtype=float))
    o = np.asarray(offsets, dtype=float)
    worst_mm = worst_deg = 0.0
    smoothing = mm.IN_SMOOTH_PREV in {x.name for x in session.get_inputs()}
    for i in range(len(pos)):
        feed = {mm.IN_WINDOW_POS: pos[i], mm.IN_WINDOW_ROT: rot[i], mm.IN_OFFSETS: np.asarray(offsets, np.float32)[None],
                **no_sign_anchor(session), **no_pulls(session),
                **dict(zip(names, feats))}
        if smoothing:
            feed.update(_smoothing_off())
        for w in (0.0, *weights):
            wv = rng.uniform(0.0, 1.0, 6) if w is None else np.full(6, w)
            feed[mm.IN_REACH_WEIGHT] = wv
            got, net = session.run([mm.OUT_LOCAL, mm.OUT_NETWORK_LOCAL], feed)
            if w == 0.0:
                if not np.array_equal(got, net):
                    raise RuntimeError("reach weights 0 do not give the network's pose bit for bit")
                continue
            net = quat.normalize(net.astype(float))
            want = step.solve(net, pos[i][-1, 0], pos[i][-1], rot[i][-1], wv)
            mm_, deg = _pose_error(got, want, pos[i][-1, 0], o)
            worst_mm, worst_deg = max(worst_mm, mm_), max(worst_deg, deg)
    return {"reach_mm": worst_mm, "reach_deg": worst_deg}
