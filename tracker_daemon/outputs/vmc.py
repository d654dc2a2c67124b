"""VMC protocol output (Performer -> Marionette: EVMC4U, VSeeFace, VNyan, VMC4B...).

Follows the VMC Protocol Marionette specification (protocol.vmc.info,
``docs/marionette-spec``; see ``docs/outputs.md``). Per frame, ONE OSC bundle:

- ``/VMC/Ext/Root/Pos (s)"root" (f)p.x p.y p.z (f)q.x q.y q.z q.w`` - the
  absolute pose of the model's root object ("root" is fixed by the spec), in
  SteamVR's Unity frame (:mod:`tracker_daemon.outputs.unity`), identity rotation.
- ``/VMC/Ext/Bone/Pos (s)name (f)p.x p.y p.z (f)q.x q.y q.z q.w`` for each
  humanoid bone: the bone's LOCAL pose (relative to its parent; Hips relative to
  the root), name = Unity ``HumanBodyBones`` name. What the positions carry
  (``bone_positions``) and the bone frames (the canonical T-pose, or an avatar's
  raw bones with ``avatar=``) are :mod:`tracker_daemon.outputs.vmc_pose`'s.
- ``/VMC/Ext/OK (i)loaded (i)calibration state (i)calibration mode (i)tracking status``
  (the V2.7 form; older receivers read only the first argument).
- ``/VMC/Ext/T (f)time`` - the sender's relative time, seconds since the first frame.

Without an avatar, rotations are those of a T-pose with world-aligned bone
frames (UniVRM 0.x's normalized bones); with ``avatar=FILE.vrm`` they are in that
model's own bone frames, as the VMC specification recommends for VRM 1.0.
"""
from __future__ import annotations

import logging
import math
import struct
from typing import Any

import numpy as np

from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS
from tracker_daemon.outputs.avatar import Avatar, load_avatar
from tracker_daemon.outputs.base import BodyFrame
from tracker_daemon.outputs.osc_sender import (
    FloatBundle,
    NonFiniteError,
    OSCOutput,
    all_finite_f32,
    encode_message,
)
from tracker_daemon.outputs.vmc_pose import VMCPoser

log = logging.getLogger(__name__)

VMC_DEFAULT_HOST = "127.0.0.1"
VMC_DEFAULT_PORT = 39539

# /VMC/Ext/OK argument values (VMC Protocol V2.5 / V2.7).
CALIBRATION_STATES = {"uncalibrated": 0, "waiting": 1, "calibrating": 2, "calibrated": 3}
CALIBRATION_MODES = {"normal": 0, "mr_normal": 1, "mr_floor": 2}
ROOT_MODES = ("floor", "origin")
_F32 = struct.Struct(">f")


def _lookup(table: dict[str, int], value: Any, field: str) -> int:
    if isinstance(value, str):
        try:
            return table[value.lower()]
        except KeyError:
            raise ValueError(f"vmc: {field} must be one of {', '.join(table)}, got {value!r}") from None
    v = int(value)
    if v not in table.values():
        raise ValueError(f"vmc: {field} must be one of {sorted(table.values())}, got {value!r}")
    return v


