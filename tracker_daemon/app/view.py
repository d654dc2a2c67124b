"""`sparseposer-daemon view`: `run` with the live 3D view (see docs/view.md).

Everything `run` does (live SteamVR or ``--log`` replay, the outputs, the statistics), plus the body,
the six devices and their tracking states drawn live on http://127.0.0.1:8080 (``--view-port``).
``run --view`` and ``demo --view`` do the same.
"""
from __future__ import annotations

import argparse

from tracker_daemon.app import run
from tracker_daemon.app.options import add_session_arguments


def add_view_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "view", help="like run, and draw the body and the devices live in a browser (127.0.0.1:8080)",
        description="Full-body tracking as `run` does it, with a live 3D view of the reconstructed body, the six "
                    "devices and their tracking states on http://127.0.0.1:8080 (needs the [view] extra). "
                    "Without a headset: calibrate --log examples/varied.jsonl.gz --out cal.yaml, then "
                    "view --log examples/varied.jsonl.gz --calibration cal.yaml --loop.",
    )
    add_session_arguments(p)
    return p


def run_view(args: argparse.Namespace) -> int:
    args.view = True
    return run.run_run(args)
