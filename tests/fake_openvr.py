"""A fake of the subset of pyopenvr that tracker_daemon/backends/openvr_backend.py uses.

Same names, signatures and constant values as pyopenvr 1.x (``openvr.init``,
``openvr.shutdown``, ``openvr.VREvent_t``, ``IVRSystem.getDeviceToAbsoluteTrackingPose``,
``getTrackedDeviceClass``, ``getStringTrackedDeviceProperty``,
``getControllerRoleForTrackedDeviceIndex``, ``pollNextEvent``,
``acknowledgeQuit_Exiting``), plus test controls: connect / disconnect /
press / quit / set_running, and ``FakeDevice.serial_not_yet``.

Errors surface as pyopenvr 2.x raises them: a failed property read raises the
``openvr.error_code`` class named after its ETrackedPropertyError value (e.g.
``openvr.error_code.TrackedProp_NotYetAvailable``, a ``TrackedPropertyError``,
an ``OpenVRError``) with ``error_value`` set and an empty message. (The
top-level ``openvr.TrackedProp_*`` names are the enum's integer values, and
``openvr.TrackedPropertyError`` is the ctypes enum type, not the exception.)
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

# Constants, with pyopenvr's values.
VRApplication_Background = 3
TrackingUniverseStanding = 1
k_unMaxTrackedDeviceCount = 64
TrackedDeviceClass_Invalid = 0
TrackedDeviceClass_HMD = 1
TrackedDeviceClass_Controller = 2
TrackedDeviceClass_GenericTracker = 3
TrackedDeviceClass_TrackingReference = 4
TrackedControllerRole_Invalid = 0
TrackedControllerRole_LeftHand = 1
TrackedControllerRole_RightHand = 2
Prop_SerialNumber_String = 1002
TrackedProp_Success = 0
TrackedProp_InvalidDevice = 5
TrackedProp_NotYetAvailable = 9
VREvent_TrackedDeviceActivated = 100
VREvent_TrackedDeviceDeactivated = 101
VREvent_TrackedDeviceUpdated = 102
VREvent_TrackedDeviceRoleChanged = 108
VREvent_ButtonPress = 200
VREvent_ButtonUnpress = 201
VREvent_Quit = 700
k_EButton_System = 0
k_EButton_ApplicationMenu = 1
k_EButton_Grip = 2
k_EButton_A = 7
k_EButton_SteamVR_Touchpad = 32
k_EButton_SteamVR_Trigger = 33
TrackingResult_Uninitialized = 1
TrackingResult_Calibrating_InProgress = 100
TrackingResult_Calibrating_OutOfRange = 101
TrackingResult_Running_OK = 200
TrackingResult_Running_OutOfRange = 201
TrackingResult_Fallback_RotationOnly = 300

_CLASS = {"HMD": 1, "Controller": 2, "GenericTracker": 3, "TrackingReference": 4}
_ROLE = {None: 0, "LeftHand": 1, "RightHand": 2}


class InitError_Init_NoServerForBackgroundApp(Exception):
    """What pyopenvr raises (an openvr.error_code.OpenVRError) when no SteamVR server runs."""


class IPCError(Exception):
    pass


class error_code:  # stands in for pyopenvr's openvr.error_code package
    class OpenVRError(Exception):
        pass

    class ErrorCode(OpenVRError):
        def __init__(self, error_value, message=""):
            super().__init__(message)  # pyopenvr passes no message: str(e) == ""
            self.error_value = error_value

    class TrackedPropertyError(ErrorCode):
        pass

    class TrackedProp_InvalidDevice(TrackedPropertyError):
        pass

    class TrackedProp_NotYetAvailable(TrackedPropertyError):
        pass


class HmdMatrix34_t:
    def __init__(self, m: np.ndarray):
        self.m = [[float(x) for x in row] for row in np.asarray(m, dtype=float).reshape(3, 4)]


@dataclass
class TrackedDevicePose_t:
    mDeviceToAbsoluteTracking: HmdMatrix34_t
    eTrackingResult: int = TrackingResult_Uninitialized
    bPoseIsValid: bool = False
    bDeviceIsConnected: bool = False


class _Controller:
    def __init__(self) -> None:
        self.button = 0


class _Data:
    def __init__(self) -> None:
        self.controller = _Controller()


class VREvent_t:
    def __init__(self) -> None:
        self.eventType = 0
        self.trackedDeviceIndex = 0
        self.eventAgeSeconds = 0.0
        self.data = _Data()


@dataclass
class FakeDevice:
    device_class: str
    serial: str
    role: str | None = None
    matrix: np.ndarray = field(default_factory=lambda: np.hstack([np.eye(3), np.zeros((3, 1))]))
    valid: bool = True
    connected: bool = True
    result: int = TrackingResult_Running_OK
    serial_not_yet: int = 0  # this many serial reads raise TrackedProp_NotYetAvailable (as just after connecting)


class FakeSystem:
    """The IVRSystem subset."""

    def __init__(self, vr: "FakeOpenVR"):
        self.vr = vr
        self.alive = True
        self.pose_calls = 0
        self.serial_calls = 0

    def _check(self) -> None:
        if not self.alive:
            raise IPCError("IVRSystem used after shutdown")
        if self.vr.fail_ipc:
            raise IPCError("pipe broken")

    def getDeviceToAbsoluteTrackingPose(self, origin, predictedSecondsToPhotonsFromNow, trackedDevicePoseArray):
        self._check()
        assert origin == TrackingUniverseStanding
        n = trackedDevicePoseArray if isinstance(trackedDevicePoseArray, int) else len(trackedDevicePoseArray)
        self.pose_calls += 1
        out = []
        for i in range(n):
            d = self.vr.devices.get(i)
            if d is None:
                out.append(TrackedDevicePose_t(HmdMatrix34_t(np.zeros((3, 4)))))
            else:
                out.append(TrackedDevicePose_t(HmdMatrix34_t(d.matrix), d.result if d.connected else TrackingResult_Uninitialized,
                                               d.valid and d.connected, d.connected))
        return out

    def getTrackedDeviceClass(self, deviceIndex):
        self._check()
        d = self.vr.devices.get(deviceIndex)
        return TrackedDeviceClass_Invalid if d is None else _CLASS[d.device_class]

    def getStringTrackedDeviceProperty(self, deviceIndex, prop):
        self._check()
        assert prop == Prop_SerialNumber_String
        self.serial_calls += 1
        d = self.vr.devices.get(deviceIndex)
        if d is None:
            raise error_code.TrackedProp_InvalidDevice(TrackedProp_InvalidDevice)
        if d.serial_not_yet > 0:
            d.serial_not_yet -= 1
            raise error_code.TrackedProp_NotYetAvailable(TrackedProp_NotYetAvailable)
        return d.serial

    def getControllerRoleForTrackedDeviceIndex(self, deviceIndex):
        self._check()
        d = self.vr.devices.get(deviceIndex)
        return _ROLE.get(d.role, 0) if d is not None else 0

    def pollNextEvent(self, event):
        self._check()
        if not self.vr.events:
            return False
        et, idx, button = self.vr.events.popleft()
        event.eventType, event.trackedDeviceIndex = et, idx
        event.data.controller.button = button
        return True

    def acknowledgeQuit_Exiting(self) -> None:
        self.vr.acks += 1


class FakeOpenVR:
    """Pass an instance where the ``openvr`` module is expected."""

    VREvent_t = VREvent_t
    error_code = error_code

    def __init__(self, running: bool = True):
        for name, value in globals().items():
            if isinstance(value, int) and not name.startswith("_"):
                setattr(self, name, value)
        self.running = running
        self.devices: dict[int, FakeDevice] = {}
        self.events: deque = deque()
        self.system: FakeSystem | None = None
        self.init_calls: list[int] = []
        self.shutdowns = 0
        self.acks = 0
        self.fail_ipc = False

    # pyopenvr module functions
    def init(self, applicationType, pStartupInfo=None):
        self.init_calls.append(applicationType)
        if not self.running:
            raise InitError_Init_NoServerForBackgroundApp()
        self.system = FakeSystem(self)
        return self.system

    def shutdown(self):
        self.shutdowns += 1
        if self.system is not None:
            self.system.alive = False
            self.system = None

    # test controls
    def connect(self, index: int, device: FakeDevice, event: bool = True) -> None:
        self.devices[index] = device
        device.connected = True
        if event:
            self.events.append((VREvent_TrackedDeviceActivated, index, 0))

    def disconnect(self, index: int) -> None:
        self.devices[index].connected = False
        self.events.append((VREvent_TrackedDeviceDeactivated, index, 0))

    def press(self, index: int, button: int = k_EButton_SteamVR_Trigger, pressed: bool = True) -> None:
        self.events.append((VREvent_ButtonPress if pressed else VREvent_ButtonUnpress, index, button))

    def quit(self) -> None:
        """SteamVR is closing: a VREvent_Quit; init fails until set_running(True)."""
        self.events.append((VREvent_Quit, 0, 0))
        self.running = False
