"""``sparseposer-train``: train the generator and the learned IK on the shared mocap.

Each iteration (paper Sec. 5): the generator takes a step on L_DQ, then the IK
takes a step on L_S + lambda * L_Reg with the generator's (pre-step) output
detached. Checkpoints are atomic, resume is automatic when ``--out`` holds one,
``--time-budget`` and ``--max-steps`` count the whole run across resumes, and
Ctrl-C saves a checkpoint before exiting.
"""
from __future__ import annotations

import argparse
import csv
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import CHECKPOINT_NAME, load_checkpoint, save_checkpoint
from model.config import ModelConfig
from model.data import (
    DEFAULT_DATA,
    REPO_ROOT,
    Augment,
    NormStats,
    Prefetcher,
    WindowSampler,
    list_bvh_files,
    load_motions,
    split_files,
    split_hash,
)
from model.generator import Generator
from model.ik import LearnedIK, fk_root_space, split_dq
from model.losses import loss_dq, loss_ik, loss_temporal
from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS
from tracker_daemon.motion.retarget import JointMap

log = logging.getLogger("sparseposer.train")

# What the weights' shapes depend on: fixed when fine-tuning from a checkpoint.
ARCHITECTURE_FIELDS = ("window", "neighbour_distance", "levels", "kernel_size", "fine_kernel_size", "enc_channels",
                       "static_channels", "padding_mode", "ik_hidden", "ik_layers")

LOG_FIELDS = ["step", "elapsed_s", "split", "l_dq", "l_ik", "l_s", "l_reg", "ee_cm", "l_t", "l_t_ik", "lr",
              "windows_per_s"]


# --------------------------------------------------------------------------- training step


