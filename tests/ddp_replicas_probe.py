"""Run by tests/test_ddp.py under ``torch.distributed.run --nproc_per_node=2``: every rank builds the same
small model; with ``differ``, rank 1 moves one weight up and another down by the same amount (the tensor's
sum unchanged). Each rank prints ``agree True`` or ``agree False`` (model.distributed.replicas_agree)."""
from __future__ import annotations

import sys

import torch
import torch.nn as nn

from model.distributed import replicas_agree, setup, teardown

d = setup("cpu")
torch.manual_seed(0)
model = nn.Sequential(nn.Linear(8, 16), nn.Tanh(), nn.Linear(16, 4))
if sys.argv[1:] == ["differ"] and d.rank == 1:
    with torch.no_grad():
        w = model[0].weight
        w[0, 0] += 1e-2
        w[3, 5] -= 1e-2
print(f"rank {d.rank} agree {replicas_agree([model], d)}", flush=True)
teardown(d)
