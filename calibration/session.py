"""The interactive calibration flow over any :class:`DeviceBackend`.

Stand in a T-pose; on a trigger press (any controller), Enter on the terminal,
or after ``countdown`` seconds, the devices are averaged over a short window
around that moment (``window_s``, centred on it). A user who moved gets the
next still window within ``max_wait_s``, else an error; live sessions then
wait for another press instead of giving up (``retry``).

Time is the frames' own clock (``FrameSample.t``), so a replayed log behaves
the same in fast mode as in real time.
"""
from __future__ import annotations

import logging
import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from calibration.devices import average_devices, tracked_samples
from calibration.errors import CalibrationError
from calibration.fit import CalibrationResult, solve
from calibration.roles import CALIBRATION_ORDER
from tracker_daemon.backends.base import DeviceBackend, FrameSample
from tracker_daemon.kinematics import quat
from tracker_daemon.tracking.sensors import BY_ROLE, DeviceClass

log = logging.getLogger(__name__)

TRIGGER_BUTTONS = ("Trigger",)


@dataclass
class SessionConfig:
    countdown: float | None = None  # seconds from the first frame; None: wait for a press
    enter: bool = True  # also accept Enter on the terminal (when stdin is a terminal)
    window_s: float = 0.5  # averaged stretch, centred on the trigger
    max_wait_s: float = 2.0  # after the trigger, how long a still window may be looked for
    max_motion_m: float = 0.04  # a device moving more than this (from its mean) is "moving"
    max_motion_deg: float = 10.0
    retry: bool = False  # after a failed attempt, report it and wait for the next trigger
    max_attempts: int = 5
    timeout_s: float | None = None  # give up waiting for a trigger after this long (frame clock)
    poll_interval_s: float = 0.0  # sleep between polls (live backends; 0 for fast replay)
    overrides: dict[str, str] = field(default_factory=dict)
    height: float | None = None
    arm_span: float | None = None
    force: bool = False
    # The pivot step (calibration/pivot.py): right after the still stretch, this long of nodding
    # and shaking the head and rolling the wrists, arms still out. 0 skips it.
    pivot_s: float = 2.5

    def __post_init__(self) -> None:
        def finite(name: str, lo: float, strict: bool, optional: bool = False) -> None:
            v = getattr(self, name)
            if v is None and optional:
                return
            ok = isinstance(v, (int, float)) and math.isfinite(v) and (v > lo if strict else v >= lo)
            if not ok:
                raise ValueError(f"SessionConfig.{name}: must be a number {'>' if strict else '>='} {lo:g}, found {v!r}")

        finite("window_s", 0.0, True)  # a zero window never ends the search for a still stretch
        finite("max_wait_s", 0.0, True)
        finite("pivot_s", 0.0, False)
        finite("poll_interval_s", 0.0, False)
        finite("countdown", 0.0, False, optional=True)
        finite("timeout_s", 0.0, True, optional=True)


