"""Training data: BVH files -> canonical 60 Hz motions -> augmented 64-frame windows.

Pipeline: ``list_bvh_files`` -> ``model.split.make_split`` (whole styles held out, or
random by file name) -> ``load_motions`` (retarget + resample, cached) -> ``WindowSampler``
(balanced over dataset x content x style; the augmentations of ``model/augment.py``:
mirroring, body size, posture, heading, time warp, sensor noise; simulated tracking loss) ->
batches of the paper's representation (root-space dual quaternions Q, displacement D,
offsets S).
Numpy only, so the runtime could use it too; torch enters in ``model/trainer.py``.
"""
from __future__ import annotations

import glob
import hashlib
import logging
import os
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model.augment import (  # noqa: F401 (the augmentations, re-exported)
    _MIRROR_V,
    SEGMENTS,
    Augment,
    add_sensor_noise,
    bend_knees,
    bend_neck,
    bend_posture,
    mirror_motion,
    mirror_rotations,
    random_speed,
    resample_window,
    scale_body,
    warp_times,
)
from model.split import parse_label, split_files, split_hash  # noqa: F401 (re-exported)
from tracker_daemon.files.atomic import AtomicFile
from tracker_daemon.kinematics import dualquat, fk, quat
from tracker_daemon.kinematics.dualquat import canonical_sign, sparse_from_world  # noqa: F401 (re-exported)
from tracker_daemon.kinematics.skeleton import MIRROR, N_JOINTS, PARENTS, SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import (
    CanonicalMotion,
    JointMap,
    auto_map,
    load_canonical,
)
from tracker_daemon.paths import REPO_ROOT

log = logging.getLogger(__name__)

# The mocap: $SPARSEPOSER_DATA, else ../shared/data/bandai-namco beside the repository.
DEFAULT_DATA = Path(os.environ.get("SPARSEPOSER_DATA") or REPO_ROOT.parent / "shared" / "data" / "bandai-namco")
CACHE_VERSION = 1
FPS = 60.0
WINDOW = 64


# --------------------------------------------------------------------------- files