class VMCOutput(OSCOutput):
    """Streams :class:`BodyFrame` s as VMC protocol bundles."""

    kind = "vmc"

    def __init__(
        self,
        host: str = VMC_DEFAULT_HOST,
        port: int = VMC_DEFAULT_PORT,
        *,
        root: str = "floor",
        bone_positions: str = "none",
        upper_chest: str = "auto",
        avatar: str | Avatar | None = None,
        hips_height: float | None = None,
        calibration_state: str | int = "calibrated",
        calibration_mode: str | int = "normal",
        name: str | None = None,
        rearm_after_s: float = 10.0,
    ) -> None:
        if root not in ROOT_MODES:
            raise ValueError(f"vmc: root must be one of {', '.join(ROOT_MODES)}, got {root!r}")
        if isinstance(avatar, str):
            avatar = load_avatar(avatar)  # AvatarError: one line naming the file
        self.poser = VMCPoser(avatar, bone_positions=bone_positions, upper_chest=upper_chest, root=root,
                              hips_height=hips_height)
        state = _lookup(CALIBRATION_STATES, calibration_state, "calibration_state")
        mode = _lookup(CALIBRATION_MODES, calibration_mode, "calibration_mode")
        super().__init__(host, port, name=name or "vmc", rearm_after_s=rearm_after_s)  # (options checked first)
        self.root_mode = root
        self.bone_positions = bone_positions
        self.avatar = avatar
        self.loaded = 1
        self.calibration_state = state
        self.calibration_mode = mode
        self.tracking = 1
        self._t0: float | None = None
        self._bundles: dict[tuple, FloatBundle] = {}  # by /VMC/Ext/OK's arguments (and the bones)

    def set_state(
        self,
        *,
        loaded: bool | None = None,
        calibration_state: str | int | None = None,
        tracking: bool | None = None,
    ) -> None:
        """What the next frames' ``/VMC/Ext/OK`` says (e.g. tracking lost). The daemon
        calls ``set_state(tracking=...)`` (:class:`~tracker_daemon.outputs.base.Output`)."""
        if loaded is not None:
            self.loaded = int(bool(loaded))
        if calibration_state is not None:
            self.calibration_state = _lookup(CALIBRATION_STATES, calibration_state, "calibration_state")
        if tracking is not None:
            self.tracking = int(bool(tracking))

    def encode(self, frame: BodyFrame) -> bytes | None:
        names = tuple(frame.names)
        if names != JOINT_NAMES:
            raise ValueError(f"vmc: frame joints {names} are not the canonical skeleton's")
        if not self.frame_is_finite(frame):
            return None
        # The local and world rotations normalised as one stack (np.linalg.norm's arithmetic, row by row).
        local = np.asarray(frame.local_rotations, dtype=float)
        q = np.concatenate([local, np.asarray(frame.world_rotations, dtype=float)])
        n = np.sqrt(np.add.reduce(q * q, axis=-1, keepdims=True))
        if n.min() < 1e-6:
            return None
        q = q / n
        j = len(local)
        pose = self.poser.pose(q[:j], q[j:], np.asarray(frame.root_position, dtype=float).reshape(3),
                               np.asarray(frame.offsets, dtype=float), np.asarray(frame.world_positions, dtype=float))
        # root (position, rotation), the bones' rows, the time
        values = np.concatenate([pose.root_position, pose.root_rotation, pose.bones.reshape(-1), [0.0]])
        if not all_finite_f32(values[:-1]):
            return None

        if self._t0 is None:
            self._t0 = float(frame.t)
        t_rel = float(frame.t) - self._t0
        if not math.isfinite(t_rel):  # (refused as encode_message refuses it)
            raise NonFiniteError(f"/VMC/Ext/T: non-finite float argument {t_rel!r}")
        try:
            _F32.pack(t_rel)
        except OverflowError:
            raise NonFiniteError(f"/VMC/Ext/T: float argument {t_rel!r} exceeds float32") from None
        values[-1] = t_rel
        return self._bundle(pose.names).pack(values)

    def _bundle(self, names: tuple[str, ...]) -> FloatBundle:
        """This frame's layout: the root, one message per bone, the state (its current arguments), the time."""
        ok = (self.loaded, self.calibration_state, self.calibration_mode, self.tracking)
        b = self._bundles.get((ok, names))
        if b is None:
            b = self._bundles[ok, names] = FloatBundle(
                [("/VMC/Ext/Root/Pos", 7, "root")] + [("/VMC/Ext/Bone/Pos", 7, name) for name in names]
                + [encode_message("/VMC/Ext/OK", [("i", v) for v in ok]), ("/VMC/Ext/T", 1, None)])
        return b


# The bone hierarchy the bones are local to (for receivers and tests that rebuild the body).
VMC_BONE_PARENTS: dict[str, str | None] = {
    n: (JOINT_NAMES[p] if p >= 0 else None) for n, p in zip(JOINT_NAMES, PARENTS)
}
