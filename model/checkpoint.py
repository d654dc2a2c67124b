"""Checkpoints: one torch file holding everything needed to resume or to run the model.

Format (a dict saved with ``torch.save``; load with ``weights_only=False`` as it
holds numpy arrays):

    {"format": "sparseposer-checkpoint", "version": 1,
     "config": ModelConfig.to_dict(),
     "generator": state_dict, "ik": state_dict,
     "opt_generator": state_dict | None, "opt_ik": state_dict | None,
     "step": int, "elapsed_s": float (training time so far),
     "norm_stats": {q_mean (J,8), q_std, d_mean (3,), d_std, s_mean (J,3), s_std},
     "split_hash": str, "n_train_files": int, "n_val_files": int,
     "max_steps": int | None, "time_budget_s": float | None (the run's totals: a resume keeps its schedule),
     "rng": {"sampler": numpy bit-generator state, "torch": CPU generator state} (as of the last step's batch),
     "init_from", "init_step", "init_elapsed_s", "init_split_hash" (a fine-tuning run's source)}
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.config import ModelConfig
from model.data import NormStats
from model.generator import Generator
from model.ik import LearnedIK
from tracker_daemon.app.errors import first_line
from tracker_daemon.files.atomic import AtomicFile

log = logging.getLogger(__name__)

FORMAT = "sparseposer-checkpoint"
VERSION = 1
CHECKPOINT_NAME = "checkpoint.pt"


@dataclass
class Loaded:
    config: ModelConfig
    generator: Generator
    ik: LearnedIK
    norm: NormStats
    step: int
    elapsed_s: float
    split_hash: str
    raw: dict


def save_checkpoint(path: str | Path, *, config: ModelConfig, generator: Generator, ik: LearnedIK,
                    norm: NormStats, step: int, elapsed_s: float, split_hash: str,
                    opt_generator=None, opt_ik=None, extra: dict | None = None) -> Path:
    path = Path(path)
    ckpt = {
        "format": FORMAT,
        "version": VERSION,
        "config": config.to_dict(),
        "generator": generator.state_dict(),
        "ik": ik.state_dict(),
        "opt_generator": opt_generator.state_dict() if opt_generator is not None else None,
        "opt_ik": opt_ik.state_dict() if opt_ik is not None else None,
        "step": int(step),
        "elapsed_s": float(elapsed_s),
        "norm_stats": {k: np.asarray(v, dtype=np.float64) for k, v in norm.as_dict().items()},
        "split_hash": split_hash,
    }
    if extra:
        ckpt.update(extra)
    with AtomicFile(path) as f:  # a crash mid-write leaves the previous checkpoint to resume from
        torch.save(ckpt, f)
    return path


def load_checkpoint(path: str | Path, map_location: str = "cpu") -> Loaded:
    path = Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_NAME
    if not path.exists():
        raise FileNotFoundError(f"{path}: no checkpoint there")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # pickle's, zipfile's, torch's own: a file that is not one, or truncated
        raise ValueError(f"{path}: not a readable checkpoint ({type(e).__name__}: {first_line(e)[:160]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise ValueError(f"{path}: not a SparsePoser checkpoint (field 'format')")
    if ckpt.get("version") != VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt.get('version')}, expected {VERSION}")
    cfg = ModelConfig.from_dict(ckpt["config"])
    gen = Generator(cfg)
    gen.load_state_dict(ckpt["generator"])
    ik = LearnedIK(cfg)
    ik.load_state_dict(ckpt["ik"])
    norm = NormStats(**{k: np.asarray(v) for k, v in ckpt["norm_stats"].items()})
    return Loaded(cfg, gen, ik, norm, int(ckpt["step"]), float(ckpt.get("elapsed_s", 0.0)),
                  str(ckpt.get("split_hash", "")), ckpt)
