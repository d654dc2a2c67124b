"""The exported graphs: the static encoder and the real-time step, as plain tensor programs.

Both graphs are rebuilt from the trained weights, so that what runs at every frame
is only what the current frame needs:

* masks folded: every skeletal convolution's ``weight * mask`` becomes one constant;
* normalisation folded: the input normalisation of Q and D into the first encoder
  convolution (per-channel affine maps commute with the reflect padding), the
  output de-normalisation into the last decoder convolution and the last static
  projection, the offsets' normalisation into the static graph; the daemon passes
  raw root-space dual quaternions, the raw displacement and metres;
* last-frame decoder: the real-time graph computes only the receptive field of the
  window's last frame (``export/time_plan.py``), then the learned IK on that frame only.
  ``last_only=False`` builds the full-window twin (same arithmetic on all 64 frames),
  which the benchmark uses to measure what the trimming buys;
* shift ensemble (``phases`` K > 1, tracker_daemon/engines/shift_ensemble.py): the batch comes in
  groups of K windows of one moment, and element k of a group gives its frame W-1-k
  (the current frame, on phase k of the stride grid); the plan then keeps the last K
  frames; the tick graph (``export/tick_graph.py``) prepares the K windows and blends
  the K estimates around this network;
* few ONNX nodes: quaternion products through the torch twin's ``*_onnx`` forms
  (``model/kinematics``), the learned IK vectorised (:class:`VectorIK`).
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from export.time_plan import plan_time, time_ops
from model.generator import DQ, Generator
from model.ik import LearnedIK, rot6d_from_matrix
from model.kinematics import dualquat as tdualquat
from model.kinematics import quat as tquat
from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS


def _f32(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.float32).clone()


class StaticGraph(nn.Module):
    """offsets (B, J, 3) metres -> the decoder's static terms, one per block (B, J_l * C_l)."""

    def __init__(self, gen: Generator, norm) -> None:
        super().__init__()
        enc = gen.static_encoder
        self.register_buffer("s_mean", _f32(norm.s_mean))
        self.register_buffer("s_std", _f32(norm.s_std))
        self.n_levels = len(enc.linears)
        for l, (lin, pool) in enumerate(zip(enc.linears, enc.pools)):
            w = lin.masked_weight().detach()[:, :, 0]
            # Fold the mean pooling into the linear map: pool(Wx + b) = (P W) x + P b.
            C = pool.channels
            P = torch.kron(pool.matrix.detach(), torch.eye(C))
            self.register_buffer(f"enc_w{l}", (P @ w).contiguous())
            self.register_buffer(f"enc_b{l}", (P @ lin.bias.detach()).contiguous())
        q_std = _f32(norm.q_std).reshape(-1)
        n_blocks = len(gen.decoder.static_proj)
        for i, proj in enumerate(gen.decoder.static_proj):
            w = proj.masked_weight().detach()[:, :, 0].clone()
            b = proj.bias.detach().clone()
            if i == n_blocks - 1:  # the last block's output is de-normalised: scale by q_std
                w = w * q_std[:, None]
                b = b * q_std
            self.register_buffer(f"proj_w{i}", w.contiguous())
            self.register_buffer(f"proj_b{i}", b.contiguous())
        self.n_blocks = n_blocks
        self.slope = gen.static_encoder.slope

    def forward(self, offsets: torch.Tensor) -> tuple[torch.Tensor, ...]:
        x = ((offsets - self.s_mean) / self.s_std).flatten(1)
        feats = [x]
        for l in range(self.n_levels):
            x = F.leaky_relu(F.linear(x, getattr(self, f"enc_w{l}"), getattr(self, f"enc_b{l}")), self.slope)
            feats.append(x)
        B = self.n_blocks
        return tuple(F.linear(feats[B - 1 - i], getattr(self, f"proj_w{i}"), getattr(self, f"proj_b{i}"))
                     for i in range(B))


