"""The analytic IK baseline (``tracker_daemon/engines/analytic_ik.py``, numpy only) behind the PoseEngine protocol.

A fallback when no ONNX model is at hand (``--engine ik``) and the yardstick the
learned model is compared against. It solves each frame on its own: of the
window it is given it reads only the current (last) frame, with the plain-float
twin of the solver (``analytic_ik_frame.FrameIK``: the same solve, ~0.15 ms instead
of numpy's several ms on one frame). ``last_ms`` is the last solve alone (the
bench's graph_ms for this engine).
"""
from __future__ import annotations

import time

import numpy as np

from tracker_daemon.engines.analytic_ik import IKBaseline, IKBaselineConfig
from tracker_daemon.engines.analytic_ik_frame import FrameIK
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, TPOSE_LOCAL


class IKPoseEngine:
    name = "ik"
    reach_settings = None  # the daemon runs the reach step after it, in numpy (engines/base.py)

    def __init__(self, offsets: np.ndarray | None = None, config: IKBaselineConfig | None = None,
                 window: int = 64) -> None:
        # The window only sizes the daemon's ring buffer; IK reads the last frame.
        self.window = int(window)
        self.config = config
        self._ik: FrameIK | None = None
        self._prev: np.ndarray | None = None
        self.last_ms = 0.0
        if offsets is not None:
            self.set_skeleton(offsets)

    def set_skeleton(self, offsets: np.ndarray) -> None:
        # The toes at the T-pose's flat-foot rotation: the foot tracker's joint as the calibration measured it
        toes_rest = TPOSE_LOCAL[[JOINT_INDEX["LeftToes"], JOINT_INDEX["RightToes"]]]
        self._ik = FrameIK(IKBaseline(np.asarray(offsets, dtype=float), self.config, toes_rest))
        self._prev = None

    def infer(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> np.ndarray:
        if self._ik is None:
            raise RuntimeError("IKPoseEngine: call set_skeleton(offsets) first")
        t0 = time.perf_counter()
        local, _root = self._ik.solve(sparse_pos[-1], sparse_rot[-1])
        self.last_ms = (time.perf_counter() - t0) * 1000.0
        local /= np.linalg.norm(local, axis=-1, keepdims=True)  # quat.normalize (the solve's are unit already)
        prev = self._prev
        if prev is not None:  # quat.align_hemisphere
            local *= np.where(np.einsum("ij,ij->i", local, prev) < 0.0, -1.0, 1.0)[:, None]
        self._prev = local
        return local

    def describe(self) -> str:
        return "analytic IK baseline (tracker_daemon/engines/analytic_ik.py)"
