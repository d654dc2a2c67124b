"""A tiny real training run completes, checkpoints, and resumes from its step."""
from __future__ import annotations

import csv

import pytest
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


# --------------------------------------------------------------------------- the 3 Jan review of the training CLI


def _tiny(tmp_path, data, out, *more):
    return ["--data", str(data), "--out", str(out), "--files-limit", "4", "--batch-size", "8",
            "--cache-dir", str(tmp_path / "cache"), "--val-windows", "16", *more]


def test_fine_tuning_on_other_mocap_starts_a_split_of_its_own(tmp_path, bundled_data_dir):
    """--init-from once checked the source's split hash too: fine-tuning on your own mocap (the point of
    docs/your-own-mocap.md) failed with 'trained on split ...', --fresh or not. A resume still checks it."""
    base, ft = tmp_path / "base", tmp_path / "ft"
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", base, "--max-steps", "1")) == 0
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-1", ft, "--init-from", str(base / "checkpoint.pt"),
                      "--max-steps", "1")) == 0
    src, ck = load_checkpoint(base), load_checkpoint(ft)
    assert ck.split_hash and ck.split_hash != src.split_hash
    assert ck.raw["init_split_hash"] == src.split_hash and ck.raw["split"]["hash"] == ck.split_hash
    # resuming the fine-tuning run keeps where it came from, and must see its own split again
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-1", ft, "--max-steps", "2")) == 0
    assert load_checkpoint(ft).raw["init_split_hash"] == src.split_hash
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", ft, "--max-steps", "3")) == 2


def test_a_resume_keeps_the_runs_totals_and_so_its_schedule(tmp_path, bundled_data_dir, caplog):
    """--max-steps and --time-budget were not in the checkpoint: a resume without them trained with no end
    and the learning rate back at its peak. Now they are the checkpoint's unless given again (then said)."""
    import logging

    from model.config import ModelConfig
    from model.trainer import lr_at

    out = tmp_path / "run"
    common = _tiny(tmp_path, bundled_data_dir / "dataset-2", out, "--log-every", "1")
    # a budget of 4 ms stops the run after its first step: a run of 6 steps, stopped early
    assert main(common + ["--max-steps", "6", "--time-budget", "0.0000667", "--set", "warmup_steps=0"]) == 0
    assert load_checkpoint(out).step == 1 and load_checkpoint(out).raw["max_steps"] == 6
    with caplog.at_level(logging.INFO, logger="sparseposer.train"):
        assert main(common + ["--resume", "--time-budget", "0.5"]) == 0
    assert "--max-steps 6, the checkpoint's" in caplog.text
    assert "--time-budget 0.5 in place of the checkpoint's" in caplog.text
    ck = load_checkpoint(out)
    assert ck.step == 6 and ck.raw["time_budget_s"] == 30.0
    cfg = ModelConfig.from_dict(ck.config.to_dict())
    rows = {int(r["step"]): float(r["lr"]) for r in csv.DictReader((out / "log.csv").open()) if r["split"] == "train"}
    for s in range(2, 7):  # the cosine over the 6 steps (the 30 s budget is far from spent)
        assert rows[s] == pytest.approx(lr_at(cfg, s - 1, (s - 1) / 6), rel=1e-6), (s, rows)
    assert rows[6] < 0.5 * cfg.lr
    # and with neither flag: both totals are the checkpoint's, so a finished run stays finished
    assert main(common + ["--resume"]) == 0
    assert load_checkpoint(out).step == 6


def test_a_resume_at_its_totals_trains_nothing_and_says_so(tmp_path, bundled_data_dir, caplog):
    """A resume whose saved total is reached (--max-steps 2, resumed with --time-budget alone: the checkpoint's
    --max-steps stays) trained nothing, without a word, and logged its last validation again."""
    import logging

    out = tmp_path / "run"
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", out, "--max-steps", "2")) == 0
    with caplog.at_level(logging.INFO, logger="sparseposer.train"):
        assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", out, "--time-budget", "0.05")) == 0
    assert load_checkpoint(out).step == 2
    assert "nothing to train: the run is at its totals (step 2)" in caplog.text
    lines = (out / "log.csv").read_text().splitlines()
    col = lines[0].split(",").index("split")
    rows = [(r.split(",")[0], r.split(",")[col]) for r in lines[1:]]
    assert len(rows) == len(set(rows)), rows  # each (step, split) once


def test_the_log_has_each_step_once(tmp_path, bundled_data_dir):
    """log.csv: a resume after a kill that followed a periodic checkpoint logged the steps past it twice;
    --fresh appended the new run to the old one's log."""
    import shutil

    out = tmp_path / "run"
    common = _tiny(tmp_path, bundled_data_dir / "dataset-2", out, "--log-every", "1", "--val-every", "2")
    assert main(common + ["--max-steps", "2"]) == 0
    shutil.copy(out / "checkpoint.pt", tmp_path / "at2.pt")
    assert main(common + ["--max-steps", "4"]) == 0
    # as if killed after step 4 with the last (periodic) checkpoint at step 2
    shutil.copy(tmp_path / "at2.pt", out / "checkpoint.pt")
    assert main(common + ["--max-steps", "4"]) == 0

    def steps(path, split):
        return [int(r["step"]) for r in csv.DictReader(path.open()) if r["split"] == split]

    assert steps(out / "log.csv", "train") == [1, 2, 3, 4]
    assert steps(out / "log.csv", "val") == [2, 2, 4, 4]  # each step's periodic and each run's final validation
    assert main(common + ["--max-steps", "2", "--fresh"]) == 0
    assert steps(out / "log.csv", "train") == [1, 2]
    assert steps(out / "log.prev.csv", "train") == [1, 2, 3, 4]  # the old run's log, moved aside


