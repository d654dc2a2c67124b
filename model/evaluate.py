"""``sparseposer-eval``: the paper's six metrics for the learned method, the generator
alone and the analytic IK baseline, on BVH files (the validation split by default).

A *method* is a callable ``reconstruct(motion: CanonicalMotion) -> (local_rot (T,J,4),
root_pos (T,3))``. Its input is only what the daemon gets after calibration: the six
sparse joints' world transforms per frame (from the ground truth's FK) and the user's
skeleton offsets. Learned methods run in real-time order: frame t is produced from a
window of frames ending at t (t+K with ``--future K``); the IK baseline is stateless
per frame. See ``model/metrics.py`` for the metric definitions.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from model import eval_logs, metrics
from model.data import DEFAULT_DATA, FPS, list_bvh_files
from model.report import format_table, write_report
from model.split import DEFAULT_VAL_STYLES, SPLITS, make_split, parse_styles, split_hash, style_of
from tracker_daemon.engines import analytic_ik
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine
from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.engines.smoothing import DEFAULT_SMOOTHING, min_alpha, smooth
from tracker_daemon.files.atomic import check_output_path, write_atomic
from tracker_daemon.kinematics import fk, quat
from tracker_daemon.kinematics.skeleton import PARENTS, SPARSE_JOINTS
from tracker_daemon.motion.resample import resample
from tracker_daemon.motion.retarget import CanonicalMotion, JointMap, load_canonical
from tracker_daemon.paths import DEFAULT_MODEL_DIR

log = logging.getLogger(__name__)

Method = Callable[[CanonicalMotion], "tuple[np.ndarray, np.ndarray]"]
METHODS = ("learned", "generator", "ik", "reach")
DEFAULT_MODEL = DEFAULT_MODEL_DIR


# --------------------------------------------------------------------------- data


def default_files(split: str = "random", styles: tuple[str, ...] = DEFAULT_VAL_STYLES) -> list[Path]:
    """The validation files of the shared Bandai Namco data under a split (model/split.py)."""
    return make_split(list_bvh_files(DEFAULT_DATA), split, styles).val


def model_split(model_path: str | Path) -> tuple[str, tuple[str, ...]]:
    """The split a model was trained on (kind, held-out styles): :func:`model_training`'s first two."""
    kind, styles, _ = model_training(model_path)
    return kind, styles


def model_training(model_path: str | Path) -> tuple[str, tuple[str, ...], str]:
    """What a model was trained on: its split (kind, held-out styles) and the hash of its training files
    (``model.split.split_hash``; "" when unknown), from its checkpoint, else from its ONNX file's metadata
    (the config and ``training_split_hash`` the export wrote). A checkpoint older than the split option was
    trained on the random split; a model with neither gets today's default, the style-held-out split."""
    from model.config import ModelConfig  # no torch

    p = Path(model_path)
    ckpt = p if p.suffix in (".pt", ".pth") else next(iter(sorted(p.glob("*.pt"))), None) if p.is_dir() else None
    if ckpt is None or not ckpt.exists():
        onnx = _onnx_file(p) if p.exists() else None
        cfg = ModelConfig()
        if onnx is None:
            return cfg.split, tuple(cfg.val_styles), ""
        meta = _onnx_metadata(onnx)
        own = meta.config or {}
        # (an export's config is the checkpoint's: a config without "split" is a model of the random split)
        kind = str(own.get("split", "random")) if own else cfg.split
        styles = tuple(own.get("val_styles", cfg.val_styles)) if own else tuple(cfg.val_styles)
        return kind, styles, meta.training_split_hash
    from model.checkpoint import load_checkpoint  # torch enters here only

    c = load_checkpoint(ckpt)
    return c.config.split, tuple(c.config.val_styles), c.split_hash


def _onnx_metadata(path: Path):
    """An ONNX export's metadata (``tracker_daemon.engines.metadata.ModelMetadata``), without building its engine."""
    import onnxruntime as ort

    from tracker_daemon.engines.metadata import ModelMetadata

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    return ModelMetadata.from_props(dict(session.get_modelmeta().custom_metadata_map), path.name)


def pick_files(files: list[Path], max_files: int | None) -> list[Path]:
    """Up to ``max_files`` files spread evenly over the (sorted) list, so that a
    short run still sees many actions and styles."""
    if max_files is None or max_files >= len(files):
        return list(files)
    idx = np.unique(np.linspace(0, len(files) - 1, max_files).round().astype(int))
    return [files[i] for i in idx]


