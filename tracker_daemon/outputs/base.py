"""The one interface every output implements.

An output gets one :class:`BodyFrame` per daemon tick, in the canonical frame
(metres, right-handed, Y up, avatar facing +Z in its T-pose, +X its left; see
``tracker_daemon/kinematics/skeleton.py``). Each output converts to its own
convention (Unity's left-handed axes for VMC and VRChat) and sends.

:class:`Output` is what the daemon relies on, and every output has all of it
(the daemon calls each member directly, without ``getattr``/``hasattr``):

- ``name``: a short label for logs and the final statistics ("vmc", "vrchat");
- ``stats``: counters with ``as_dict()`` (a JSON-ready dict), printed at shutdown;
- ``destination``: where it sends, "host:port", or None for an output that
  sends nowhere over the network (a file recorder, say);
- ``send(frame)``: one frame; never raises for network trouble (report once, go on);
- ``set_state(tracking=...)``: whether the devices are tracking (VMC sends it in
  ``/VMC/Ext/OK``; an output with nowhere to say it makes this a no-op);
- ``close()``: release the socket or file; a closed output ignores ``send``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tracker_daemon.kinematics.skeleton import JOINT_NAMES


@dataclass
class BodyFrame:
    t: float  # seconds, daemon clock
    local_rotations: np.ndarray  # (J, 4) w x y z, local to the parent, canonical skeleton
    root_position: np.ndarray  # (3,) world position of Hips
    offsets: np.ndarray  # (J, 3) the calibrated user's skeleton offsets
    world_positions: np.ndarray  # (J, 3)
    world_rotations: np.ndarray  # (J, 4)
    head_position: np.ndarray | None = None  # HMD-derived head joint, world (for VRChat alignment)
    head_rotation: np.ndarray | None = None
    names: tuple[str, ...] = JOINT_NAMES
    _finite: bool | None = field(default=None, init=False, repr=False, compare=False)  # numbers_finite()'s answer

    def __setattr__(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)
        if name != "_finite":  # a field set anew: numbers_finite() asks again
            object.__setattr__(self, "_finite", None)

    def is_finite(self) -> bool:
        return all_finite(self.local_rotations, self.root_position, self.world_positions, self.world_rotations)

    def numbers_finite(self) -> bool:
        """Every number of the frame is finite: its time, pose, offsets and head fields. The daemon's check
        and every output ask it of each frame; it is worked out once (setting a field asks again; the
        arrays are not changed in place once the frame is built)."""
        if self._finite is None:
            self._finite = math.isfinite(self.t) and all_finite(
                self.local_rotations, self.root_position, self.world_positions, self.world_rotations,
                self.offsets, self.head_position, self.head_rotation)
        return self._finite


def all_finite(*arrays: Any) -> bool:
    """Every number of these arrays (None: skipped) is finite. Checked by one sum each: a sum is finite
    only if every term is (a sum of finite numbers that overflows takes the long way, one by one)."""
    total = 0.0
    with np.errstate(over="ignore", invalid="ignore"):
        for a in arrays:
            if a is not None:
                total += float(np.add.reduce(a, axis=None))
    if math.isfinite(total):
        return True
    return all(a is None or bool(np.all(np.isfinite(a))) for a in arrays)


@runtime_checkable
class Stats(Protocol):
    """An output's counters."""

    def as_dict(self) -> dict[str, Any]: ...


@runtime_checkable
class Output(Protocol):
    """Where the reconstructed body goes (see the module docstring for each member).
    ``name``, ``stats`` and ``destination`` may be plain attributes or properties."""

    @property
    def name(self) -> str: ...

    @property
    def stats(self) -> Stats: ...

    @property
    def destination(self) -> str | None: ...

    def send(self, frame: BodyFrame) -> None:
        """Send one frame. Never raises for network trouble: report once, keep going."""

    def set_state(self, *, tracking: bool) -> None:
        """Whether the devices are tracking; takes effect from the next frame sent."""

    def close(self) -> None: ...
