"""One daemon session as the ``run``, ``demo`` and ``bench`` commands assemble it.

The pieces they share: the engine, the opened backend, the outputs, the calibration (from
its file, or measured in memory on the stream's T-pose), the daemon wired from them, a
clean stop on SIGINT / SIGTERM, and the closing statistics (printed, and written as JSON
with ``--stats-json``). A problem the user can fix is raised as a one-line
:class:`~tracker_daemon.app.errors.UserError`.
"""
from __future__ import annotations

import logging
import os
import signal
import threading
from pathlib import Path
from typing import Any, Callable

import numpy as np

from calibration.apply import Calibration
from calibration.errors import CalibrationError
from calibration.file import load_calibration
from calibration.session import CalibrationSession, SessionConfig
from tracker_daemon.app.config import DEFAULT_MODEL, ENGINES, ConfigError, DaemonConfig
from tracker_daemon.app.errors import UserError
from tracker_daemon.app.status import StatusLine, format_summary
from tracker_daemon.backends.base import DeviceBackend
from tracker_daemon.backends.factory import make_backend
from tracker_daemon.daemon import Daemon, TickResult
from tracker_daemon.engines.base import PoseEngine
from tracker_daemon.engines.ik_engine import IKPoseEngine
from tracker_daemon.engines.onnx_engine import EngineError, OnnxPoseEngine
from tracker_daemon.engines.smoothing import DEFAULT_SMOOTHING
from tracker_daemon.files.destination_lock import claim_destinations
from tracker_daemon.kinematics.skeleton import SPARSE_JOINTS
from tracker_daemon.outputs import Output, make_output
from tracker_daemon.outputs.avatar import load_avatar
from tracker_daemon.outputs.bvh_recorder import BVHRecorder
from tracker_daemon.pacer import WindowsTimer
from tracker_daemon.paths import EXAMPLES_DIR
from tracker_daemon.stats import write_json_atomic
from tracker_daemon.tracking.gate import GateLimits
from tracker_daemon.view import start_view

log = logging.getLogger(__name__)

DEMO_LOG = "varied.jsonl.gz"  # the bundled example demo and bench replay by default


def say(msg: str, quiet: bool = False) -> None:
    """A line for the user on stdout (not a log record), unless ``quiet``."""
    if not quiet:
        print(msg, flush=True)


def example_log(name: str = DEMO_LOG) -> Path:
    for base in (EXAMPLES_DIR, Path.cwd() / "examples"):
        p = base / name
        if p.exists():
            return p
    raise UserError(f"the example pose log {name} is not there (looked in {EXAMPLES_DIR}); pass --log FILE")


def replay_log(path: str | None) -> Path:
    """The pose log a replaying command was given, or the bundled example."""
    return Path(path) if path else example_log()


def make_engine(kind: str, model: str | Path | None = None, threads: int = 1,
                smoothing: float = DEFAULT_SMOOTHING) -> PoseEngine:
    """The pose engine: ``onnx`` (SparsePoser through onnxruntime) or ``ik`` (analytic IK baseline)."""
    if kind == "ik":
        return IKPoseEngine()
    if kind != "onnx":
        raise UserError(f"unknown engine {kind!r} (engines: {', '.join(ENGINES)})")
    cores = os.cpu_count() or 1
    if threads > cores:
        # More intra-op threads than cores only makes them wait for each other (and for the game).
        log.warning("--threads %d is more than this machine's %d cores: using %d", threads, cores, cores)
        threads = cores
    path = Path(model) if model else DEFAULT_MODEL
    if not path.exists():
        raise UserError(f"no ONNX model at {path}: pass --model PATH (a folder from sparseposer-export), "
                        f"or use --engine ik for the analytic IK baseline")
    try:
        return OnnxPoseEngine(path, threads=threads, smoothing=smoothing)
    except ImportError as e:
        raise UserError(f"onnxruntime is not installed ({e}); pip install onnxruntime, or use --engine ik") from None
    except EngineError as e:  # one line naming the file (MetadataError is a ValueError: one line too)
        raise UserError(f"{e} (or use --engine ik)") from None