def list_bvh_files(paths: str | Path | list[str | Path]) -> list[Path]:
    """BVH files (``.bvh``, ``.bvh.gz``, any case) under directories, or matching globs, sorted."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out: set[Path] = set()
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.update(x for x in p.rglob("*") if _is_bvh(x))
        elif p.is_file():
            out.add(p)
        else:
            hits = [Path(h) for h in glob.glob(str(p), recursive=True)]
            if not hits:
                raise FileNotFoundError(f"{p}: no BVH files there")
            out.update(h for h in hits if _is_bvh(h))
    return sorted(out, key=lambda x: (x.name, str(x)))


def _is_bvh(p: Path) -> bool:
    # Windows exporters write TAKE.BVH; the reader tells gzip by its magic bytes, not the name.
    return p.name.lower().endswith((".bvh", ".bvh.gz"))


# --------------------------------------------------------------------------- loading + cache


def _cache_key(files: list[Path], fps: float, joint_map: JointMap) -> str:
    h = hashlib.sha256(f"v{CACHE_VERSION} fps={fps} map={joint_map.name}".encode())
    for f in files:
        st = Path(f).stat()
        h.update(f"{Path(f).resolve()}|{st.st_size}|{int(st.st_mtime)}\n".encode())
    return h.hexdigest()[:20]


def load_motions(
    files: list[Path],
    fps: float = FPS,
    cache_dir: Path | None = REPO_ROOT / ".cache",
    joint_map: JointMap | None = None,
    min_frames: int = 16,
) -> list[CanonicalMotion]:
    """Retarget and resample every file; cache the result as one npz per file list."""
    joint_map = joint_map or auto_map()  # no map: joints, rest pose and unit found from each file
    files = [Path(f) for f in files]
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"motions-{_cache_key(files, fps, joint_map)}.npz"
        if cache.exists():
            t0 = time.perf_counter()
            motions = _read_cache(cache)
            log.info("loaded %d motions from cache %s in %.2f s", len(motions), cache, time.perf_counter() - t0)
            return motions
    t0 = time.perf_counter()
    motions = []
    for i, f in enumerate(files):
        m = resample(load_canonical(f, joint_map), fps)
        if m.n_frames >= min_frames:
            motions.append(m)
        if (i + 1) % 200 == 0:
            log.info("parsed %d/%d BVH files (%.0f s)", i + 1, len(files), time.perf_counter() - t0)
    log.info("parsed %d BVH files in %.1f s", len(files), time.perf_counter() - t0)
    if cache is not None:
        _write_cache(cache, motions)
    return motions


def _write_cache(path: Path, motions: list[CanonicalMotion]) -> None:
    with AtomicFile(path) as f:
        np.savez(
            f,
            lengths=np.array([m.n_frames for m in motions]),
            rotations=np.concatenate([m.rotations for m in motions]).astype(np.float32),
            root=np.concatenate([m.root_positions for m in motions]).astype(np.float32),
            offsets=np.stack([m.offsets for m in motions]).astype(np.float32),
            fps=np.array([m.fps for m in motions]),
            sources=np.array([m.source for m in motions]),
        )


def _read_cache(path: Path) -> list[CanonicalMotion]:
    z = np.load(path)
    ends = np.cumsum(z["lengths"])
    starts = ends - z["lengths"]
    rot, root = z["rotations"].astype(np.float64), z["root"].astype(np.float64)
    return [
        CanonicalMotion(rot[a:b], root[a:b], z["offsets"][i].astype(np.float64), float(z["fps"][i]), str(z["sources"][i]))
        for i, (a, b) in enumerate(zip(starts, ends))
    ]


# --------------------------------------------------------------------------- windows


def window_starts(n_frames: int, window: int = WINDOW, stride: int = 8) -> np.ndarray:
    if n_frames < window:
        return np.zeros(0, dtype=int)
    return np.arange(0, n_frames - window + 1, stride)


def pad_front(a: np.ndarray, window: int) -> np.ndarray:
    """Repeat the first frame so that a short motion fills a window (as the daemon starts)."""
    if a.shape[0] >= window:
        return a
    return np.concatenate([np.repeat(a[:1], window - a.shape[0], axis=0), a], axis=0)


class WindowSampler:
    """Random augmented windows from a list of motions, as numpy batches.

    Batch keys: ``q`` (B,T,J,8) full-body root-space DQ target; ``q_sparse`` (B,T,6,8) and
    ``d`` (B,T,3) the network input (with any sensor noise and simulated tracking loss);
    ``s`` (B,J,3) offsets; ``local_rot`` (B,T,J,4); ``root_pos`` (B,T,3); ``world_pos`` (B,T,J,3).

    ``consecutive=K`` (> 1): each sample is a stretch of T + K - 1 frames cut into the K
    windows ending at its last K frames, as the daemon sees them one frame after the other
    (each window signed and rooted on its own); the batch then holds B * K windows, sample-major.

    ``balance`` b: a window is drawn with probability proportional to n^-b, n the number of
    windows of its (dataset, content, style) cell (``model.split.parse_label`` of the motion's
    source; unlabelled files share one cell): 0 draws every window alike, 1 every cell alike.
    """

    def __init__(
        self,
        motions: list[CanonicalMotion],
        window: int = WINDOW,
        stride: int = 8,
        augment: Augment | None = None,
        seed: int = 0,
        consecutive: int = 1,
        balance: float = 0.0,
    ) -> None:
        if not motions:
            raise ValueError("no motions to sample windows from")
        if consecutive < 1:
            raise ValueError(f"consecutive must be >= 1, got {consecutive}")
        if not 0.0 <= balance <= 1.0:
            raise ValueError(f"balance must be in 0..1, got {balance}")
        self.window = window
        self.consecutive = consecutive
        span = window + consecutive - 1
        self.augment = augment if augment is not None else Augment()
        self.rng = np.random.default_rng(seed)
        self.rot = [m.rotations.astype(np.float32) for m in motions]
        self.root = [m.root_positions.astype(np.float32) for m in motions]
        self.offsets = [m.offsets for m in motions]
        idx = [(i, s) for i, m in enumerate(motions) for s in window_starts(m.n_frames, span, stride)]
        if not idx:
            raise ValueError(f"no motion is {span} frames long")
        self.index = np.array(idx, dtype=int)
        self.cells = [parse_label(m.source) for m in motions]
        self.balance = float(balance)
        self.probabilities = window_probabilities(self.cells, self.index[:, 0], balance)
        self._cdf = np.cumsum(self.probabilities)
        self._cdf /= self._cdf[-1]

    def __len__(self) -> int:
        return len(self.index)

    def draw(self, n: int) -> np.ndarray:
        """``n`` window indices drawn with ``self.probabilities`` (uniform: the stream of before)."""
        if self.balance == 0.0:
            return self.rng.integers(0, len(self.index), n)
        return np.minimum(np.searchsorted(self._cdf, self.rng.random(n), side="right"), len(self.index) - 1)

    def _frames(self, i: int, s: int, W: int, aug: Augment) -> tuple[np.ndarray, np.ndarray]:
        """W frames of motion i from frame s, played at a random speed under time warp."""
        if aug.time_warp <= 1.0:
            return self.rot[i][s : s + W], self.root[i][s : s + W]
        times = warp_times(len(self.rot[i]), s, W, random_speed(self.rng, aug.time_warp))
        return resample_window(self.rot[i], self.root[i], times)

    def batch(self, batch_size: int, indices: np.ndarray | None = None, augment: bool = True) -> dict[str, np.ndarray]:
        if indices is None:
            indices = self.draw(batch_size)
        W = self.window + self.consecutive - 1  # frames per sample
        aug = self.augment if augment else Augment(False, False, False, 0.0)
        B = len(indices)
        # float32 throughout: the batch is built every step, and halves its cost.
        rot = np.empty((B, W, N_JOINTS, 4), dtype=np.float32)
        root = np.empty((B, W, 3), dtype=np.float32)
        offs = np.empty((B, N_JOINTS, 3), dtype=np.float32)
        for b, k in enumerate(indices):
            i, s = self.index[k]
            r, p = self._frames(i, s, W, aug)
            o = self.offsets[i].copy()
            if aug.mirror and self.rng.random() < 0.5:
                r, p, o = mirror_rotations(r), p * _MIRROR_V, o[MIRROR] * _MIRROR_V
            if aug.posture_deg > 0:
                r = bend_posture(r, self.rng, aug.posture_deg)
            if aug.scale:
                o, rs = scale_body(o, self.rng)
                p = p * rs
            if aug.yaw:
                yq = quat.from_yaw(self.rng.uniform(-np.pi, np.pi))
                r = r.copy()
                r[:, 0] = quat.mul(yq, r[:, 0])
                pivot = p[-1] * np.array([1.0, 0.0, 1.0])
                p = quat.rotate(yq, p - pivot) + pivot
            rot[b], root[b], offs[b] = r, p, o
        if aug.posture_neck_deg > 0:
            rot = bend_neck(rot, self.rng, aug.posture_neck_deg)
        if aug.posture_knee_deg > 0:
            rot, root = bend_knees(rot, root, offs, self.rng, aug.posture_knee_deg)
        world_pos, world_rot = fk.forward_kinematics(rot, root, offs[:, None], PARENTS)
        sp_pos = world_pos[:, :, SPARSE_JOINTS].copy()
        sp_rot = world_rot[:, :, SPARSE_JOINTS].copy()
        if aug.noisy:
            add_sensor_noise(sp_pos, sp_rot, aug, self.rng)
        if aug.dropout_prob > 0:
            self._simulate_tracking_loss(sp_pos, sp_rot, aug)
        if self.consecutive > 1:
            cut = self._consecutive_windows
            world_pos, world_rot, sp_pos, sp_rot, rot, root = map(cut, (world_pos, world_rot, sp_pos, sp_rot, rot, root))
            offs = np.repeat(offs, self.consecutive, axis=0)
        q = canonical_sign(dualquat.root_space_from_world(world_pos, world_rot))
        q_sparse, d = sparse_from_world(sp_pos, sp_rot)
        f32 = np.float32
        return {
            "q": q.astype(f32),
            "q_sparse": q_sparse.astype(f32),
            "d": d.astype(f32),
            "s": offs.astype(f32),
            "local_rot": rot.astype(f32),
            "root_pos": root.astype(f32),
            "world_pos": world_pos.astype(f32),
        }

    def _consecutive_windows(self, a: np.ndarray) -> np.ndarray:
        """(B, W + K - 1, ...) -> (B * K, W, ...): the K windows ending at the last K frames."""
        W, K = self.window, self.consecutive
        return np.stack([a[:, k : k + W] for k in range(K)], axis=1).reshape((-1, W) + a.shape[2:])

    def _simulate_tracking_loss(self, pos: np.ndarray, rot: np.ndarray, aug: Augment) -> None:
        """A lost sensor holds its last pose for a few frames (what the daemon feeds the model)."""
        B, W = pos.shape[:2]
        for b in np.flatnonzero(self.rng.random(B) < aug.dropout_prob):
            sensor = int(self.rng.integers(0, pos.shape[2]))
            n = int(self.rng.integers(aug.dropout_frames[0], aug.dropout_frames[1] + 1))
            start = int(self.rng.integers(1, W))
            end = min(W, start + n)
            pos[b, start:end, sensor] = pos[b, start - 1, sensor]
            rot[b, start:end, sensor] = rot[b, start - 1, sensor]

    def fixed_batches(self, batch_size: int, max_windows: int | None = None) -> list[dict[str, np.ndarray]]:
        """Deterministic, un-augmented batches over (up to ``max_windows``) windows: validation."""
        n = len(self.index) if max_windows is None else min(max_windows, len(self.index))
        sel = np.linspace(0, len(self.index) - 1, n).astype(int)
        return [self.batch(0, sel[i : i + batch_size], augment=False) for i in range(0, n, batch_size)]


def window_probabilities(cells: list, motion_of_window: np.ndarray, balance: float) -> np.ndarray:
    """Per window: n_cell^-balance, normalised (``cells`` per motion, any hashable, None alike)."""
    keys = [cells[i] for i in motion_of_window]
    count: dict = {}
    for k in keys:
        count[k] = count.get(k, 0) + 1
    w = np.array([count[k] for k in keys], dtype=float) ** -float(balance)
    return w / w.sum()


# --------------------------------------------------------------------------- normalisation


@dataclass
class NormStats:
    """Mean and std of the network's inputs and outputs, computed on the train split."""

    q_mean: np.ndarray  # (J, 8)
    q_std: np.ndarray
    d_mean: np.ndarray  # (3,)
    d_std: np.ndarray
    s_mean: np.ndarray  # (J, 3)
    s_std: np.ndarray

    @classmethod
    def compute(cls, sampler: WindowSampler, n_batches: int = 8, batch_size: int = 256) -> "NormStats":
        qs, ds, ss = [], [], []
        for _ in range(n_batches):
            b = sampler.batch(batch_size)
            qs.append(b["q"].reshape(-1, N_JOINTS, 8))
            ds.append(b["d"].reshape(-1, 3))
            ss.append(b["s"])
        q, d, s = np.concatenate(qs), np.concatenate(ds), np.concatenate(ss)

        def std(x: np.ndarray) -> np.ndarray:
            sd = x.std(axis=0)
            return np.where(sd < 1e-4, 1.0, sd)

        return cls(q.mean(0), std(q), d.mean(0), std(d), s.mean(0), std(s))

    def save(self, path: str | Path) -> None:
        with AtomicFile(path) as f:
            np.savez(f, **{k: getattr(self, k) for k in self.__dataclass_fields__})

    @classmethod
    def load(cls, path: str | Path) -> "NormStats":
        z = np.load(path)
        return cls(**{k: z[k].astype(np.float64) for k in cls.__dataclass_fields__})

    def as_dict(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


class Prefetcher:
    """Build the next batches in a background thread while the current one trains.

    The sampler's numpy work releases the GIL in its large array operations, so
    it overlaps with torch's step; batches come out in the order they were made.
    """

    def __init__(self, make_batch, depth: int = 2) -> None:
        self._make = make_batch
        self._queue: "queue.Queue" = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="batch-prefetch", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                item = (True, self._make())
            except BaseException as e:  # hand the error to the consumer
                item = (False, e)
            while not self._stop.is_set():
                try:
                    self._queue.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            if not item[0]:
                return

    def __iter__(self):
        return self

    def __next__(self) -> dict[str, np.ndarray]:
        ok, value = self._queue.get()
        if not ok:
            raise value
        return value

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