class _EnterKey:
    """Enter on the terminal, read on a daemon thread (works on Windows too)."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="calibrate-enter")
        self._thread.start()

    def _run(self) -> None:
        try:
            while True:
                line = sys.stdin.readline()
                if not line:
                    return
                self.event.set()
        except (OSError, ValueError):
            return

    def pressed(self) -> bool:
        if self.event.is_set():
            self.event.clear()
            return True
        return False


def _trigger_in(frame: FrameSample) -> bool:
    classes = {d.index: d.device_class for d in frame.devices}
    for e in frame.events:
        if e.pressed and e.button in TRIGGER_BUTTONS and classes.get(e.device_index, DeviceClass.CONTROLLER) == DeviceClass.CONTROLLER:
            return True
    return False


def _device_summary(frame: FrameSample) -> str:
    n = {c: 0 for c in (DeviceClass.HMD, DeviceClass.CONTROLLER, DeviceClass.TRACKER)}
    for d in frame.devices:
        if d.ok and d.device_class in n:
            n[d.device_class] += 1
    return (f"{n[DeviceClass.HMD]} headset, {n[DeviceClass.CONTROLLER]} controllers, "
            f"{n[DeviceClass.TRACKER]} trackers")


class CalibrationSession:
    def __init__(self, backend: DeviceBackend, config: SessionConfig | None = None,
                 report: Callable[[str], None] | None = None, sleep: Callable[[float], None] = time.sleep):
        self.backend = backend
        self.config = config or SessionConfig()
        self.report = report or (lambda s: log.info("%s", s))
        self.sleep = sleep
        self.frames_read = 0
        self.window: list[FrameSample] = []  # the frames the calibration used
        self.pivot_frames = 0  # frames of the pivot step

    def _poll(self) -> FrameSample | None:
        f = self.backend.poll()
        if f is not None:
            self.frames_read += 1
        if self.config.poll_interval_s:
            self.sleep(self.config.poll_interval_s)
        return f

    def run(self) -> CalibrationResult:
        """Calibrate; raises :class:`CalibrationError` (one line) when it cannot."""
        cfg = self.config
        enter = _EnterKey() if cfg.enter and sys.stdin is not None and sys.stdin.isatty() else None
        how = []
        if cfg.countdown is not None:
            how.append(f"in {cfg.countdown:g} s")
        else:
            how.append("press a controller's trigger")
            if enter:
                how.append("or Enter here")
        self.report("stand in a T-pose (arms straight out, feet hip-width apart, look ahead); calibrating: "
                    + " ".join(how))
        recent: deque[FrameSample] = deque()
        t_first: float | None = None
        last_summary = ""
        attempts = 0
        countdown_done = False
        while True:
            f = self._poll()
            if f is None:
                if cfg.countdown is not None and not countdown_done:
                    raise CalibrationError("the pose log ended before the countdown did")
                raise CalibrationError(
                    "the pose log ended before a trigger press (press the trigger in the T-pose, or use --countdown N)"
                )
            if t_first is None:
                t_first = f.t
            recent.append(f)
            while recent and recent[0].t < f.t - cfg.window_s:
                recent.popleft()
            summary = _device_summary(f)
            if summary != last_summary:
                self.report(f"devices: {summary}")
                last_summary = summary
            fired = False
            if cfg.countdown is not None:
                if not countdown_done and f.t - t_first >= cfg.countdown:
                    fired = countdown_done = True
            elif _trigger_in(f) or (enter is not None and enter.pressed()):
                fired = True
            if not fired:
                if cfg.timeout_s is not None and f.t - t_first > cfg.timeout_s:
                    raise CalibrationError(f"no trigger press within {cfg.timeout_s:g} s")
                continue
            attempts += 1
            try:
                return self._attempt(f.t, list(recent))
            except CalibrationError as e:
                if not cfg.retry or cfg.countdown is not None or attempts >= cfg.max_attempts:
                    raise
                self.report(f"calibration failed: {e}")
                self.report("try again: stand in a T-pose and press the trigger")
                recent.clear()

    def _attempt(self, t_trigger: float, before: list[FrameSample]) -> CalibrationResult:
        cfg = self.config
        half = cfg.window_s / 2
        frames = [f for f in before if f.t >= t_trigger - half]
        start = t_trigger - half
        worst: tuple[str, float, float] | None = None
        warned = False
        ended = False
        while True:
            end = start + cfg.window_s
            while not ended and (not frames or frames[-1].t < end):
                f = self._poll()
                if f is None:
                    ended = True
                    break
                frames.append(f)
            win = [f for f in frames if start <= f.t <= end]
            if win:
                not_rotations: dict[str, int] = {}
                devices, still = average_devices(win, not_rotations=not_rotations)
                if devices and still.is_still(cfg.max_motion_m, cfg.max_motion_deg):
                    self.window = win
                    pivots = self._pivot_step(end, [f for f in frames if f.t > end], ended)
                    try:
                        return solve(devices, overrides=cfg.overrides, height=cfg.height,
                                     arm_span=cfg.arm_span, force=cfg.force, pivot_frames=pivots)
                    except CalibrationError as e:
                        raise _with_unusable(e, not_rotations, devices, len(win)) from None
                if devices:
                    w = still.worst()
                    if worst is None or w[1] < worst[1]:
                        worst = w
                if not warned:
                    self.report("hold still...")
                    warned = True
            if ended or start - t_trigger >= cfg.max_wait_s:
                break
            start += cfg.window_s / 4
        if worst is None:
            raise CalibrationError("missing device: nothing was tracking when the trigger was pressed")
        serial, dp, da = worst
        if cfg.force:
            devices, _ = average_devices([f for f in frames if t_trigger - half <= f.t <= t_trigger + half])
            self.report(f"warning: you moved ({serial} moved {dp * 100:.0f} cm / {da:.0f} degrees); forced")
            return solve(devices, overrides=cfg.overrides, height=cfg.height, arm_span=cfg.arm_span, force=True)
        raise CalibrationError(
            f"you moved during calibration: device {serial} moved {dp * 100:.0f} cm / {da:.0f} degrees within "
            f"{cfg.window_s:g} s (limit {cfg.max_motion_m * 100:.0f} cm / {cfg.max_motion_deg:.0f} degrees); "
            "hold the T-pose still for a second after pressing the trigger"
        )

    def _pivot_step(self, t_start: float, frames: list[FrameSample], ended: bool) -> dict[str, np.ndarray] | None:
        """Device matrices by serial over the pivot step (``pivot_s`` from ``t_start``); None
        when the step is off. Frames already read after the still stretch come first."""
        cfg = self.config
        if cfg.pivot_s <= 0:
            return None
        self.report(f"got the T-pose; now, arms still out, nod and shake your head and roll both wrists "
                    f"for {cfg.pivot_s:g} s")
        t_end = t_start + cfg.pivot_s
        while not ended and (not frames or frames[-1].t < t_end):
            f = self._poll()
            if f is None:
                break
            frames.append(f)
        step = [f for f in frames if f.t <= t_end]
        self.pivot_frames = len(step)
        self.report("done")
        return {k: np.array(mats) for k, (_, mats) in tracked_samples(step).items()}


def _with_unusable(e: CalibrationError, not_rotations: dict[str, int], devices: dict, frames: int) -> CalibrationError:
    """A failed solve, with the devices it never saw because their poses were not rotations (a device
    missing for that reason is otherwise a puzzle: it is connected and tracking)."""
    unusable = sorted(s for s in not_rotations if s not in devices)
    if not unusable:
        return e
    which = ", ".join(f"{s or '(no serial)'} in {not_rotations[s]} of {frames} frames" for s in unusable)
    return CalibrationError(f"{e}; tracking but left out, their rotation blocks not rotations (zero, scaled, sheared "
                            f"or mirrored: a driver or log fault): {which}")


def format_report(res: CalibrationResult) -> list[str]:
    """A few lines for the user: dimensions, roles with serials, offsets, warnings."""
    d = res.dimensions
    lines = [
        f"height {d['height']:.2f} m, arm span {d['arm_span']:.2f} m, hip height {d['hip_height']:.2f} m "
        f"(eyes at {d['eye_height']:.2f} m); facing {np.degrees(res.yaw):+.0f} deg; "
        f"scale {res.scales['torso']:.3f} (arms {res.scales['arms'] / res.scales['torso'] * 100 - 100:+.0f}%, "
        f"legs {res.scales['legs'] / res.scales['torso'] * 100 - 100:+.0f}%)"
    ]
    for role in CALIBRATION_ORDER:
        dev = res.roles[role]
        t, q = res.offsets[role]
        lines.append(
            f"  {role:<9} {dev.device_class:<14} {dev.serial:<16} -> {BY_ROLE[role].joint:<9} "
            f"offset {np.linalg.norm(t) * 100:4.1f} cm, {np.degrees(quat.angle(q)):5.1f} deg"
            + (" (pivot)" if role in res.pivots and res.pivots[role].ok else "")
        )
    lines.extend(f"warning: {w}" for w in res.warnings)
    return lines