def backend_for(cfg: DaemonConfig) -> DeviceBackend:
    """The configured backend (unopened): live SteamVR, or the replay of ``cfg.log``."""
    return make_backend(cfg.backend, cfg.log, realtime=cfg.realtime, loop=cfg.loop, on_error="skip")


def open_backend(backend: DeviceBackend) -> None:
    try:
        backend.open()
    except RuntimeError as e:  # SteamVRUnavailable: one line, what to start or how to replay
        raise UserError(str(e)) from None


def make_outputs(cfg: DaemonConfig, calibration: Calibration | None = None) -> list[Output]:
    outs = []
    avatars: dict[str, Any] = {}
    for i, o in enumerate(cfg.outputs):
        opts = dict(o.options)
        try:
            if o.kind == "vmc":
                vmc_options(opts, cfg, calibration, avatars)
            outs.append(make_output(o.kind, o.host, o.port, **opts))
        except (TypeError, ValueError) as e:
            where = f"{cfg.source}: " if cfg.source else ""
            raise ConfigError(f"{where}outputs[{i}] ({o.kind}): {e}") from None
    return outs


def vmc_options(opts: dict[str, Any], cfg: DaemonConfig, calibration: Calibration | None,
                avatars: dict[str, Any]) -> None:
    """A VMC output's avatar (``--avatar``, read once) and the user's standing hip height (the
    calibration T-pose's), which the default bone positions split the hips' translation by."""
    path = opts.get("avatar", cfg.avatar)
    if isinstance(path, str):
        if path not in avatars:
            avatars[path] = load_avatar(path)  # AvatarError: one line naming the file
        opts["avatar"] = avatars[path]
    if calibration is not None and "hips_height" not in opts:
        opts["hips_height"] = float(calibration.tpose_joints()[0][0, 1])


def load_user_calibration(path: str | Path) -> Calibration:
    return load_calibration(path)  # CalibrationFileError (ValueError): one line, says how to make one


def calibrate_from_stream(backend: DeviceBackend, height: float | None = None,
                          report: Callable[[str], None] | None = None) -> tuple[Calibration, int]:
    """Walk-In-Avatar calibration in memory (``calibration.session``): poll until a trigger
    press, average the half second around it (the user standing in a T-pose), solve.
    Returns the :class:`calibration.apply.Calibration` and the number of frames consumed."""
    realtime = bool(getattr(backend, "realtime", True))  # a live or real-time source: do not spin on it
    session = CalibrationSession(backend, SessionConfig(enter=False, height=height,
                                                        poll_interval_s=0.004 if realtime else 0.0),
                                 report=report or (lambda s: log.info("calibration: %s", s)))
    try:
        with WindowsTimer():  # its short sleeps between polls: 1 ms, not Windows' 15.6 ms
            result = session.run()
    except CalibrationError as e:
        raise UserError(f"calibration failed: {e}") from None
    for w in result.warnings:
        log.warning("calibration: %s", w)
    return result.to_calibration(), session.frames_read


def check_rate_matches_model(engine: PoseEngine, rate_hz: float, source: str = "") -> None:
    model_fps = getattr(getattr(engine, "metadata", None), "fps", None)
    if model_fps is not None and abs(float(model_fps) - float(rate_hz)) > 1e-6:
        # The window would hold frames at another rate than the model was trained on.
        where = f"{source}: " if source else ""
        raise UserError(f"{where}rate_hz {rate_hz:g} differs from the model's frame rate {float(model_fps):g} Hz: "
                        f"run at --rate {float(model_fps):g}")


