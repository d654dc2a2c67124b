"""The tick graph: everything the engine computes per tick, as one ONNX graph.

``TickGraph`` wraps the network (:class:`export.graphs.RealtimeGraph`) between the
per-tick math that used to run in numpy around it, so that the daemon's engine makes
one ``session.run`` per tick and nothing else of note:

* front (:class:`PhaseFront`, float64 like the numpy it replaces): the window of world
  transforms (W, 6, 3/4) -> the K shift-ensemble phase windows (the last K-1 frames
  extrapolated at constant velocity, ``tracker_daemon/engines/shift_ensemble.py``) ->
  root-space dual quaternions of every frame, with one sign convention anchored at the current
  frame and held from the tick before (``shift_ensemble.anchored_sign``: input ``sign_ref``,
  output ``sign_anchor``), and the displacement (``dualquat.sparse_from_world``);
* the network and the learned IK on the K windows (float32);
* back (:class:`BlendBack`): the K estimates blended as dual quaternions
  (``shift_ensemble.blend``) and turned into local rotations
  (``dualquat.local_from_root_space``);
* optionally the pose smoothing (:class:`SmoothGraph`, the twin of
  ``tracker_daemon/engines/smoothing.py``) on the network's rotations, from the filter's last
  output (inputs ``smooth_prev``, ``smooth_alpha_min``), then
* optionally the pulls (:class:`PullGraph`): the tracking state's steadying and the calibration
  hold, the twins of ``TrackingState.steady`` and ``CalibrationHold.apply``, on the filtered pose
  (inputs ``steady_from``, ``steady_weight``, ``hold_pose``, ``hold_weight``), so that a tick whose pose
  they change is one call too; then
* optionally the reach step (``export/reach_graph.py``, the twin of
  ``tracker_daemon/engines/reach.py``): the hands, feet and head on the window's last frame's
  sensor joints, with the per-sensor weights the daemon eases (input ``reach_weight``).

Constant gathers and 0/1 matrices stand for the numpy indexing: the sign convention's
product of flips to the anchor is a count of flips (a MatMul with a constant band matrix)
and its parity. ``phases`` 1 is the paper's plain inference: no
extrapolated frames, no blend.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from export.graphs import RealtimeGraph
from model.kinematics import quat as tquat
from tracker_daemon.engines.shift_ensemble import SIGN_BAND
from tracker_daemon.engines.smoothing import ROOT_OPEN_CHORD, ROOT_POWER
from tracker_daemon.kinematics.skeleton import N_JOINTS, PARENTS


def _f64(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float64).clone()


def product_matrices() -> dict[str, np.ndarray]:
    """Quaternion products as MatMuls of same-shape operands (no broadcast outer products,
    which onnxruntime runs element by element): a * b = ((a @ sa) * (b @ sb)) @ hamilton,
    with ``sa_conj`` for conj(a) * b, ``sb_conj`` for a * conj(b), ``sb_pure`` for a * (0, v)."""
    sa, sb = np.zeros((4, 16)), np.zeros((4, 16))
    for j in range(4):
        for k in range(4):
            sa[j, 4 * j + k] = 1.0
            sb[k, 4 * j + k] = 1.0
    conj = np.array([1.0, -1.0, -1.0, -1.0])[:, None]
    return {"sa": sa, "sb": sb, "sa_conj": sa * conj, "sb_conj": sb * conj,
            "sb_pure": sb[1:], "hamilton": tquat._mul_coefficients()}


class _Products(nn.Module):
    """The constants of :func:`product_matrices` as buffers of one dtype."""

    def __init__(self, dtype: torch.dtype) -> None:
        super().__init__()
        for k, v in product_matrices().items():
            self.register_buffer(k, torch.as_tensor(v, dtype=dtype).clone())

    def mul(self, a: torch.Tensor, b: torch.Tensor, sa: str = "sa", sb: str = "sb") -> torch.Tensor:
        return torch.matmul(torch.matmul(a, getattr(self, sa)) * torch.matmul(b, getattr(self, sb)), self.hamilton)


def sign_matrices(window: int, phases: int) -> tuple[np.ndarray, np.ndarray]:
    """Constants of the sign convention over the F = W + K - 1 frames of one tick (one anchor, the
    current frame W-1, for every window: ``shift_ensemble.anchored_sign``): ``flips`` (F, F-1)
    counts, for each frame, the neighbour flips between it and the anchor; ``frames`` (K, W) the
    frame index of each window's frames."""
    W, K = window, phases
    Fn = W + K - 1
    a = W - 1
    flips = np.zeros((Fn, Fn - 1))
    for i in range(Fn):
        if i < a:
            flips[i, i:a] = 1.0
        elif i > a:
            flips[i, a:i] = 1.0
    frames = np.arange(K)[:, None] + np.arange(W)[None, :]
    return flips, frames


