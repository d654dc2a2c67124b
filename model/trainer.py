"""One training iteration of the generator and the learned IK (paper Sec. 5), and the schedule.

The generator takes a step on L_DQ (plus our temporal term with ``temporal_frames`` > 1),
then the IK takes a step on L_S + lambda * L_Reg with the generator's (pre-step) output
detached. ``model/train.py`` runs the loop. Under ``torchrun`` the two forward passes go
through DistributedDataParallel (``model/distributed.py``), which averages the gradients.
"""
from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn as nn

from model.config import ModelConfig
from model.data import NormStats
from model.distributed import Dist, wrap
from model.generator import Generator
from model.ik import LearnedIK, fk_root_space, split_dq
from model.losses import loss_dq, loss_ik, loss_temporal
from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS


class _IKFromDQ(nn.Module):
    """``LearnedIK.from_dq`` as a module's forward, so that DistributedDataParallel can wrap it."""

    def __init__(self, ik: LearnedIK) -> None:
        super().__init__()
        self.ik = ik

    def forward(self, gen_dq: torch.Tensor, sparse: torch.Tensor, offsets: torch.Tensor,
                perturb: torch.Tensor | None = None):
        return self.ik.from_dq(gen_dq, sparse, offsets, perturb)


class Trainer:
    """Holds the two networks, their optimisers and the normalisation (as tensors), on one
    device; ``dist`` (torchrun) wraps the training passes in DistributedDataParallel."""

    def __init__(self, cfg: ModelConfig, generator: Generator, ik: LearnedIK, norm: NormStats,
                 dist: Dist | None = None) -> None:
        self.cfg = cfg
        self.dist = dist or Dist()
        self.device = self.dist.device
        self.gen = generator.to(self.device)
        self.ik = ik.to(self.device)
        self.norm = norm
        dev = self.device
        f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=dev)  # noqa: E731
        self.q_mean, self.q_std = f(norm.q_mean), f(norm.q_std)
        self.d_mean, self.d_std = f(norm.d_mean), f(norm.d_std)
        self.s_mean, self.s_std = f(norm.s_mean), f(norm.s_std)
        sp = torch.as_tensor(np.asarray(SPARSE_JOINTS), dtype=torch.long, device=dev)
        self.qs_mean, self.qs_std = self.q_mean[sp], self.q_std[sp]
        generator.set_norm(norm.q_mean, norm.q_std)
        # The training passes (gradients averaged across processes under torchrun).
        self.gen_fwd = wrap(self.gen, self.dist)
        self.ik_fwd = wrap(_IKFromDQ(self.ik), self.dist)
        self.opt_gen = torch.optim.AdamW(generator.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.opt_ik = torch.optim.AdamW(ik.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def set_lr(self, lr: float) -> None:
        for opt in (self.opt_gen, self.opt_ik):
            for g in opt.param_groups:
                g["lr"] = lr

    def tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        t = {k: torch.from_numpy(np.ascontiguousarray(batch[k])).to(self.device) for k in ("q", "q_sparse", "d", "s")}
        t["qn"] = (t["q"] - self.q_mean) / self.q_std
        t["qsn"] = (t["q_sparse"] - self.qs_mean) / self.qs_std
        t["dn"] = (t["d"] - self.d_mean) / self.d_std
        t["sn"] = (t["s"] - self.s_mean) / self.s_std
        return t

    def _ik_inputs(self, t: dict[str, torch.Tensor], pred: torch.Tensor):
        F_ = min(self.cfg.ik_frames, pred.shape[1])
        B, _, J, _ = pred.shape
        gen_dq = self.gen.denormalize(pred[:, -F_:]).reshape(B * F_, J, 8)
        sparse = t["q_sparse"][:, -F_:].reshape(B * F_, -1, 8)
        offsets = t["s"][:, None].expand(B, F_, J, 3).reshape(B * F_, J, 3)
        gt_rot, gt_pos = split_dq(t["q"][:, -F_:].reshape(B * F_, J, 8))
        return gen_dq, sparse, offsets, gt_rot, gt_pos

    def _ik(self, training: bool):
        """The IK's forward: in training, through DDP and with the input perturbation (if any)."""
        if not training:
            return self.ik.from_dq
        sd = self.cfg.ik_input_noise_deg

        def forward(gen_dq, sparse, offsets):
            perturb = self.ik.limb_perturbation(gen_dq.shape[0], sd, gen_dq) if sd > 0 else None
            return self.ik_fwd(gen_dq, sparse, offsets, perturb)
        return forward

    def _loss_ik(self, ik_rot, gen_rot, offsets, gt_pos, gt_rot):
        return loss_ik(ik_rot, gen_rot, offsets, gt_pos, gt_rot, self.cfg.lambda_reg, self.cfg.ik_pos_weight,
                       self.ik.end_effectors, self.ik.inner_joints)

    def ik_loss(self, t, pred, training: bool = False):
        gen_dq, sparse, offsets, gt_rot, gt_pos = self._ik_inputs(t, pred)
        gen_rot, ik_rot = self._ik(training)(gen_dq, sparse, offsets)
        return self._loss_ik(ik_rot, gen_rot, offsets, gt_pos, gt_rot)

    # With cfg.temporal_frames = K > 1 a batch holds B samples of K consecutive windows
    # (WindowSampler(consecutive=K)); the real-time frames are the windows' last frames.

    def _last_frames(self, t: dict[str, torch.Tensor], pred: torch.Tensor):
        """Generator DQs, sensors, offsets and ground truth of each window's last frame, (B*K, ...)."""
        gen_dq = self.gen.denormalize(pred[:, -1])
        gt_rot, gt_pos = split_dq(t["q"][:, -1])
        return gen_dq, t["q_sparse"][:, -1], t["s"], gt_rot, gt_pos

    def _sequence(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(-1, self.cfg.temporal_frames, *x.shape[1:])

    def temporal_loss(self, rot: torch.Tensor, offsets: torch.Tensor, gt_pos: torch.Tensor) -> torch.Tensor:
        """L_T of root-space rotations (B*K, J, 4) of the real-time frames against the ground truth."""
        pos = fk_root_space(rot, offsets)
        return loss_temporal(self._sequence(pos), self._sequence(gt_pos))

    def ik_loss_realtime(self, t, pred, training: bool = False):
        gen_dq, sparse, offsets, gt_rot, gt_pos = self._last_frames(t, pred)
        gen_rot, ik_rot = self._ik(training)(gen_dq, sparse, offsets)
        li = self._loss_ik(ik_rot, gen_rot, offsets, gt_pos, gt_rot)
        l_t = self.temporal_loss(ik_rot, offsets, gt_pos)
        return li, l_t, li.total + self.cfg.temporal_weight_ik * l_t

    def step(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        self.gen.train()
        self.ik.train()
        t = self.tensors(batch)
        temporal = self.cfg.temporal_frames > 1
        pred = self.gen_fwd(t["qsn"], t["dn"], t["sn"])
        l_dq = loss_dq(pred, t["qn"])
        out: dict[str, float] = {"l_dq": l_dq.item()}
        l_gen = l_dq
        if temporal:
            gen_dq, _, offsets, _, gt_pos = self._last_frames(t, pred)
            l_t = self.temporal_loss(split_dq(gen_dq)[0], offsets, gt_pos)
            l_gen = l_dq + self.cfg.temporal_weight * l_t
            out["l_t"] = l_t.item()
        self.opt_gen.zero_grad(set_to_none=True)
        l_gen.backward()
        self.opt_gen.step()
        # IK on the generator's (pre-step) output, frozen.
        if temporal:
            li, l_t_ik, total = self.ik_loss_realtime(t, pred.detach(), training=True)
            out["l_t_ik"] = l_t_ik.item()
        else:
            li = self.ik_loss(t, pred.detach(), training=True)
            total = li.total
        self.opt_ik.zero_grad(set_to_none=True)
        total.backward()
        self.opt_ik.step()
        out.update({"l_ik": li.total.item(), "l_s": li.l_s.item(), "l_reg": li.l_reg.item(), "ee_cm": li.ee_cm.item()})
        return out

    @torch.no_grad()
    def evaluate(self, batches: list[dict[str, np.ndarray]]) -> dict[str, float]:
        self.gen.eval()
        self.ik.eval()
        acc: dict[str, float] = {}
        n = 0
        for b in batches:
            t = self.tensors(b)
            pred = self.gen(t["qsn"], t["dn"], t["sn"])
            w = len(b["q"])
            vals = {"l_dq": loss_dq(pred, t["qn"]).item()}
            if self.cfg.temporal_frames > 1 and w % self.cfg.temporal_frames == 0:
                gen_dq, _, offsets, _, gt_pos = self._last_frames(t, pred)
                vals["l_t"] = self.temporal_loss(split_dq(gen_dq)[0], offsets, gt_pos).item()
                li, l_t_ik, _ = self.ik_loss_realtime(t, pred)
                vals["l_t_ik"] = l_t_ik.item()
            else:
                li = self.ik_loss(t, pred)
            vals.update({"l_ik": li.total.item(), "l_s": li.l_s.item(), "l_reg": li.l_reg.item(),
                         "ee_cm": li.ee_cm.item()})
            for k, v in vals.items():
                acc[k] = acc.get(k, 0.0) + v * w
            n += w
        return {k: v / max(n, 1) for k, v in acc.items()}


def lr_at(cfg: ModelConfig, step: int, progress: float | None) -> float:
    """Linear warm-up, then cosine decay from cfg.lr to cfg.lr_min over the run's progress (0..1)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if progress is None:
        return cfg.lr
    p = min(max(progress, 0.0), 1.0)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * p))