class VectorIK(nn.Module):
    """``LearnedIK`` as a handful of batched tensor ops (the same arithmetic): FK through
    rotation matrices and a constant ancestor matrix, each stage's limb MLPs as one
    batched matmul per layer, its joints put back with one gather. The
    module's Python loops over joints would become ~1500 tiny ONNX nodes."""

    def __init__(self, ik: LearnedIK) -> None:
        super().__init__()
        parents = [int(p) for p in ik.parents]
        J = len(parents)
        self.n_joints = J
        lens = {len(c) for c in ik.chains}
        if len(lens) != 1:
            raise ValueError("VectorIK needs limb chains of one length")
        self.chain_len = L = lens.pop()
        self.n_stages = len(ik.stages)
        self.stage_sizes = [len(stage) for stage in ik.stages]
        layers_of = [[m for m in mlp.net if isinstance(m, nn.Linear)] for mlp in ik.mlps]
        self.n_layers = len(layers_of[0])
        for si, stage in enumerate(ik.stages):  # each stage's buffers end in _{si}
            chains = [ik.chains[li] for li in stage]
            self._buffer("chains", si, torch.tensor([list(c) for c in chains], dtype=torch.long))
            self._buffer("rot_idx", si, torch.tensor([[ik.bases[li]] + list(ik.chains[li]) for li in stage],
                                                     dtype=torch.long))
            self._buffer("chain_first", si, torch.tensor([c[0] for c in chains], dtype=torch.long))
            self._buffer("chain_last", si, torch.tensor([c[-1] for c in chains], dtype=torch.long))
            self._buffer("chain_rest", si, torch.tensor([list(c[1:]) for c in chains], dtype=torch.long))
            self._buffer("targets", si, torch.tensor([ik.targets[li] for li in stage], dtype=torch.long))
            # MLPs stacked per layer: (limbs, in, out) and (limbs, 1, out).
            layers = [layers_of[li] for li in stage]
            for k in range(self.n_layers):
                self._buffer(f"mlp_w{k}", si, torch.stack([ls[k].weight.detach().t() for ls in layers]).contiguous())
                self._buffer(f"mlp_b{k}", si, torch.stack([ls[k].bias.detach()[None] for ls in layers]).contiguous())
            select = list(range(J))
            for n, c in enumerate(chains):
                for k, j in enumerate(c):
                    select[j] = J + n * L + k
            self._buffer("select", si, torch.tensor(select, dtype=torch.long))
        # FK: pos[j] = sum over ancestors-or-self a of j (a not the root) of R[parent(a)] @ offset[a],
        # with the root's frame the identity (root space).
        anc = np.zeros((J, J))
        for j in range(J):
            a = j
            while a > 0:
                anc[j, a] = 1.0
                a = parents[a]
        self.register_buffer("ancestors", _f32(anc))
        self.register_buffer("parent_idx", torch.tensor([max(p, 0) for p in parents], dtype=torch.long))
        use_parent = np.array([1.0 if p > 0 else 0.0 for p in parents])
        self.register_buffer("use_parent", _f32(use_parent).reshape(1, J, 1, 1))
        self.register_buffer("eye", torch.eye(3).reshape(1, 1, 3, 3))
        self.register_buffer("identity", torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def _buffer(self, name: str, stage: int, value: torch.Tensor) -> None:
        self.register_buffer(f"{name}_{stage}", value)

    def _get(self, name: str, stage: int) -> torch.Tensor:
        return getattr(self, f"{name}_{stage}")

    def fk(self, mat: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Root-space positions (N, J, 3) from rotation matrices (N, J, 3, 3)."""
        rp = torch.index_select(mat, 1, self.parent_idx)
        rp = rp * self.use_parent + self.eye * (1.0 - self.use_parent)
        v = torch.matmul(rp, offsets.unsqueeze(-1)).squeeze(-1)
        return torch.matmul(self.ancestors, v)

    def forward(self, rot: torch.Tensor, offsets: torch.Tensor, target_pos: torch.Tensor,
                target_rot: torch.Tensor) -> torch.Tensor:
        for si in range(self.n_stages):
            rot = self._stage(si, rot, offsets, target_pos, target_rot)
        return rot

    def _stage(self, si: int, rot: torch.Tensor, offsets: torch.Tensor, target_pos: torch.Tensor,
               target_rot: torch.Tensor) -> torch.Tensor:
        N = rot.shape[0]
        mat = tquat.to_matrix_onnx(rot)
        pos = self.fk(mat, offsets)
        r6 = rot6d_from_matrix(mat)
        targets = self._get("targets", si)
        tp = torch.index_select(target_pos, 1, targets)  # (N, limbs, 3)
        tr6 = rot6d_from_matrix(tquat.to_matrix_onnx(torch.index_select(target_rot, 1, targets)))
        p_first = torch.index_select(pos, 1, self._get("chain_first", si))
        p_last = torch.index_select(pos, 1, self._get("chain_last", si))
        nl = self.stage_sizes[si]
        feat = torch.cat([
            torch.index_select(r6, 1, self._get("rot_idx", si).reshape(-1)).reshape(N, nl, -1),
            p_first, tp - p_first, tp - p_last, tr6,
            torch.index_select(offsets, 1, self._get("chain_rest", si).reshape(-1)).reshape(N, nl, -1),
        ], dim=-1).transpose(0, 1)  # (limbs, N, in)
        x = feat
        for k in range(self.n_layers):
            x = torch.matmul(x, self._get(f"mlp_w{k}", si)) + self._get(f"mlp_b{k}", si)
            if k < self.n_layers - 1:
                x = torch.relu(x)
        delta = x.transpose(0, 1).reshape(N, nl, self.chain_len, 4)
        corr = tquat.normalize(delta + self.identity)
        chains = self._get("chains", si)
        chain_rot = torch.index_select(rot, 1, chains.reshape(-1)).reshape(N, nl, self.chain_len, 4)
        new = tquat.normalize(tquat.mul_onnx(corr, chain_rot)).reshape(N, nl * self.chain_len, 4)
        return torch.index_select(torch.cat([rot, new], dim=1), 1, self._get("select", si))

    @staticmethod
    def split_dq(dq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``model.ik.split_dq`` through the few-node products: unit rotations, translations."""
        r, t = tdualquat.to_rot_trans_onnx(dq)
        return tquat.normalize(r), t

    def from_dq(self, gen_dq: torch.Tensor, sparse_dq: torch.Tensor, offsets: torch.Tensor) -> torch.Tensor:
        """Raw DQs (N, J, 8), (N, 6, 8) -> the output DQs (N, J, 8) after the IK."""
        rot, _ = self.split_dq(gen_dq)
        t_rot, t_pos = self.split_dq(sparse_dq)
        ik_rot = self(rot, offsets, t_pos, t_rot)
        # The root's rotation is the root sensor's, never the network's (model/inference.py).
        ik_rot = torch.cat([t_rot[:, :1], ik_rot[:, 1:]], dim=1)
        return tdualquat.from_rot_trans_onnx(ik_rot, self.fk(tquat.to_matrix_onnx(ik_rot), offsets))


class RealtimeGraph(nn.Module):
    """Raw sparse DQs (B, W, 6, 8), displacement (B, W, 3), offsets (B, J, 3) and the
    static terms -> (dq, generator_dq), each (B, J, 8): the last frame's full body
    in root space after / before the learned IK. In ``dq`` joint 0 carries the root
    sensor's rotation (as model/inference.py), in ``generator_dq`` the network's."""

    def __init__(self, gen: Generator, ik: LearnedIK, norm, last_only: bool = True, layout: str = "time_major",
                 phases: int = 1) -> None:
        super().__init__()
        if layout not in ("time_major", "conv"):
            raise ValueError(f"layout must be 'time_major' or 'conv', found {layout!r}")
        self.layout = layout
        cfg = gen.cfg
        self.window = cfg.window
        if not 1 <= phases <= cfg.window // 2:
            raise ValueError(f"phases must be in 1..{cfg.window // 2}, found {phases}")
        self.phases = int(phases)
        K, W = self.phases, cfg.window
        # Element k of each group of K: window frame W-1-k, as an index into the flattened
        # (k, frame) axes of the group: of the last K decoder frames, and of the window.
        self.register_buffer("phase_out", torch.tensor([k * K + (K - 1 - k) for k in range(K)], dtype=torch.long))
        self.register_buffer("phase_frame", torch.tensor([k * W + (W - 1 - k) for k in range(K)], dtype=torch.long))
        self.n_joints = gen.n_joints
        self.n_primal = gen.levels.n_joints[-1]
        self.c_latent = cfg.enc_channels[-1]
        self.slope = cfg.leaky_slope
        self.last_only = last_only
        self.register_buffer("primal_order", torch.tensor(gen.levels.primal_order, dtype=torch.long))
        self.ops = plan_time(time_ops(cfg), last_only, n_last=self.phases)

        # ---- encoder, input normalisation folded into the first convolution
        sp = np.asarray(SPARSE_JOINTS)
        q_mean, q_std = np.asarray(norm.q_mean, float), np.asarray(norm.q_std, float)
        mean = np.concatenate([q_mean[sp][gen.levels.primal_order].reshape(-1), np.asarray(norm.d_mean, float),
                               np.zeros(DQ - 3)])
        std = np.concatenate([q_std[sp][gen.levels.primal_order].reshape(-1), np.asarray(norm.d_std, float),
                              np.ones(DQ - 3)])
        a, c = 1.0 / std, -mean / std  # normalised = a * raw + c, per input channel
        convs = list(gen.dynamic_encoder.convs) + list(gen.decoder.convs)
        n_enc = len(gen.dynamic_encoder.convs)
        for i, conv in enumerate(convs):
            w = conv.masked_weight().detach().double()
            b = conv.bias.detach().double()
            if i == 0:
                ta, tc = torch.as_tensor(a), torch.as_tensor(c)
                b = b + (w * tc[None, :, None]).sum((1, 2))
                w = w * ta[None, :, None]
            if i == len(convs) - 1:  # de-normalise the output: raw = y * q_std + q_mean
                qs, qm = torch.as_tensor(q_std.reshape(-1)), torch.as_tensor(q_mean.reshape(-1))
                w = w * qs[:, None, None]
                b = b * qs + qm
            if layout == "time_major":  # im2col weights: rows (tap, input channel), columns output channels
                w = w.permute(2, 1, 0).reshape(-1, w.shape[0])
            self.register_buffer(f"conv_w{i}", w.float().contiguous())
            self.register_buffer(f"conv_b{i}", b.float().contiguous())
        self.n_enc = n_enc
        self.n_dec = len(gen.decoder.convs)
        self.unpool_shape = []  # (coarse joints, channels per joint) entering each unpooling
        for i, unpool in enumerate(gen.decoder.unpools):
            self.register_buffer(f"unpool{i}", unpool.joint_map.detach().clone())
            self.unpool_shape.append((int(unpool.n_coarse), int(unpool.channels)))
        # ---- time constants (gather indices, interpolation matrices)
        for k, op in enumerate(self.ops):
            if op.kind == "conv":
                idx = op.index
                if layout == "time_major":  # (output frame, tap) pairs, flattened
                    idx = np.array([op.index[r * op.stride + j] for r in range(op.n_out) for j in range(op.kernel)])
                self.register_buffer(f"t_index{k}", torch.as_tensor(idx, dtype=torch.long))
            else:
                self.register_buffer(f"t_matrix{k}", _f32(op.matrix if layout == "conv" else op.matrix.T))
        self.ik = VectorIK(ik)

    def _conv(self, x: torch.Tensor, k: int, i: int) -> torch.Tensor:
        op = self.ops[k]
        x = torch.index_select(x, 2, getattr(self, f"t_index{k}"))
        return F.conv1d(x, getattr(self, f"conv_w{i}"), getattr(self, f"conv_b{i}"), stride=op.stride)

    def conv_macs(self) -> int:
        """Multiply-adds of the temporal convolutions as planned (dense weights)."""
        total = 0
        for k, op in enumerate(self.ops):
            if op.kind == "conv":
                i = sum(1 for o in self.ops[:k] if o.kind == "conv")
                w = getattr(self, f"conv_w{i}")
                total += op.n_out * int(np.prod(w.shape))
        return total

    def _conv_tm(self, x: torch.Tensor, k: int, i: int) -> torch.Tensor:
        """Time-major (B, n_in, C) -> (B, n_out, C_out): gather the taps, one MatMul."""
        op = self.ops[k]
        x = torch.index_select(x, 1, getattr(self, f"t_index{k}"))
        x = x.reshape(-1, op.n_out, op.kernel * x.shape[-1])
        return torch.matmul(x, getattr(self, f"conv_w{i}")) + getattr(self, f"conv_b{i}")

    def forward(self, q_sparse: torch.Tensor, displacement: torch.Tensor, offsets: torch.Tensor,
                *static: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.layout == "time_major":
            return self._forward_tm(q_sparse, displacement, offsets, *static)
        return self._forward_conv(q_sparse, displacement, offsets, *static)

    def _forward_tm(self, q_sparse, displacement, offsets, *static):
        x = torch.index_select(q_sparse, 2, self.primal_order).flatten(2)  # (B, T, 48)
        d8 = F.pad(displacement, (0, DQ - displacement.shape[-1]))
        x = torch.cat([x, d8], dim=-1)  # (B, T, 56), time-major
        k = 0
        for i in range(self.n_enc):
            x = F.leaky_relu(self._conv_tm(x, k, i), self.slope)
            k += 1
        for i in range(self.n_dec):
            x = torch.matmul(getattr(self, f"t_matrix{k}"), x)  # linear upsampling, needed frames only
            k += 1
            n = x.shape[1]
            unpool = getattr(self, f"unpool{i}")
            if i == 0:
                x4 = x.reshape(-1, n, self.n_primal + 1, self.c_latent)
                up = torch.index_select(x4[:, :, : self.n_primal], 2, unpool)
                x = (up + x4[:, :, self.n_primal :]).flatten(2)
            else:
                jc, c = self.unpool_shape[i]
                x = torch.index_select(x.reshape(-1, n, jc, c), 2, unpool).flatten(2)
            x = self._conv_tm(x, k, self.n_enc + i) + static[i].unsqueeze(1)
            k += 1
            if i < self.n_dec - 1:
                x = F.leaky_relu(x, self.slope)
        return self._finish(x, q_sparse, offsets)

    def _finish(self, x: torch.Tensor, q_sparse: torch.Tensor, offsets: torch.Tensor):
        """Decoder frames (B, n, J*8), time-major -> (dq, generator_dq) of each element's frame."""
        T, K = self.window, self.phases
        if K == 1:
            frame = x[:, -1]  # (B, J*8): the window's last frame, de-normalised
            target = q_sparse[:, T - 1]
        else:
            jc = x.shape[-1]
            frame = torch.index_select(x[:, -K:].reshape(-1, K * K, jc), 1, self.phase_out).reshape(-1, jc)
            qs = q_sparse.reshape(-1, K * T, q_sparse.shape[2], DQ)
            target = torch.index_select(qs, 1, self.phase_frame).reshape(-1, q_sparse.shape[2], DQ)
        gen_dq = tdualquat.normalize(frame.reshape(-1, self.n_joints, DQ))
        return self.ik.from_dq(gen_dq, target, offsets), gen_dq

    def _forward_conv(self, q_sparse, displacement, offsets, *static):
        x = torch.index_select(q_sparse, 2, self.primal_order).flatten(2)  # (B, T, 48)
        d8 = F.pad(displacement, (0, DQ - displacement.shape[-1]))
        x = torch.cat([x, d8], dim=-1).transpose(1, 2)  # (B, 56, T)
        k = 0
        for i in range(self.n_enc):
            x = F.leaky_relu(self._conv(x, k, i), self.slope)
            k += 1
        for i in range(self.n_dec):
            x = torch.matmul(x, getattr(self, f"t_matrix{k}"))  # linear upsampling, needed frames only
            k += 1
            n = x.shape[-1]
            unpool = getattr(self, f"unpool{i}")
            if i == 0:
                x4 = x.reshape(-1, self.n_primal + 1, self.c_latent, n)
                up = torch.index_select(x4[:, : self.n_primal], 1, unpool)
                x = (up + x4[:, self.n_primal :]).flatten(1, 2)
            else:
                jc, c = self.unpool_shape[i]
                x = torch.index_select(x.reshape(-1, jc, c, n), 1, unpool).flatten(1, 2)
            x = self._conv(x, k, self.n_enc + i) + static[i].unsqueeze(-1)
            k += 1
            if i < self.n_dec - 1:
                x = F.leaky_relu(x, self.slope)
        return self._finish(x.transpose(1, 2), q_sparse, offsets)

