"""`sparseposer-daemon demo`: see it work without a headset (see docs/daemon.md).

Replays the bundled example log, calibrates on its T-pose in memory, streams to the default ports
(VMC 127.0.0.1:39539, VRChat 127.0.0.1:9000), prints a closing summary (with the error against the
example's ground truth, when it is beside the log) and writes a short BVH.
"""
from __future__ import annotations

import argparse
import logging
from typing import Any

import numpy as np

from tracker_daemon.app.options import add_session_arguments, config_from_args
from tracker_daemon.app.session import (
    DEMO_LOG,
    SignalStop,
    build_daemon,
    calibrate_from_stream,
    destinations,
    finish,
    make_engine,
    replay_log,
    say,
)
from tracker_daemon.app.status import StatusLine
from tracker_daemon.backends.factory import make_backend
from tracker_daemon.daemon import TickResult
from tracker_daemon.tools.ground_truth import (
    GroundTruth,
    ground_truth_path,
    load_ground_truth,
)

log = logging.getLogger(__name__)


class GroundTruthScore:
    """Mean joint position error of what the daemon sends against a synthesised log's ground truth."""

    def __init__(self, gt: GroundTruth, from_frame: int | None = None) -> None:
        self.gt = gt
        self.from_frame = gt.motion_start if from_frame is None else from_frame
        self.sum = 0.0
        self.n = 0
        self.per_joint = np.zeros(gt.positions.shape[1])

    def index(self, t: float) -> int:
        i = int(np.searchsorted(self.gt.t, t))
        if i >= len(self.gt.t):
            return len(self.gt.t) - 1
        if i > 0 and abs(self.gt.t[i - 1] - t) <= abs(self.gt.t[i] - t):
            return i - 1
        return i

    def add(self, t: float, world_positions: np.ndarray) -> None:
        i = self.index(t)
        if i < self.from_frame:
            return
        e = np.linalg.norm(world_positions - self.gt.positions[i], axis=-1)
        self.per_joint += e
        self.sum += float(e.mean())
        self.n += 1

    def on_tick(self, r: TickResult) -> None:
        if r.frame is not None:
            self.add(r.sample.t, r.frame.world_positions)

    @property
    def mean_m(self) -> float:
        return self.sum / self.n if self.n else float("nan")


def add_demo_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "demo", help="see it work without a headset: replay the bundled example, stream it over OSC",
        description="Replays the bundled example pose log, calibrates on its T-pose, streams the body to "
                    "VMC 127.0.0.1:39539 (Unity/EVMC4U, VSeeFace, VNyan...) and VRChat 127.0.0.1:9000, "
                    "and writes a BVH of what it reconstructed.",
    )
    add_session_arguments(p, demo=True)
    p.add_argument("--log", metavar="LOG", help=f"pose log to replay (default: the bundled examples/{DEMO_LOG})")
    p.add_argument("--bvh-out", metavar="FILE", default="demo_output.bvh",
                   help="BVH of the reconstruction (default demo_output.bvh; 'none' for no file)")
    p.add_argument("--fast", dest="realtime", action="store_false", default=True,
                   help="replay as fast as possible instead of in real time")
    return p


def run_demo(args: argparse.Namespace) -> int:
    log_path = replay_log(args.log)
    backend = make_backend("replay", log_path, realtime=args.realtime)
    bvh = None if str(args.bvh_out).lower() == "none" else args.bvh_out
    cfg = config_from_args(args, backend="replay", log=str(log_path), realtime=args.realtime, loop=False,
                           bvh_out=bvh)
    engine = make_engine(cfg.engine, cfg.model, cfg.threads, cfg.engine_smoothing)
    backend.open()
    calibration, _ = calibrate_from_stream(backend)
    say(f"calibrated on the T-pose of {log_path.name} at the trigger press: "
        f"height {calibration.dimensions.get('height', float('nan')):.2f} m", cfg.quiet)
    score = None
    try:
        if ground_truth_path(log_path).exists():
            score = GroundTruthScore(load_ground_truth(log_path))
    except ValueError as e:  # the demo runs on without a score
        log.warning("not scoring against the ground truth: %s", e)
    status = StatusLine(quiet=cfg.quiet)
    daemon, recorder = build_daemon(cfg, calibration, backend=backend, status=status,
                                    on_tick=score.on_tick if score is not None else None, engine=engine)
    say(f"streaming {log_path.name} ({'real time' if cfg.realtime else 'fast'}, engine {cfg.engine}) to "
        + destinations(cfg) + ". Ctrl+C stops.", cfg.quiet)
    with SignalStop(daemon.stop) as sig:  # (the files written inside: a closing console waits for them)
        try:
            daemon.run(duration_s=cfg.duration_s)
        finally:
            daemon.close()
        extra: dict[str, Any] = {"engine": cfg.engine, "log": str(log_path), "stopped_by": sig.received or "end"}
        if score is not None and score.n:
            extra["mean_joint_error_cm"] = round(100 * score.mean_m, 2)
            extra["scored_frames"] = score.n
        finish(daemon, cfg, recorder, extra)
    if score is not None and score.n:
        say(f"mean joint error vs ground truth: {100 * score.mean_m:.2f} cm over {score.n} frames of motion")
    return 0
