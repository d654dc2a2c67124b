"""What a training run writes beside its checkpoint and shows on the terminal:
``log.csv`` (train and validation rows), ``losses.png``, and the progress line."""
from __future__ import annotations

import csv
import io
import logging
import sys
import time
from pathlib import Path

from tracker_daemon.files.atomic import AtomicFile

log = logging.getLogger("sparseposer.train")

LOG_FIELDS = ["step", "elapsed_s", "split", "l_dq", "l_ik", "l_s", "l_reg", "ee_cm", "l_t", "l_t_ik", "lr",
              "windows_per_s"]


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


def truncate_log(path: Path, step: int) -> int:
    """Drop the rows past ``step`` (a run killed after its last checkpoint logged steps that its
    resume trains again); returns how many were dropped."""
    if not path.exists():
        return 0
    with path.open(newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        return 0
    header, body = rows[0], rows[1:]
    if "step" not in header:
        return 0
    i = header.index("step")
    keep = [r for r in body if not (len(r) > i and r[i].isdigit() and int(r[i]) > step)]
    if len(keep) < len(body):
        text = io.StringIO(newline="")
        w = csv.writer(text)
        w.writerow(header)
        w.writerows(keep)
        with AtomicFile(path) as f:
            f.write(text.getvalue().encode())
    return len(body) - len(keep)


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
    with AtomicFile(png_path) as f:
        fig.savefig(f, format="png", dpi=90)
    plt.close(fig)


class Progress:
    """A plain-text progress line on stderr (carriage return on a terminal); silent when not
    ``enabled`` (the other processes of a data-parallel run)."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.tty = sys.stderr.isatty() and enabled
        self.last = 0.0

    def show(self, text: str, force: bool = False) -> None:
        if not self.enabled:
            return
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


def fmt_time(s: float) -> str:
    s = max(0, int(s))
    return f"{s // 3600:d}:{s // 60 % 60:02d}:{s % 60:02d}"
