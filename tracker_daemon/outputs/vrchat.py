"""VRChat OSC trackers output (docs.vrchat.com/docs/osc-trackers).

Per frame, ONE OSC bundle with, for each configured tracker in slot order 1..8:

- ``/tracking/trackers/<slot>/position (f)x (f)y (f)z`` - world position in
  SteamVR's Unity frame (left-handed, +y up, OpenVR's (x, y, z) -> (x, y, -z),
  :mod:`tracker_daemon.outputs.unity`), metres (VRChat: "1.0f = 1m in real-world space");
- ``/tracking/trackers/<slot>/rotation (f)x (f)y (f)z`` - world rotation (S R M) as
  Unity Euler angles in degrees (Z, then X, then Y);

and, when ``send_head`` (default), ``/tracking/trackers/head/position`` and
``/rotation`` from the HMD-derived head (``frame.head_position``/``head_rotation``,
else the reconstructed Head joint), which VRChat uses to align the OSC tracking
space with the avatar's head bone (position every frame, yaw lerped). Euler
(0, 0, 0) is VRChat's neutral forward-looking head: a head looking along
Unity +Z (OpenVR -Z, SteamVR's forward), level.

Trackers: ``hip, chest, left_foot, right_foot, left_knee, right_knee,
left_elbow, right_elbow`` (VRChat's eight: "hip, chest, 2x feet, 2x knees,
2x elbows (upper arms)"). Knee and elbow trackers sit at the knee / elbow
joint (LowerLeg / LowerArm origin) and turn with the segment a real tracker is
strapped to, the thigh / upper arm (VRChat's "(upper arms)").

Default: ``chest, left_knee, right_knee``. The daemon's user wears three VIVE
Trackers on the hips and feet, which VRChat already reads through SteamVR: OSC
trackers add to those (doubled-up trackers fight), and VRChat advises sending
few. See ``docs/outputs.md``.
"""
from __future__ import annotations

import logging
import math
from typing import Sequence

import numpy as np

from tracker_daemon.kinematics.skeleton import JOINT_INDEX, JOINT_NAMES
from tracker_daemon.outputs.base import BodyFrame
from tracker_daemon.outputs.osc_sender import _F32_MAX, FloatBundle, OSCOutput
from tracker_daemon.outputs.unity import world_euler_rows

log = logging.getLogger(__name__)

VRCHAT_DEFAULT_HOST = "127.0.0.1"
VRCHAT_DEFAULT_PORT = 9000
MAX_TRACKERS = 8

# tracker name -> (joint giving the position, joint giving the rotation)
TRACKER_JOINTS: dict[str, tuple[str, str]] = {
    "hip": ("Hips", "Hips"),
    "chest": ("Chest", "Chest"),
    "left_foot": ("LeftFoot", "LeftFoot"),
    "right_foot": ("RightFoot", "RightFoot"),
    "left_knee": ("LeftLowerLeg", "LeftUpperLeg"),
    "right_knee": ("RightLowerLeg", "RightUpperLeg"),
    "left_elbow": ("LeftLowerArm", "LeftUpperArm"),
    "right_elbow": ("RightLowerArm", "RightUpperArm"),
}
ALL_TRACKERS: tuple[str, ...] = tuple(TRACKER_JOINTS)
# What SteamVR's hip and foot trackers do not already give VRChat (docs/outputs.md explains each).
DEFAULT_TRACKERS: tuple[str, ...] = ("chest", "left_knee", "right_knee")
# Names for whole sets, accepted in 'trackers' alone.
TRACKER_SETS: dict[str, tuple[str, ...]] = {"all": ALL_TRACKERS, "default": DEFAULT_TRACKERS}


def parse_trackers(trackers: str | Sequence[str]) -> tuple[str, ...]:
    """Validate a tracker subset ("hip,left_foot", a list, or a set name: "all", "default");
    order = slot order."""
    if isinstance(trackers, str):
        items = [t.strip() for t in trackers.split(",") if t.strip()]
    else:
        items = [str(t).strip() for t in trackers]
    names = tuple(t.lower().replace("-", "_") for t in items)
    if len(names) == 1 and names[0] in TRACKER_SETS:
        return TRACKER_SETS[names[0]]
    for t in names:
        if t not in TRACKER_JOINTS:
            raise ValueError(f"vrchat: unknown tracker {t!r} in 'trackers' (known: {', '.join(ALL_TRACKERS)}; "
                             f"or all, default)")
    dup = sorted({t for t in names if names.count(t) > 1})
    if dup:
        raise ValueError(f"vrchat: tracker(s) listed twice in 'trackers': {', '.join(dup)}")
    if len(names) > MAX_TRACKERS:
        raise ValueError(f"vrchat: at most {MAX_TRACKERS} trackers, got {len(names)} in 'trackers'")
    return names


