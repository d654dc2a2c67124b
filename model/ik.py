"""Learned IK (paper Sec. 4.2): one small MLP per limb, applied to one frame.

Everything here is in *root space* (the root's frame, root at the origin;
joint 0's own rotation is left alone): the generator's pose there, the skeleton's
offsets, and the end-effector targets (the sparse sensors) there.

Each limb network reads (root-space, metres):
  * the generator's rotations (6D: two columns of the matrix, sign-free) of the
    chain's parent joint (Chest for arms, Hips for legs) and of the 4 chain joints;
  * the chain base position (FK of the generator's spine), the target position
    relative to it and relative to the generator's end effector;
  * the target rotation (6D) and the offsets of the chain's joints 1..3;
and outputs, per chain joint (including the end effector), a root-space correction
quaternion that premultiplies the generator's rotation (the last layer starts at
zero, so an untrained IK returns the generator's pose). The spine (Hips..Head)
is passed through untouched, bit for bit.

Ours, not the paper's (``ModelConfig.ik_head``, off by default): a fifth network of the same
shape for the spine chain (Spine, Chest, Neck, Head onto the headset, the hips its base). It
runs first; the limbs then read the pose it corrected (their bases, the chest's shoulders and
the hips, sit where the corrected spine puts them).
"""
from __future__ import annotations

import torch
import torch.nn as nn

from model.config import ModelConfig
from model.kinematics import dualquat as tdualquat
from model.kinematics import quat as tquat
from tracker_daemon.kinematics.skeleton import (
    LIMB_CHAINS,
    PARENTS,
    SPARSE_JOINTS,
    SPINE_JOINTS,
)

LIMB_NAMES = ("left_arm", "right_arm", "left_leg", "right_leg")
HEAD_CHAIN = tuple(SPINE_JOINTS[1:])  # Spine, Chest, Neck, Head (the hips stay the root's)


def rot6d_from_matrix(m: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) -> (..., 6): the first two columns (continuous, sign-free)."""
    return torch.cat([m[..., :, 0], m[..., :, 1]], dim=-1)


def rot6d(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) -> (..., 6): the first two matrix columns (continuous, sign-free)."""
    return rot6d_from_matrix(tquat.to_matrix(q))


def fk_root_space(rot: torch.Tensor, offsets: torch.Tensor, parents=PARENTS) -> torch.Tensor:
    """Root-space joint positions (..., J, 3) from root-space rotations (..., J, 4).

    The root is the origin and its frame is the identity (joint 0's rotation,
    which is the root's world rotation, is ignored).
    """
    parents = [int(p) for p in parents]
    offsets = offsets.expand(rot.shape[:-1] + (3,))
    pos: list[torch.Tensor] = []
    for j, p in enumerate(parents):
        if p < 0:
            pos.append(torch.zeros_like(offsets[..., j, :]))
        elif p == 0:
            pos.append(pos[0] + offsets[..., j, :])
        else:
            pos.append(pos[p] + tquat.rotate(rot[..., p, :], offsets[..., j, :]))
    return torch.stack(pos, dim=-2)