def build_daemon(cfg: DaemonConfig, calibration: Calibration, backend: DeviceBackend | None = None,
                 status: StatusLine | None = None, on_tick: Callable[[TickResult], None] | None = None,
                 engine: PoseEngine | None = None) -> tuple[Daemon, BVHRecorder | None]:
    """The daemon ``cfg`` describes, with its BVH recorder when ``cfg.bvh_out`` asks for one."""
    backend = backend if backend is not None else backend_for(cfg)
    engine = engine if engine is not None else make_engine(cfg.engine, cfg.model, cfg.threads, cfg.engine_smoothing)
    check_rate_matches_model(engine, cfg.rate_hz, cfg.source)
    outputs = make_outputs(cfg, calibration)
    view = None
    if cfg.view:  # the live view: an output, fed the whole tick (devices too) through on_tick
        view = start_view(cfg.view_port)
        say(f"live view on {view.url} (open it in a browser)", cfg.quiet)
        outputs.append(view)
        on_tick = view.tick_callback(on_tick)
    recorder = BVHRecorder() if cfg.bvh_out else None
    paced = cfg.backend != "replay" or cfg.realtime
    d = Daemon(backend, calibration, engine, outputs, rate_hz=cfg.rate_hz, hold_s=cfg.hold_s,
               resume_blend_frames=cfg.resume_blend_frames, lost_policy=cfg.lost_policy, paced=paced,
               gate_limits=GateLimits(room_m=cfg.room_m, max_speed_m_s=cfg.max_device_speed_m_s,
                                      body_reach_m=cfg.body_reach_m), reach=cfg.reach,
               calibration_hold=cfg.calibration_hold, status=status, recorder=recorder, on_tick=on_tick)
    if view is not None:
        view.attach(d)
    check_engine_answers(d, cfg)
    # Held (the files stay open) until the process ends; the OS lets go however it ends.
    d.resources.extend(claim_destinations([o.destination or "" for o in outputs]))
    return d, recorder


def check_engine_answers(daemon: Daemon, cfg: DaemonConfig) -> None:
    """A model whose graph answers NaN or inf on the calibrated T-pose is refused at start-up
    (broken weights stream nothing, for ever)."""
    tp, tq = daemon.calibration.tpose_joints()
    w = max(int(getattr(daemon.engine, "window", 64)), 1)
    wp = np.broadcast_to(tp[SPARSE_JOINTS], (w, len(SPARSE_JOINTS), 3)).copy()
    wq = np.broadcast_to(tq[SPARSE_JOINTS], (w, len(SPARSE_JOINTS), 4)).copy()
    try:
        local = np.asarray(daemon.engine.infer(wp, wq), dtype=float)
    except Exception as e:  # noqa: BLE001 - any failure of a model is the user's model's
        first = (str(e).splitlines() or [""])[0]
        raise UserError(f"{cfg.model}: the model fails on a T-pose ({type(e).__name__}: {first})") from None
    if not np.all(np.isfinite(local)):
        raise UserError(f"{cfg.model}: the model answers non-finite values (NaN or inf) on a T-pose: its weights "
                        "are broken; export it again, or run with --engine ik")


def destinations(cfg: DaemonConfig) -> str:
    """Where the body is streamed, for the opening line."""
    return ", ".join(o.describe() for o in cfg.outputs) or "nothing"


# Windows' console control events after whose handler the process is ended (the console window closed, the
# user logging off, the machine shutting down): Windows waits about 5 s for the handler, then kills the process.
CONSOLE_ENDING_EVENTS = {2: "CTRL_CLOSE_EVENT", 5: "CTRL_LOGOFF_EVENT", 6: "CTRL_SHUTDOWN_EVENT"}
CONSOLE_GRACE_S = 4.5