def test_bad_data_checkpoints_and_intervals_are_one_line(tmp_path, bundled_data_dir, capsys):
    """Were tracebacks: a malformed BVH under --data, a corrupt checkpoint in --out (no word of --fresh),
    --val-every 0 and --log-every 0 (ZeroDivisionError at step 1)."""
    import shutil

    good = bundled_data_dir / "dataset-2"
    data = tmp_path / "data"  # two good files and a malformed one
    data.mkdir()
    for f in sorted(good.glob("*.bvh.gz"))[:2]:
        (data / f.name).symlink_to(f)
    (data / "x.bvh").write_text("HIERARCHY\nROOT Hips\n{\ngarbage\n")
    run = tmp_path / "run"
    (tmp_path / "corrupt").mkdir()
    shutil.copy(sorted(good.glob("*.bvh.gz"))[0], tmp_path / "corrupt" / "checkpoint.pt")
    for argv, words in ((_tiny(tmp_path, data, run, "--max-steps", "1"), "x.bvh:4: unexpected 'garbage'"),
                        (_tiny(tmp_path, good, tmp_path / "corrupt", "--max-steps", "1"),
                         "checkpoint.pt: not a readable checkpoint"),
                        (_tiny(tmp_path, good, run, "--max-steps", "1", "--val-every", "0"),
                         "--val-every must be at least 1, found 0"),
                        (_tiny(tmp_path, good, run, "--max-steps", "1", "--log-every", "0"),
                         "--log-every must be at least 1, found 0")):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert words in err[-1] and "Traceback" not in "\n".join(err), err
        assert not (run / "checkpoint.pt").exists()
        if "checkpoint" in words:
            assert err[-1].endswith("(--fresh starts a new run over it)"), err
    assert main(_tiny(tmp_path, good, tmp_path / "corrupt", "--max-steps", "1", "--fresh")) == 0


def _start(tmp_path, bundled_data_dir, out):
    """A training run in a process of its own, and its stderr up to its first progress line."""
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parents[1]
    # every window of 6 files (stride 1): a final validation of about a second, for the second Ctrl-C
    argv = [sys.executable, "-m", "model.train", "--data", str(bundled_data_dir / "dataset-2"), "--out", str(out),
            "--split", "style", "--val-styles", "dataset-2_active", "--set", "stride=1", "--batch-size", "8",
            "--val-windows", "4096", "--val-every", "100000", "--cache-dir", str(tmp_path / "cache"),
            "--time-budget", "1"]
    p = subprocess.Popen(argv, cwd=repo, stderr=subprocess.PIPE, stdout=subprocess.DEVNULL, text=True)
    seen = []
    for line in p.stderr:
        seen.append(line)
        if line.startswith("step 1 |"):
            break
    return p, seen


def _until(p, seen, words):
    for line in p.stderr:
        seen.append(line)
        if words in line:
            return True
    return False


def test_ctrl_c_saves_and_a_second_one_aborts_in_one_line(tmp_path, bundled_data_dir):
    """The first Ctrl-C said nothing until the end; the second, during the final validation, met the
    default handler (restored too early): a KeyboardInterrupt traceback and no checkpoint."""
    import signal
    import time

    out = tmp_path / "once"
    p, seen = _start(tmp_path, bundled_data_dir, out)
    p.send_signal(signal.SIGINT)
    assert _until(p, seen, "stopping: saving the checkpoint (Ctrl-C again to abort without saving)"), "".join(seen)
    seen += p.stderr.readlines()
    assert p.wait(timeout=120) == 0, "".join(seen)
    assert load_checkpoint(out).step >= 1 and "Traceback" not in "".join(seen)

    out = tmp_path / "twice"
    p, seen = _start(tmp_path, bundled_data_dir, out)
    p.send_signal(signal.SIGINT)
    assert _until(p, seen, "stopping: saving the checkpoint"), "".join(seen)
    time.sleep(0.3)  # past the step it stopped at: into the final validation
    p.send_signal(signal.SIGINT)
    seen += p.stderr.readlines()
    assert p.wait(timeout=120) == 130, "".join(seen)
    assert "Traceback" not in "".join(seen), "".join(seen)
    assert "the checkpoint was not saved" in seen[-1] and not (out / "checkpoint.pt").exists()


def test_a_resumed_run_trains_on_the_batches_of_an_uninterrupted_one(tmp_path, bundled_data_dir):
    """The sampler's and torch's random states were reseeded (seed + step) on resume, and the prefetcher's
    look-ahead lost: a resumed run trained on other batches. The checkpoint now holds both states as of the
    batch last trained on, so 1 + 3 steps give the weights of 4."""
    common = ["--max-steps", "4", "--val-every", "2", "--set", "ik_input_noise_deg=2"]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    # all three from the cache (it holds float32: a run that parsed the files differs in the last bit)
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", tmp_path / "warm", "--max-steps", "0")) == 0
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", whole, *common, "--time-budget", "1")) == 0
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", parts, *common, "--time-budget", "0.0000667")) == 0
    assert load_checkpoint(parts).step == 1
    assert main(_tiny(tmp_path, bundled_data_dir / "dataset-2", parts, "--resume", "--time-budget", "1")) == 0
    a, b = load_checkpoint(whole), load_checkpoint(parts)
    assert a.step == b.step == 4
    for x, y in ((a.generator, b.generator), (a.ik, b.ik)):
        for (k, v), w in zip(x.state_dict().items(), y.state_dict().values()):
            assert torch.equal(v, w), k
