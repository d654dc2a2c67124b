"""Torch inference in real-time order: what the daemon does, for evaluation and parity.

For every frame t the generator sees the 64-frame window ending at t (or at
t + k with k future frames, the paper's Ours-k), padded at the start by
repeating the first frame as the daemon does when it starts. Only the frame
being reconstructed goes through the learned IK. The root is placed and
oriented from the root sensor, never predicted.

With ``phases`` K > 1 (no future frames) frame t is estimated on K phases of the
generator's stride grid and blended, as the daemon's engine does
(tracker_daemon/engines/shift_ensemble.py); ``phases`` defaults to the checkpoint's
``inference_phases``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.kinematics import quat as tquat
from tracker_daemon.engines.shift_ensemble import (
    anchor_signs,
    blend_rotations,
    phase_windows,
)
from tracker_daemon.kinematics.dualquat import (
    local_from_root_space_rot,
    root_space_from_world,
    sparse_from_world,
)
from tracker_daemon.kinematics.skeleton import PARENTS, SPARSE_JOINTS
from tracker_daemon.motion.retarget import CanonicalMotion


def window_indices(n_frames: int, window: int, future: int = 0) -> np.ndarray:
    """(T, W) frame indices of each frame's window, clamped at both ends."""
    ends = np.arange(n_frames) + future
    idx = ends[:, None] - (window - 1) + np.arange(window)[None, :]
    return np.clip(idx, 0, n_frames - 1)


