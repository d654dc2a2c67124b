"""`sparseposer-daemon run`: the daemon as users meet it (see docs/daemon.md).

Live SteamVR (or ``--log LOG`` replay) -> calibration -> engine -> OSC outputs, with a live status
line, final statistics on Ctrl+C / SIGTERM, ``--stats-json`` and ``--bvh-out``. The session's
pieces are assembled in :mod:`tracker_daemon.app.session`.
"""
from __future__ import annotations

import argparse

from tracker_daemon.app.options import add_session_arguments, config_from_args
from tracker_daemon.app.session import (
    SignalStop,
    backend_for,
    build_daemon,
    destinations,
    finish,
    load_user_calibration,
    make_engine,
    open_backend,
    say,
)
from tracker_daemon.app.status import StatusLine


def add_run_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "run", help="track live (SteamVR) or from a pose log, stream over OSC",
        description="Full-body tracking beside SteamVR: six devices -> SparsePoser -> OSC (VMC, VRChat). "
                    "Ctrl+C stops and prints the statistics.",
    )
    add_session_arguments(p)
    return p


def run_run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    calibration = load_user_calibration(cfg.calibration)
    engine = make_engine(cfg.engine, cfg.model, cfg.threads, cfg.engine_smoothing)
    backend = backend_for(cfg)
    open_backend(backend)
    status = StatusLine(quiet=cfg.quiet)
    daemon, recorder = build_daemon(cfg, calibration, backend=backend, status=status, engine=engine)
    src = f"replaying {cfg.log} ({'real time' if cfg.realtime else 'fast'})" if cfg.backend == "replay" \
        else "live SteamVR"
    say(f"sparseposer-daemon: {src}, engine {cfg.engine}, calibration {cfg.calibration}; streaming to "
        + destinations(cfg) + ". Ctrl+C stops.", cfg.quiet)
    error: Exception | None = None
    with SignalStop(daemon.stop) as sig:  # (the files written inside: a closing console waits for them)
        try:
            daemon.run(duration_s=cfg.duration_s)
        except (ValueError, OSError) as e:  # e.g. a corrupt log mid-run: keep the statistics and the BVH
            error = e
        finally:
            daemon.close()
        extra = {"engine": cfg.engine, "stopped_by": sig.received or ("error" if error else "end")}
        finish(daemon, cfg, recorder, extra)
    if error is not None:
        raise error
    return 0