class SignalStop:
    """SIGINT / SIGTERM (and Ctrl+Break on Windows, SIGHUP elsewhere) -> a clean stop of the loop; restored on exit.

    On Windows the console window closing (or a logoff, a shutdown) stops the loop too, and holds the process
    until the ``with`` block has finished (at most ``CONSOLE_GRACE_S``): the statistics, the BVH and a
    recording are written before Windows ends it. (Python's own SIGBREAK handler only sets a flag, and the
    process is gone before the flag is read.) So a command writes its files inside the block."""

    def __init__(self, stop: Callable[[], None]) -> None:
        self.stop = stop
        self.received: str | None = None
        self._old: dict[int, Any] = {}
        self._finished = threading.Event()
        self._console: tuple[Any, Any] | None = None  # (kernel32, the registered routine) on Windows

    def _handler(self, signum: int, _frame: Any) -> None:
        name = signal.Signals(signum).name
        if self.received is not None:
            if name in ("SIGINT", "SIGBREAK"):  # a second Ctrl+C: stop now
                raise KeyboardInterrupt
            return  # a SIGTERM or SIGHUP again (a closing terminal sends more than one): stopping already
        self.received = name
        if name == "SIGHUP":
            _leave_the_terminal()
        self.stop()

    def console_event(self, event: int) -> bool:
        """Windows' console control handler (called on a thread of its own): True for the events that end
        the process, after stopping the loop and waiting for the block to finish; False for the others
        (Ctrl+C, Ctrl+Break), which go on to the signal handlers."""
        name = CONSOLE_ENDING_EVENTS.get(int(event))
        if name is None:
            return False
        if self.received is None:
            self.received = name
        self.stop()
        self._finished.wait(CONSOLE_GRACE_S)
        return True

    def __enter__(self) -> "SignalStop":
        self._finished.clear()
        if threading.current_thread() is not threading.main_thread():
            return self
        sigs = [signal.SIGINT, signal.SIGTERM]
        if hasattr(signal, "SIGBREAK"):
            sigs.append(signal.SIGBREAK)  # type: ignore[attr-defined]
        # POSIX: the terminal closed (by default it ends the process, files unwritten); not under nohup
        if hasattr(signal, "SIGHUP") and signal.getsignal(signal.SIGHUP) is not signal.SIG_IGN:
            sigs.append(signal.SIGHUP)
        for s in sigs:
            try:
                self._old[s] = signal.signal(s, self._handler)
            except (ValueError, OSError):
                pass
        if os.name == "nt":
            self._watch_console()
        return self

    def _watch_console(self) -> None:
        try:
            import ctypes

            kernel32 = ctypes.WinDLL("kernel32")  # type: ignore[attr-defined]
            routine = ctypes.WINFUNCTYPE(ctypes.c_int, ctypes.c_uint)(  # type: ignore[attr-defined]
                lambda event: int(self.console_event(event)))
            if kernel32.SetConsoleCtrlHandler(routine, True):
                self._console = (kernel32, routine)  # (the routine must outlive its registration)
        except (OSError, AttributeError) as e:
            log.debug("no console control handler: %s", e)

    def __exit__(self, *exc: Any) -> None:
        self._finished.set()  # a console handler waiting for the block lets Windows end the process now
        if self._console is not None:
            kernel32, routine = self._console
            try:
                kernel32.SetConsoleCtrlHandler(routine, False)
            except (OSError, AttributeError):
                pass
            self._console = None
        for s, h in self._old.items():
            try:
                signal.signal(s, h)
            except (ValueError, OSError):
                pass
        self._old.clear()


def _leave_the_terminal() -> None:
    """After SIGHUP: what still goes to the closed terminal goes nowhere instead (a write there fails with EIO,
    and the summary printed before ``--stats-json`` would end the finish). Redirected output stays."""
    try:
        null = os.open(os.devnull, os.O_WRONLY)
    except OSError:
        return
    for fd in (1, 2):
        try:
            if os.isatty(fd):
                os.dup2(null, fd)
        except OSError:
            pass
    os.close(null)


def finish(daemon: Daemon, cfg: DaemonConfig, recorder: BVHRecorder | None, extra: dict | None = None,
           quiet: bool = False) -> dict:
    """The closing statistics: the BVH written (``--bvh-out``), the JSON (``--stats-json``), the summary
    printed. A BVH that cannot be written is logged; the statistics are still written and printed."""
    summary = daemon.summary()
    if extra:
        summary.update(extra)
    if recorder is not None and cfg.bvh_out:
        try:
            p = recorder.write(cfg.bvh_out, cfg.rate_hz)
        except OSError as e:
            log.error("cannot write %s (%s)", cfg.bvh_out, e.strerror or e)
            p = None
        if p is not None:
            summary["bvh_out"] = str(p)
            summary["bvh_frames"] = len(recorder)
    # The statistics are printed before the JSON is written: a write that fails loses nothing.
    say(format_summary(summary), quiet)
    if summary.get("bvh_out"):
        say(f"wrote {summary['bvh_out']} ({summary['bvh_frames']} frames)", quiet)
    if cfg.stats_json:
        try:
            write_json_atomic(cfg.stats_json, summary)
        except OSError as e:
            raise UserError(f"cannot write the statistics to {cfg.stats_json} ({e.strerror or e}); "
                            "they are printed above") from None
        say(f"wrote {cfg.stats_json}", quiet)
    return summary