def scale_motion(m: CanonicalMotion, s: float) -> CanonicalMotion:
    """The same motion on a body scaled by ``s`` (offsets and root path scaled)."""
    if s == 1.0:
        return m
    return CanonicalMotion(m.rotations.copy(), m.root_positions * s, m.offsets * s, m.fps, m.source + f"#scale{s:g}")


def load_eval_motion(path: Path, joint_map: JointMap | None = None, scale: float = 1.0, fps: float = FPS) -> CanonicalMotion:
    return scale_motion(resample(load_canonical(path, joint_map), fps), scale)


def sparse_input(motion: CanonicalMotion) -> tuple[np.ndarray, np.ndarray]:
    """The six sensors' world positions (T, 6, 3) and rotations (T, 6, 4)."""
    pos, rot = motion.world()
    return pos[:, SPARSE_JOINTS], rot[:, SPARSE_JOINTS]


# --------------------------------------------------------------------------- methods


def engine_method(engine, future: int = 0) -> Method:
    """A method from any ``tracker_daemon.engines.base.PoseEngine`` (e.g. the ONNX engine),
    run exactly as the daemon runs it: frame by frame, the window holds the past
    frames and the current one (the first frame repeated before the start)."""
    if future:
        raise ValueError("a PoseEngine returns the current (last) frame of its window: --future needs a checkpoint")

    def method(motion: CanonicalMotion) -> tuple[np.ndarray, np.ndarray]:
        sp, sr = sparse_input(motion)
        engine.set_skeleton(motion.offsets)
        W = int(engine.window)
        T = motion.n_frames
        pad_p = np.concatenate([np.repeat(sp[:1], W - 1, axis=0), sp])
        pad_r = np.concatenate([np.repeat(sr[:1], W - 1, axis=0), sr])
        out = np.empty((T,) + motion.rotations.shape[1:])
        for t in range(T):
            out[t] = engine.infer(pad_p[t : t + W], pad_r[t : t + W])
        return quat.unroll(out, axis=0), sp[:, 0].copy()

    return method


def load_model_method(model_path: str | Path, mode: str, future: int = 0, phases: int | None = None) -> Method:
    """Adapter from a trained model to a method. ``mode``: ``learned`` (generator +
    learned IK) or ``generator`` (no IK). A checkpoint (directory or ``.pt``) goes
    through ``model.inference.Reconstructor``; an ``.onnx`` file (or a directory with
    only ONNX files) through the runtime engine ``tracker_daemon.engines.onnx_engine``."""
    if mode not in ("learned", "generator"):
        raise ValueError(f"unknown model mode {mode!r} (learned, generator)")
    model_path = Path(model_path)
    if not model_path.exists():
        raise FileNotFoundError(f"{model_path}: no model there")
    onnx = _onnx_file(model_path)
    if onnx is not None:
        if mode != "learned":
            raise ValueError(f"{onnx}: an ONNX model is the full method; 'generator' needs a checkpoint")
        eng = OnnxPoseEngine(onnx)
        if phases is not None and phases != eng.phases:
            raise ValueError(f"{onnx}: exported for {eng.phases} phase(s); --phases {phases} needs a checkpoint")
        return engine_method(eng, future)
    return _torch_method(model_path, mode, future, phases)


def _onnx_file(p: Path) -> Path | None:
    if p.is_file():
        return p if p.suffix == ".onnx" else None
    onnx = sorted(p.glob("*.onnx"))
    has_ckpt = any(p.glob("*.pt")) or any(p.glob("*.pth"))
    return onnx[0] if onnx and not has_ckpt else None


def _torch_method(model_path: Path, mode: str, future: int, phases: int | None = None) -> Method:
    """A learned method through ``model.inference.Reconstructor`` (torch), in real-time
    order; 'learned' and 'generator' of one model share one pass per motion."""
    try:
        from model.inference import Reconstructor  # torch enters here only
    except ImportError as e:
        raise ImportError(f"{model_path}: the learned methods need torch ({e})") from None
    key = (str(Path(model_path).resolve()), future, phases)
    if key not in _SHARED:
        _SHARED[key] = {"rec": Reconstructor.load(model_path, phases), "motion": None, "out": None}
    shared = _SHARED[key]

    def method(motion: CanonicalMotion) -> tuple[np.ndarray, np.ndarray]:
        # 'learned' and 'generator' share one generator pass per motion.
        if shared["motion"] is not motion:
            sp, sr = sparse_input(motion)
            shared["out"] = (shared["rec"].reconstruct_both(sp, sr, motion.offsets, future=future), sp[:, 0].copy())
            shared["motion"] = motion
        (learned, generator), root = shared["out"]
        local = learned if mode == "learned" else generator
        return quat.unroll(np.asarray(local, dtype=float), axis=0), root

    return method


