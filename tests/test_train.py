"""A tiny real training run completes, checkpoints, and resumes from its step."""
from __future__ import annotations

import csv

import torch

from model.checkpoint import load_checkpoint
from model.train import main


def test_tiny_run_and_resume(tmp_path, bundled_data_dir):
    out = tmp_path / "run"
    common = ["--data", str(bundled_data_dir / "dataset-2"), "--out", str(out), "--files-limit", "4",
              "--batch-size", "16", "--cache-dir", str(tmp_path / "cache"), "--val-windows", "16"]
    assert main(common + ["--max-steps", "3"]) == 0
    ck = load_checkpoint(out)
    assert ck.step == 3 and ck.split_hash
    assert ck.raw["opt_generator"] is not None and ck.raw["opt_ik"] is not None
    assert (out / "losses.png").stat().st_size > 0 and (out / "norm_stats.npz").exists()
    w3 = {k: v.clone() for k, v in ck.generator.state_dict().items()}

    assert main(common + ["--max-steps", "5", "--resume"]) == 0
    ck2 = load_checkpoint(out)
    assert ck2.step == 5
    assert any(not torch.equal(w3[k], v) for k, v in ck2.generator.state_dict().items())
    rows = list(csv.DictReader((out / "log.csv").open()))
    steps = [int(r["step"]) for r in rows if r["split"] == "train"]
    assert steps[-1] == 5 and 3 in steps
    assert any(r["split"] == "val" for r in rows)


def test_resume_requires_a_checkpoint(tmp_path, bundled_data_dir):
    assert main(["--data", str(bundled_data_dir / "dataset-2"), "--out", str(tmp_path / "none"), "--resume",
                 "--max-steps", "1"]) == 2


def test_fine_tune_with_the_temporal_loss(tmp_path, bundled_data_dir):
    """--init-from starts a new run from a checkpoint's weights; temporal_frames=4 trains on four
    consecutive real-time windows per sample and logs L_T for the generator and the IK."""
    base = tmp_path / "base"
    common = ["--data", str(bundled_data_dir / "dataset-2"), "--files-limit", "4", "--cache-dir", str(tmp_path / "cache"),
              "--val-windows", "16"]
    assert main(common + ["--out", str(base), "--batch-size", "16", "--max-steps", "2"]) == 0
    ft = tmp_path / "ft"
    assert main(common + ["--out", str(ft), "--init-from", str(base), "--batch-size", "16", "--max-steps", "2",
                          "--set", "temporal_frames=4"]) == 0
    ck = load_checkpoint(ft)
    assert ck.step == 2 and ck.config.temporal_frames == 4
    assert ck.raw["init_from"] == str(base) and ck.raw["init_step"] == 2
    rows = list(csv.DictReader((ft / "log.csv").open()))
    assert all(float(r["l_t"]) > 0 and float(r["l_t_ik"]) > 0 for r in rows if r["split"] in ("train", "val"))
    # the architecture is the checkpoint's
    assert main(common + ["--out", str(tmp_path / "arch"), "--init-from", str(base), "--max-steps", "1",
                          "--set", "enc_channels=12,24,48"]) == 2
    # a batch that does not split into groups of K windows is refused in one line
    assert main(common + ["--out", str(tmp_path / "bad"), "--init-from", str(base), "--batch-size", "10",
                          "--max-steps", "1", "--set", "temporal_frames=4"]) == 2


def test_fine_tune_adds_the_head_network(tmp_path, bundled_data_dir):
    """--init-from a four-limb checkpoint with --set ik_head=true: the limbs' networks as trained, a fifth
    for the head that trains; the reverse (dropping a trained head network) is refused in one line."""
    base, ft = tmp_path / "base", tmp_path / "ft"
    common = ["--data", str(bundled_data_dir / "dataset-2"), "--files-limit", "4", "--cache-dir", str(tmp_path / "cache"),
              "--val-windows", "16", "--batch-size", "16"]
    assert main(common + ["--out", str(base), "--max-steps", "2"]) == 0
    assert main(common + ["--out", str(ft), "--init-from", str(base), "--max-steps", "3", "--set", "ik_head=true"]) == 0
    before, after = load_checkpoint(base), load_checkpoint(ft)
    assert after.config.ik_head and len(after.ik.mlps) == 5 and len(before.ik.mlps) == 4
    assert after.ik.mlps[4].net[-1].weight.abs().sum() > 0  # it trained (it started at zero)
    assert main(common + ["--out", str(tmp_path / "drop"), "--init-from", str(ft), "--max-steps", "1",
                          "--set", "ik_head=false"]) == 2


