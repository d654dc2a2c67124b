"""Data-parallel training across processes: ``torchrun --nproc_per_node=N -m model.train ...``.

torchrun sets ``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE`` and the rendezvous address; without
them training runs as one process, exactly as before. With them every process builds the
same model from the same checkpoint (or seed), draws its own batches (a different sampler
seed per rank) of ``batch_size / world`` windows, and DistributedDataParallel averages the
gradients, so one step is one step of the global batch. gloo on CPU, nccl on CUDA.
Rank 0 alone writes checkpoints, logs, the plot and the progress line; the decision to stop
(time budget, step limit, Ctrl-C on any rank) is rank 0's budget combined with every rank's
flag, taken together each step so that no rank waits for a collective the others skipped.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.nn as nn

log = logging.getLogger("sparseposer.train")


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def choose_device(name: str, local_rank: int = 0) -> torch.device:
    """``auto``: this process's CUDA device when there is one, else the CPU."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    if name != "cpu":
        raise ValueError(f"--device {name!r}: expected auto, cpu or cuda")
    return torch.device("cpu")


def setup(device: str = "auto") -> Dist:
    """Join the process group torchrun describes (nothing to join without it)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = choose_device(device, local)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
        log.info("rank %d of %d (%s, %s)", rank, world, dist.get_backend(), dev)
    return Dist(rank, world, local, dev)


def teardown(d: Dist) -> None:
    if d.enabled and dist.is_initialized():
        dist.destroy_process_group()


def wrap(module: nn.Module, d: Dist) -> nn.Module:
    """The module under DistributedDataParallel (its buffers are constants: not re-broadcast)."""
    if not d.enabled:
        return module
    ids = [d.device.index] if d.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(module, device_ids=ids, broadcast_buffers=False)


def agree(flag: bool, value: float, d: Dist) -> tuple[bool, float]:
    """(whether ``flag`` is true on any rank, rank 0's ``value``) on every rank: one collective
    per step, which every rank must call. The value is rank 0's training time, so that the
    time-based learning-rate schedule and the budget are the same on all ranks."""
    if not d.enabled:
        return flag, value
    t = torch.tensor([1.0 if flag else 0.0, value if d.main else 0.0], dtype=torch.float64, device=d.device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return bool(t[0].item() > 0), float(t[1].item())


def replicas_agree(modules: list[nn.Module], d: Dist, tol: float = 1e-5) -> bool:
    """Whether every rank holds the same weights (a collective): the check that the gradients
    were averaged, since each rank trains on batches of its own. Weight by weight (a few MB, at
    each checkpoint): a difference that a tensor's sum hides (one weight up, another down) counts."""
    if not d.enabled:
        return True
    w = torch.cat([p.detach().double().reshape(-1) for m in modules for p in m.parameters()]).to(d.device)
    hi, lo = w.clone(), -w
    dist.all_reduce(hi, op=dist.ReduceOp.MAX)
    dist.all_reduce(lo, op=dist.ReduceOp.MAX)
    spread = float((hi + lo).abs().max())  # max - min over ranks, per weight
    return spread <= tol * max(1.0, float(w.abs().max()))


def broadcast(obj, d: Dist):
    """Rank 0's ``obj`` on every rank (a collective)."""
    if not d.enabled:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]


def barrier(d: Dist) -> None:
    if d.enabled:
        dist.barrier()
