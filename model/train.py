"""``sparseposer-train``: train the generator and the learned IK on the shared mocap.

The command and its loop; one iteration (paper Sec. 5) is ``model/trainer.py``, the
log, plot and progress line ``model/train_log.py``. Checkpoints are atomic, resume is
automatic when ``--out`` holds one, ``--time-budget`` and ``--max-steps`` count the
whole run across resumes (a resume keeps the checkpoint's unless given again), and Ctrl-C
saves a checkpoint before exiting (a second Ctrl-C aborts without saving). The validation
split (``--split``, ``model/split.py``) is stored in the config and the checkpoint.
``torchrun --nproc_per_node=N -m model.train ...`` trains data-parallel (``model/distributed.py``).
"""
from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

import torch

from model import distributed
from model.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from model.config import CAPACITY, ModelConfig
from model.data import (
    DEFAULT_DATA,
    REPO_ROOT,
    Augment,
    NormStats,
    Prefetcher,
    WindowSampler,
    list_bvh_files,
    load_motions,
)
from model.generator import Generator
from model.ik import LearnedIK, with_head_network
from model.split import SPLITS, make_split, parse_styles, split_hash
from model.train_log import Progress, append_log, fmt_time, plot_losses, truncate_log
from model.trainer import Trainer, lr_at
from tracker_daemon.app.errors import EXIT_INTERRUPTED, first_line
from tracker_daemon.files.atomic import check_output_path
from tracker_daemon.motion.retarget import JointMap

log = logging.getLogger("sparseposer.train")

# What the weights' shapes depend on: fixed when fine-tuning from a checkpoint.
ARCHITECTURE_FIELDS = ("window", "neighbour_distance", "levels", "kernel_size", "fine_kernel_size", "enc_channels",
                       "static_channels", "padding_mode", "ik_hidden", "ik_layers")