_SHARED: dict = {}


def reach_method(base: Method, smoothing: float = DEFAULT_SMOOTHING) -> Method:
    """``base`` followed by the daemon's pose smoothing (``tracker_daemon/engines/smoothing.py``, from
    frame to frame; 0: none) and its reach step (``tracker_daemon/engines/reach.py``) on every frame, every
    sensor tracking: the hands, feet and head on the sparse input's joints, as the daemon puts them on the
    devices'. The product's chain on mocap input (the paper's method is ``learned``)."""
    alpha = min_alpha(smoothing)

    def method(motion: CanonicalMotion) -> tuple[np.ndarray, np.ndarray]:
        local, root = base(motion)
        sp, sr = sparse_input(motion)
        step = ReachStep(np.asarray(motion.offsets, dtype=float))
        weight = np.ones(len(SPARSE_JOINTS))
        out, prev = [], None
        for t in range(len(local)):
            prev = smooth(prev, local[t], alpha)
            out.append(step.solve(prev, sp[t, 0], sp[t], sr[t], weight))
        return quat.unroll(np.array(out), axis=0), root

    return method


def get_methods(names: list[str], model_path: str | Path = DEFAULT_MODEL, future: int = 0,
                phases: int | None = None) -> dict[str, Method]:
    """``phases``: the learned methods' shift-ensemble phases (None: the model's own)."""
    out: dict[str, Method] = {}
    for n in names:
        if n == "ik":
            out[n] = analytic_ik.ik_method()
        elif n in ("learned", "generator"):
            out[n] = load_model_method(model_path, n, future, phases)
        elif n == "reach":  # what the daemon streams: the learned method, then the reach step
            out[n] = reach_method(load_model_method(model_path, "learned", future, phases))
        else:
            raise ValueError(f"unknown method {n!r}; choose from {', '.join(METHODS)}")
    return out


# --------------------------------------------------------------------------- evaluation


@dataclass
class EvalResult:
    summary: dict[str, dict[str, dict[str, float]]]  # method -> metric -> mean/std
    per_joint: dict[str, dict[str, np.ndarray]]  # method -> metric -> (J,)
    gt_jitter: dict[str, float]
    n_files: int
    n_frames: int
    sample: dict[str, np.ndarray] = field(default_factory=dict)  # "ground truth"/method -> world pos (T,J,3)
    sample_source: str = ""
    seconds: dict[str, float] = field(default_factory=dict)
    # group (e.g. style) -> {"summary": {method: metric: mean/std}, "gt_jitter", "n_files", "n_frames"}
    groups: dict[str, dict] = field(default_factory=dict)


def evaluate(
    methods: dict[str, Method],
    files: list[Path],
    joint_map: JointMap | None = None,
    scale: float = 1.0,
    progress: bool = False,
    sample_index: int = 0,
    group_of: Callable[[Path], str] | None = None,
) -> EvalResult:
    """``group_of``: a file's group (e.g. ``model.split.style_of``): the summary per group too."""
    per_method: dict[str, list[metrics.MotionMetrics]] = {k: [] for k in methods}
    file_group: list[str] = []
    file_frames: list[int] = []
    gt_only: list[metrics.MotionMetrics] = []
    seconds = {k: 0.0 for k in methods}
    sample: dict[str, np.ndarray] = {}
    sample_source = ""
    n_frames = 0
    t_start = time.perf_counter()
    for i, f in enumerate(files):
        m = load_eval_motion(Path(f), joint_map, scale)
        n_frames += m.n_frames
        file_group.append(group_of(Path(f)) if group_of else "")
        file_frames.append(m.n_frames)
        for name, meth in methods.items():
            t0 = time.perf_counter()
            rot, root = meth(m)
            seconds[name] += time.perf_counter() - t0
            mm = metrics.evaluate_motion(rot, root, m.rotations, m.root_positions, m.offsets, m.fps, source=str(f))
            per_method[name].append(mm)
            if i == sample_index:
                sample[name] = fk.forward_kinematics(rot, root, m.offsets, PARENTS)[0]
        if i == sample_index:
            sample["ground truth"] = m.world()[0]
            sample_source = str(f)
        if not methods:
            gt_only.append(metrics.evaluate_motion(m.rotations, m.root_positions, m.rotations, m.root_positions, m.offsets, m.fps))
        if progress:
            el = time.perf_counter() - t_start
            print(f"\r[{i + 1}/{len(files)}] {n_frames} frames, {el:.0f} s, eta {el / (i + 1) * (len(files) - i - 1):.0f} s",
                  end="", file=sys.stderr, flush=True)
    if progress:
        print(file=sys.stderr)
    any_results = next(iter(per_method.values())) if per_method else gt_only
    return EvalResult(
        summary={k: metrics.aggregate(v) for k, v in per_method.items()},
        per_joint={k: metrics.aggregate_per_joint(v) for k, v in per_method.items()},
        gt_jitter=metrics.aggregate_gt_jitter(any_results),
        n_files=len(files),
        n_frames=n_frames,
        sample=sample,
        sample_source=sample_source,
        seconds=seconds,
        groups=_groups(per_method, gt_only, file_group, file_frames) if group_of else {},
    )


