"""What the daemon asks of a pose engine: a window of sparse joints in, the current body out.

Implementations: ``tracker_daemon.engines.onnx_engine.OnnxPoseEngine`` (SparsePoser through
onnxruntime, the product) and ``tracker_daemon.engines.ik_engine.IKPoseEngine`` (the
analytic IK baseline, a fallback and a yardstick).

The reach step (``engines/reach.py``) runs after the engine, in numpy. An engine that does it
itself (the ONNX engine on a tick graph exported with it) says so, with no change to the
protocol's required part:

* ``reach_settings``: the settings its solve uses (``ReachStep.settings()``), or None / absent;
* ``infer_reach(sparse_pos, sparse_rot, reach_weight) -> (network_local, reached_local)``: the
  same window, plus the per-sensor easing weights (6,) that the daemon keeps
  (``ReachStep.update``), in one call: the engine's own rotations and the reached ones, on the
  window's last frame (the root at its sensor 0).

The daemon hands the solve over only when ``reach_settings`` equals its own ``ReachStep``'s,
and on the ticks where the tracking state steadies a limb first reaches from the steadied pose itself
(through the shipped reach graph, ``engines/reach_session.py``, or numpy's step where it is not usable).
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class PoseEngine(Protocol):
    window: int  # frames of history the engine wants (64 for SparsePoser)

    def set_skeleton(self, offsets: np.ndarray) -> None:
        """The calibrated user's skeleton offsets (J, 3); once per calibration."""

    def infer(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> np.ndarray:
        """World positions (W, 6, 3) and rotations (W, 6, 4) of the six sparse joints
        (SPARSE_JOINTS order, oldest frame first, the current frame last) ->
        local rotations (J, 4) of the current frame (the engine's own, before any reach step).
        The root is placed by the caller from the root sensor, never predicted."""