def resolve_data(path: str | None) -> Path:
    if path is None:
        return DEFAULT_DATA
    p = Path(path).expanduser()
    if p.exists() or any(ch in str(p) for ch in "*?["):
        return p
    alt = REPO_ROOT / p  # relative to the repository, wherever we run from
    return alt if alt.exists() else p


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sparseposer-train", description=__doc__.split("\n")[0])
    ap.add_argument("--data", default=None, help=f"BVH folder(s)/globs (default {DEFAULT_DATA})", nargs="*")
    ap.add_argument("--out", default="runs/default", help="run directory (checkpoint, log.csv, losses.png)")
    ap.add_argument("--time-budget", type=float, default=None,
                    help="minutes of training in total (across resumes; default on resume: the checkpoint's)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="total iterations (across resumes; default on resume: the checkpoint's)")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--resume", action="store_true", help="require a checkpoint in --out (resuming is automatic anyway)")
    ap.add_argument("--fresh", action="store_true",
                    help="ignore an existing checkpoint in --out (it is overwritten; log.csv moves to log.prev.csv)")
    ap.add_argument("--init-from", default=None, metavar="CKPT",
                    help="fine-tune: start a new run in --out from this checkpoint's weights, normalisation and "
                         "config (--set may change training fields), with fresh optimisers and schedule")
    ap.add_argument("--checkpoint-every", type=float, default=300.0, help="seconds between checkpoints")
    ap.add_argument("--val-every", type=int, default=250, help="steps between validations")
    ap.add_argument("--val-windows", type=int, default=1024, help="validation windows (fixed, un-augmented)")
    ap.add_argument("--log-every", type=int, default=25, help="steps between train rows in log.csv")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--joint-map", default=None, metavar="YAML",
                    help="joint map (joint names, unit, axes) where the automatic match needs help; default: joints, "
                         "rest pose and unit found from each file (docs/your-own-mocap.md)")
    ap.add_argument("--files-limit", type=int, default=None, help="use only the first N train files (tiny runs)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a ModelConfig field on a fresh run, e.g. --set enc_channels=12,24,48")
    ap.add_argument("--split", choices=SPLITS, default=None,
                    help="validation split of a fresh run: 'style' (default: the --val-styles held out of training "
                         "whole) or 'random' (10%% by file name, the model of 12 Dec's)")
    ap.add_argument("--val-styles", default=None, metavar="LIST",
                    help="held-out styles of the style split (default dataset-1_old,dataset-1_chimpira,"
                         "dataset-2_elderly; see model/split.py)")
    ap.add_argument("--capacity", choices=sorted(CAPACITY), default=None,
                    help="network size preset of a fresh run (default: 'default', the network of 12 Dec; 'shipped': "
                         "the shipped model's; 'paper': the paper's channels 16,32,64 and kernel 15); --set overrides "
                         "single fields")
    ap.add_argument("--device", default="auto", help="auto (CUDA when there is one), cpu or cuda")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads (per process under torchrun)")
    ap.add_argument("--cache-dir", default=str(REPO_ROOT / ".cache"))
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def _fail(msg: str) -> int:
    """A problem the user can fix: one line (from rank 0 alone under torchrun), exit code 2."""
    if os.environ.get("RANK", "0") == "0":
        print(f"sparseposer-train: {msg}", file=sys.stderr)
    return 2


def _total(raw: dict, key: str, flag: str, given, per_unit: float):
    """A resumed run's --max-steps or --time-budget (``per_unit`` of ``raw[key]`` a unit of the flag): the one
    given, else the checkpoint's (a run that reaches it trains nothing, and says so)."""
    if key not in raw:  # a checkpoint from before they were saved
        return given
    was = raw[key]

    def shown(v) -> str:
        return "none" if v is None else f"{v / per_unit:g}"

    if given is None:
        if was is not None:
            log.info("%s %s, the checkpoint's", flag, shown(was))
        return was
    if given != was:
        log.info("%s %s in place of the checkpoint's %s: the schedule follows the new total", flag, shown(given),
                 shown(was))
    return given


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        dd = distributed.setup(args.device)
    except ValueError as e:
        return _fail(str(e))
    try:
        return _run(args, dd)
    finally:
        distributed.teardown(dd)


def _run(args, dd: distributed.Dist) -> int:
    level = (logging.DEBUG if args.verbose else logging.INFO) if dd.main else logging.WARNING
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    torch.set_num_threads(max(1, args.threads))
    if args.batch_size is not None and args.batch_size < 1:
        return _fail(f"--batch-size must be at least 1, found {args.batch_size}")
    if args.lr is not None and not (math.isfinite(args.lr) and args.lr > 0):
        return _fail(f"--lr must be a positive number, found {args.lr:g}")
    for flag in ("val_every", "log_every"):  # steps between rows: 0 would divide by zero at step 1
        if getattr(args, flag) < 1:
            return _fail(f"--{flag.replace('_', '-')} must be at least 1, found {getattr(args, flag)}")
    out = Path(args.out)
    if dd.main:
        problem = check_output_path(out / CHECKPOINT_NAME, "--out")  # a file in the way, a folder not writable
        if problem:
            return _fail(problem)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            return _fail(f"--out {out}: cannot create it ({e.strerror or e})")
    ckpt_path = out / CHECKPOINT_NAME
    resume = ckpt_path.exists() and not args.fresh
    if args.resume and not resume:
        return _fail(f"--resume: no checkpoint at {ckpt_path}")

    try:
        loaded = load_checkpoint(ckpt_path) if resume else None
    except ValueError as e:
        return _fail(f"{e} (--fresh starts a new run over it)")
    init = None
    if args.init_from and not resume:
        try:
            init = load_checkpoint(args.init_from)
        except (FileNotFoundError, ValueError) as e:
            return _fail(f"--init-from: {e}")
    elif args.init_from:
        log.info("--init-from ignored: resuming the fine-tuning run in %s", out)
    cfg = loaded.config if loaded else (ModelConfig.from_dict(init.config.to_dict()) if init else ModelConfig())
    preset = [f"{k}={','.join(map(str, v)) if isinstance(v, tuple) else v}"
              for k, v in CAPACITY.get(args.capacity or "", {}).items()]
    fresh_fields = [x for x in (args.split, args.val_styles) if x is not None]
    if (args.set or preset or fresh_fields) and resume:
        log.warning("--set/--capacity/--split/--val-styles ignored: resuming uses the checkpoint's config")
    elif args.set or preset or fresh_fields:
        try:
            cfg.override(preset + args.set)
            if args.split is not None:
                cfg.split = args.split
            if args.val_styles is not None:
                cfg.val_styles = parse_styles(args.val_styles)
        except ValueError as e:
            return _fail(str(e))
        changed = [f for f in ARCHITECTURE_FIELDS if init and getattr(cfg, f) != getattr(init.config, f)]
        if changed:
            return _fail(f"--set {changed[0]}: the architecture cannot change when fine-tuning "
                         f"(--init-from {args.init_from})")
        if init and init.config.ik_head and not cfg.ik_head:
            return _fail(f"--set ik_head=false: {args.init_from} has a trained head IK network")
    if args.batch_size is not None:
        cfg.batch_size = args.batch_size
    if args.lr is not None:
        cfg.lr = args.lr
    if args.seed is not None and not resume:
        cfg.seed = args.seed
    torch.manual_seed(cfg.seed + (loaded.step if loaded else 0))

    # ---- data
    data_paths = [resolve_data(p) for p in args.data] if args.data else [resolve_data(None)]
    try:
        files = list_bvh_files(data_paths)
    except FileNotFoundError as e:
        return _fail(str(e))
    if not files:
        return _fail(f"no BVH files under {', '.join(map(str, data_paths))}")
    try:
        split = make_split(files, cfg.split, cfg.val_styles)
    except ValueError as e:
        return _fail(str(e))
    if split.kind == "style" and not split.val:
        if args.split == "style" or args.val_styles is not None or resume:
            return _fail(f"--split style: none of the held-out styles ({', '.join(split.styles)}) is in the data "
                         "(name them with --val-styles, or --split random)")
        log.warning("none of the held-out styles (%s) is in the data: random split instead", ", ".join(split.styles))
        cfg.split, cfg.val_styles = "random", ()
        split = make_split(files, "random")
    if split.kind == "style" and split.missing:
        log.warning("held-out styles with no file in the data: %s", ", ".join(split.missing))
    train_files, val_files = split.train, split.val
    if args.files_limit:
        train_files = train_files[: args.files_limit]
        val_files = val_files[: max(1, args.files_limit // 4)]
    shash = split_hash(train_files)
    # Only a resume must see its own split again; a fine-tuning run starts one of its own (on other mocap).
    if loaded and loaded.split_hash and loaded.split_hash != shash:
        return _fail(f"{ckpt_path}: trained on split {loaded.split_hash}, these files give {shash} "
                     "(same --data/--files-limit/--split, or --fresh)")
    log.info("%s; split %s", split.describe(), shash)
    if init and init.split_hash and init.split_hash != shash:
        log.info("--init-from %s was trained on split %s: this run's split is its own", args.init_from,
                 init.split_hash)
    if args.files_limit:
        log.info("--files-limit %d: %d train files, %d validation files", args.files_limit, len(train_files),
                 len(val_files))
    cache = Path(args.cache_dir) if args.cache_dir else None
    try:
        joint_map = JointMap.load(args.joint_map) if args.joint_map else None
    except ValueError as e:
        print(f"sparseposer-train: --joint-map: {e}", file=sys.stderr)
        return 2
    if not dd.main:  # rank 0 parses (and caches) first; the others then read its cache
        distributed.barrier(dd)
    bad_file = None
    try:
        train_motions = load_motions(train_files, cache_dir=cache, joint_map=joint_map)
        val_motions = load_motions(val_files, cache_dir=cache, joint_map=joint_map) if val_files and dd.main else []
    except (ValueError, KeyError, OSError) as e:  # a malformed or non-humanoid file: it names itself
        bad_file = first_line(e).strip("'\"")  # (a KeyError's text comes quoted)
    if dd.main:
        distributed.barrier(dd)  # reached on failure too: the others then fail on the same file
    # (only rank 0 reads the validation files: its failure is everyone's)
    bad_file = distributed.broadcast(bad_file, dd) or bad_file
    if bad_file:
        return _fail(bad_file)
    K = max(1, cfg.temporal_frames)
    if cfg.batch_size % (K * dd.world):
        return _fail(f"batch size {cfg.batch_size} is not a multiple of temporal_frames {K} x {dd.world} processes")
    per_rank = cfg.batch_size // dd.world  # windows per process and step: the global batch is cfg.batch_size
    try:
        sampler = WindowSampler(train_motions, window=cfg.window, stride=cfg.stride,
                                augment=Augment.from_config(cfg), balance=cfg.balance,
                                seed=cfg.seed + (loaded.step if loaded else 0) + 1_000_003 * dd.rank,
                                consecutive=K)
    except ValueError as e:
        return _fail(str(e))
    val_batches = []
    try:
        if val_motions:
            vs = WindowSampler(val_motions, window=cfg.window, stride=cfg.stride, seed=1234, consecutive=K)
            val_batches = vs.fixed_batches(cfg.batch_size // K, max(1, args.val_windows // K))
    except ValueError as e:
        log.warning("no validation windows: %s", e)
    log.info("%d train windows, %d validation windows", len(sampler), sum(len(b["q"]) for b in val_batches))

    # ---- model
    if loaded:
        norm, gen, ik = loaded.norm, loaded.generator, loaded.ik
    elif init:
        norm, gen, ik = init.norm, init.generator, init.ik
        log.info("fine-tuning from %s (step %d, %.1f min trained)", args.init_from, init.step, init.elapsed_s / 60)
        if cfg.ik_head and not init.config.ik_head:
            ik = with_head_network(init.ik, cfg)
            log.info("--set ik_head=true: a new head IK network (it starts as the identity; the limbs' four as trained)")
    else:
        # Rank 0's statistics for every process (each samples its own windows).
        norm = NormStats.compute(sampler, n_batches=8 if len(sampler) > 2048 else 2, batch_size=256) if dd.main else None
        norm = distributed.broadcast(norm, dd)
        gen, ik = Generator(cfg), LearnedIK(cfg)
    log_path = out / "log.csv"
    if dd.main:
        norm.save(out / "norm_stats.npz")
        if loaded:  # a run killed after its last checkpoint logged steps that the resume trains again
            dropped = truncate_log(log_path, loaded.step)
            if dropped:
                log.info("%s: dropped %d rows past the checkpoint's step %d", log_path, dropped, loaded.step)
        elif log_path.exists():  # a new run (--fresh, or no checkpoint) starts a log of its own
            os.replace(log_path, out / "log.prev.csv")
            log.info("a new run: the old %s is now log.prev.csv", log_path)
    trainer = Trainer(cfg, gen, ik, norm, dd)
    step, elapsed = 0, 0.0
    if loaded:
        step, elapsed = loaded.step, loaded.elapsed_s
        if loaded.raw.get("opt_generator"):
            trainer.opt_gen.load_state_dict(loaded.raw["opt_generator"])
        if loaded.raw.get("opt_ik"):
            trainer.opt_ik.load_state_dict(loaded.raw["opt_ik"])
        log.info("resumed %s at step %d (%.1f min trained)", ckpt_path, step, elapsed / 60)
    n_gen = sum(p.numel() for p in gen.parameters())
    n_ik = sum(p.numel() for p in ik.parameters())
    log.info("generator %d parameters (dense, masks included), IK %d; batch %d, lr %.2g (cosine to %.1g)",
             n_gen, n_ik, cfg.batch_size, cfg.lr, cfg.lr_min)
    if dd.enabled:
        log.info("data parallel: %d processes x %d windows per step on %s", dd.world, per_rank, dd.device)

    max_steps = args.max_steps
    budget_s = args.time_budget * 60.0 if args.time_budget is not None else None
    if loaded:  # the run's totals, and so its schedule, are the checkpoint's unless given again
        max_steps = _total(loaded.raw, "max_steps", "--max-steps", max_steps, 1.0)
        budget_s = _total(loaded.raw, "time_budget_s", "--time-budget", budget_s, 60.0)
    # A fine-tuning run remembers where it started (its own step and time count from zero).
    init_info = {k: loaded.raw[k] for k in ("init_from", "init_step", "init_elapsed_s", "init_split_hash")
                 if loaded and k in loaded.raw}
    if init:
        init_info = {"init_from": str(args.init_from), "init_step": init.step, "init_elapsed_s": init.elapsed_s,
                     "init_split_hash": init.split_hash}

    def progress_frac() -> float | None:
        fr = []
        if max_steps:
            fr.append(step / max_steps)
        if budget_s:
            fr.append(elapsed / budget_s)
        return max(fr) if fr else None

    extra_info: dict = {}
    rng_state: dict = {}  # the sampler's, as of the batch last trained on (set below)
    on_disk = {"step": loaded.step if loaded else None}  # the step of the checkpoint in --out

    def save(reason: str) -> None:
        if not dd.main:
            return
        save_checkpoint(ckpt_path, config=cfg, generator=gen, ik=ik, norm=norm, step=step, elapsed_s=elapsed,
                        split_hash=shash, opt_generator=trainer.opt_gen, opt_ik=trainer.opt_ik,
                        extra={"rng": {**rng_state, "torch": torch.get_rng_state()},
                               "n_train_files": len(train_files), "n_val_files": len(val_files),
                               "split": {**split.to_dict(), "hash": shash, "n_train_files": len(train_files),
                                         "n_val_files": len(val_files)},
                               "world_size": dd.world, "max_steps": max_steps, "time_budget_s": budget_s,
                               **init_info, **extra_info})
        on_disk["step"] = step
        plot_losses(out / "log.csv", out / "losses.png")
        log.info("checkpoint (%s) at step %d -> %s", reason, step, ckpt_path)

    stop = {"flag": False}

    def on_signal(signum, frame):  # noqa: ARG001
        if stop["flag"]:
            raise KeyboardInterrupt  # caught below: abort without saving
        stop["flag"] = True
        if prog.tty:
            prog.done()
        log.info("stopping: saving the checkpoint (Ctrl-C again to abort without saving)")

    # Ctrl-C, or torchrun's SIGTERM to its workers: stop at the next step and save. The handler stays
    # until the checkpoint is written, so that a second Ctrl-C during the final validation is ours too.
    prog = Progress(enabled=dd.main)
    old_handlers = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    acc: dict[str, float] = {}
    acc_n = 0
    last_ckpt = time.monotonic()
    win_t0, win_n = time.monotonic(), 0
    wps = 0.0
    if loaded and "rng" in loaded.raw and not dd.enabled:  # the batches and noise of an uninterrupted run
        sampler.rng.bit_generator.state = loaded.raw["rng"]["sampler"]
        torch.set_rng_state(loaded.raw["rng"]["torch"])
    # The sampler's state after each batch travels with it: a checkpoint saves that of the batch last
    # trained on, not of the ones the prefetcher made ahead.
    rng_state["sampler"] = sampler.rng.bit_generator.state
    batches = Prefetcher(lambda: (sampler.batch(per_rank // K), sampler.rng.bit_generator.state))
    try:
        try:
            while True:
                # Every rank stops at the same step, and follows rank 0's clock (budget, lr schedule).
                halt, elapsed = distributed.agree(stop["flag"], elapsed, dd)
                if halt or (max_steps is not None and step >= max_steps) or (
                        budget_s is not None and elapsed >= budget_s):
                    break
                t0 = time.perf_counter()
                lr = lr_at(cfg, step, progress_frac())
                trainer.set_lr(lr)
                batch, sampler_after = next(batches)
                losses = trainer.step(batch)
                step += 1
                rng_state["sampler"] = sampler_after
                elapsed += time.perf_counter() - t0
                for k, v in losses.items():
                    acc[k] = acc.get(k, 0.0) + v
                acc_n += 1
                win_n += cfg.batch_size
                now = time.monotonic()
                if now - win_t0 >= 5.0:
                    wps, win_t0, win_n = win_n / (now - win_t0), now, 0
                elif wps == 0.0 and step >= 2:
                    wps = win_n / max(now - win_t0, 1e-6)
                fr = progress_frac()
                eta = f" ETA {fmt_time(elapsed * (1 - fr) / fr)}" if fr and fr > 0 else ""
                lt = f" | L_T {losses['l_t']:.4f}/{losses['l_t_ik']:.4f}" if "l_t" in losses else ""
                prog.show(f"step {step} | L_DQ {losses['l_dq']:.4f} | L_IK {losses['l_ik']:.4f}{lt} | "
                          f"EE {losses['ee_cm']:.1f} cm | {wps:.0f} win/s | lr {lr:.2g} | {fmt_time(elapsed)}{eta}")
                if dd.main and (step % args.log_every == 0 or step == 1):
                    row = {k: v / acc_n for k, v in acc.items()}
                    append_log(log_path, {"step": step, "elapsed_s": f"{elapsed:.1f}", "split": "train", "lr": lr,
                                          "windows_per_s": f"{wps:.1f}", **row})
                    acc, acc_n = {}, 0
                if val_batches and step % args.val_every == 0:
                    v = trainer.evaluate(val_batches)
                    append_log(log_path, {"step": step, "elapsed_s": f"{elapsed:.1f}", "split": "val", "lr": lr, **v})
                    prog.show(f"step {step} | val L_DQ {v['l_dq']:.4f} | val L_IK {v['l_ik']:.4f} | "
                              f"val EE {v['ee_cm']:.1f} cm", force=True)
                    if prog.tty:
                        prog.done()
                if now - last_ckpt >= args.checkpoint_every:
                    save("periodic")
                    last_ckpt = time.monotonic()
        finally:
            batches.close()
            prog.done()
        if loaded and step == loaded.step:  # a resume at its totals trains nothing
            log.info("nothing to train: the run is at its totals (step %d); give a larger --max-steps or "
                     "--time-budget to go on", step)
            val_batches = []  # (its last validation is in log.csv already)
        if acc_n and dd.main:
            row = {k: v / acc_n for k, v in acc.items()}
            append_log(log_path, {"step": step, "elapsed_s": f"{elapsed:.1f}", "split": "train",
                                  "lr": lr_at(cfg, step, progress_frac()), "windows_per_s": f"{wps:.1f}", **row})
        if val_batches:
            v = trainer.evaluate(val_batches)
            append_log(log_path, {"step": step, "elapsed_s": f"{elapsed:.1f}", "split": "val", **v})
            log.info("final validation: L_DQ %.4f, L_IK %.4f, EE %.2f cm", v["l_dq"], v["l_ik"], v["ee_cm"])
        in_sync = distributed.replicas_agree([gen, ik], dd)
        if not in_sync:
            log.error("the processes' weights differ: the gradients were not averaged (checkpoint of rank 0 saved)")
        if dd.enabled:
            extra_info["ranks_in_sync"] = in_sync
        save("interrupted" if stop["flag"] else "final")
    except KeyboardInterrupt:  # the second Ctrl-C (or SIGTERM): the user chose not to wait for the save
        if dd.main:
            if on_disk["step"] == step:
                print(f"sparseposer-train: aborted at step {step}; checkpoint saved to {ckpt_path}", file=sys.stderr)
            else:
                last = f" ({ckpt_path} is still that of step {on_disk['step']})" if on_disk["step"] is not None else ""
                print(f"sparseposer-train: aborted at step {step}: the checkpoint was not saved{last}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        for sig, h in old_handlers.items():
            signal.signal(sig, h)
    if stop["flag"] and dd.main:
        print(f"interrupted at step {step}; checkpoint saved to {ckpt_path}", file=sys.stderr)
    distributed.barrier(dd)  # the others wait for rank 0's checkpoint
    return 0


if __name__ == "__main__":
    sys.exit(main())
