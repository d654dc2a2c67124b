"""The real-time loop: devices -> calibration -> tracking-loss policy -> ring buffer -> engine -> outputs.

One tick (:meth:`Daemon.step`):

1. poll the backend (a :class:`~tracker_daemon.backends.base.FrameSample`);
2. apply the calibration (joint = device x offset) -> the six sparse joints;
3. the tracking-loss policy (:mod:`tracker_daemon.tracking.state`);
4. push them into the 64-frame ring buffer (:mod:`tracker_daemon.tracking.ring_buffer`);
5. the pose engine: the window -> local rotations of the current frame; while the user still
   stands in the calibration T-pose, that pose (:mod:`tracker_daemon.tracking.calibration_hold`);
   then the reach step (:mod:`tracker_daemon.engines.reach`), in the engine's graph; where the tracking
   state or the hold changes the engine's pose, the graph does those too (format 6: still one call);
   with an older graph, from the changed pose through the shipped reach graph
   (:mod:`tracker_daemon.engines.reach_session`), or numpy's step where that graph is not usable;
6. build the :class:`BodyFrame`: root (Hips) position from the pelvis sensor,
   world transforms by FK with the calibrated offsets, the head from the HMD;
7. validate it (finite, unit quaternions, sane positions; a bad one is never
   sent: the last good frame goes instead) and send it to every output;
8. then, the tick's clock read, the backend's work for the next poll (``prefetch``: the replay
   decodes its next frames while the core is still warm, so that its poll is a device's).

Scheduling: :mod:`tracker_daemon.pacer`.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol, Sequence

import numpy as np

from calibration.apply import Calibration
from tracker_daemon.backends.base import DeviceBackend, FrameSample
from tracker_daemon.engines.base import PoseEngine
from tracker_daemon.engines.reach import ReachStep
from tracker_daemon.engines.reach_session import ReachSession, open_reach_session
from tracker_daemon.kinematics.fk import forward_kinematics_frame, local_from_global
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS, SPARSE_JOINTS
from tracker_daemon.outputs.base import BodyFrame, Output
from tracker_daemon.outputs.bvh_recorder import BVHRecorder
from tracker_daemon.pacer import Pacer, WindowsTimer
from tracker_daemon.paths import REACH_GRAPH
from tracker_daemon.stats import TickStats
from tracker_daemon.tracking import gate
from tracker_daemon.tracking.calibration_hold import CalibrationHold
from tracker_daemon.tracking.gate import GateLimits
from tracker_daemon.tracking.ring_buffer import SparseRingBuffer
from tracker_daemon.tracking.role_check import RoleCheck
from tracker_daemon.tracking.sensors import HEAD, LossPolicy, TrackingStatus
from tracker_daemon.tracking.state import TrackingState

log = logging.getLogger(__name__)

# Nothing farther from the origin reaches the wire (the gate already refuses device poses outside
# its room bound, 30 m by default; this is the last line, for every output and the VRChat head).
MAX_ABS_POSITION_M = 100.0


# --------------------------------------------------------------------------- frames


class StatusSink(Protocol):
    """Where the loop reports its live state (the terminal line, :mod:`tracker_daemon.app.status`)."""

    def update(self, stats: TickStats, devices: dict[str, str]) -> None: ...

    def clear(self) -> None: ...



def validate_frame(frame: BodyFrame) -> str | None:
    """None if the frame may go on the wire, else why not."""
    if not frame.numbers_finite():  # (one test for all, which the outputs' own reuses; then which)
        if not math.isfinite(frame.t):
            return "time not finite"
        if not frame.is_finite():  # (BodyFrame.is_finite: every array of the frame)
            return "not finite"
        if frame.head_position is not None and not np.all(np.isfinite(frame.head_position)):
            return "head position not finite"
        if frame.head_rotation is not None and not np.all(np.isfinite(frame.head_rotation)):
            return "head rotation not finite"
        return "offsets not finite"
    q = np.asarray(frame.local_rotations, dtype=float)
    n = np.sqrt(np.add.reduce(q * q, axis=-1))  # (np.linalg.norm's arithmetic)
    if _beyond(n - 1.0, 1e-3):
        return "rotations not unit quaternions"
    if _beyond(frame.world_positions, MAX_ABS_POSITION_M) or _beyond(frame.root_position, MAX_ABS_POSITION_M):
        return "positions out of range"
    if frame.head_position is not None and _beyond(frame.head_position, MAX_ABS_POSITION_M):
        return "head position out of range"
    return None


def _unit_rows(q: np.ndarray) -> bool:
    """Every row finite and far from zero length (a degenerate solve gives zeros, not NaN)."""
    n = np.einsum("ij,ij->i", q, q)
    return bool(np.isfinite(n).all() and n.min() > 1e-12)


def _beyond(a: np.ndarray, limit: float) -> bool:
    """Some |value| > limit (the values are finite: the largest one tells)."""
    a = np.abs(a)
    return a.size > 0 and bool(a.max() > limit)


@dataclass
class TickResult:
    sample: FrameSample
    frame: BodyFrame | None  # what was sent (None: nothing valid yet)
    tick_ms: float
    graph_ms: float  # the engine's own compute, as it times it (onnx: the session.run; ik: the solve)


class Daemon:
    """Wires a backend, a calibration, an engine and outputs into ticks."""

    def __init__(
        self,
        backend: DeviceBackend,
        calibration: Calibration,
        engine: PoseEngine,
        outputs: Sequence[Output],
        rate_hz: float = 60.0,
        hold_s: float = 0.5,
        resume_blend_frames: int = 10,
        lost_policy: LossPolicy | str = LossPolicy.FOLLOW,
        paced: bool = True,
        status: StatusSink | None = None,
        recorder: BVHRecorder | None = None,
        on_tick: Callable[[TickResult], None] | None = None,
        lost_smoothing: float = 0.25,
        gate_limits: GateLimits | None = None,
        reach: bool = True,
        calibration_hold: bool = True,
        reach_graph: str | Path | None = REACH_GRAPH,
    ) -> None:
        self.backend = backend
        # a backend's work for the next tick that can be done once this one has sent (the replay decodes its
        # next frames): after the tick's clock, while the core is still warm from it
        self._prefetch: Callable[[], None] | None = getattr(backend, "prefetch", None)
        self.engine = engine
        self.outputs = list(outputs)
        self.rate_hz = float(rate_hz)
        self.paced = paced
        self.status = status
        self.recorder = recorder
        self.on_tick = on_tick
        self.hold_s = hold_s
        self.resume_blend_frames = resume_blend_frames
        self.lost_policy = LossPolicy(lost_policy)
        self.lost_smoothing = float(lost_smoothing)
        self.gate_limits = gate_limits
        self.use_reach = bool(reach)
        # the calibration pose while the user stands in it: part of the product's chain, like the reach
        # (reach off is the paper's chain: the network's pose throughout)
        self.use_calibration_hold = bool(calibration_hold) and self.use_reach
        # The reach from a pose the tracking state or the hold changed (the engine's graph reached from its
        # own): one session.run of the shipped reach graph, ~0.4 ms, where numpy's step costs ~2 ms (4 ms
        # paced); those ticks (a device lost or coming back, the calibration pose) were the slowest.
        self._reach_graph: ReachSession | None = open_reach_session(reach_graph) if self.use_reach else None
        self.stats = TickStats(rate_hz=self.rate_hz)
        self.tick_end = 0.0  # time.perf_counter() at the end of the last tick
        self.stop_event = threading.Event()
        self.ring = SparseRingBuffer(max(int(getattr(engine, "window", 64)), 1))
        self._last_good: BodyFrame | None = None
        self._last_local: np.ndarray | None = None
        self._bad_reported: set[str] = set()
        self._reported_lost = False
        self.resources: list = []  # released by close() (e.g. the destination locks of the app)
        self.set_calibration(calibration)

    # -- calibration
    def set_calibration(self, calibration: Calibration) -> None:
        """Use a (new) calibration: the skeleton goes to the engine, the history starts over."""
        self.calibration = calibration
        calibration.reset()
        self.offsets = np.asarray(calibration.skeleton.offsets, dtype=float)
        self.engine.set_skeleton(self.offsets)
        tp, tq = calibration.tpose_joints()
        self.tracking = TrackingState(
            hold_s=self.hold_s, blend_frames=self.resume_blend_frames, policy=self.lost_policy,
            rest_positions=tp[SPARSE_JOINTS], rest_rotations=tq[SPARSE_JOINTS],
            serials=calibration.serials_in_sensor_order(), lost_smoothing=self.lost_smoothing,
            gate_limits=self.gate_limits,
        )
        self.role_check = RoleCheck(rate_hz=self.rate_hz)
        self.reach = ReachStep(self.offsets) if self.use_reach else None
        self.reach_after: ReachSession | None = None  # the reach graph for the steadied poses (None: numpy's)
        if self.reach is not None and self._reach_graph is not None:
            if self._reach_graph.settings == self.reach.settings():
                self.reach_after = self._reach_graph
                self.reach_after.set_offsets(self.offsets)
            else:
                log.debug("%s solves with other settings than this version's reach: numpy's step instead",
                          self._reach_graph.path)
        self.hold = CalibrationHold(tp[SPARSE_JOINTS], local_from_global(tq, PARENTS)) \
            if self.use_calibration_hold else None
        # An engine whose graph solves the reach with these very settings is handed the weights
        # (one session.run a tick); any other runs the numpy solve after it.
        self.reach_in_graph = self.reach is not None and getattr(self.engine, "reach_settings", None) == \
            self.reach.settings()
        self._check_reach_graph()
        # the engine's graph steadies and holds the pose before its reach too (format 6): every tick one call
        self.pulls_in_graph = self.reach_in_graph and bool(getattr(self.engine, "pulls_in_graph", False))
        self.reach_graph_ticks = 0  # ticks sent with the engine graph's reach
        self.pulled_ticks = 0  # of those, ticks whose pose the graph steadied or held before it
        self.reach_after_ticks = 0  # ticks reached from a steadied pose through the reach graph (not numpy)
        self.ring.reset()
        self._last_good = None
        self._last_local = None

    # -- one tick
    def step(self, t_start: float | None = None) -> TickResult | None:
        """Poll, reconstruct, send. None when the source has ended. ``t_start``: when the tick began, on
        ``time.perf_counter`` (the loop passes the pacer's reading): one clock read per tick, at its end."""
        if t_start is None:
            t_start = time.perf_counter()
        sample = self.backend.poll()
        if sample is None:
            return None
        sj = self.calibration.apply(sample)
        fed_p, fed_q = self.tracking.update(sj.t, sj.positions, sj.rotations, sj.valid, sj.device_rotations)
        lost = self.tracking.any_lost
        if lost != self._reported_lost:  # VMC's /VMC/Ext/OK tracking status follows the devices
            self._reported_lost = lost
            for out in self.outputs:
                out.set_state(tracking=not lost)
        ok = np.fromiter((s == TrackingStatus.OK for s in self.tracking.states), bool, len(fed_p))
        if not self.role_check.done:
            self.role_check.feed(fed_p, fed_q, bool(ok.all()))
        self.ring.push(fed_p, fed_q)
        wp, wq = self.ring.window()
        weight = reached = None
        if self.reach is not None:  # the easing weights, per sensor, from who is tracking now
            weight = self.reach.update(ok)
        held = self.hold is not None and self.hold.update(fed_p, bool(ok.all())) > 0.0
        pulled = False  # the graph steadied and held the pose itself, with these weights
        steady_w = None
        try:
            # the network and the reach (on the window's last frame: fed_p, fed_q) in one call; where the
            # pose changes before the reach (the tracking state steadies it, or the calibration pose
            # holds), in that call too if the graph does those (format 6), else the reach after it
            if self.reach_in_graph and not held and not self.tracking.may_steady(self._last_local):
                local, reached = self.engine.infer_reach(wp, wq, weight)
            elif self.reach_in_graph and self.pulls_in_graph:
                steady_w = self.tracking.steady_weights(self._last_local)
                local, reached = self.engine.infer_reach(
                    wp, wq, weight, steady=None if steady_w is None else (self._last_local, steady_w),
                    hold=(self.hold.rest_local, self.hold.joint_weights()) if held else None)
                pulled = True
            else:
                local = self.engine.infer(wp, wq)
            local = np.asarray(local, dtype=float)
            graph_ms = float(getattr(self.engine, "last_ms", 0.0))  # the engine times its own call
        except Exception as e:  # an engine failure must not stop the avatar
            first = (str(e).splitlines() or [""])[0]  # onnxruntime's messages span lines
            self._report_bad("engine", f"pose engine failed ({type(e).__name__}: {first}); holding the last pose")
            local = None
            graph_ms = 0.0
        intact = False
        if local is not None:
            local, intact = self._clean_local(local)
        if local is not None:
            try:
                if pulled:  # the graph steadied and held the pose itself: its reach serves, unless rows were mended
                    serves = intact and _unit_rows(reached)
                    steadied = local
                    if not serves:  # then the same steps here, and the reach from their pose
                        if steady_w is not None:
                            steadied = self.tracking.apply_steady(local, self._last_local, steady_w)
                        if held:
                            steadied = self.hold.apply(steadied)
                else:
                    steadied = self.tracking.steady(local, self._last_local)
                    if held:
                        steadied = self.hold.apply(steadied)
                    # the graph reached from the network's pose itself: right whenever steady left it as it was
                    # (every sensor tracking and let go)
                    serves = reached is not None and intact and \
                        (steadied is local or np.array_equal(steadied, local)) and _unit_rows(reached)
                if self.reach is None:
                    local = steadied
                elif serves:
                    local = reached / np.linalg.norm(reached, axis=-1, keepdims=True)
                    self.reach_graph_ticks += 1
                    self.pulled_ticks += pulled
                else:  # hands, feet and head exactly where their devices are, from the steadied pose
                    local = self._reach_from(steadied, fed_p, fed_q, weight)
            except Exception as e:  # the body must not stop on a numerical corner case: the last good pose
                self._report_bad("post", f"the reach step failed ({type(e).__name__}: {e}); holding the last pose")
                local = None
        if local is not None and self._last_local is not None:
            # one hemisphere from tick to tick (quat.align_hemisphere), whichever path made this pose:
            # a receiver that interpolates quaternions must not see q turn into -q
            local = local * np.where(np.einsum("ij,ij->i", local, self._last_local) < 0.0, -1.0, 1.0)[:, None]

        frame: BodyFrame | None
        if local is None:
            frame = self._resend(sample.t)
        elif self.tracking.freeze_output and self._last_good is not None:
            frame = self._resend(sample.t)
            self.stats.frozen_frames += 1
        else:
            frame = self.build_frame(sample.t, local, fed_p, fed_q)
            why = validate_frame(frame)
            if why is not None:
                self.stats.dropped_frames += 1
                self._report_bad("frame", f"a reconstructed frame was {why}: sending the last good one instead")
                frame = self._resend(sample.t)
            else:
                self._last_good = frame
                self._last_local = local
        if frame is not None:
            for out in self.outputs:
                out.send(frame)
            if self.recorder is not None:
                self.recorder.add(frame)
        self.tick_end = t_end = time.perf_counter()
        tick_ms = (t_end - t_start) * 1000.0
        self.stats.add_tick(tick_ms, graph_ms, now=t_end)
        res = TickResult(sample, frame, tick_ms, graph_ms)
        if self._prefetch is not None:
            self._prefetch()
        if self.on_tick is not None:
            self.on_tick(res)
        return res

    def _reach_from(self, local: np.ndarray, fed_p: np.ndarray, fed_q: np.ndarray, weight: np.ndarray) -> np.ndarray:
        """The reach step from ``local`` (not the engine's own pose): the reach graph where it is usable and
        answers unit rows, numpy's :class:`ReachStep` otherwise (the same body, to well under a micrometre)."""
        if self.reach_after is not None:
            try:
                reached = self.reach_after.solve(local, fed_p, fed_q, weight)
            except Exception as e:  # onnxruntime's own types: numpy's step then, the same body
                first = (str(e).splitlines() or [""])[0]
                self._report_bad("reach_after", f"{self.reach_after.path}: the reach graph failed ({type(e).__name__}: "
                                 f"{first}); numpy's reach step instead")
            else:
                if _unit_rows(reached):
                    self.reach_after_ticks += 1
                    return reached / np.linalg.norm(reached, axis=-1, keepdims=True)
        return self.reach.solve(local, fed_p[0], fed_p, fed_q, weight)

    def _check_reach_graph(self) -> None:
        """A graph that solves the reach with other settings (exported before the reach step changed) is
        not handed the solve: the numpy step runs after it, the same body at a dearer tick. Say so, once."""
        graph = getattr(self.engine, "reach_settings", None)
        if self.reach is None or graph is None or self.reach_in_graph:
            return
        want = self.reach.settings()
        key = next(k for k in sorted(set(graph) | set(want)) if graph.get(k) != want.get(k))
        where = getattr(self.engine, "path", None) or getattr(self.engine, "reach_path", None) or "the engine"
        self._report_bad("reach_settings", f"{where}: its graph's reach step has {key} {graph.get(key)!r}, this "
                         f"version's {want.get(key)!r}; the reach runs in numpy after it instead (the same body, a "
                         f"dearer tick): re-export it (sparseposer-export; the IK engine's: --reach-graph)")

    def _report_bad(self, key: str, msg: str) -> None:
        if key not in self._bad_reported:
            self._bad_reported.add(key)
            log.warning("%s (reported once)", msg)
        else:
            log.debug("%s", msg)

    def _clean_local(self, local: np.ndarray) -> tuple[np.ndarray | None, bool]:
        """The engine's rotations normalised, bad rows replaced by the last good ones (None: nothing
        to send), and whether they came intact (nothing replaced)."""
        if local.shape != (len(JOINT_NAMES), 4):
            self._report_bad("shape", f"pose engine answered shape {local.shape}, expected ({len(JOINT_NAMES)}, 4)")
            return None, False
        n = np.sqrt(np.add.reduce(local * local, axis=-1))  # (np.linalg.norm's arithmetic)
        if n.min() >= 1e-6 and math.isfinite(n.max()):  # (a row with NaN or inf has a norm that is not)
            return local / n[:, None], True
        bad = ~gate.finite_rows(local)
        bad |= n < 1e-6
        if np.any(bad):
            self.stats.dropped_frames += 1
            if self._last_local is None:
                self._report_bad("engine_nan_first", "pose engine answered non-finite rotations and there is no "
                                 "earlier answer to use: nothing is sent until it answers finite ones")
                return None, False
            self._report_bad("engine_nan", "pose engine answered non-finite rotations: using the last good ones")
            local = np.where(bad[:, None], self._last_local, local)
            n = np.linalg.norm(local, axis=-1)
            return local / n[:, None], False
        return local / n[:, None], True

    def _resend(self, t: float) -> BodyFrame | None:
        g = self._last_good
        if g is None:
            return None
        return BodyFrame(t=t, local_rotations=g.local_rotations, root_position=g.root_position, offsets=g.offsets,
                         world_positions=g.world_positions, world_rotations=g.world_rotations,
                         head_position=g.head_position, head_rotation=g.head_rotation)

    def build_frame(self, t: float, local: np.ndarray, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> BodyFrame:
        root = np.array(sparse_pos[0], dtype=float)
        wpos, wrot = forward_kinematics_frame(local, root, self.offsets)
        return BodyFrame(t=float(t), local_rotations=local, root_position=root, offsets=self.offsets,
                         world_positions=wpos, world_rotations=wrot,
                         head_position=np.array(sparse_pos[HEAD], dtype=float),
                         head_rotation=np.array(sparse_rot[HEAD], dtype=float))

    # -- the loop
    def stop(self) -> None:
        self.stop_event.set()

    def run(self, duration_s: float | None = None, max_ticks: int | None = None) -> TickStats:
        """Tick until stopped, the source ends, ``duration_s`` or ``max_ticks``. Returns the statistics."""
        stats = self.stats
        if stats.ticks == 0:
            stats.start()
        base_overruns, base_missed = stats.overruns, stats.missed_deadlines
        pacer = Pacer(self.rate_hz)
        mem_every = max(int(self.rate_hz), 1)
        with WindowsTimer():
            pacer.start()
            t_end = None if duration_s is None else pacer.t0 + duration_s
            n = 0
            tick_start = None
            while not self.stop_event.is_set():
                if self.paced:
                    late = pacer.wait()
                    tick_start = pacer.deadline() + late  # the time the pacer read as it woke
                    stats.late.add(late * 1000.0)
                res = self.step(tick_start)
                if res is None:
                    log.info("the device source has ended")
                    break
                n += 1
                tick_start = self.tick_end  # unpaced: a tick starts where the last one ended
                if self.paced:
                    pacer.finish()
                    stats.overruns = base_overruns + pacer.overruns
                    stats.missed_deadlines = base_missed + pacer.missed
                    stats.extra["pacer_probes"] = pacer.probes  # > 0: sleeps were seen to overshoot a period
                if n % mem_every == 0:  # once a second at the tick rate
                    stats.sample_memory()
                    stats.sample_cpu()
                if self.status is not None:
                    self.status.update(stats, self.tracking.summary())
                if max_ticks is not None and n >= max_ticks:
                    break
                if t_end is not None and self.tick_end >= t_end:
                    break
        if self.status is not None:
            self.status.clear()
        return stats

    def summary(self) -> dict:
        s = self.stats.summary()
        s.update(self.tracking.statistics())
        if self.role_check.message:
            s["role_warning"] = self.role_check.message
        skipped = getattr(self.backend, "skipped", None)
        if isinstance(skipped, int):
            s["skipped_log_lines"] = skipped
        invalid = getattr(self.backend, "invalid_poses", None)
        if isinstance(invalid, int):
            s["invalid_device_poses"] = invalid
        resyncs = getattr(self.backend, "time_resyncs", None)
        if isinstance(resyncs, int):
            s["time_resyncs"] = resyncs
        read_error = getattr(self.backend, "read_error", None)
        if read_error:
            s["read_error"] = str(read_error)
        outs = {}
        for i, out in enumerate(self.outputs):
            d = out.stats.as_dict()
            if out.destination is not None:
                d["destination"] = out.destination
            outs[f"{out.name}#{i}"] = d
        if outs:
            s["outputs"] = outs
        return s

    def close(self) -> None:
        for out in self.outputs:
            try:
                out.close()
            except Exception as e:  # closing must never hide the run's result
                log.debug("closing %s: %s", out, e)
        try:
            self.backend.close()
        except Exception as e:
            log.debug("closing the backend: %s", e)
        for r in self.resources:
            r.release()
        self.resources.clear()
