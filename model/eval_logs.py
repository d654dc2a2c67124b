"""``sparseposer-eval --logs LOG...``: the whole chain, scored on synthesized pose logs.

For each log (made by ``sparseposer-daemon synth``, with its ground truth beside it) and each
engine: calibrate on the log's own T-pose, as a user would, then run the daemon's own chain
frame by frame (calibration, tracking state, ring buffer, engine, frame building; fast, no
network), and score what would go on the wire against the ground truth:

- the paper's six metrics (``model/metrics.py``), on the frames of motion, and per joint;
- the mean world joint error (cm);
- the hands' and the head's distances to the ground truth and to their own targets (the joints
  the calibrated devices put them at: where the user's controllers and headset are), and the
  hands' world-rotation error against the ground truth (degrees);
- the error inside the log's tracker-loss windows, and in the first second after calibration
  (the user still standing in the T-pose).

This is the end-to-end benchmark of the product (issue 13); the table goes in the README.
"""
from __future__ import annotations

import argparse
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from model import metrics
from tracker_daemon.app.session import calibrate_from_stream, make_engine
from tracker_daemon.backends.replay import ReplayBackend
from tracker_daemon.daemon import Daemon
from tracker_daemon.engines.smoothing import DEFAULT_SMOOTHING, chain_smoothing
from tracker_daemon.files.atomic import write_atomic
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX
from tracker_daemon.paths import DEFAULT_MODEL_DIR
from tracker_daemon.tools.ground_truth import GroundTruth, load_ground_truth
from tracker_daemon.tracking.sensors import SENSOR_INDEX, Role

log = logging.getLogger(__name__)

HANDS = (JOINT_INDEX["LeftHand"], JOINT_INDEX["RightHand"])
HEAD = JOINT_INDEX["Head"]
FIRST_SECOND = 60  # frames after calibration


@dataclass
class LogScore:
    log: str
    engine: str
    values: dict[str, float] = field(default_factory=dict)
    per_joint: dict[str, list[float]] = field(default_factory=dict)


def _chain(log_path: Path, engine_kind: str, model: Path, reach: bool = True, smoothing: float | None = None,
           calibration_hold: bool = True) -> tuple[GroundTruth, dict[str, np.ndarray], Daemon]:
    """Replay one log through the daemon's chain: per sent frame, its GT index, the body, the targets."""
    gt = load_ground_truth(log_path)
    backend = ReplayBackend(log_path, realtime=False, on_error="skip")
    backend.open()
    calibration, _ = calibrate_from_stream(backend)
    rows: dict[str, list] = {k: [] for k in ("i", "pos", "rot", "local", "root", "target", "valid")}
    engine = make_engine(engine_kind, model, smoothing=_smoothing(reach, smoothing))
    daemon = Daemon(backend, calibration, engine, [], paced=False, reach=reach, calibration_hold=calibration_hold)

    def on_tick(r) -> None:
        if r.frame is None:
            return
        sj = calibration.apply(r.sample)  # where the calibrated devices put the sparse joints
        rows["i"].append(int(np.argmin(np.abs(gt.t - r.sample.t))))
        rows["pos"].append(r.frame.world_positions)
        rows["rot"].append(r.frame.world_rotations)
        rows["local"].append(r.frame.local_rotations)
        rows["root"].append(r.frame.root_position)
        rows["target"].append(sj.positions)
        rows["valid"].append(sj.valid)

    daemon.on_tick = on_tick
    daemon.run()
    daemon.close()
    out = {k: np.array(v) for k, v in rows.items()}
    out["offsets"] = daemon.offsets
    return gt, out, daemon


def _smoothing(reach: bool, smoothing: float | None) -> float:
    """The pose smoothing of a run: as given, else the daemon's (``smoothing.chain_smoothing``)."""
    return float(smoothing) if smoothing is not None else chain_smoothing(reach)


