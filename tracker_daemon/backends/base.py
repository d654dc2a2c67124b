"""The one interface every device backend implements.

A backend is polled once per daemon tick and answers with a :class:`FrameSample`:
what OpenVR would report at that instant for every tracked device, plus the
button events since the last poll.

Backends stamp frames with ``time.perf_counter``, not ``time.monotonic``: on Windows before Python 3.13
``time.monotonic`` ticks every 15.6 ms, so a 60 Hz stream's frame times would come in 15.6 and 31.3 ms
steps (the tracking state's speeds and predictions off by up to half, a replay repeating and skipping frames).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tracker_daemon.tracking.sensors import ControllerHand, DeviceClass

# OpenVR's device classes, by the names the pose log uses.
DEVICE_CLASSES: tuple[str, ...] = tuple(c.value for c in DeviceClass)
# OpenVR tracking results whose pose can be trusted. Running_OutOfRange and
# Fallback_RotationOnly keep pose_valid set while the position drifts on the IMU:
# the daemon must treat those as lost (hold the last good pose), as the model was trained.
TRACKING_OK = ("Running_OK", "Calibrating_InProgress")
# Controller roles (OpenVR's ETrackedControllerRole), by the names the pose log uses.
CONTROLLER_ROLES: tuple[str, ...] = tuple(h.value for h in ControllerHand)


@dataclass
class DeviceSample:
    index: int  # OpenVR device index
    device_class: str  # one of DEVICE_CLASSES
    serial: str
    role: str | None  # "LeftHand" / "RightHand" for controllers when known
    matrix: np.ndarray  # (3, 4) device-to-absolute (standing universe), metres
    pose_valid: bool
    connected: bool = True
    tracking_result: str = "Running_OK"

    @property
    def ok(self) -> bool:
        """Usable pose: connected, valid, tracking properly, and finite (NaN/inf count as invalid)."""
        return (self.connected and self.pose_valid and self.tracking_result in TRACKING_OK
                and bool(np.all(np.isfinite(self.matrix))))


@dataclass
class ButtonEvent:
    device_index: int
    button: str  # e.g. "Trigger"
    pressed: bool = True


@dataclass
class FrameSample:
    t: float  # seconds on the backend's clock
    devices: list[DeviceSample] = field(default_factory=list)
    events: list[ButtonEvent] = field(default_factory=list)

    def by_serial(self) -> dict[str, DeviceSample]:
        return {d.serial: d for d in self.devices}


class DeviceBackend(Protocol):
    """``open``, ``poll`` once a tick, ``close``. A backend may also have ``prefetch()``: work for the next
    poll that can be done between ticks (the daemon calls it once a tick has sent; the replay decodes ahead)."""

    def open(self) -> None: ...

    def poll(self) -> FrameSample | None:
        """The current devices; None when the source has ended (a replay without loop)."""

    def close(self) -> None: ...
