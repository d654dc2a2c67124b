"""Live devices from SteamVR through pyopenvr.

The backend initialises OpenVR as a background application (it never starts
SteamVR and needs no HMD display), and on every poll reads
``getDeviceToAbsoluteTrackingPose(TrackingUniverseStanding, 0, k_unMaxTrackedDeviceCount)``.
Device class, serial and controller role are read once per device and again
when OpenVR says a device was activated or changed role. A serial OpenVR does
not know yet (``TrackedProp_NotYetAvailable`` just after a tracker connects) is
asked for again every ``serial_retry_s`` until it comes; meanwhile the device is
reported with serial ``""`` (no identity: no calibrated role is given to it). When SteamVR quits,
the backend acknowledges (``acknowledgeQuit_Exiting``), shuts OpenVR down and
keeps trying to reconnect with a growing backoff; meanwhile ``poll`` answers
frames with no devices. It never raises from ``poll``.

The ``openvr`` module is injectable (``OpenVRBackend(openvr_module=...)``) so
that tests can hand it a fake of the subset of pyopenvr used here:
``init``, ``shutdown``, ``VREvent_t``, the constants below, and on the
``IVRSystem`` object: ``getDeviceToAbsoluteTrackingPose``,
``getTrackedDeviceClass``, ``getStringTrackedDeviceProperty``,
``getControllerRoleForTrackedDeviceIndex``, ``pollNextEvent``,
``acknowledgeQuit_Exiting``.
"""
from __future__ import annotations

import logging
import os
import sys
import tempfile
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any, Callable

import numpy as np

from tracker_daemon.backends.base import ButtonEvent, DeviceSample, FrameSample

log = logging.getLogger(__name__)

DEFAULT_CLASSES = ("HMD", "Controller", "GenericTracker")

# pyopenvr constant names -> pose-log names.
_CLASS_CONSTANTS = {
    "TrackedDeviceClass_HMD": "HMD",
    "TrackedDeviceClass_Controller": "Controller",
    "TrackedDeviceClass_GenericTracker": "GenericTracker",
    "TrackedDeviceClass_TrackingReference": "TrackingReference",
    "TrackedDeviceClass_DisplayRedirect": "Other",
}
_ROLE_CONSTANTS = {"TrackedControllerRole_LeftHand": "LeftHand", "TrackedControllerRole_RightHand": "RightHand"}
_RESULT_CONSTANTS = {
    "TrackingResult_Uninitialized": "Uninitialized",
    "TrackingResult_Calibrating_InProgress": "Calibrating_InProgress",
    "TrackingResult_Calibrating_OutOfRange": "Calibrating_OutOfRange",
    "TrackingResult_Running_OK": "Running_OK",
    "TrackingResult_Running_OutOfRange": "Running_OutOfRange",
    "TrackingResult_Fallback_RotationOnly": "Fallback_RotationOnly",
}
_BUTTON_CONSTANTS = {
    "k_EButton_System": "System",
    "k_EButton_ApplicationMenu": "ApplicationMenu",
    "k_EButton_Grip": "Grip",
    "k_EButton_A": "A",
    "k_EButton_SteamVR_Touchpad": "Touchpad",
    "k_EButton_SteamVR_Trigger": "Trigger",
}


class SteamVRUnavailable(RuntimeError):
    """OpenVR could not be initialised. ``str`` is one line meant for the user."""

    def __init__(self, reason: str = ""):
        self.reason = reason
        why = f" (openvr.init failed: {reason})" if reason else ""
        super().__init__(
            f"SteamVR is not running{why}: start SteamVR with your headset and trackers on, "
            f"or replay a log with --log FILE"
        )


def _error_name(e: BaseException) -> str:
    name = type(e).__name__
    msg = str(e).strip()
    if msg and "\n" not in msg and len(msg) < 120:
        return f"{name}: {msg}"
    return name


class _CaptureStderr:
    """Capture what the OpenVR C library prints on fd 2 during init, so that the
    user sees our one line and not its noise (logged at debug level instead)."""

    def __enter__(self) -> "_CaptureStderr":
        self.text = ""
        self._saved = None
        try:
            sys.stderr.flush()
            self._tmp = tempfile.TemporaryFile()
            self._saved = os.dup(2)
            os.dup2(self._tmp.fileno(), 2)
        except (OSError, ValueError, AttributeError):
            self._saved = None
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._saved is None:
            return
        try:
            os.dup2(self._saved, 2)
            os.close(self._saved)
            self._tmp.seek(0)
            self.text = self._tmp.read().decode("utf-8", "replace").strip()
            self._tmp.close()
        except OSError:
            pass


