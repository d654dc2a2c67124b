"""The command-line flags of a daemon session (``run``, ``demo``) and how they override the
configuration file: :func:`add_session_arguments` declares them, :func:`config_from_args` turns
the parsed flags into a validated :class:`~tracker_daemon.app.config.DaemonConfig`."""
from __future__ import annotations

import argparse
import logging
from typing import Any

from tracker_daemon.app.config import (
    DEFAULT_CALIBRATION,
    DEFAULT_MODEL,
    ENGINES,
    LOST_POLICIES,
    DaemonConfig,
    OutputConfig,
    apply_overrides,
    load_config,
    parse_output_spec,
)
from tracker_daemon.app.errors import UserError
from tracker_daemon.files.atomic import check_output_path

log = logging.getLogger(__name__)


def add_session_arguments(p: argparse.ArgumentParser, demo: bool = False) -> None:
    """The flags ``run`` and ``demo`` share (``demo`` replays its own log: no --log, --calibration...)."""
    p.add_argument("--config", metavar="FILE", help="YAML configuration (see examples/config.yaml)")
    p.add_argument("--engine", choices=ENGINES, help="pose engine: onnx (SparsePoser, default) or ik (IK baseline)")
    p.add_argument("--model", metavar="PATH", help=f"ONNX model folder or file (default: {DEFAULT_MODEL})")
    p.add_argument("--threads", type=int, metavar="N", help="inference threads (default 1)")
    p.add_argument("--rate", type=float, metavar="HZ", dest="rate_hz", help="tick rate (default 60)")
    p.add_argument("--output", action="append", metavar="KIND[:HOST[:PORT]]",
                   help="where to stream, repeatable, replaces the configured outputs: vmc (Unity, VSeeFace, "
                        "VNyan...; default port 39539), vrchat (OSC trackers; default port 9000), none")
    for kind, port in (("vmc", 39539), ("vrchat", 9000)):
        p.add_argument(f"--{kind}-host", metavar="HOST", help=f"{kind} output host (adds a {kind} output if none)")
        p.add_argument(f"--{kind}-port", type=int, metavar="PORT",
                       help=f"{kind} output port (default {port}; adds a {kind} output if none)")
    p.add_argument("--trackers", metavar="LIST",
                   help="VRChat trackers to send, in slot order (hip,chest,left_foot,right_foot,left_knee,"
                        "right_knee,left_elbow,right_elbow)")
    p.add_argument("--avatar", metavar="FILE.vrm",
                   help="VMC: the VRM (0.x or 1.0) your receiver shows: rotations in its own bone frames, positions "
                        "in its proportions (needs the [avatar] extra)")
    p.add_argument("--bone-positions", choices=("none", "hips", "all"),
                   help="VMC: what bone positions carry: none (rest offsets, the root moves; default), hips, all")
    p.add_argument("--upper-chest", choices=("auto", "omit"),
                   help="VMC: send the avatar's UpperChest (auto: when --avatar has one; default) or never")
    p.add_argument("--view", action="store_true", default=None,
                   help="serve a live 3D view of the body and the devices on http://127.0.0.1:PORT (needs [view])")
    p.add_argument("--view-port", type=int, metavar="PORT", help="the live view's port (default 8080)")
    p.add_argument("--hold", type=float, metavar="S", dest="hold_s",
                   help="a device that loses tracking holds its last pose this long (default 0.5)")
    p.add_argument("--lost-policy", choices=LOST_POLICIES,
                   help="after that: follow (ride with the body, default), hold, or freeze (whole avatar)")
    p.add_argument("--reach", choices=("on", "off"), default=None,
                   help="put hands, feet and head exactly on their devices after the network (default on; "
                        "off: the paper's learned IK alone)")
    p.add_argument("--smoothing", type=float, metavar="S",
                   help="steady the network's body before the reach: 0 (off) to below 1 (default 0.5; "
                        "off with --reach off; models exported with it, engines/smoothing.py)")
    p.add_argument("--calibration-hold", choices=("on", "off"), default=None,
                   help="the calibration T-pose while you still stand in it, let go as you move (default on; "
                        "off with --reach off)")
    p.add_argument("--quiet", action="store_true", default=None,
                   help="no live status line (the final statistics are still printed)")
    p.add_argument("--stats-json", metavar="FILE", help="write the final statistics as JSON")
    p.add_argument("--duration", type=float, metavar="S", dest="duration_s", help="stop after S seconds")
    if not demo:
        p.add_argument("--log", metavar="LOG", help="replay a pose log instead of live SteamVR")
        p.add_argument("--calibration", metavar="FILE",
                       help=f"calibration file from `sparseposer-daemon calibrate` (default {DEFAULT_CALIBRATION})")
        p.add_argument("--bvh-out", metavar="FILE", help="write what was reconstructed as a BVH at the end")
        g = p.add_mutually_exclusive_group()
        g.add_argument("--realtime", dest="realtime", action="store_true", default=None,
                       help="replay at the log's own clock (default)")
        g.add_argument("--fast", dest="realtime", action="store_false", help="replay as fast as possible")
        p.add_argument("--loop", action="store_true", default=None, help="replay: start over at the end")


