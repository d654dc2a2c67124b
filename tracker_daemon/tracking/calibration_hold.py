"""Holding the calibration pose while the user still stands in it (issue 13).

Right after a Walk-In-Avatar calibration the user is in the T-pose the calibration measured, and the
calibration knows that pose: the calibrated skeleton with its rest rotations. The network does not
know it was just calibrated: a T-pose is rare in its training motion, and it holds the chest, neck and
clavicles off (on the bundled walk the neck 15 degrees, the clavicles 4-16; the upper-arm joints 1-3 cm
from where they are, the hands then out of reach). So while every device is still where the
calibration saw it, the torso is the calibration's own, and it is let go, for good, as the devices move:

- per tick, the farthest of the six sensors' joints from its place in the calibration T-pose;
- the hold's weight is 1 up to ``near_m`` of it and 0 from ``far_m`` (smoothstep between), it falls by
  at most ``1 / let_go_frames`` a tick (the network's torso may be 15 degrees from the T-pose: taken up
  over a quarter of a second, not in the two or three ticks a quick first move takes), and it only
  ever falls (a user walking back into the T-pose gets the network's pose, not a snap to the hold);
- a device that is not tracking ends the hold too (the pose is then the network's and the tracking
  state's business); so does a first tick away from the calibration's places (`run` with a saved
  calibration, the user already elsewhere: no hold at all);
- the weight slerps the torso's rotations (``HELD``: spine, chest, neck, clavicles) towards the rest
  ones, before the reach step. The limbs stay the network's: the reach solves them onto their devices
  from the network's elbows and knees (a straight rest limb would give it no swivel to keep, and a
  straight leg's knee flickers with every millimetre of tracker jitter).

A receiver sees the avatar in the user's T-pose from the first tick, then taking up the network's
pose as the user starts to move, without a jump.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX

HELD = np.array([JOINT_INDEX[n] for n in ("Spine", "Chest", "Neck", "LeftShoulder", "RightShoulder")])


@dataclass
class CalibrationHold:
    rest_positions: np.ndarray  # (6, 3) the sensors' joints in the calibration T-pose, world
    rest_local: np.ndarray  # (J, 4) the calibration T-pose's local rotations
    near_m: float = 0.02  # devices this close to their calibration places: the calibration pose, whole
    far_m: float = 0.08  # any device this far: the network's pose
    let_go_frames: int = 15  # the weight falls from 1 to 0 over at least this many ticks
    _weight: float = field(default=1.0, init=False)
    _started: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        self.rest_positions = np.asarray(self.rest_positions, dtype=float)
        self.rest_local = quat.normalize(np.asarray(self.rest_local, dtype=float))
        if not 0.0 <= self.near_m < self.far_m:
            raise ValueError(f"calibration hold: expected 0 <= near_m < far_m, found {self.near_m}, {self.far_m}")
        if self.let_go_frames < 1:
            raise ValueError(f"calibration hold: let_go_frames must be at least 1, found {self.let_go_frames}")

    @property
    def weight(self) -> float:
        """How much of the calibration pose the body takes now (0: none, from now on)."""
        return self._weight

    def update(self, positions: np.ndarray, tracking: bool) -> float:
        """One tick: the sensors' fed joints (6, 3), whether all six are tracking -> the weight."""
        if self._weight <= 0.0:
            return 0.0
        if not tracking:
            self._weight = 0.0
            return 0.0
        away = float(np.sqrt(np.max(np.sum((np.asarray(positions, float) - self.rest_positions) ** 2, axis=-1))))
        u = min(max((away - self.near_m) / (self.far_m - self.near_m), 0.0), 1.0)
        target = 1.0 - u * u * (3.0 - 2.0 * u)
        if not self._started:  # the first tick: nothing was shown yet, so no let-go to spread (a saved
            self._started = True  # calibration loaded by `run` while the user stands elsewhere: none)
            self._weight = target
        else:
            self._weight = max(min(self._weight, target), self._weight - 1.0 / self.let_go_frames, 0.0)
        return self._weight

    def joint_weights(self) -> np.ndarray:
        """Each joint's share of the calibration pose now (J,): the weight on the torso's, 0 elsewhere
        (what :meth:`apply` does, for a tick graph that does it itself)."""
        w = np.zeros(len(self.rest_local))
        w[HELD] = self._weight
        return w

    def apply(self, local: np.ndarray) -> np.ndarray:
        """The engine's rotations (J, 4), the torso's taken ``weight`` of the way to the calibration pose."""
        return held_pose(local, self.rest_local, self._weight)


def held_pose(local: np.ndarray, rest_local: np.ndarray, weight: float) -> np.ndarray:
    """``local`` (J, 4) with the torso's rotations (``HELD``) taken ``weight`` of the way to ``rest_local``'s
    (0: ``local`` itself; 1 or more: the rest rotations)."""
    if weight <= 0.0:
        return local
    out = np.array(local, dtype=float)
    out[HELD] = rest_local[HELD] if weight >= 1.0 else quat.slerp(out[HELD], rest_local[HELD],
                                                                  np.full(len(HELD), weight))
    return out