@dataclass
class _DeviceInfo:
    device_class: str
    serial: str  # "" while OpenVR has none yet
    role: str | None
    serial_retry_at: float = 0.0  # when to ask for a missing serial again


class OpenVRBackend:
    def __init__(
        self,
        openvr_module: ModuleType | Any | None = None,
        classes: tuple[str, ...] = DEFAULT_CLASSES,
        retry_initial_s: float = 1.0,
        retry_max_s: float = 30.0,
        clock: Callable[[], float] = time.perf_counter,  # (not monotonic: backends/base.py says why)
        max_events_per_poll: int = 64,
        serial_retry_s: float = 0.5,
    ):
        self._ovr = openvr_module
        self.classes = tuple(classes)
        self.retry_initial_s = retry_initial_s
        self.retry_max_s = retry_max_s
        self.clock = clock
        self.max_events_per_poll = max_events_per_poll
        self.serial_retry_s = serial_retry_s
        self.system: Any = None
        self.connected = False  # OpenVR initialised and usable
        self.reconnects = 0
        self.quits = 0
        self._info: dict[int, _DeviceInfo] = {}
        self._backoff = retry_initial_s
        self._next_retry = 0.0
        self._warned: set[str] = set()
        self._event = None

    # -- module access
    @property
    def openvr(self) -> Any:
        if self._ovr is None:
            try:
                import openvr  # type: ignore[import-not-found]
            except ImportError as e:  # pragma: no cover - openvr is a dependency
                raise SteamVRUnavailable(f"the pyopenvr package is not installed ({e})") from None
            self._ovr = openvr
        return self._ovr

    def _const(self, name: str, default: int | None = None) -> Any:
        return getattr(self.openvr, name, default)

    def _lookup(self, table: dict[str, str], value: int) -> str | None:
        for cname, label in table.items():
            c = self._const(cname)
            if c is not None and int(c) == int(value):
                return label
        return None

    # -- lifecycle
    def _init(self) -> None:
        ovr = self.openvr
        with _CaptureStderr() as cap:
            try:
                system = ovr.init(ovr.VRApplication_Background)
            except Exception as e:  # pyopenvr raises openvr.error_code.InitError_* (OpenVRError)
                err = e
            else:
                err = None
        if cap.text:
            log.debug("openvr: %s", cap.text)
        if err is not None:
            raise SteamVRUnavailable(_error_name(err))
        self.system = system
        self.connected = True
        self._info.clear()
        self._event = ovr.VREvent_t()
        self._backoff = self.retry_initial_s
        log.info("connected to SteamVR")

    def open(self) -> None:
        """Connect to SteamVR; raises :class:`SteamVRUnavailable` (one line) when it is not there."""
        self._init()

    def close(self) -> None:
        if self.connected:
            try:
                self.openvr.shutdown()
            except Exception as e:  # never crash on the way out
                log.debug("openvr.shutdown failed: %s", e)
        self.connected = False
        self.system = None

    def __enter__(self) -> "OpenVRBackend":
        self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _lost(self, why: str, now: float) -> None:
        """SteamVR went away: shut down and schedule a reconnect with backoff."""
        log.warning("SteamVR connection lost (%s); retrying to connect every %.0f s at most", why, self.retry_max_s)
        self.close()
        self._next_retry = now + self._backoff

    def _try_reconnect(self, now: float) -> None:
        if now < self._next_retry:
            return
        try:
            self._init()
        except SteamVRUnavailable as e:
            self._backoff = min(self._backoff * 2.0, self.retry_max_s)
            self._next_retry = now + self._backoff
            log.debug("reconnect failed (%s); next try in %.1f s", e.reason, self._backoff)
            return
        self.reconnects += 1
        log.warning("reconnected to SteamVR")

    # -- devices
    def _device_info(self, i: int, now: float) -> _DeviceInfo | None:
        info = self._info.get(i)
        if info is not None:
            if not info.serial and now >= info.serial_retry_at:
                info.serial = self._serial(i, info, now)
                if info.serial:
                    self._warned.discard(f"serial{i}")  # a later device at this index gets its own warning
                    log.info("device %d (%s) found its serial: %s", i, info.device_class, info.serial)
            return info
        s = self.system
        cls = self._lookup(_CLASS_CONSTANTS, s.getTrackedDeviceClass(i))
        if cls is None:  # TrackedDeviceClass_Invalid: no device at this index
            return None
        role = None
        if cls == "Controller":
            role = self._lookup(_ROLE_CONSTANTS, s.getControllerRoleForTrackedDeviceIndex(i))
        info = _DeviceInfo(cls, "", role)
        info.serial = self._serial(i, info, now)
        self._info[i] = info
        log.info("device %d: %s %s%s", i, cls, info.serial or "(no serial yet)", f" ({role})" if role else "")
        return info

    def _serial(self, i: int, info: _DeviceInfo, now: float) -> str:
        """The device's serial, or "" when OpenVR has none yet (asked again ``serial_retry_s`` later:
        a placeholder would be a fake identity, and the 60 Hz poll need not ask every frame)."""
        try:
            serial = str(self.system.getStringTrackedDeviceProperty(i, self._const("Prop_SerialNumber_String")))
        except Exception as e:  # pyopenvr raises openvr.error_code.TrackedProp_NotYetAvailable and the like
            serial = ""
            self._warn_once(f"serial{i}", f"device {i} has no serial yet ({_error_name(e)}); asking again until it has")
        if not serial:
            info.serial_retry_at = now + self.serial_retry_s
        return serial

    def _warn_once(self, key: str, msg: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            log.warning(msg)

    def _events(self) -> tuple[list[ButtonEvent], bool]:
        """Drain the event queue. Returns (button events, quit requested)."""
        s, ev = self.system, self._event
        quit_types = {int(self._const(n)) for n in ("VREvent_Quit", "VREvent_DriverRequestedQuit") if self._const(n) is not None}
        activated = self._const("VREvent_TrackedDeviceActivated")
        deactivated = self._const("VREvent_TrackedDeviceDeactivated")
        role_changed = self._const("VREvent_TrackedDeviceRoleChanged")
        updated = self._const("VREvent_TrackedDeviceUpdated")
        press, unpress = self._const("VREvent_ButtonPress"), self._const("VREvent_ButtonUnpress")
        buttons: list[ButtonEvent] = []
        quit_requested = False
        for _ in range(self.max_events_per_poll):
            if not s.pollNextEvent(ev):
                break
            et, idx = int(ev.eventType), int(ev.trackedDeviceIndex)
            if et in quit_types:
                quit_requested = True
            elif et in (activated, updated):
                self._info.pop(idx, None)  # read class, serial and role again
                self._warned.discard(f"serial{idx}")  # (the device there now gets its own "no serial yet")
                log.info("device %d %s", idx, "connected" if et == activated else "updated")
            elif et == deactivated:
                # Keep what we know: the device stays in the frames with connected=False.
                log.info("device %d disconnected", idx)
            elif et == role_changed:
                for i, info in list(self._info.items()):
                    if info.device_class == "Controller":
                        self._info.pop(i)
            elif et in (press, unpress):
                code = int(ev.data.controller.button)
                name = self._lookup(_BUTTON_CONSTANTS, code) or f"Button{code}"
                buttons.append(ButtonEvent(device_index=idx, button=name, pressed=(et == press)))
            if quit_requested:
                break
        return buttons, quit_requested

    def poll(self) -> FrameSample:
        """The devices now. Never raises; while SteamVR is away the frame has no devices."""
        now = self.clock()
        if not self.connected:
            self._try_reconnect(now)
            if not self.connected:
                return FrameSample(t=now)
        ovr = self.openvr
        try:
            buttons, quit_requested = self._events()
            if quit_requested:
                self.quits += 1
                try:
                    self.system.acknowledgeQuit_Exiting()
                except Exception as e:
                    log.debug("acknowledgeQuit_Exiting failed: %s", e)
                self._lost("SteamVR is quitting", now)
                return FrameSample(t=now, events=buttons)
            poses = self.system.getDeviceToAbsoluteTrackingPose(
                ovr.TrackingUniverseStanding, 0, ovr.k_unMaxTrackedDeviceCount
            )
            devices = []
            for i in range(min(len(poses), int(ovr.k_unMaxTrackedDeviceCount))):
                p = poses[i]
                if not p.bDeviceIsConnected and i not in self._info:
                    continue
                info = self._device_info(i, now)
                if info is None or info.device_class not in self.classes:
                    continue
                m = p.mDeviceToAbsoluteTracking.m
                matrix = np.array([[float(m[r][c]) for c in range(4)] for r in range(3)])
                devices.append(
                    DeviceSample(
                        index=i,
                        device_class=info.device_class,
                        serial=info.serial,
                        role=info.role,
                        matrix=matrix,
                        pose_valid=bool(p.bPoseIsValid) and bool(np.all(np.isfinite(matrix))),
                        connected=bool(p.bDeviceIsConnected),
                        tracking_result=self._lookup(_RESULT_CONSTANTS, p.eTrackingResult) or str(int(p.eTrackingResult)),
                    )
                )
            return FrameSample(t=now, devices=devices, events=buttons)
        except Exception as e:  # a dead IPC pipe, a half-shut runtime: reconnect, never crash
            self._lost(_error_name(e), now)
            return FrameSample(t=now)