def held_anchors(sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> np.ndarray:
    """(T, 6, 4): frame by frame, the sign anchor the daemon's tick graph holds (``shift_ensemble.
    anchor_signs`` from the frame before's, the first canonical), on the frames' root-space rotations."""
    real = root_space_from_world(np.asarray(sparse_pos, float), np.asarray(sparse_rot, float))[..., :4]
    out = np.empty_like(real)
    ref = None
    for t in range(len(real)):
        ref = out[t] = real[t] * anchor_signs(real[t], ref)[:, None]
    return out


class Reconstructor:
    """A trained generator + learned IK, from a checkpoint (file or directory)."""

    def __init__(self, loaded, phases: int | None = None) -> None:
        self.cfg = loaded.config
        self.phases = int(phases if phases is not None else getattr(loaded.config, "inference_phases", 1))
        self.gen = loaded.generator.eval()
        self.ik = loaded.ik.eval()
        self.norm = loaded.norm
        self.step = loaded.step
        self.split_hash = loaded.split_hash
        f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        sp = np.asarray(SPARSE_JOINTS)
        self.qs_mean, self.qs_std = f(self.norm.q_mean[sp]), f(self.norm.q_std[sp])
        self.d_mean, self.d_std = f(self.norm.d_mean), f(self.norm.d_std)
        self.s_mean, self.s_std = f(self.norm.s_mean), f(self.norm.s_std)

    @classmethod
    def load(cls, path: str | Path, phases: int | None = None) -> "Reconstructor":
        return cls(load_checkpoint(path), phases)

    @property
    def window(self) -> int:
        return int(self.cfg.window)

    @torch.no_grad()
    def static_biases(self, offsets: np.ndarray) -> list[torch.Tensor]:
        s = (torch.as_tensor(offsets, dtype=torch.float32)[None] - self.s_mean) / self.s_std
        return self.gen.static_features(s)

    @torch.no_grad()
    def infer_windows(
        self, sparse_pos: np.ndarray, sparse_rot: np.ndarray, offsets: np.ndarray, frame: int = -1,
        biases: list[torch.Tensor] | None = None, anchors: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Windows (N, W, 6, 3/4) -> for window frame ``frame``: root-space rotations (N, J, 4)
        after the learned IK and from the generator alone (joint 0 = the root sensor's world
        rotation in both), and the generator's raw DQs (N, J, 8). ``anchors`` (N, 6, 4): the
        signs the daemon holds (``shift_ensemble.anchored_sign``), frame ``frame`` of each window
        taking that sign; None: each window canonical at its last frame (the training's)."""
        q_sparse, d = sparse_from_world(sparse_pos, sparse_rot)
        if anchors is not None:
            at = np.sum(q_sparse[:, frame, :, :4] * anchors, axis=-1)  # (N, 6)
            q_sparse = q_sparse * np.where(at < 0.0, -1.0, 1.0)[:, None, :, None]
        qs = torch.as_tensor(q_sparse, dtype=torch.float32)
        qsn = (qs - self.qs_mean) / self.qs_std
        dn = (torch.as_tensor(d, dtype=torch.float32) - self.d_mean) / self.d_std
        if biases is None:
            biases = self.static_biases(offsets)
        n = qs.shape[0]
        biases = [b.expand(n, *b.shape[1:]) for b in biases]
        pred = self.gen.dynamic(qsn, dn, biases)[:, frame]  # (N, J, 8) normalised
        gen_dq = self.gen.denormalize(pred)
        sparse_dq = qs[:, frame]
        offs = torch.as_tensor(offsets, dtype=torch.float32)[None].expand(n, -1, -1)
        gen_rot, ik_rot = self.ik.from_dq(gen_dq, sparse_dq, offs)
        # The root's rotation is the root sensor's, never the network's.
        root = sparse_dq[:, :1, :4]
        ik_rot = torch.cat([root, ik_rot[:, 1:]], dim=1)
        gen_rot = torch.cat([root, tquat.normalize(gen_rot[:, 1:])], dim=1)
        f64 = lambda x: x.numpy().astype(np.float64)  # noqa: E731
        return f64(ik_rot), f64(gen_rot), f64(gen_dq)

    def reconstruct_both(
        self, sparse_pos: np.ndarray, sparse_rot: np.ndarray, offsets: np.ndarray, future: int = 0,
        batch_size: int = 256,
    ) -> tuple[np.ndarray, np.ndarray]:
        """World transforms of the six sparse joints (T, 6, 3/4) -> local rotations (T, J, 4)
        with the learned IK and from the generator alone (one generator pass serves both)."""
        T = sparse_pos.shape[0]
        W = self.window
        if not 0 <= future < W:
            raise ValueError(f"future frames must be in 0..{W - 1}, got {future}")
        idx = window_indices(T, W, future)
        biases = self.static_biases(offsets)
        # the daemon's signs, held from frame to frame (real-time order only: the current frame is the last)
        anchors = held_anchors(sparse_pos, sparse_rot) if future == 0 else None
        learned = np.empty((T, len(PARENTS), 4))
        generator = np.empty_like(learned)
        K = self.phases if future == 0 else 1  # real future frames need no extrapolated ones
        for a in range(0, T, batch_size):
            sel = idx[a : a + batch_size]
            if K == 1:
                ik_rot, gen_rot, _ = self.infer_windows(sparse_pos[sel], sparse_rot[sel], offsets,
                                                        frame=W - 1 - future, biases=biases,
                                                        anchors=None if anchors is None else anchors[a : a + batch_size])
            else:
                pw, rw = phase_windows(sparse_pos[sel], sparse_rot[sel], K)  # (N, K, W, 6, .)
                runs = [self.infer_windows(pw[:, k], rw[:, k], offsets, frame=W - 1 - k, biases=biases,
                                           anchors=anchors[a : a + batch_size]) for k in range(K)]
                ik_rot = blend_rotations(np.stack([r[0] for r in runs]))
                gen_rot = blend_rotations(np.stack([r[1] for r in runs]))
            learned[a : a + batch_size] = local_from_root_space_rot(ik_rot, PARENTS)
            generator[a : a + batch_size] = local_from_root_space_rot(gen_rot, PARENTS)
        return learned, generator

    def reconstruct_sequence(
        self, sparse_pos: np.ndarray, sparse_rot: np.ndarray, offsets: np.ndarray, future: int = 0,
        use_ik: bool = True, batch_size: int = 256,
    ) -> np.ndarray:
        learned, generator = self.reconstruct_both(sparse_pos, sparse_rot, offsets, future, batch_size)
        return learned if use_ik else generator

    def reconstruct(self, motion: CanonicalMotion, future: int = 0, use_ik: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """A whole motion, frame by frame as the daemon would see it: (local_rot, root_pos)."""
        pos, rot = motion.world()
        sp, sr = pos[:, SPARSE_JOINTS], rot[:, SPARSE_JOINTS]
        return self.reconstruct_sequence(sp, sr, motion.offsets, future, use_ik), sp[:, 0].copy()