def test_consecutive_windows_are_the_daemons_successive_windows(walk_file):
    import numpy as np

    from model.data import Augment, WindowSampler, load_motions
    from tracker_daemon.kinematics import dualquat
    from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS

    motions = load_motions([walk_file], cache_dir=None)
    s = WindowSampler(motions, consecutive=4, augment=Augment(False, False, False, 0.0), seed=0)
    b = s.batch(2, indices=np.array([0, 5]))
    assert b["q"].shape[:2] == (8, 64) and b["q_sparse"].shape[:2] == (8, 64)
    i, start = s.index[5]
    pos, rot = motions[i].world()
    for k in range(4):  # sample 1, window k ends at frame start + 63 + k
        end = start + 64 + k
        q, d = dualquat.sparse_from_world(pos[end - 64 : end, SPARSE_JOINTS], rot[end - 64 : end, SPARSE_JOINTS])
        np.testing.assert_allclose(b["q_sparse"][4 + k], q, atol=1e-5)
        np.testing.assert_allclose(b["d"][4 + k], d, atol=1e-5)


def test_the_style_split_is_named_in_the_config_and_the_checkpoint(tmp_path, bundled_data_dir, caplog):
    import logging

    out = tmp_path / "style"
    common = ["--data", str(bundled_data_dir / "dataset-2"), "--out", str(out), "--batch-size", "16",
              "--cache-dir", str(tmp_path / "cache"), "--val-windows", "16", "--val-every", "2"]
    assert main(common + ["--split", "style", "--val-styles", "dataset-2_active", "--max-steps", "2",
                          "--capacity", "medium"]) == 0
    ck = load_checkpoint(out)
    assert ck.config.split == "style" and ck.config.val_styles == ("dataset-2_active",)
    assert ck.raw["split"]["kind"] == "style" and ck.raw["split"]["n_val_files"] == 6
    assert ck.raw["split"]["n_train_files"] == 11 and ck.raw["split"]["hash"] == ck.split_hash
    assert ck.config.enc_channels == (12, 24, 48) and ck.config.kernel_size == 7
    # the levers' defaults of a new run
    assert ck.config.balance == 0.5 and ck.config.time_warp == 1.25 and ck.config.noise_pos_cm > 0
    rows = list(csv.DictReader((out / "log.csv").open()))
    assert any(r["split"] == "val" for r in rows)
    # resuming keeps the checkpoint's split; another split is another run
    assert main(common + ["--max-steps", "3", "--split", "random"]) == 0
    assert load_checkpoint(out).config.split == "style" and load_checkpoint(out).step == 3
    # held-out styles the data does not have: one line, exit 2 (unless the split was the default)
    assert main(common[:3] + [str(tmp_path / "none"), "--split", "style", "--val-styles", "dataset-2_elderly",
                              "--max-steps", "1"]) == 2
    with caplog.at_level(logging.WARNING, logger="sparseposer.train"):
        assert main(common[:3] + [str(tmp_path / "fallback"), "--max-steps", "1", "--batch-size", "16",
                                  "--cache-dir", str(tmp_path / "cache"), "--files-limit", "4"]) == 0
    assert "random split instead" in caplog.text
    assert load_checkpoint(tmp_path / "fallback").config.split == "random"


def test_bad_options_and_paths_are_one_line_before_any_work(tmp_path, capsys):
    """Found by the 25 Dec review: --lr nan and --batch-size 0 were tracebacks minutes in, a file in the
    way of --out a traceback; a file that is not a checkpoint (--init-from) a pickle error."""
    from model.train import main as train_main

    (tmp_path / "afile").write_text("x")
    for argv, words in ((["--lr", "nan"], "--lr must be a positive number, found nan"),
                        (["--lr", "-1"], "--lr must be a positive number, found -1"),
                        (["--batch-size", "0"], "--batch-size must be at least 1, found 0"),
                        (["--init-from", str(tmp_path / "afile")], "not a readable checkpoint")):
        out = tmp_path / "run"
        assert train_main(["--out", str(out), "--max-steps", "1", *argv]) != 0
        err = capsys.readouterr().err.strip().splitlines()
        assert words in err[-1] and "Traceback" not in "\n".join(err), err
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    assert train_main(["--out", str(tmp_path / "afile" / "run"), "--max-steps", "1"]) != 0
    assert "afile is a file, not a folder" in capsys.readouterr().err


def test_eval_checks_its_outputs_before_evaluating(tmp_path, capsys, bundled_data_dir):
    from model.evaluate import main as eval_main

    (tmp_path / "afile").write_text("x")
    data = ["--data", str(bundled_data_dir), "--max-files", "1"]
    assert eval_main(["--json", str(tmp_path / "afile" / "e.json"), *data]) == 2
    assert "--json" in capsys.readouterr().err
    assert eval_main(["--model", str(tmp_path / "afile"), *data]) == 2
    assert "not a readable checkpoint" in capsys.readouterr().err
