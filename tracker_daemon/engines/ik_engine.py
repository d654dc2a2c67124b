"""The analytic IK baseline (``tracker_daemon/engines/analytic_ik.py``, numpy only) behind the PoseEngine protocol.

A fallback when no ONNX model is at hand (``--engine ik``) and the yardstick the
learned model is compared against. It solves each frame on its own: of the
window it is given it reads only the current (last) frame, with the plain-float
twin of the solver (``analytic_ik_frame.FrameIK``: the same solve, ~0.15 ms instead
of numpy's several ms on one frame). The reach step after it runs through the reach graph
that ships with the runtime (``engines/reach_session.py``: ~1 ms against numpy's ~2), handed
over as the ONNX engine's is (``engines/base.py``): ``reach_settings`` and ``infer_reach``.
Without that file (or with ``reach_graph=None``) the daemon runs the numpy step, the same body.
``last_ms`` is the last call's solve (and reach: the bench's graph_ms for this engine).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from tracker_daemon.engines.analytic_ik import IKBaseline, IKBaselineConfig
from tracker_daemon.engines.analytic_ik_frame import FrameIK
from tracker_daemon.engines.reach_session import open_reach_session
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, TPOSE_LOCAL
from tracker_daemon.paths import REACH_GRAPH


class IKPoseEngine:
    name = "ik"

    def __init__(self, offsets: np.ndarray | None = None, config: IKBaselineConfig | None = None,
                 window: int = 64, reach_graph: str | Path | None = REACH_GRAPH) -> None:
        # The window only sizes the daemon's ring buffer; IK reads the last frame.
        self.window = int(window)
        self.config = config
        self._ik: FrameIK | None = None
        self._prev: np.ndarray | None = None
        self.last_ms = 0.0
        self._reach = open_reach_session(reach_graph)
        # None: the daemon runs the reach step after it, in numpy (engines/base.py)
        self.reach_settings = self._reach.settings if self._reach is not None else None
        self.reach_path = self._reach.path if self._reach is not None else None
        if offsets is not None:
            self.set_skeleton(offsets)

    def set_skeleton(self, offsets: np.ndarray) -> None:
        # The toes at the T-pose's flat-foot rotation: the foot tracker's joint as the calibration measured it
        toes_rest = TPOSE_LOCAL[[JOINT_INDEX["LeftToes"], JOINT_INDEX["RightToes"]]]
        self._ik = FrameIK(IKBaseline(np.asarray(offsets, dtype=float), self.config, toes_rest))
        self._prev = None
        if self._reach is not None:
            self._reach.set_offsets(offsets)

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

    def infer_reach(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray,
                    reach_weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The IK pose (J, 4) and the reached one, the sensors' limbs and head eased by ``reach_weight``
        (6,) onto the window's last frame (``ReachStep.solve``), through the reach graph."""
        if self._reach is None:
            raise RuntimeError("IKPoseEngine: no reach graph (reach_settings is None)")
        t0 = time.perf_counter()
        local = self.infer(sparse_pos, sparse_rot)
        reached = self._reach.solve(local, sparse_pos[-1], sparse_rot[-1], reach_weight)
        self.last_ms = (time.perf_counter() - t0) * 1000.0
        return local, reached

    def describe(self) -> str:
        where = f"reach graph {self._reach.path.name}" if self._reach is not None else "numpy reach"
        return f"analytic IK baseline (tracker_daemon/engines/analytic_ik.py; {where})"