def split_dq(dq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Raw root-space DQs (..., 8) -> unit rotations (..., 4), translations (..., 3)."""
    r, t = tdualquat.to_rot_trans(dq)
    return tquat.normalize(r), t


class LimbMLP(nn.Module):
    def __init__(self, n_in: int, n_out: int, hidden: int, layers: int) -> None:
        super().__init__()
        mods: list[nn.Module] = []
        c = n_in
        for _ in range(layers):
            mods += [nn.Linear(c, hidden), nn.ReLU()]
            c = hidden
        last = nn.Linear(c, n_out)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        mods.append(last)
        self.net = nn.Sequential(*mods)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class LearnedIK(nn.Module):
    """Four limb MLPs (five with ``cfg.ik_head``) applied to one frame's pose.

    ``forward(rot, offsets, target_pos, target_rot) -> rot'``:
      rot (N, J, 4) generator's root-space rotations (unit), offsets (N, J, 3) metres,
      target_pos (N, 6, 3) / target_rot (N, 6, 4) the sparse joints in root space,
      SPARSE_JOINTS order. Returns (N, J, 4): limbs replaced, spine untouched (with the
      head network: the spine too, before the limbs).

    ``chains[i]`` is network ``i``'s joints (the limbs in ``LIMB_NAMES`` order, then the head's);
    ``stages`` the networks in the order they run, each stage from the pose the one before left.
    """

    N_IN = 5 * 6 + 3 + 3 + 3 + 6 + 3 * 3

    def __init__(self, cfg: ModelConfig | None = None, parents=PARENTS) -> None:
        super().__init__()
        cfg = cfg or ModelConfig()
        self.parents = [int(p) for p in parents]
        self.n_joints = len(self.parents)
        sparse = [int(j) for j in SPARSE_JOINTS]
        self.chains = [tuple(LIMB_CHAINS[n]) for n in LIMB_NAMES]
        limbs = list(range(len(self.chains)))
        self.stages: list[list[int]] = [limbs]
        if cfg.ik_head:  # appended, so a checkpoint without it loads into the first four
            self.chains.append(HEAD_CHAIN)
            self.stages = [[len(self.chains) - 1], limbs]
        self.bases = [self.parents[c[0]] for c in self.chains]
        self.targets = [sparse.index(c[-1]) for c in self.chains]  # index into the sparse list
        self.mlps = nn.ModuleList(LimbMLP(self.N_IN, 4 * len(c), cfg.ik_hidden, cfg.ik_layers) for c in self.chains)
        owner = {}
        for li, c in enumerate(self.chains):
            for k, j in enumerate(c):
                owner[j] = (li, k)
        self.owner = owner  # joint -> (limb, position in chain); spine joints absent (no head network)
        self.spine = [j for j in range(self.n_joints) if j not in owner]
        self.end_effectors = [c[-1] for c in self.chains]  # what L_S puts on the targets
        self.inner_joints = [j for c in self.chains for j in c[:-1]]  # what L_Reg keeps near the generator
        self.register_buffer("identity", torch.tensor([1.0, 0.0, 0.0, 0.0]))

    def forward(self, rot: torch.Tensor, offsets: torch.Tensor, target_pos: torch.Tensor,
                target_rot: torch.Tensor) -> torch.Tensor:
        for stage in self.stages:
            rot = self._stage(stage, rot, offsets, target_pos, target_rot)
        return rot

    def _stage(self, stage: list[int], rot: torch.Tensor, offsets: torch.Tensor, target_pos: torch.Tensor,
               target_rot: torch.Tensor) -> torch.Tensor:
        """The networks of one stage on ``rot``; every joint not theirs as it came."""
        pos = fk_root_space(rot, offsets, self.parents)
        r6 = rot6d(rot)
        new: dict[int, torch.Tensor] = {}
        for li in stage:
            chain, base, ti = self.chains[li], self.bases[li], self.targets[li]
            idx = [base] + list(chain)
            tp = target_pos[:, ti]
            feat = torch.cat(
                [
                    r6[:, idx].flatten(1),
                    pos[:, chain[0]],
                    tp - pos[:, chain[0]],
                    tp - pos[:, chain[-1]],
                    rot6d(target_rot[:, ti]),
                    offsets[:, list(chain[1:])].flatten(1),
                ],
                dim=-1,
            )
            delta = self.mlps[li](feat).reshape(-1, len(chain), 4)
            corr = tquat.normalize(delta + self.identity)
            new[li] = tquat.normalize(tquat.mul(corr, rot[:, list(chain)]))
        out = []
        for j in range(self.n_joints):
            li, k = self.owner.get(j, (-1, 0))
            if li in new:
                out.append(new[li][:, k])
            else:
                out.append(rot[:, j])
        return torch.stack(out, dim=1)

    def from_dq(self, gen_dq: torch.Tensor, sparse_dq: torch.Tensor, offsets: torch.Tensor,
                perturb: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw root-space DQs (N, J, 8), (N, 6, 8) -> (generator rotations, IK rotations), (N, J, 4).
        ``perturb`` (N, J, 4), training only: rotations that premultiply the pose the IK reads (the
        generator's rotations returned are the clean ones, which L_Reg holds the IK to)."""
        rot, _ = split_dq(gen_dq)
        t_rot, t_pos = split_dq(sparse_dq)
        seen = rot if perturb is None else tquat.normalize(tquat.mul(perturb, rot))
        return rot, self(seen, offsets, t_pos, t_rot)

    def limb_perturbation(self, n: int, sd_deg: float, like: torch.Tensor) -> torch.Tensor:
        """(n, J, 4) random rotations for ``from_dq``'s ``perturb``: each limb joint turned by a
        rotation vector of sd ``sd_deg`` per axis, the spine left alone."""
        rv = torch.randn(n, self.n_joints, 3, dtype=like.dtype, device=like.device) * (sd_deg * torch.pi / 180.0)
        limb = torch.zeros(self.n_joints, 1, dtype=like.dtype, device=like.device)
        limb[list(self.owner)] = 1.0
        return tquat.from_rotvec(rv * limb)


def with_head_network(ik: LearnedIK, cfg: ModelConfig) -> LearnedIK:
    """``ik``'s four limb networks in a LearnedIK of ``cfg`` (``ik_head`` on): the head's network new,
    its last layer zero, so the pose is ``ik``'s until it trains."""
    if not cfg.ik_head or len(ik.chains) != len(LIMB_NAMES):
        raise ValueError("with_head_network: from a four-limb IK to a config with ik_head")
    out = LearnedIK(cfg, ik.parents)
    missing, unexpected = out.load_state_dict(ik.state_dict(), strict=False)
    if unexpected or any(not k.startswith(f"mlps.{len(LIMB_NAMES)}.") for k in missing):
        raise ValueError(f"with_head_network: the limb networks do not match ({missing + unexpected})")
    return out