class Trainer:
    """Holds the two networks, their optimisers and the normalisation (as tensors)."""

    def __init__(self, cfg: ModelConfig, generator: Generator, ik: LearnedIK, norm: NormStats) -> None:
        self.cfg = cfg
        self.gen = generator
        self.ik = ik
        self.norm = norm
        f = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        self.q_mean, self.q_std = f(norm.q_mean), f(norm.q_std)
        self.d_mean, self.d_std = f(norm.d_mean), f(norm.d_std)
        self.s_mean, self.s_std = f(norm.s_mean), f(norm.s_std)
        sp = torch.as_tensor(np.asarray(SPARSE_JOINTS), dtype=torch.long)
        self.qs_mean, self.qs_std = self.q_mean[sp], self.q_std[sp]
        generator.set_norm(norm.q_mean, norm.q_std)
        self.opt_gen = torch.optim.AdamW(generator.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.opt_ik = torch.optim.AdamW(ik.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    def set_lr(self, lr: float) -> None:
        for opt in (self.opt_gen, self.opt_ik):
            for g in opt.param_groups:
                g["lr"] = lr

    def tensors(self, batch: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        t = {k: torch.from_numpy(np.ascontiguousarray(batch[k])) for k in ("q", "q_sparse", "d", "s")}
        t["qn"] = (t["q"] - self.q_mean) / self.q_std
        t["qsn"] = (t["q_sparse"] - self.qs_mean) / self.qs_std
        t["dn"] = (t["d"] - self.d_mean) / self.d_std
        t["sn"] = (t["s"] - self.s_mean) / self.s_std
        return t

    def _ik_inputs(self, t: dict[str, torch.Tensor], pred: torch.Tensor):
        F_ = min(self.cfg.ik_frames, pred.shape[1])
        B, _, J, _ = pred.shape
        gen_dq = self.gen.denormalize(pred[:, -F_:]).reshape(B * F_, J, 8)
        sparse = t["q_sparse"][:, -F_:].reshape(B * F_, -1, 8)
        offsets = t["s"][:, None].expand(B, F_, J, 3).reshape(B * F_, J, 3)
        gt_rot, gt_pos = split_dq(t["q"][:, -F_:].reshape(B * F_, J, 8))
        return gen_dq, sparse, offsets, gt_rot, gt_pos

    def ik_loss(self, t, pred):
        gen_dq, sparse, offsets, gt_rot, gt_pos = self._ik_inputs(t, pred)
        gen_rot, ik_rot = self.ik.from_dq(gen_dq, sparse, offsets)
        return loss_ik(ik_rot, gen_rot, offsets, gt_pos, gt_rot, self.cfg.lambda_reg, self.cfg.ik_pos_weight)

    # With cfg.temporal_frames = K > 1 a batch holds B samples of K consecutive windows
    # (WindowSampler(consecutive=K)); the real-time frames are the windows' last frames.

    def _last_frames(self, t: dict[str, torch.Tensor], pred: torch.Tensor):
        """Generator DQs, sensors, offsets and ground truth of each window's last frame, (B*K, ...)."""
        gen_dq = self.gen.denormalize(pred[:, -1])
        gt_rot, gt_pos = split_dq(t["q"][:, -1])
        return gen_dq, t["q_sparse"][:, -1], t["s"], gt_rot, gt_pos

    def _sequence(self, x: torch.Tensor) -> torch.Tensor:
        return x.reshape(-1, self.cfg.temporal_frames, *x.shape[1:])

    def temporal_loss(self, rot: torch.Tensor, offsets: torch.Tensor, gt_pos: torch.Tensor) -> torch.Tensor:
        """L_T of root-space rotations (B*K, J, 4) of the real-time frames against the ground truth."""
        pos = fk_root_space(rot, offsets)
        return loss_temporal(self._sequence(pos), self._sequence(gt_pos))

    def ik_loss_realtime(self, t, pred):
        gen_dq, sparse, offsets, gt_rot, gt_pos = self._last_frames(t, pred)
        gen_rot, ik_rot = self.ik.from_dq(gen_dq, sparse, offsets)
        li = loss_ik(ik_rot, gen_rot, offsets, gt_pos, gt_rot, self.cfg.lambda_reg, self.cfg.ik_pos_weight)
        l_t = self.temporal_loss(ik_rot, offsets, gt_pos)
        return li, l_t, li.total + self.cfg.temporal_weight_ik * l_t

    def step(self, batch: dict[str, np.ndarray]) -> dict[str, float]:
        self.gen.train()
        self.ik.train()
        t = self.tensors(batch)
        temporal = self.cfg.temporal_frames > 1
        pred = self.gen(t["qsn"], t["dn"], t["sn"])
        l_dq = loss_dq(pred, t["qn"])
        out: dict[str, float] = {"l_dq": l_dq.item()}
        l_gen = l_dq
        if temporal:
            gen_dq, _, offsets, _, gt_pos = self._last_frames(t, pred)
            l_t = self.temporal_loss(split_dq(gen_dq)[0], offsets, gt_pos)
            l_gen = l_dq + self.cfg.temporal_weight * l_t
            out["l_t"] = l_t.item()
        self.opt_gen.zero_grad(set_to_none=True)
        l_gen.backward()
        self.opt_gen.step()
        # IK on the generator's (pre-step) output, frozen.
        if temporal:
            li, l_t_ik, total = self.ik_loss_realtime(t, pred.detach())
            out["l_t_ik"] = l_t_ik.item()
        else:
            li = self.ik_loss(t, pred.detach())
            total = li.total
        self.opt_ik.zero_grad(set_to_none=True)
        total.backward()
        self.opt_ik.step()
        out.update({"l_ik": li.total.item(), "l_s": li.l_s.item(), "l_reg": li.l_reg.item(), "ee_cm": li.ee_cm.item()})
        return out

    @torch.no_grad()
    def evaluate(self, batches: list[dict[str, np.ndarray]]) -> dict[str, float]:
        self.gen.eval()
        self.ik.eval()
        acc: dict[str, float] = {}
        n = 0
        for b in batches:
            t = self.tensors(b)
            pred = self.gen(t["qsn"], t["dn"], t["sn"])
            w = len(b["q"])
            vals = {"l_dq": loss_dq(pred, t["qn"]).item()}
            if self.cfg.temporal_frames > 1 and w % self.cfg.temporal_frames == 0:
                gen_dq, _, offsets, _, gt_pos = self._last_frames(t, pred)
                vals["l_t"] = self.temporal_loss(split_dq(gen_dq)[0], offsets, gt_pos).item()
                li, l_t_ik, _ = self.ik_loss_realtime(t, pred)
                vals["l_t_ik"] = l_t_ik.item()
            else:
                li = self.ik_loss(t, pred)
            vals.update({"l_ik": li.total.item(), "l_s": li.l_s.item(), "l_reg": li.l_reg.item(),
                         "ee_cm": li.ee_cm.item()})
            for k, v in vals.items():
                acc[k] = acc.get(k, 0.0) + v * w
            n += w
        return {k: v / max(n, 1) for k, v in acc.items()}


def lr_at(cfg: ModelConfig, step: int, progress: float | None) -> float:
    """Linear warm-up, then cosine decay from cfg.lr to cfg.lr_min over the run's progress (0..1)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    if progress is None:
        return cfg.lr
    p = min(max(progress, 0.0), 1.0)
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1.0 + math.cos(math.pi * p))


# --------------------------------------------------------------------------- logging / plots


def append_log(path: Path, row: dict) -> None:
    new = not path.exists()
    fields = LOG_FIELDS
    if not new:  # a log begun by an older version keeps its own columns
        with path.open(newline="") as f:
            fields = next(csv.reader(f), None) or LOG_FIELDS
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        if new:
            w.writeheader()
        w.writerow({k: row.get(k, "") for k in fields})


def plot_losses(log_path: Path, png_path: Path) -> None:
    if not log_path.exists():
        return
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        log.warning("matplotlib missing: no %s", png_path)
        return
    rows = list(csv.DictReader(log_path.open()))
    if not rows:
        return
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    for ax, key, title in zip(axes, ("l_dq", "l_ik", "ee_cm"), ("L_DQ (generator)", "L_S + λ L_Reg (IK)", "end-effector error (cm)")):
        for split, style in (("train", "-"), ("val", "o-")):
            pts = [(int(r["step"]), float(r[key])) for r in rows if r["split"] == split and r[key] not in ("", None)]
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, style, label=split, markersize=3)
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.set_yscale("log")
        ax.grid(True, alpha=0.3)
        ax.legend()
    fig.tight_layout()
    tmp = png_path.with_name(png_path.name + ".tmp")
    fig.savefig(tmp, format="png", dpi=90)
    plt.close(fig)
    os.replace(tmp, png_path)


class Progress:
    """A plain-text progress line on stderr (carriage return on a terminal)."""

    def __init__(self) -> None:
        self.tty = sys.stderr.isatty()
        self.last = 0.0

    def show(self, text: str, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last < (0.5 if self.tty else 10.0):
            return
        self.last = now
        if self.tty:
            sys.stderr.write("\r" + text[:200].ljust(120))
        else:
            sys.stderr.write(text + "\n")
        sys.stderr.flush()

    def done(self) -> None:
        if self.tty:
            sys.stderr.write("\n")
            sys.stderr.flush()


def _fmt_time(s: float) -> str:
    s = max(0, int(s))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"


# --------------------------------------------------------------------------- CLI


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
    ap.add_argument("--time-budget", type=float, default=None, help="minutes of training in total (across resumes)")
    ap.add_argument("--max-steps", type=int, default=None, help="total iterations (across resumes)")
    ap.add_argument("--batch-size", type=int, default=None)
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--resume", action="store_true", help="require a checkpoint in --out (resuming is automatic anyway)")
    ap.add_argument("--fresh", action="store_true", help="ignore an existing checkpoint in --out (it is overwritten)")
    ap.add_argument("--init-from", default=None, metavar="CKPT",
                    help="fine-tune: start a new run in --out from this checkpoint's weights, normalisation and "
                         "config (--set may change training fields), with fresh optimisers and schedule")
    ap.add_argument("--checkpoint-every", type=float, default=300.0, help="seconds between checkpoints")
    ap.add_argument("--val-every", type=int, default=250, help="steps between validations")
    ap.add_argument("--val-windows", type=int, default=1024, help="validation windows (fixed, un-augmented)")
    ap.add_argument("--log-every", type=int, default=25, help="steps between train rows in log.csv")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--joint-map", default=None, metavar="YAML",
                    help="joint map for a non-Bandai skeleton (see tracker_daemon/motion/joint_maps/bandai.yaml)")
    ap.add_argument("--files-limit", type=int, default=None, help="use only the first N train files (tiny runs)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a ModelConfig field on a fresh run, e.g. --set enc_channels=12,24,48")
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    ap.add_argument("--cache-dir", default=str(REPO_ROOT / ".cache"))
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    torch.set_num_threads(max(1, args.threads))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / CHECKPOINT_NAME
    resume = ckpt_path.exists() and not args.fresh
    if args.resume and not resume:
        print(f"sparseposer-train: --resume: no checkpoint at {ckpt_path}", file=sys.stderr)
        return 2

    loaded = load_checkpoint(ckpt_path) if resume else None
    init = None
    if args.init_from and not resume:
        try:
            init = load_checkpoint(args.init_from)
        except (FileNotFoundError, ValueError) as e:
            print(f"sparseposer-train: --init-from: {e}", file=sys.stderr)
            return 2
    elif args.init_from:
        log.info("--init-from ignored: resuming the fine-tuning run in %s", out)
    cfg = loaded.config if loaded else (ModelConfig.from_dict(init.config.to_dict()) if init else ModelConfig())
    if args.set:
        if resume:
            log.warning("--set ignored: resuming uses the checkpoint's config")
        else:
            try:
                cfg.override(args.set)
            except ValueError as e:
                print(f"sparseposer-train: {e}", file=sys.stderr)
                return 2
            changed = [f for f in ARCHITECTURE_FIELDS if init and getattr(cfg, f) != getattr(init.config, f)]
            if changed:
                print(f"sparseposer-train: --set {changed[0]}: the architecture cannot change when fine-tuning "
                      f"(--init-from {args.init_from})", file=sys.stderr)
                return 2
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
        print(f"sparseposer-train: {e}", file=sys.stderr)
        return 2
    if not files:
        print(f"sparseposer-train: no BVH files under {', '.join(map(str, data_paths))}", file=sys.stderr)
        return 2
    train_files, val_files = split_files(files)
    if args.files_limit:
        train_files = train_files[: args.files_limit]
        val_files = val_files[: max(1, args.files_limit // 4)]
    shash = split_hash(train_files)
    for src, what in ((loaded, ckpt_path), (init, args.init_from)):
        if src and src.split_hash and src.split_hash != shash:
            print(f"sparseposer-train: {what}: trained on split {src.split_hash}, these files give {shash} "
                  f"(same --data/--files-limit, or --fresh)", file=sys.stderr)
            return 2
    log.info("%d train files, %d validation files (split %s)", len(train_files), len(val_files), shash)
    cache = Path(args.cache_dir) if args.cache_dir else None
    joint_map = JointMap.load(args.joint_map) if args.joint_map else None
    train_motions = load_motions(train_files, cache_dir=cache, joint_map=joint_map)
    val_motions = load_motions(val_files, cache_dir=cache, joint_map=joint_map) if val_files else []
    K = max(1, cfg.temporal_frames)
    if cfg.batch_size % K:
        print(f"sparseposer-train: batch size {cfg.batch_size} is not a multiple of temporal_frames {K}", file=sys.stderr)
        return 2
    sampler = WindowSampler(train_motions, window=cfg.window, stride=cfg.stride,
                            augment=Augment(dropout_prob=cfg.dropout_prob),
                            seed=cfg.seed + (loaded.step if loaded else 0), consecutive=K)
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
    else:
        norm = NormStats.compute(sampler, n_batches=8 if len(sampler) > 2048 else 2, batch_size=256)
        gen, ik = Generator(cfg), LearnedIK(cfg)
    norm.save(out / "norm_stats.npz")
    trainer = Trainer(cfg, gen, ik, norm)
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

    budget_s = args.time_budget * 60.0 if args.time_budget is not None else None
    # A fine-tuning run remembers where it started (its own step and time count from zero).
    init_info = {k: loaded.raw[k] for k in ("init_from", "init_step", "init_elapsed_s") if loaded and k in loaded.raw}
    if init:
        init_info = {"init_from": str(args.init_from), "init_step": init.step, "init_elapsed_s": init.elapsed_s}

    def progress_frac() -> float | None:
        fr = []
        if args.max_steps:
            fr.append(step / args.max_steps)
        if budget_s:
            fr.append(elapsed / budget_s)
        return max(fr) if fr else None

    def save(reason: str) -> None:
        save_checkpoint(ckpt_path, config=cfg, generator=gen, ik=ik, norm=norm, step=step, elapsed_s=elapsed,
                        split_hash=shash, opt_generator=trainer.opt_gen, opt_ik=trainer.opt_ik,
                        extra={"n_train_files": len(train_files), "n_val_files": len(val_files), **init_info})
        plot_losses(out / "log.csv", out / "losses.png")
        log.info("checkpoint (%s) at step %d -> %s", reason, step, ckpt_path)

    stop = {"flag": False}

    def on_sigint(signum, frame):  # noqa: ARG001
        if stop["flag"]:
            raise KeyboardInterrupt
        stop["flag"] = True

    old_handler = signal.signal(signal.SIGINT, on_sigint)
    prog = Progress()
    log_path = out / "log.csv"
    acc: dict[str, float] = {}
    acc_n = 0
    last_ckpt = time.monotonic()
    win_t0, win_n = time.monotonic(), 0
    wps = 0.0
    batches = Prefetcher(lambda: sampler.batch(cfg.batch_size // K))
    try:
        while not stop["flag"]:
            if args.max_steps is not None and step >= args.max_steps:
                break
            if budget_s is not None and elapsed >= budget_s:
                break
            t0 = time.perf_counter()
            lr = lr_at(cfg, step, progress_frac())
            trainer.set_lr(lr)
            batch = next(batches)
            losses = trainer.step(batch)
            step += 1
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
            eta = f" ETA {_fmt_time(elapsed * (1 - fr) / fr)}" if fr and fr > 0 else ""
            lt = f" | L_T {losses['l_t']:.4f}/{losses['l_t_ik']:.4f}" if "l_t" in losses else ""
            prog.show(f"step {step} | L_DQ {losses['l_dq']:.4f} | L_IK {losses['l_ik']:.4f}{lt} | "
                      f"EE {losses['ee_cm']:.1f} cm | {wps:.0f} win/s | lr {lr:.2g} | {_fmt_time(elapsed)}{eta}")
            if step % args.log_every == 0 or step == 1:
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
        signal.signal(signal.SIGINT, old_handler)
        prog.done()
    if acc_n:
        row = {k: v / acc_n for k, v in acc.items()}
        append_log(log_path, {"step": step, "elapsed_s": f"{elapsed:.1f}", "split": "train", "lr": lr_at(cfg, step, progress_frac()),
                              "windows_per_s": f"{wps:.1f}", **row})
    if val_batches:
        v = trainer.evaluate(val_batches)
        append_log(log_path, {"step": step, "elapsed_s": f"{elapsed:.1f}", "split": "val", **v})
        log.info("final validation: L_DQ %.4f, L_IK %.4f, EE %.2f cm", v["l_dq"], v["l_ik"], v["ee_cm"])
    save("interrupted" if stop["flag"] else "final")
    if stop["flag"]:
        print(f"interrupted at step {step}; checkpoint saved to {ckpt_path}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