def _groups(per_method, gt_only, file_group: list[str], file_frames: list[int]) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for g in sorted(set(file_group)):
        sel = [i for i, x in enumerate(file_group) if x == g]
        pick = lambda rs: [rs[i] for i in sel]  # noqa: E731
        ref = pick(next(iter(per_method.values())) if per_method else gt_only)
        out[g] = {"summary": {k: metrics.aggregate(pick(v)) for k, v in per_method.items()},
                  "gt_jitter": metrics.aggregate_gt_jitter(ref), "n_files": len(sel),
                  "n_frames": int(sum(file_frames[i] for i in sel))}
    return out


def write_json(path: Path, summary: dict) -> None:
    write_atomic(path, json.dumps(summary, indent=2) + "\n")


# --------------------------------------------------------------------------- CLI


def _phases_of(methods: dict[str, Method], asked: int | None) -> str:
    """The learned methods' phases, for the log and the report."""
    for shared in _SHARED.values():
        return str(shared["rec"].phases)
    return str(asked) if asked is not None else ("model's" if any(m != "ik" for m in methods) else "-")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sparseposer-eval", description=__doc__.split("\n\n")[0],
                                epilog="sparseposer-eval --logs LOG... scores the daemon's own chain on synthesized pose "
                                       "logs instead (model/eval_logs.py; sparseposer-eval --logs -h lists its options)")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="checkpoint directory/.pt or .onnx (default: model/default/)")
    p.add_argument("--data", nargs="+", default=None,
                   help="BVH files, directories or globs (default: the validation files of the model's split of the "
                        "shared data); with --split, only the validation part of these files")
    p.add_argument("--split", choices=SPLITS, default=None,
                   help="evaluate the validation files of this split: 'style' (whole styles held out, --val-styles) "
                        "or 'random' (the model of 12 Dec's split); default: the model's own split")
    p.add_argument("--val-styles", default=None, metavar="LIST",
                   help="held-out styles of the style split, e.g. dataset-1_old,dataset-2_elderly "
                        f"(default: the model's, else {','.join(DEFAULT_VAL_STYLES)})")
    p.add_argument("--by-style", action="store_true", help="also the metrics per style (on with --split style)")
    p.add_argument("--joint-map", type=Path, default=None,
                   help="joint map YAML (joint names, unit, axes) where the automatic match needs help; default: "
                        "joints, rest pose and unit found from each file (docs/your-own-mocap.md)")
    p.add_argument("--method", default="learned,generator,ik",
                   help="comma-separated: learned, generator, ik, reach (learned + the daemon's smoothing and reach step)")
    p.add_argument("--future", type=int, default=0, help="future frames the learned methods may see (offline)")
    p.add_argument("--phases", type=int, default=None,
                   help="shift-ensemble phases of the learned methods (default: the model's; 1 is the paper's "
                        "plain real-time inference; checkpoints only)")
    p.add_argument("--scale", type=float, default=1.0, help="evaluate on the body scaled by S")
    p.add_argument("--json", type=Path, default=None, help="write {method: {metric: {mean, std}}} here")
    p.add_argument("--report", type=Path, default=None, help="write report.md and PNG plots into this directory")
    p.add_argument("--report-suffix", default="", metavar="NAME",
                   help="name the report's files report_NAME.md, metrics_NAME.json, ... (keeps an existing report)")
    p.add_argument("--max-files", type=int, default=None, help="evaluate at most N files (spread over the list)")
    return p