def extrapolation_matrix(window: int, phases: int) -> np.ndarray:
    """(F, W): the window's frames, then K-1 frames at the last frame-to-frame velocity
    (``shift_ensemble.extrapolate``: p1 + s (p1 - p0) = (1 + s) p1 - s p0)."""
    W, K = window, phases
    m = np.zeros((W + K - 1, W))
    m[:W] = np.eye(W)
    for s in range(1, K):
        m[W - 1 + s, W - 1] = 1.0 + s
        m[W - 1 + s, W - 2] = -float(s)
    return m


def displacement_matrix(window: int, phases: int) -> np.ndarray:
    """(K*W, F): window k's D[i] = root[k+i] - root[k+i-1], D[0] = 0, as one product."""
    W, K = window, phases
    m = np.zeros((K * W, W + K - 1))
    for k in range(K):
        for i in range(1, W):
            m[k * W + i, k + i] = 1.0
            m[k * W + i, k + i - 1] = -1.0
    return m


class PhaseFront(nn.Module):
    """World window (W, 6, 3), (W, 6, 4) float64 -> q_sparse (K, W, 6, 8) and displacement
    (K, W, 3), float64: ``shift_ensemble.phase_inputs`` as a graph."""

    def __init__(self, window: int, phases: int, n_sparse: int = 6, sign_band: float = SIGN_BAND) -> None:
        super().__init__()
        W, K, S = int(window), int(phases), int(n_sparse)
        self.window, self.phases, self.n_sparse = W, K, S
        self.sign_band = float(sign_band)
        self.q = _Products(torch.float64)
        flips, frames = sign_matrices(W, K)
        self.register_buffer("flips", _f64(flips))
        self.register_buffer("frames", torch.as_tensor(frames, dtype=torch.long))  # (K, W)
        ext = extrapolation_matrix(W, K)
        self.register_buffer("extend_pos", _f64(ext))
        # positions relative to the root joint, per frame: (S*3, S*3)
        rel = np.eye(3 * S)
        for j in range(1, S):
            rel[0:3, 3 * j : 3 * j + 3] -= np.eye(3)
        rel[0:3, 0:3] = 0.0
        self.register_buffer("relative", _f64(rel))
        root = np.zeros((3 * S, 3))
        root[0:3] = np.eye(3)
        self.register_buffer("root_pos", _f64(root))
        self.register_buffer("disp", _f64(displacement_matrix(W, K) @ ext))
        # each joint's left factor inv(root) (the root's own: identity, so that its real
        # part stays its world rotation): (S*4, S*4) applied to a frame's rotations, plus a bias
        inv = np.zeros((4 * S, 4 * S))
        for j in range(1, S):
            inv[0:4, 4 * j : 4 * j + 4] = np.diag([1.0, -1.0, -1.0, -1.0])
        bias = np.zeros(4 * S)
        bias[0] = 1.0
        self.register_buffer("inv_root", _f64(inv))
        self.register_buffer("inv_bias", _f64(bias))

    def extend(self, rot: torch.Tensor) -> torch.Tensor:
        """The window's rotations and the K-1 extrapolated ones (``shift_ensemble.extrapolate``)."""
        if self.phases == 1:
            return rot
        W = self.window
        q1 = rot[W - 1 : W]  # (1, S, 4): the frames stay a dimension (a concat, not a stack)
        turn = self.q.mul(q1, rot[W - 2 : W - 1], sb="sb_conj")  # world-frame turn per frame
        qs, q = [], q1
        for _ in range(self.phases - 1):
            q = self.q.mul(turn, q)
            qs.append(q)
        # unit in, unit out: no normalisation (numpy's, after the products, moves a unit window's by 1e-16)
        return torch.cat([rot] + qs, dim=0)

    def forward(self, pos: torch.Tensor, rot: torch.Tensor, ref: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``ref`` (S, 4): the last tick's anchor (the identity: none); -> q_sparse, displacement and
        this tick's anchor (S, 4), ``q_sparse[0, -1, :, :4]``."""
        K, W, S = self.phases, self.window, self.n_sparse
        Fn = W + K - 1
        flat_p = pos.reshape(W, 3 * S)
        all_q = self.extend(rot)  # (F, S, 4)
        q = all_q.reshape(Fn * S, 4)
        rel_p = torch.matmul(self.extend_pos, torch.matmul(flat_p, self.relative)).reshape(Fn * S, 3)
        # dualquat.root_space_from_world: real part inv(root) * q (the root: its world rotation),
        # dual part 0.5 * (0, rel) * real = 0.5 * inv(root) * (0, p - p_root) * q (0 for the root).
        inv = (torch.matmul(all_q.reshape(Fn, 4 * S), self.inv_root) + self.inv_bias).reshape(Fn * S, 4)
        left = torch.matmul(inv, self.q.sa)
        right = torch.matmul(q, self.q.sb)
        real = torch.matmul(left * right, self.q.hamilton)
        moved = torch.matmul(left * torch.matmul(rel_p, self.q.sb_pure), self.q.hamilton)
        dual = torch.matmul(torch.matmul(moved, self.q.sa) * right, 0.5 * self.q.hamilton)
        dq = torch.cat([real, dual], dim=-1).reshape(Fn, S, 8)
        # shift_ensemble.anchored_sign: the current frame's sign agrees with the last tick's anchor unless
        # that puts w more than the band below 0; every other frame by continuity with it. A sign is
        # (-1) ** (number of flips): the flips to the anchor are a count (a MatMul with a band matrix).
        r = real.reshape(Fn, S, 4)
        at = r[W - 1]
        w = at[:, 0]
        # the raw frame flips where w is below -band (it agrees with ref) or below +band (it does not)
        flip = (w < torch.sign(torch.sum(at * ref, dim=-1)) * -self.sign_band).to(torch.float64)  # (S,)
        neg_step = (torch.sum(r[:-1] * r[1:], dim=-1) < 0).to(torch.float64)  # (F-1, S)
        count = torch.matmul(self.flips, neg_step) + flip  # (F, S)
        signed = dq * torch.cos(np.pi * count)[..., None]  # exact +-1 at integers
        qs = signed[self.frames]  # (K, W, S, 8)
        d = torch.matmul(self.disp, torch.matmul(flat_p, self.root_pos))  # (K*W, 3)
        return qs, d.reshape(K, W, 3), signed[W - 1, :, :4]


class BlendBack(nn.Module):
    """The K estimates (K, J, 8) -> the blended DQs (J, 8) and the local rotations (J, 4):
    ``shift_ensemble.blend`` then ``dualquat.local_from_root_space``."""

    def __init__(self, phases: int, parents=PARENTS) -> None:
        super().__init__()
        self.phases = int(phases)
        self.q = _Products(torch.float32)
        parents = [int(p) for p in parents]
        self.register_buffer("parent_idx", torch.tensor(parents[1:], dtype=torch.long))

    def forward(self, est: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.phases == 1:
            dq = est[0]
            rot = dq[:, :4] / torch.clamp_min(torch.linalg.vector_norm(dq[:, :4], dim=-1, keepdim=True), 1e-12)
        else:
            r = est[..., :4]
            sign = torch.where(torch.sum(r * r[:1], dim=-1, keepdim=True) < 0, -1.0, 1.0)
            m = torch.mean(est * sign, dim=0)
            n = torch.clamp_min(torch.linalg.vector_norm(m[:, :4], dim=-1, keepdim=True), 1e-12)
            rot, d = m[:, :4] / n, m[:, 4:] / n
            dq = torch.cat([rot, d - rot * torch.sum(rot * d, dim=-1, keepdim=True)], dim=-1)
        # dualquat.local_from_root_space_rot: world rotations (root first), then parent^-1 * child.
        root = rot[:1]
        world = torch.cat([root, self.q.mul(root.expand(rot.shape[0] - 1, 4), rot[1:])], dim=0)
        parent = torch.index_select(world, 0, self.parent_idx)
        local = torch.cat([root, self.q.mul(parent, world[1:], sa="sa_conj")], dim=0)
        return dq, local


class SmoothGraph(nn.Module):
    """``smoothing.smooth`` in float32: local (J, 4), prev (J, 4), alpha_min (1,) -> (J, 4); an
    alpha_min of 1 or more passes ``local`` through bit for bit (smoothing off, the first tick). The
    root's (row 0) min alpha is ``alpha_min ** root_power``, its open chord ``root_open_chord``."""

    def __init__(self, open_chord: float, root_power: float = ROOT_POWER, root_open_chord: float = ROOT_OPEN_CHORD,
                 n_joints: int = N_JOINTS) -> None:
        super().__init__()
        self.open_chord, self.root_power, self.root_open_chord = float(open_chord), float(root_power), \
            float(root_open_chord)
        power, chord = np.ones((n_joints, 1)), np.full((n_joints, 1), self.open_chord)
        power[0], chord[0] = self.root_power, self.root_open_chord
        self.register_buffer("power", torch.tensor(power, dtype=torch.float32))
        self.register_buffer("inv_chord", torch.tensor(1.0 / chord, dtype=torch.float32))

    def settings(self) -> dict:
        """The metadata's ``smoothing``."""
        return {"open_chord": self.open_chord, "root_power": self.root_power, "root_open_chord": self.root_open_chord}

    def forward(self, local: torch.Tensor, prev: torch.Tensor, alpha_min: torch.Tensor) -> torch.Tensor:
        q = torch.where(torch.sum(local * prev, dim=-1, keepdim=True) < 0.0, -local, local)  # prev's hemisphere
        chord = torch.linalg.vector_norm(q - prev, dim=-1, keepdim=True)
        a = torch.pow(alpha_min, self.power)  # (J, 1): the root's own
        alpha = torch.maximum(torch.clamp_max(a + (1.0 - a) * (chord * self.inv_chord), 1.0), a)
        out = prev + alpha * (q - prev)
        out = out / torch.clamp_min(torch.linalg.vector_norm(out, dim=-1, keepdim=True), 1e-12)
        return torch.where(alpha_min >= 1.0, local, out)


def _raw(raw: torch.Tensor, *_: torch.Tensor) -> torch.Tensor:
    """The pulls' If when none is on: the network's rotations as the reach takes them."""
    return raw.clone()


class PullGraph(nn.Module):
    """The daemon's two changes to the network's pose before the reach, float64, with the reach's own slerp
    (``ReachGraph._slerp``, the twin of ``quat.slerp``): local (J, 4) float32 (the filtered pose),
    steady_from (J, 4), steady_weight (J,), hold_pose (J, 4), hold_weight (J,) -> (J, 4) float64.

    * the steadying (``TrackingState.steady``): each joint ``slerp(steady_from, q, steady_weight)``, q where
      the weight is 1 or more;
    * then the hold (``CalibrationHold.apply``): each joint ``slerp(that, hold_pose, hold_weight)``,
      ``hold_pose`` itself from a weight of 1, untouched at 0;

    q is the network's pose normalised as the daemon cleans it (``Daemon._clean_local``). With every
    weight neutral (the usual tick) an ONNX If skips it all and the rotations go to the reach as they came,
    bit for bit the graph without the pulls."""

    def __init__(self, reach: nn.Module) -> None:
        super().__init__()
        self.__dict__["reach"] = reach  # (its slerp; registered once, as the tick graph's reach)

    def forward(self, local: torch.Tensor, steady_from: torch.Tensor, steady_weight: torch.Tensor,
                hold_pose: torch.Tensor, hold_weight: torch.Tensor) -> torch.Tensor:
        raw = local.to(torch.float64)
        on = torch.logical_or(torch.amin(steady_weight, dim=0) < 1.0, torch.amax(hold_weight, dim=0) > 0.0)
        return torch.cond(on, self._pull, _raw, (raw, steady_from, steady_weight, hold_pose, hold_weight))

    def _pull(self, raw: torch.Tensor, steady_from: torch.Tensor, steady_weight: torch.Tensor,
              hold_pose: torch.Tensor, hold_weight: torch.Tensor) -> torch.Tensor:
        q = raw / torch.sqrt(torch.sum(raw * raw, dim=-1, keepdim=True))
        t = steady_weight.reshape(-1, 1)
        q = torch.where(t >= 1.0, q, self.reach._slerp(steady_from, q, t))
        h = hold_weight.reshape(-1, 1)
        held = torch.where(h >= 1.0, hold_pose, self.reach._slerp(q, hold_pose, h))
        return torch.where(h <= 0.0, q, held)


class TickGraph(nn.Module):
    """window_pos (W, 6, 3), window_rot (W, 6, 4) float64, offsets (1, J, 3) and the static
    terms -> local_rotations (J, 4), dq (J, 8) (the blend), phase_dq and generator_dq
    (K, J, 8) (each phase's estimate after / before the learned IK), q_sparse (K, W, 6, 8)
    and displacement (K, W, 3) (the network's input, float32).

    With ``reach`` (a :class:`export.reach_graph.ReachGraph`): one more input after the offsets,
    reach_weight (6,) float64, and one more output, network_local_rotations (J, 4), the rotations
    before the reach; local_rotations is the reached pose, on the targets of the window's last
    frame (what the daemon fed: window_pos[-1], window_rot[-1], the root at window_pos[-1, 0]).
    With ``smooth`` (a :class:`SmoothGraph`, only beside the reach): two more inputs after the
    weights, smooth_prev (J, 4) and smooth_alpha_min (1,) float32; the network's rotations are
    filtered before the reach, and network_local_rotations is the filtered pose.

    With ``pulls`` (only beside the reach and the smoothing): four more inputs after the smoothing's,
    steady_from (J, 4), steady_weight (J,), hold_pose (J, 4), hold_weight (J,) float64 (:class:`PullGraph`),
    on the filtered pose before the reach.

    Last of its own inputs, always: sign_ref (6, 4) float64, the anchor of the window's sign convention
    from the tick before (the identity at the first: ``shift_ensemble.anchored_sign``); and last of
    the outputs, sign_anchor (6, 4) float64, this tick's, for the next."""

    def __init__(self, network: RealtimeGraph, reach: nn.Module | None = None,
                 smooth: SmoothGraph | None = None, pulls: bool = False) -> None:
        super().__init__()
        if smooth is not None and reach is None:
            raise ValueError("tick graph: the pose smoothing comes only with the reach step")
        if pulls and smooth is None:
            raise ValueError("tick graph: the pulls come only with the reach step and the smoothing")
        self.network = network
        self.phases = network.phases
        self.front = PhaseFront(network.window, network.phases)
        self.back = BlendBack(network.phases)
        self.reach = reach
        self.smooth = smooth
        self.pulls = PullGraph(reach) if pulls else None

    def forward(self, window_pos: torch.Tensor, window_rot: torch.Tensor, offsets: torch.Tensor,
                *rest: torch.Tensor):
        own = (self.reach is not None) + 2 * (self.smooth is not None) + 4 * (self.pulls is not None) + 1
        extra, static = rest[:own], rest[own:]
        q, d, anchor = self.front(window_pos, window_rot, extra[-1])
        q, d = q.to(torch.float32), d.to(torch.float32)
        offs = offsets.expand(self.phases, -1, -1)
        est, gen = self.network(q, d, offs, *static)
        dq, local = self.back(est)
        if self.reach is None:
            return local, dq, est, gen, q, d, anchor
        if self.smooth is not None:
            local = self.smooth(local, extra[1], extra[2])
        pose = local if self.pulls is None else self.pulls(local, *extra[3:7])
        reached = self.reach(pose, window_pos[-1], window_rot[-1], offsets[0], extra[0]).to(torch.float32)
        return reached, dq, est, gen, q, d, local, anchor