def config_from_args(args: argparse.Namespace, **forced: Any) -> DaemonConfig:
    """The configuration file (``--config``) overridden by the flags, then by ``forced``, validated;
    output paths are checked now, not after the session."""
    cfg = load_config(getattr(args, "config", None))
    ov: dict[str, Any] = {}
    for k in ("engine", "model", "threads", "rate_hz", "hold_s", "lost_policy", "quiet", "stats_json",
              "duration_s", "calibration", "bvh_out", "realtime", "loop", "avatar", "view", "view_port", "smoothing"):
        v = getattr(args, k, None)
        if v is not None:
            ov[k] = v
    if getattr(args, "reach", None) is not None:
        ov["reach"] = args.reach == "on"
    if getattr(args, "calibration_hold", None) is not None:
        ov["calibration_hold"] = args.calibration_hold == "on"
    if getattr(args, "log", None):
        ov["backend"] = "replay"
        ov["log"] = args.log
    if getattr(args, "output", None):
        specs = [s for s in args.output if s.strip().lower() != "none"]
        ov["outputs"] = [parse_output_spec(s) for s in specs]
    ov.update(forced)
    cfg = apply_overrides(cfg, **ov)
    for kind in ("vmc", "vrchat"):
        host, port = getattr(args, f"{kind}_host", None), getattr(args, f"{kind}_port", None)
        if host is None and port is None:
            continue
        outs = [o for o in cfg.outputs if o.kind == kind]
        if not outs:
            outs = [OutputConfig(kind)]
            cfg.outputs.append(outs[0])
        for o in outs:
            o.host = host if host is not None else o.host
            o.port = port if port is not None else o.port
        cfg.validate(f"--{kind}-host/--{kind}-port")
    # Flags for one kind of output set it on every output of that kind (over the file's own setting:
    # the command line overrides the file); with no such output they do nothing, and say so.
    for flag, key, kind in (("trackers", "trackers", "vrchat"), ("avatar", "avatar", "vmc"),
                            ("bone_positions", "bone_positions", "vmc"), ("upper_chest", "upper_chest", "vmc")):
        value = getattr(args, flag, None)
        if value is None or value == "":
            continue
        outs = [o for o in cfg.outputs if o.kind == kind]
        for o in outs:
            o.options[key] = value
        if not outs:
            log.warning("--%s applies to %s outputs, and there is none (outputs: %s): ignored", flag.replace("_", "-"),
                        kind, ", ".join(o.kind for o in cfg.outputs) or "none")
    if getattr(args, "trackers", None):
        cfg.validate("--trackers")
    for value, what in ((cfg.stats_json, "stats_json (--stats-json)"), (cfg.bvh_out, "bvh_out (--bvh-out)")):
        problem = check_output_path(value, what) if value else None
        if problem:  # found now, not after the session
            raise UserError(problem)
    return cfg
