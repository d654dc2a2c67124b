"""Hyperparameters of the SparsePoser model and its training, saved in every checkpoint."""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

from model.split import DEFAULT_VAL_STYLES


@dataclass
class ModelConfig:
    # Architecture (paper values in comments).
    window: int = 64  # frames per window (paper: 64)
    neighbour_distance: int = 2  # skeletal neighbourhood d (paper: 2)
    levels: int = 3  # B: pooling levels (paper: 3)
    kernel_size: int = 5  # temporal kernel (paper: 15; smaller fits the CPU budget, see model/README.md)
    fine_kernel_size: int = 3  # kernel of the last decoder block (21 joints x 64 frames, the costliest)
    enc_channels: tuple[int, ...] = (8, 16, 32)  # per joint after each dynamic-encoder block (paper: 16, 32, 64)
    static_channels: tuple[int, ...] = (6, 12)  # per joint after each static-encoder block (paper: 6, 12)
    leaky_slope: float = 0.2
    padding_mode: str = "reflect"
    ik_hidden: int = 128  # paper: 128
    ik_layers: int = 2  # hidden layers per limb MLP (paper: 2)
    # Ours: a fifth IK network for the spine chain onto the headset, run before the limbs (model/ik.py).
    ik_head: bool = False
    # Real-time inference (ours): estimates of the current frame on this many phases of the
    # stride grid, blended (tracker_daemon/engines/shift_ensemble.py); 1 is the paper's inference.
    inference_phases: int = 1

    # Training.
    batch_size: int = 256  # paper: 256
    lr: float = 1e-3  # paper: 1e-4 over 500 epochs; we get ~50 CPU minutes, see model/README.md
    lr_min: float = 1e-5  # cosine decay floor
    warmup_steps: int = 100
    weight_decay: float = 0.01  # AdamW default
    lambda_reg: float = 0.1  # weight of L_Reg in the IK loss (paper's lambda)
    ik_pos_weight: float = 10.0  # end-effector positions (m^2) vs rotation-matrix MSE in L_S
    ik_frames: int = 4  # IK trained on the last frames of each window (real time uses the last one)
    # Training only: the limbs of the pose the IK reads turned by a random rotation each (sd, deg), so
    # that it learns to correct poses further off than the generator's on its own training data.
    ik_input_noise_deg: float = 0.0
    dropout_prob: float = 0.15  # sampler's simulated tracking loss (a frozen sensor per window)
    stride: int = 8  # window stride over the training motions
    # Validation split (model/split.py): "style" holds the val_styles out of training whole;
    # "random" is 10 % by file name (the split of the model of 12 Dec).
    split: str = "style"
    val_styles: tuple[str, ...] = DEFAULT_VAL_STYLES
    # Levers for motion the model has not seen (model/README.md, the lever table).
    balance: float = 0.5  # window probability ~ n_cell^-balance over (dataset, content, style) cells; 0 = uniform
    time_warp: float = 1.25  # playback speed log-uniform in [1/w, w] (1.25: 0.8x-1.25x); 1 = off
    noise_pos_cm: float = 0.2  # Gaussian noise on the sparse input, per frame and sensor (sd, cm)
    noise_rot_deg: float = 0.5  # the same on its rotations (sd of the rotation angle per axis, deg)
    noise_bias_cm: float = 0.0  # one offset per window and sensor (a calibration error; sd, cm)
    noise_bias_deg: float = 0.0  # the same for rotations (deg)
    posture_deg: float = 0.0  # the spine and chest bent per window (sd, deg; model/augment.py bend_posture)
    posture_neck_deg: float = 0.0  # the neck bent per window, the head half back (sd, deg; bend_neck)
    posture_knee_deg: float = 0.0  # both knees bent per window, the hips lowered (sd, deg; bend_knees)
    # Temporal consistency (ours, not the paper's): each sample is K consecutive real-time windows
    # (ending at t-K+1 .. t); the jerk and velocity of their last frames, the frames the daemon
    # shows, are matched to the ground truth's. 1 = off (the paper's training).
    temporal_frames: int = 1
    temporal_weight: float = 1.0  # generator: L_DQ + w * L_T
    temporal_weight_ik: float = 0.1  # learned IK: L_S + lambda * L_Reg + w * L_T
    seed: int = 0

    def override(self, assignments: list[str]) -> None:
        """Apply ``key=value`` strings (``enc_channels=12,24,48``), typed after the field."""
        types = {f.name: f for f in fields(self)}
        for a in assignments:
            k, sep, v = a.partition("=")
            if not sep or k not in types:
                raise ValueError(f"--set {a!r}: expected key=value with key one of {', '.join(types)}")
            cur = getattr(self, k)
            if isinstance(cur, tuple):
                item = type(cur[0]) if cur else str
                val = tuple(item(x.strip()) for x in v.split(",") if x.strip())
            elif isinstance(cur, bool):
                val = v.lower() in ("1", "true", "yes")
            else:
                val = type(cur)(v)
            setattr(self, k, val)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        """A saved config; a field it lacks (a checkpoint older than the field) takes the value
        that training had before the field existed (LEGACY), else the default."""
        known = {f.name for f in fields(cls)}
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known}
        kw.update({k: v for k, v in LEGACY.items() if k not in d})
        return cls(**kw)


# What the fields added after the model of 12 Dec meant before they existed: that
# checkpoint was trained on the random split, without balancing, time warp or input noise.
LEGACY: dict = {"split": "random", "val_styles": (), "balance": 0.0, "time_warp": 1.0, "noise_pos_cm": 0.0,
                "noise_rot_deg": 0.0, "noise_bias_cm": 0.0, "noise_bias_deg": 0.0}

# Capacity presets (sparseposer-train --capacity NAME; the architecture fields only).
# "default" is ModelConfig()'s network (the model of 12 Dec); "shipped" the network of the
# shipped model (model/runs/style_v8: medium, 256-wide IK MLPs and the head's IK network);
# "paper" the paper's channels and kernel.
CAPACITY: dict[str, dict] = {
    "default": {"enc_channels": (8, 16, 32), "kernel_size": 5, "fine_kernel_size": 3},
    "medium": {"enc_channels": (12, 24, 48), "kernel_size": 7, "fine_kernel_size": 5},
    "shipped": {"enc_channels": (12, 24, 48), "kernel_size": 7, "fine_kernel_size": 5, "ik_hidden": 256,
                "ik_head": True},
    "paper": {"enc_channels": (16, 32, 64), "kernel_size": 15, "fine_kernel_size": 15},
}
