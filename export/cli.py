"""``sparseposer-export``: a trained checkpoint -> the ONNX files the daemon runs (and a benchmark).

    sparseposer-export [--checkpoint model/default/checkpoint.pt] [--out model/default/]
                       [--dynamic-batch] [--no-reach] [--no-smoothing] [--bench] [--json OUT] [--iterations N]

Writes ``sparseposer.onnx`` (the tick graph: a 64-frame window of the six sparse joints'
world transforms in, the current frame's local rotations out, with the K shift-ensemble
phase windows, K = ``--phases`` or the checkpoint's ``inference_phases``, prepared and
blended inside, then the reach step unless ``--no-reach``) and ``sparseposer_static.onnx``
(static encoder, once per calibration),
plus ``sparseposer_batch.onnx`` (the network alone, dynamic batch, offline) with
``--dynamic-batch``; checks them against torch eager before replacing anything.
``--bench`` then times torch eager vs onnxruntime per frame, single-threaded, side by side.

    sparseposer-export --reach-graph [OUT]

writes only the reach step's graph (default ``tracker_daemon/assets/reach.onnx``, shipped with the
runtime: the IK engine's reach). It has no weights; re-export it after changing ``engines/reach.py``
(a test compares the shipped file with the numpy step).
"""
from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

import torch

from export.bench import format_table, run_bench, write_json
from export.onnx_export import DEFAULT_OPSET, export_model, export_reach_graph
from model.checkpoint import load_checkpoint
from tracker_daemon.app.errors import first_line
from tracker_daemon.engines import metadata as mm
from tracker_daemon.files.atomic import check_output_path
from tracker_daemon.paths import DEFAULT_MODEL_DIR, REACH_GRAPH


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sparseposer-export", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=str(DEFAULT_MODEL_DIR / "checkpoint.pt"),
                    help="checkpoint file or run directory (default model/default/checkpoint.pt)")
    ap.add_argument("--out", default=None, help="output directory (default: model/default/)")
    ap.add_argument("--dynamic-batch", action="store_true",
                    help="also export sparseposer_batch.onnx (the network alone, dynamic batch)")
    ap.add_argument("--opset", type=int, default=None, help="ONNX opset (default 18)")
    ap.add_argument("--full-window", action="store_true",
                    help="export the full-window decoder instead of the last-frame one (for comparison)")
    ap.add_argument("--phases", type=int, default=None,
                    help="shift-ensemble phases of the tick graph (default: the checkpoint's; 1: the paper's "
                         "plain inference)")
    ap.add_argument("--no-reach", action="store_true",
                    help="leave the reach step out of the tick graph (the daemon then runs it in numpy)")
    ap.add_argument("--no-smoothing", action="store_true",
                    help="leave the pose smoothing out of the tick graph (tracker_daemon/engines/smoothing.py)")
    ap.add_argument("--reach-graph", nargs="?", const=str(REACH_GRAPH), default=None, metavar="OUT",
                    help="export only the reach step's graph, the IK engine's (no checkpoint needed; default "
                         "tracker_daemon/assets/reach.onnx), and stop")
    ap.add_argument("--bench", action="store_true", help="benchmark torch eager vs onnxruntime afterwards")
    ap.add_argument("--json", default=None, help="write the benchmark result here (JSON)")
    ap.add_argument("--iterations", type=int, default=2000, help="timed iterations per variant (default 2000)")
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--no-export", action="store_true", help="benchmark the files already in --out")
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    if args.reach_graph is not None:
        torch.set_num_threads(1)
        try:
            path = export_reach_graph(args.reach_graph, opset=args.opset or DEFAULT_OPSET)
        except (RuntimeError, ValueError, OSError) as e:
            print(f"sparseposer-export: {args.reach_graph}: {e}", file=sys.stderr)
            return 1
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
        return 0
    ckpt = Path(args.checkpoint)
    out = Path(args.out) if args.out else DEFAULT_MODEL_DIR
    if not ckpt.exists():
        print(f"sparseposer-export: {ckpt}: no checkpoint there (train one with sparseposer-train)", file=sys.stderr)
        return 2
    if args.json and not args.bench:
        print("sparseposer-export: --json needs --bench", file=sys.stderr)
        return 2
    if args.iterations < 10:
        print("sparseposer-export: --iterations must be at least 10", file=sys.stderr)
        return 2
    torch.set_num_threads(1)
    try:
        loaded = load_checkpoint(ckpt)
    except (ValueError, FileNotFoundError, KeyError, RuntimeError) as e:
        print(f"sparseposer-export: {e}", file=sys.stderr)
        return 2
    rt_path, st_path = out / mm.REALTIME_FILE, out / mm.STATIC_FILE
    if not args.no_export:
        problem = check_output_path(rt_path, "--out")  # before the minutes of export, not after them
        if problem:
            print(f"sparseposer-export: {problem}", file=sys.stderr)
            return 2
        interrupted = _Interrupted()
        try:
            with interrupted:
                res = export_model(loaded, out, dynamic_batch=args.dynamic_batch, opset=args.opset or DEFAULT_OPSET,
                                   last_only=not args.full_window, phases=args.phases, reach=not args.no_reach,
                                   smoothing=not args.no_smoothing)
        except BaseException as e:
            if interrupted.seen or isinstance(e, KeyboardInterrupt):  # (torch's exporter may wrap the interrupt)
                print(f"sparseposer-export: interrupted; {out} was not changed", file=sys.stderr)
                return 130
            if isinstance(e, OSError):  # a folder that cannot be written, a full disk: the pair there is as it was
                print(f"sparseposer-export: cannot write {e.filename or out} ({e.strerror or e}); the model there "
                      "was not changed", file=sys.stderr)
                return 2
            if isinstance(e, (RuntimeError, ValueError)):
                print(f"sparseposer-export: {first_line(e)}", file=sys.stderr)
                return 1
            raise
        for p in res.files:
            print(f"wrote {p} ({p.stat().st_size / 1e6:.2f} MB)")
        print("parity vs torch eager (max abs DQ error): "
              + ", ".join(f"{k} {v:.2e}" for k, v in res.parity.items()))
        rt_path, st_path = res.realtime, res.static
    if args.bench:
        result = run_bench(loaded, rt_path, st_path, iterations=args.iterations, warmup=args.warmup)
        print(format_table(result))
        if args.json:
            write_json(result, args.json)
            print(f"wrote {args.json}")
    return 0


class _Interrupted:
    """Ctrl+C during the export, noted: torch's exporter can turn the KeyboardInterrupt it catches into an
    error of its own, which must still read as an interruption."""

    def __init__(self) -> None:
        self.seen = False
        self._old = None

    def _handler(self, signum, frame) -> None:
        self.seen = True
        raise KeyboardInterrupt

    def __enter__(self) -> "_Interrupted":
        try:
            self._old = signal.signal(signal.SIGINT, self._handler)
        except ValueError:  # not the main thread: no handler of ours
            self._old = None
        return self

    def __exit__(self, *exc) -> None:
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)


if __name__ == "__main__":
    sys.exit(main())