class VRChatOutput(OSCOutput):
    """Streams :class:`BodyFrame` s as VRChat OSC trackers."""

    kind = "vrchat"

    def __init__(
        self,
        host: str = VRCHAT_DEFAULT_HOST,
        port: int = VRCHAT_DEFAULT_PORT,
        *,
        trackers: str | Sequence[str] = DEFAULT_TRACKERS,
        send_head: bool = True,
        name: str | None = None,
        rearm_after_s: float = 10.0,
    ) -> None:
        # the options checked before the socket opens (a refused option must not leave one open)
        parsed = parse_trackers(trackers)
        if not isinstance(send_head, bool):  # "false" from a quoted YAML value must not mean True
            raise ValueError(f"send_head must be true or false, found {send_head!r}")
        super().__init__(host, port, name=name or "vrchat", rearm_after_s=rearm_after_s)
        self.trackers = parsed
        self.send_head = send_head
        self.slots: dict[str, int] = {t: i + 1 for i, t in enumerate(self.trackers)}
        self._pos_idx = np.array([JOINT_INDEX[TRACKER_JOINTS[t][0]] for t in self.trackers], dtype=int)
        self._rot_idx = np.array([JOINT_INDEX[TRACKER_JOINTS[t][1]] for t in self.trackers], dtype=int)
        self._addresses = [
            (f"/tracking/trackers/{s}/position", f"/tracking/trackers/{s}/rotation")
            for s in range(1, len(self.trackers) + 1)
        ]
        self._pos_rows, self._rot_rows = self._pos_idx.tolist(), self._rot_idx.tolist()
        self._bundles: dict[bool, FloatBundle] = {}  # with and without the head

    def _bundle(self, head: bool) -> FloatBundle:
        b = self._bundles.get(head)
        if b is None:
            addresses = self._addresses + ([("/tracking/trackers/head/position", "/tracking/trackers/head/rotation")]
                                           if head else [])
            b = self._bundles[head] = FloatBundle([(a, 3, None) for pair in addresses for a in pair])
        return b

    def set_state(self, *, tracking: bool) -> None:
        """Nothing to do: VRChat's OSC trackers carry no tracking status."""

    def encode(self, frame: BodyFrame) -> bytes | None:
        if tuple(frame.names) != JOINT_NAMES:
            raise ValueError(f"vrchat: frame joints {tuple(frame.names)} are not the canonical skeleton's")
        if not self.frame_is_finite(frame):
            return None
        wpos = np.asarray(frame.world_positions, dtype=float)
        wrot = np.asarray(frame.world_rotations, dtype=float)
        # A few rows: plain floats (every one is finite: frame_is_finite checked each array they come from).
        p_all, r_all = wpos.tolist(), wrot.tolist()
        pos = [p_all[i] for i in self._pos_rows]
        rot = [r_all[i] for i in self._rot_rows]
        head = self.send_head
        if head:
            hp = frame.head_position if frame.head_position is not None else wpos[JOINT_INDEX["Head"]]
            hr = frame.head_rotation if frame.head_rotation is not None else wrot[JOINT_INDEX["Head"]]
            pos.append(np.asarray(hp, dtype=float).reshape(1, 3)[0].tolist())
            rot.append(np.asarray(hr, dtype=float).reshape(1, 4)[0].tolist())
        for w, x, y, z in rot:
            if math.sqrt(w * w + x * x + y * y + z * z) < 1e-6:  # (np.linalg.norm's sum)
                return None
        # Each tracker's position (SteamVR's map: x, y, -z) and rotation, in message order.
        values = []
        for (x, y, z), e in zip(pos, world_euler_rows(rot)):
            values += (x, y, -z)
            values += e
        if not all(abs(v) <= _F32_MAX for v in values):  # (all_finite_f32; NaN is not <=)
            return None
        return self._bundle(head).pack(values)
