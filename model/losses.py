"""Losses: the generator's L_DQ, the learned IK's L_S + lambda * L_Reg, and our
temporal term L_T on consecutive real-time frames."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from model.ik import fk_root_space
from model.kinematics import quat as tquat
from tracker_daemon.kinematics.skeleton import END_EFFECTORS, LIMB_CHAINS, PARENTS

EE = list(END_EFFECTORS)
# Limb joints other than the end effectors (what L_Reg keeps near the generator).
LIMB_INNER = [j for c in LIMB_CHAINS.values() for j in c[:-1]]


def mse(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return ((a - b) ** 2).mean()


def loss_dq(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MSE between normalised root-space dual quaternions (B, T, J, 8)."""
    return mse(pred, target)


@dataclass
class IKLoss:
    total: torch.Tensor
    l_s: torch.Tensor
    l_reg: torch.Tensor
    ee_cm: torch.Tensor  # mean end-effector distance (cm), for logging


def loss_ik(
    ik_rot: torch.Tensor,
    gen_rot: torch.Tensor,
    offsets: torch.Tensor,
    gt_pos: torch.Tensor,
    gt_rot: torch.Tensor,
    lambda_reg: float = 0.1,
    pos_weight: float = 10.0,
    end_effectors: list[int] | None = None,
    inner_joints: list[int] | None = None,
) -> IKLoss:
    """All inputs root space, (N, J, 4) rotations / (N, J, 3) positions (metres).

    L_S: FK positions and rotation matrices of hands and toes (``end_effectors``: the IK's, which
    with its head network include the head) vs ground truth.
    L_Reg: FK positions and rotations of the other limb joints (``inner_joints``) vs the generator's.
    ``ee_cm`` is over hands and toes whatever the IK, so that logs compare.
    """
    ee = EE if end_effectors is None else list(end_effectors)
    inner = LIMB_INNER if inner_joints is None else list(inner_joints)
    p_ik = fk_root_space(ik_rot, offsets, PARENTS)
    p_gen = fk_root_space(gen_rot, offsets, PARENTS)
    m_ik = tquat.to_matrix(ik_rot)
    l_s = pos_weight * mse(p_ik[:, ee], gt_pos[:, ee]) + mse(m_ik[:, ee], tquat.to_matrix(gt_rot[:, ee]))
    l_reg = pos_weight * mse(p_ik[:, inner], p_gen[:, inner]) + mse(
        m_ik[:, inner], tquat.to_matrix(gen_rot[:, inner])
    )
    with torch.no_grad():
        ee_cm = 100.0 * (p_ik[:, EE] - gt_pos[:, EE]).norm(dim=-1).mean()
    return IKLoss(l_s + lambda_reg * l_reg, l_s, l_reg, ee_cm)


def loss_temporal(pred_pos: torch.Tensor, gt_pos: torch.Tensor) -> torch.Tensor:
    """L_T on (B, K, J, 3) root-space positions (metres) of K consecutive real-time frames:
    MSE of the last jerk (third difference, when K >= 4) and of the velocities (first
    differences), in cm per frame^n so that both are of order one. The jitter metric is
    mean jerk, and a window's last frame (what the daemon shows) is the least constrained."""
    K = pred_pos.shape[1]
    if K < 2:
        raise ValueError(f"loss_temporal needs at least 2 consecutive frames, got {K}")
    p, g = 100.0 * pred_pos, 100.0 * gt_pos
    loss = mse(p[:, 1:] - p[:, :-1], g[:, 1:] - g[:, :-1])
    if K >= 4:
        jp = p[:, 3:] - 3 * p[:, 2:-1] + 3 * p[:, 1:-2] - p[:, :-3]
        jg = g[:, 3:] - 3 * g[:, 2:-1] + 3 * g[:, 1:-2] - g[:, :-3]
        loss = loss + mse(jp, jg)
    return loss