def _eval_files(args, names: list[str]) -> tuple[list[Path], str]:
    """The files to evaluate and what they are: --data as given, or a split's validation part (``names``:
    the methods asked for)."""
    if args.data and args.split is None:
        if args.val_styles:
            raise ValueError("--val-styles needs --split style")
        return list_bvh_files(args.data), ""
    learned = any(n != "ik" for n in names)
    # The model is read only where it matters: for its split, or to check the split against its training files
    # (an IK-only run on a given split needs no model, nor torch).
    if learned or not args.split or (args.split == "style" and not args.val_styles):
        own_kind, own_styles, own_hash = model_training(args.model)
    else:
        own_kind, own_styles, own_hash = args.split, DEFAULT_VAL_STYLES, ""
    kind, styles = (args.split, None) if args.split else (own_kind, own_styles)
    if args.val_styles:
        if kind != "style":
            raise ValueError("--val-styles needs --split style")
        styles = parse_styles(args.val_styles)
    elif styles is None or not styles:
        styles = own_styles if own_kind == "style" and own_styles else DEFAULT_VAL_STYLES
    split = make_split(list_bvh_files(args.data or DEFAULT_DATA), kind, styles)
    if kind == "style" and split.missing:
        log.warning("held-out styles with no file in the data: %s", ", ".join(split.missing))
    if learned and own_hash and split_hash(split.train) != own_hash:  # its numbers would not be held out
        log.warning("%s was trained on other files than this split's training part (split %s, these give %s): "
                    "some of these validation files may be in its training data; pass the split it was trained "
                    "on (--split, --val-styles, --data)", args.model, own_hash, split_hash(split.train))
    return split.val, "validation of the " + split.describe()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--logs" in argv:  # the end-to-end benchmark on synthesized pose logs (model/eval_logs.py)
        return eval_logs.main(argv)
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        names = [n.strip() for n in args.method.split(",") if n.strip()]
        bad = [n for n in names if n not in METHODS]
        if bad or not names:
            raise ValueError(f"--method: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(METHODS)}")
        if args.future < 0:
            raise ValueError("--future must be >= 0")
        if not (math.isfinite(args.scale) and args.scale > 0):
            raise ValueError(f"--scale must be a positive number, found {args.scale:g}")
        if args.phases is not None and not 1 <= args.phases <= 8:
            raise ValueError("--phases must be in 1..8")
        for path, flag in ((args.json, "--json"), (args.report and Path(args.report) / "report.json", "--report")):
            problem = check_output_path(path, flag) if path else None  # before the evaluation, not after it
            if problem:
                raise ValueError(problem)
        files, split_desc = _eval_files(args, names)
        files = pick_files(files, args.max_files)
        if not files:
            raise FileNotFoundError("no BVH files to evaluate")
        joint_map = JointMap.load(args.joint_map) if args.joint_map else None
        methods = get_methods(names, args.model, args.future, args.phases)
    except (ValueError, FileNotFoundError, ImportError) as e:
        print(f"sparseposer-eval: {e}", file=sys.stderr)
        return 2
    by_style = args.by_style or "style split" in split_desc
    phases = _phases_of(methods, args.phases)
    print(f"evaluating {', '.join(names)} on {len(files)} files (scale {args.scale:g}, future {args.future}, "
          f"phases {phases})", file=sys.stderr)
    try:
        res = evaluate(methods, files, joint_map, args.scale, progress=True, group_of=style_of if by_style else None)
    except ValueError as e:  # a BVH that is malformed or not a humanoid: one line
        print(f"\nsparseposer-eval: {e}", file=sys.stderr)
        return 2
    print(format_table(res.summary, res.gt_jitter))
    for g, r in res.groups.items():
        print(f"\n{g} ({r['n_files']} files, {r['n_frames']} frames)\n" + format_table(r["summary"], r["gt_jitter"]))
    print(f"{res.n_files} files, {res.n_frames} frames at {FPS:g} Hz", file=sys.stderr)
    if args.json:
        write_json(args.json, res.summary)
    if args.report:
        data = split_desc if not args.data else " ".join(args.data) + (f" ({split_desc})" if split_desc else "")
        write_report(res, args.report, meta={"model": str(args.model), "scale": args.scale, "future": args.future,
                                             "phases": phases, "data": data}, suffix=args.report_suffix)
    return 0


if __name__ == "__main__":
    sys.exit(main())
