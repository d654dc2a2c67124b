"""Data-parallel training: ``torchrun --nproc_per_node=2 -m model.train`` with two CPU processes
(gloo) on the bundled clips trains, checkpoints once, logs once, and resumes."""
from __future__ import annotations

import csv
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch.distributed as dist

from model.checkpoint import load_checkpoint

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not dist.is_available() or not dist.is_gloo_available(),
                                reason="torch.distributed with gloo is not available")


def _torchrun(args: list[str], tmp_path: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "model.train", *args]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def test_two_processes_train_resume_and_stay_in_sync(tmp_path, bundled_data_dir):
    out = tmp_path / "run"
    common = ["--data", str(bundled_data_dir / "dataset-2"), "--out", str(out), "--files-limit", "6",
              "--batch-size", "16", "--cache-dir", str(tmp_path / "cache"), "--val-windows", "16",
              "--val-every", "2", "--threads", "1", "--device", "cpu", "--split", "random"]
    r = _torchrun(common + ["--max-steps", "3"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    ck = load_checkpoint(out)
    assert ck.step == 3 and ck.raw["world_size"] == 2
    # each rank trained on its own batches: equal weights mean the gradients were averaged
    assert ck.raw["ranks_in_sync"] is True
    assert ck.raw["split"]["kind"] == "random" and ck.config.split == "random"
    assert r.stderr.count("data parallel: 2 processes x 8 windows per step") == 1  # rank 0 alone logs

    r2 = _torchrun(common + ["--max-steps", "5", "--resume"], tmp_path)
    assert r2.returncode == 0, r2.stderr[-3000:]
    assert "resumed" in r2.stderr and r2.stderr.count("resumed") == 1
    ck2 = load_checkpoint(out)
    assert ck2.step == 5 and ck2.raw["ranks_in_sync"] is True
    rows = list(csv.DictReader((out / "log.csv").open()))
    train_steps = [int(x["step"]) for x in rows if x["split"] == "train"]
    assert train_steps == sorted(set(train_steps)) and train_steps[-1] == 5  # one writer: no duplicate rows
    assert [int(x["step"]) for x in rows if x["split"] == "val"].count(2) == 1


def test_a_batch_that_does_not_split_over_the_processes_is_refused(tmp_path, bundled_data_dir):
    r = _torchrun(["--data", str(bundled_data_dir / "dataset-2"), "--out", str(tmp_path / "odd"), "--files-limit", "4",
                   "--batch-size", "15", "--max-steps", "1", "--threads", "1", "--device", "cpu",
                   "--cache-dir", str(tmp_path / "cache")], tmp_path)
    assert r.returncode != 0
    assert "batch size 15 is not a multiple of temporal_frames 1 x 2 processes" in r.stderr


@pytest.mark.parametrize("differ", [False, True])
def test_the_in_sync_check_sees_one_weight_apart(tmp_path, differ):
    # The check behind "ranks_in_sync": weights that differ on one rank, with every tensor's sum the same
    # (one weight up, another down), must not pass as in sync; identical replicas must.
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(REPO / "tests" / "ddp_replicas_probe.py"), *(["differ"] if differ else [])]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    answers = sorted(re.findall(r"rank (\d) agree (True|False)", r.stdout))  # (the ranks' lines may run together)
    assert answers == [(str(k), str(not differ)) for k in (0, 1)], r.stdout



def test_a_bad_validation_file_stops_every_process_in_one_line(tmp_path, bundled_data_dir):
    """Only rank 0 reads the validation files: its one-line error left rank 1 to die in a collective
    ('Connection closed by peer'). Now every rank stops on rank 0's line."""
    import shutil

    data = tmp_path / "data"
    data.mkdir()
    for f in (bundled_data_dir / "dataset-2").iterdir():
        shutil.copy(f, data / f.name)
    (data / "dataset-2_walk_active_099.bvh").write_text("HIERARCHY\nROOT Hips\n{\n garbage\n")
    r = _torchrun(["--data", str(data), "--out", str(tmp_path / "bad"), "--split", "style", "--val-styles",
                   "dataset-2_active", "--batch-size", "16", "--max-steps", "1", "--threads", "1", "--device", "cpu",
                   "--cache-dir", str(tmp_path / "cache")], tmp_path)
    assert r.returncode != 0
    assert "dataset-2_walk_active_099.bvh:4: unexpected 'garbage' in HIERARCHY" in r.stderr, r.stderr[-3000:]
    assert "Connection closed by peer" not in r.stderr and "broadcast_object_list" not in r.stderr, r.stderr[-3000:]