def score_log(log_path: Path, engine_kind: str, model: Path = DEFAULT_MODEL_DIR, reach: bool = True,
              smoothing: float | None = None, calibration_hold: bool = True) -> LogScore:
    gt, run, _ = _chain(log_path, engine_kind, model, reach, smoothing, calibration_hold)
    idx = run["i"]
    motion = idx >= gt.motion_start
    gpos, grot = gt.positions[idx], gt.rotations[idx]
    err = np.linalg.norm(run["pos"] - gpos, axis=-1) * 100  # (N, J) cm, world
    m = metrics.evaluate_motion(run["local"][motion], run["root"][motion], gt.local_rotations[idx][motion],
                                gt.root_positions[idx][motion], gt.offsets, fps=float(gt.fps),
                                pred_offsets=run["offsets"], source=str(log_path))
    s = m.summary()
    sparse_of = {HEAD: SENSOR_INDEX[Role.HEAD], HANDS[0]: SENSOR_INDEX[Role.LEFT_HAND],
                 HANDS[1]: SENSOR_INDEX[Role.RIGHT_HAND]}  # the head's and hands' rows of the sensor table
    to_target = {j: np.linalg.norm(run["pos"][:, j] - run["target"][:, k], axis=-1) * 100
                 for j, k in sparse_of.items()}
    tracked = {j: run["valid"][:, k] for j, k in sparse_of.items()}
    hand_rot = np.degrees(quat.angle_between(run["rot"][:, list(HANDS)], grot[:, list(HANDS)]))
    in_loss = np.zeros(len(idx), dtype=bool)
    for _, a, b in gt.losses:
        in_loss |= (idx >= a) & (idx < b)
    frame_err = err.mean(axis=1)
    v = {f"{k}": s[k]["mean"] for k in metrics.METRICS}
    v.update({
        "joint_cm": float(frame_err[motion].mean()),
        "worst_frame_cm": float(frame_err[motion].max()),
        "hands_cm": float(err[motion][:, list(HANDS)].mean()),
        "head_cm": float(err[motion][:, HEAD].mean()),
        "hands_to_target_cm": float(np.mean([to_target[j][motion & tracked[j]].mean() for j in HANDS])),
        "head_to_target_cm": float(to_target[HEAD][motion & tracked[HEAD]].mean()),
        "hand_rot_deg": float(hand_rot[motion].mean()),
        "loss_windows_cm": float(frame_err[in_loss].mean()) if in_loss.any() else float("nan"),
        "first_second_cm": float(frame_err[:FIRST_SECOND].mean()),
    })
    label = engine_kind if reach else f"{engine_kind} (reach off)"
    if engine_kind == "onnx" and smoothing is not None and smoothing != _smoothing(reach, None):
        label += f" (smoothing {smoothing:g})"
    if reach and not calibration_hold:
        label += " (no calibration hold)"
    return LogScore(str(log_path), label, v, {k: [float(x) for x in a] for k, a in m.per_joint.items()})


COLUMNS = ("joint_cm", "worst_frame_cm", "hands_cm", "head_cm", "hands_to_target_cm", "head_to_target_cm",
           "hand_rot_deg", "loss_windows_cm", "first_second_cm", "pos_cm", "rot_deg", "ee_cm", "jitter")


def format_scores(scores: list[LogScore]) -> str:
    head = "| log | engine | " + " | ".join(COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 2)]
    for s in scores:
        lines.append(f"| {Path(s.log).name} | {s.engine} | " + " | ".join(f"{s.values[c]:.2f}" for c in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="sparseposer-eval --logs", description=__doc__.split("\n\n")[0])
    p.add_argument("--logs", nargs="+", required=True, type=Path, help="synthesized pose logs (with ground truth)")
    p.add_argument("--engine", default="onnx,ik", help="comma-separated: onnx, ik (default both)")
    p.add_argument("--model", type=Path, default=DEFAULT_MODEL_DIR, help="ONNX model folder (default model/default/)")
    p.add_argument("--reach", choices=("on", "off"), default="on",
                   help="the reach step after the engine (off: the paper's learned IK alone; default on)")
    p.add_argument("--smoothing", type=float, default=None, metavar="S",
                   help=f"the pose smoothing before the reach, 0 (off) to below 1 (default {DEFAULT_SMOOTHING} with "
                        "the reach, 0 without it)")
    p.add_argument("--calibration-hold", choices=("on", "off"), default="on",
                   help="the calibration T-pose while the user stands in it (tracking/calibration_hold.py; default "
                        "on, off with --reach off)")
    p.add_argument("--json", type=Path, default=None, help="write the scores here")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    engines = [e.strip() for e in args.engine.split(",") if e.strip()]
    scores = []
    for i, lp in enumerate(args.logs):
        for e in engines:
            print(f"[{i + 1}/{len(args.logs)}] {lp.name} {e} ...", flush=True)
            scores.append(score_log(lp, e, args.model, reach=args.reach == "on", smoothing=args.smoothing,
                                    calibration_hold=args.calibration_hold == "on"))
    print(format_scores(scores))
    if args.json:
        write_atomic(args.json, json.dumps([s.__dict__ for s in scores], indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
