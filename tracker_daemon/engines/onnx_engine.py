"""SparsePoser through onnxruntime: the product's pose engine (no torch).

``OnnxPoseEngine`` implements ``tracker_daemon.engines.base.PoseEngine``:

* it loads the real-time graph (``sparseposer.onnx``) and its static-encoder
  companion (named in the real-time file's metadata, ``sparseposer_static.onnx``),
  checks both files' metadata against the canonical skeleton, the sparse joints
  and the window, and refuses a mismatch with one line naming the field;
* ``set_skeleton(offsets)`` runs the static encoder once per calibration;
* ``infer(sparse_pos, sparse_rot)`` is one ``session.run`` of the tick graph
  (``export/tick_graph.py``): the window of world transforms in, the current frame's
  local rotations out. The graph does all of the per-tick math: the K shift-ensemble
  phase windows (``shift_ensemble.phase_inputs``; K = metadata ``phases``, 1 the
  paper's plain inference), their root-space dual quaternions with each window's sign
  convention and the displacement exactly as training prepares a window
  (``dualquat.sparse_from_world``), the network and the learned IK, the blend of the K
  estimates (``shift_ensemble.blend``) and the local rotations
  (``dualquat.local_from_root_space``). Around it only the rotations' hemisphere is
  kept continuous from tick to tick;
* a file exported with the reach step in its tick graph (metadata ``reach``) says so in
  ``reach_settings`` (None otherwise), and ``infer_reach(sparse_pos, sparse_rot, weight)``
  is then the same one ``session.run`` giving both the network's rotations and the reached
  ones (``engines/reach.py``, with the daemon's per-sensor easing weights); ``infer`` gives
  the network's alone;
* a file whose tick graph also carries the pose smoothing (metadata ``smoothing``,
  ``engines/smoothing.py``) filters the network's rotations from one tick to the next before the
  reach: the engine keeps the filter's last output and feeds it back (``smoothing``, the
  constructor's knob: 0 off, 0.5 the default; ``set_skeleton`` starts it afresh). ``outputs``,
  ``infer_dq`` and ``network_input`` run unfiltered and leave the filter as it was;
* a file whose tick graph also carries the pulls (metadata ``pulls``, format 6: ``pulls_in_graph``)
  takes in ``infer_reach`` the tracking state's steadying and the calibration hold (``steady``,
  ``hold``: a pose and each joint's weight) and reaches from the pose they make, in the same call.

onnxruntime runs single-threaded by default (``threads=1``) so that the engine
coexists with SteamVR and a game; ``threads`` raises the intra-op thread count.
``last_ms`` is the last ``session.run`` alone, in milliseconds (the bench's graph_ms).

A tick's call (``infer``, ``infer_reach``) runs through onnxruntime's IOBinding: its inputs and
outputs live in the engine's own buffers, bound once per skeleton, so that the call converts and
allocates nothing (on a 2-vCPU VM at 60 Hz, 0.13 ms less a call than ``session.run`` with a feed);
what changes from tick to tick is copied into them. The other calls use a plain feed.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from tracker_daemon.engines.metadata import (
    GRAPH_REALTIME,
    GRAPH_STATIC,
    IN_HOLD_POSE,
    IN_HOLD_WEIGHT,
    IN_OFFSETS,
    IN_REACH_WEIGHT,
    IN_SIGN_REF,
    IN_SMOOTH_ALPHA,
    IN_SMOOTH_PREV,
    IN_STEADY_FROM,
    IN_STEADY_WEIGHT,
    IN_WINDOW_POS,
    IN_WINDOW_ROT,
    OUT_DISPLACEMENT,
    OUT_DQ,
    OUT_LOCAL,
    OUT_NETWORK_LOCAL,
    OUT_Q_SPARSE,
    OUT_SIGN_ANCHOR,
    REACH_TICK_OUTPUTS,
    REALTIME_FILE,
    STATIC_FILE,
    TICK_OUTPUTS,
    MetadataError,
    ModelMetadata,
)
from tracker_daemon.engines.shift_ensemble import no_anchor
from tracker_daemon.engines.smoothing import DEFAULT_SMOOTHING, min_alpha
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS, SPARSE_JOINTS
from tracker_daemon.paths import DEFAULT_MODEL_DIR

log = logging.getLogger(__name__)

DEFAULT_MODEL = DEFAULT_MODEL_DIR / REALTIME_FILE
WINDOW = 64
N_SPARSE = len(SPARSE_JOINTS)  # the sensors: the reach weights' length


class EngineError(RuntimeError):
    """The model cannot be loaded or run: one line naming the file and the reason."""


class ModelMismatchError(EngineError, MetadataError):
    """A model file made for another skeleton, window, sensor set or format: one line
    naming the file and the field, expected vs found (both an EngineError and a MetadataError)."""


def session_options(threads: int = 1):
    """The engine's onnxruntime settings: ``threads`` intra-op threads (1 by default),
    one inter-op thread, every graph optimisation, sequential execution."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if threads <= 1:
        # No spinning worker threads competing with the game for the cores.
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.log_severity_level = 3
    return so


def _open(path: Path, threads: int):
    import onnxruntime as ort

    if not path.exists():
        raise EngineError(f"{path}: no model file there")
    try:
        return ort.InferenceSession(str(path), session_options(threads), providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise EngineError(f"{path}: onnxruntime cannot load it ({msg})") from None


def _metadata(session, path: Path) -> ModelMetadata:
    props = dict(session.get_modelmeta().custom_metadata_map)
    return ModelMetadata.from_props(props, path.name)


def _check_io(session, path: Path, name: str, shape: tuple, kind: str = "input", dtype: str = "float") -> None:
    args = session.get_inputs() if kind == "input" else session.get_outputs()
    found = {a.name: a for a in args}
    if name not in found:
        raise MetadataError(f"{path.name}: graph {kind} '{name}' missing (found {', '.join(found) or 'none'})")
    got = tuple(found[name].shape)
    if len(got) != len(shape) or any(isinstance(g, int) and g != e for g, e in zip(got, shape)):
        raise MetadataError(f"{path.name}: graph {kind} '{name}' expected shape {shape}, found {got}")
    if found[name].type != f"tensor({dtype})":
        raise MetadataError(f"{path.name}: graph {kind} '{name}' expected tensor({dtype}), found {found[name].type}")


_NUMPY_TYPES = {"tensor(float)": np.float32, "tensor(double)": np.float64}


class _BoundRun:
    """One tick graph call with its inputs and outputs in buffers the engine owns (onnxruntime's IOBinding:
    the OrtValues wrap the numpy memory, no copy). ``outputs``: the output names, in order."""

    def __init__(self, session, inputs: dict[str, np.ndarray], outputs: list[str]) -> None:
        import onnxruntime as ort

        self.session = session
        self.binding = session.io_binding()
        self._values = []  # kept: the binding holds the OrtValues, these the numpy memory under them
        for name, arr in inputs.items():
            v = ort.OrtValue.ortvalue_from_numpy(arr)
            self._values.append((v, arr))
            self.binding.bind_ortvalue_input(name, v)
        spec = {o.name: o for o in session.get_outputs()}
        self.outputs: list[np.ndarray] = []
        for name in outputs:
            buf = np.empty(tuple(spec[name].shape), dtype=_NUMPY_TYPES[spec[name].type])
            v = ort.OrtValue.ortvalue_from_numpy(buf)
            self._values.append((v, buf))
            self.binding.bind_ortvalue_output(name, v)
            self.outputs.append(buf)

    def run(self) -> list[np.ndarray]:
        """The outputs, in the same buffers every call (the caller copies what it keeps)."""
        self.session.run_with_iobinding(self.binding)
        return self.outputs


class OnnxPoseEngine:
    """SparsePoser (ONNX, onnxruntime) behind the PoseEngine protocol.

    ``model``: the real-time ``.onnx`` file or the directory holding it (default
    ``model/default/``). ``window``: the window the caller will pass (the daemon's
    ring buffer); a file made for another window is refused. ``threads``: intra-op
    threads (1 by default). ``offsets``: optionally calibrate at once.
    """

    name = "onnx"

    def __init__(self, model: str | Path = DEFAULT_MODEL, *, threads: int = 1, window: int = WINDOW,
                 offsets: np.ndarray | None = None, static_model: str | Path | None = None,
                 smoothing: float = DEFAULT_SMOOTHING) -> None:
        self.smoothing = float(smoothing)
        self._alpha_on = np.full(1, min_alpha(smoothing), dtype=np.float32)
        try:
            self._load(model, threads, window, static_model)
        except MetadataError as e:
            if isinstance(e, EngineError):
                raise
            raise ModelMismatchError(str(e)) from None
        if offsets is not None:
            self.set_skeleton(offsets)

    def _load(self, model, threads: int, window: int, static_model) -> None:
        path = Path(model)
        if path.is_dir():
            path = path / REALTIME_FILE
        self.path = path
        self.threads = max(1, int(threads))
        self.window = int(window)
        self.parents = np.asarray(PARENTS)
        self.n_joints = len(JOINT_NAMES)

        self._rt = _open(path, self.threads)
        self.metadata = meta = _metadata(self._rt, path)
        meta.validate(path.name, graph=GRAPH_REALTIME, window=self.window)
        self.batch_dynamic = meta.batch == "dynamic"
        self.phases = int(meta.phases)
        static_path = Path(static_model) if static_model is not None else path.with_name(meta.static_graph or STATIC_FILE)
        self.static_path = static_path
        self._st = _open(static_path, 1)
        smeta = _metadata(self._st, static_path)
        smeta.validate(static_path.name, graph=GRAPH_STATIC, window=self.window)
        if smeta.model_version != meta.model_version:
            raise MetadataError(f"{static_path.name}: metadata field 'model_version' expected {meta.model_version!r} "
                                f"(from {path.name}), found {smeta.model_version!r}")
        J, W, S = self.n_joints, self.window, len(SPARSE_JOINTS)
        _check_io(self._rt, path, IN_WINDOW_POS, (W, S, 3), dtype="double")
        _check_io(self._rt, path, IN_WINDOW_ROT, (W, S, 4), dtype="double")
        _check_io(self._rt, path, IN_OFFSETS, (1, J, 3))
        _check_io(self._rt, path, OUT_LOCAL, (J, 4), "output")
        _check_io(self._rt, path, OUT_DQ, (J, 8), "output")
        _check_io(self._st, static_path, IN_OFFSETS, (1, J, 3))
        # the reach step in the graph: its settings (the daemon compares them with its own), or None
        self.reach_settings: dict | None = dict(meta.reach) if meta.reach else None
        if self.reach_settings is not None:
            _check_io(self._rt, path, IN_REACH_WEIGHT, (S,), dtype="double")
            _check_io(self._rt, path, OUT_NETWORK_LOCAL, (J, 4), "output")
        # the pose smoothing in the graph (beside the reach only: the metadata's validate says so)
        self.smoothing_settings: dict | None = dict(meta.smoothing) if meta.smoothing else None
        if self.smoothing_settings is not None:
            _check_io(self._rt, path, IN_SMOOTH_PREV, (J, 4))
            _check_io(self._rt, path, IN_SMOOTH_ALPHA, (1,))
        # the sign anchor in the graph (format 5): the window's sign convention held from tick to tick
        self.sign_band = float(meta.sign_band)
        if self.sign_band:
            _check_io(self._rt, path, IN_SIGN_REF, (S, 4), dtype="double")
            _check_io(self._rt, path, OUT_SIGN_ANCHOR, (S, 4), "output", dtype="double")
        # the steadying and the hold in the graph too (format 6): every tick one call
        self.pulls_in_graph = self._pull_inputs = bool(meta.pulls)
        if self._pull_inputs:
            for name, shape in ((IN_STEADY_FROM, (J, 4)), (IN_STEADY_WEIGHT, (J,)), (IN_HOLD_POSE, (J, 4)),
                                (IN_HOLD_WEIGHT, (J,))):
                _check_io(self._rt, path, name, shape, dtype="double")
        self._static_names = [o.name for o in self._st.get_outputs()]
        rt_inputs = {i.name for i in self._rt.get_inputs()}
        missing = [n for n in self._static_names if n not in rt_inputs]
        n_own = 3 + (self.reach_settings is not None) + 2 * (self.smoothing_settings is not None) + bool(self.sign_band) \
            + 4 * self._pull_inputs
        if missing or len(rt_inputs) != n_own + len(self._static_names):
            raise MetadataError(f"{path.name}: graph inputs {sorted(rt_inputs)} do not match the static encoder's "
                                f"outputs {self._static_names} and metadata 'reach' {meta.reach}, 'smoothing' {meta.smoothing}, "
                                f"'pulls' {meta.pulls} (files from different exports?)")
        self._pos_shape, self._rot_shape = (W, S, 3), (W, S, 4)
        # preallocated: what a tick asks for (with the reach in the graph, the network's pose is its own output)
        self._local_only = [OUT_LOCAL] if self.reach_settings is None else [OUT_NETWORK_LOCAL]
        self._both = [OUT_NETWORK_LOCAL, OUT_LOCAL]
        if self.sign_band:  # a tick also takes this tick's sign anchor, for the next
            self._local_only.append(OUT_SIGN_ANCHOR)
            self._both.append(OUT_SIGN_ANCHOR)
        self._no_anchor = no_anchor(S)  # the current frame canonical (w >= 0)
        self._outputs = list(TICK_OUTPUTS if self.reach_settings is None else REACH_TICK_OUTPUTS)
        if self.sign_band:
            self._outputs.append(OUT_SIGN_ANCHOR)
        self._no_reach = np.zeros(N_SPARSE)
        self._alpha_off = np.ones(1, dtype=np.float32)
        self._identity = np.zeros((J, 4), dtype=np.float32)
        self._identity[:, 0] = 1.0
        # The tick calls' own input buffers (bound in set_skeleton): the window, the reach weights (0: the
        # network's pose), the filter's last output and its alpha (identity and 1: off), the sign anchor.
        self._b_pos = np.zeros(self._pos_shape)
        self._b_rot = np.zeros(self._rot_shape)
        self._b_weight = np.zeros(N_SPARSE)
        self._b_prev = self._identity.copy()
        self._b_alpha = self._alpha_off.copy()
        self._b_anchor = self._no_anchor.copy()
        self._b_steady_from, self._b_steady_w = np.tile([1.0, 0.0, 0.0, 0.0], (J, 1)), np.ones(J)  # 1: none
        self._b_hold_pose, self._b_hold_w = np.tile([1.0, 0.0, 0.0, 0.0], (J, 1)), np.zeros(J)  # 0: none
        self._filtering = False  # _b_prev holds the filter's last output (else: start afresh)
        self._tick_local: _BoundRun | None = None
        self._tick_both: _BoundRun | None = None
        self._feed: dict[str, np.ndarray] | None = None
        self._prev: np.ndarray | None = None
        self._prev_reached: np.ndarray | None = None
        self.last_ms = 0.0
        log.info("SparsePoser ONNX model %s (%s, split %s), %d thread(s)%s", path, meta.model_version,
                 meta.training_split_hash, self.threads, ", the reach step in the graph" if self.reach_settings else "")

    # ------------------------------------------------------------------ PoseEngine

    def set_skeleton(self, offsets: np.ndarray) -> None:
        """The calibrated skeleton (J, 3) metres: runs the static encoder once."""
        offsets = np.asarray(offsets, dtype=np.float32)
        if offsets.shape != (self.n_joints, 3):
            raise ValueError(f"offsets: expected shape ({self.n_joints}, 3), found {offsets.shape}")
        if not np.isfinite(offsets).all():
            raise ValueError("offsets: not finite")
        o = np.ascontiguousarray(offsets[None])
        feats = self._st.run(None, {IN_OFFSETS: o})
        # The per-skeleton inputs stay in the feed; each tick sets the window's two.
        self._feed = {IN_OFFSETS: o, **{n: np.ascontiguousarray(f, dtype=np.float32)
                                         for n, f in zip(self._static_names, feats)}}
        if self.reach_settings is not None:
            self._feed[IN_REACH_WEIGHT] = self._no_reach  # 0: the network's pose (infer, outputs)
        if self.smoothing_settings is not None:  # off: the calls that do not filter
            self._feed[IN_SMOOTH_PREV] = self._identity
            self._feed[IN_SMOOTH_ALPHA] = self._alpha_off
        self._set_filter(None)
        if self._pull_inputs:  # none, for every call but a tick's that asks for them
            self._feed.update({IN_STEADY_FROM: self._b_steady_from, IN_STEADY_WEIGHT: self._b_steady_w,
                               IN_HOLD_POSE: self._b_hold_pose, IN_HOLD_WEIGHT: self._b_hold_w})
        if self.sign_band:
            self._b_anchor[:] = self._no_anchor
            self._feed[IN_SIGN_REF] = self._b_anchor  # (the other calls start from the tick's anchor too)
        self._prev = None
        self._prev_reached = None
        bound = {**{k: v for k, v in self._feed.items() if k != IN_SIGN_REF},
                 IN_WINDOW_POS: self._b_pos, IN_WINDOW_ROT: self._b_rot}
        if self.reach_settings is not None:
            bound[IN_REACH_WEIGHT] = self._b_weight
        if self.smoothing_settings is not None:
            bound[IN_SMOOTH_PREV], bound[IN_SMOOTH_ALPHA] = self._b_prev, self._b_alpha
        if self.sign_band:
            bound[IN_SIGN_REF] = self._b_anchor
        self._tick_local = _BoundRun(self._rt, bound, self._local_only)
        self._tick_both = _BoundRun(self._rt, bound, self._both) if self.reach_settings is not None else None

    def _window(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> dict[str, np.ndarray]:
        """The feed with this window in it (float64, contiguous: the ring buffer's views pass as they are)."""
        pos, rot = self._checked(sparse_pos, sparse_rot)
        feed = self._feed
        feed[IN_WINDOW_POS] = pos
        feed[IN_WINDOW_ROT] = rot
        return feed

    def _checked(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self._feed is None:
            raise RuntimeError("OnnxPoseEngine: call set_skeleton(offsets) first")
        pos = np.ascontiguousarray(sparse_pos, dtype=np.float64)
        rot = np.ascontiguousarray(sparse_rot, dtype=np.float64)
        if pos.shape != self._pos_shape:
            raise ValueError(f"sparse_pos: expected shape {self._pos_shape}, found {pos.shape}")
        if rot.shape != self._rot_shape:
            raise ValueError(f"sparse_rot: expected shape {self._rot_shape}, found {rot.shape}")
        if not (np.isfinite(pos).all() and np.isfinite(rot).all()):  # 3 us: the daemon never sends one
            raise ValueError("sparse input: not finite")
        return pos, rot

    def _tick_window(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> None:
        """This window into the tick calls' bound buffers."""
        pos, rot = self._checked(sparse_pos, sparse_rot)
        np.copyto(self._b_pos, pos)
        np.copyto(self._b_rot, rot)

    def _run(self, names: list[str], feed: dict[str, np.ndarray]) -> list[np.ndarray]:
        t0 = time.perf_counter()
        outs = self._rt.run(names, feed)
        self.last_ms = (time.perf_counter() - t0) * 1000.0
        return outs

    def outputs(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray,
                reach_weight: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Every output of the tick graph for one window (see ``engines/metadata.py``): local_rotations,
        dq, phase_dq, generator_dq, q_sparse, displacement, and with the reach in the graph
        network_local_rotations (``reach_weight``: its weights, default 0; no hemisphere alignment)."""
        feed = self._window(sparse_pos, sparse_rot)
        if self.reach_settings is not None:
            feed = dict(feed)  # the weights for this call only
            feed[IN_REACH_WEIGHT] = self._no_reach if reach_weight is None else self._weights(reach_weight)
        return dict(zip(self._outputs, self._run(self._outputs, feed)))

    def network_input(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World transforms (W, 6, 3), (W, 6, 4) -> the network input the graph prepared: q_sparse
        (K, W, 6, 8) and displacement (K, W, 3) of the K phase windows (float32)."""
        q, d = self._run([OUT_Q_SPARSE, OUT_DISPLACEMENT], self._window(sparse_pos, sparse_rot))
        return q, d

    def infer_dq(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> np.ndarray:
        """The raw output: root-space DQs (J, 8) of the current frame after the learned IK (the
        blend of the K phase estimates)."""
        return self._run([OUT_DQ], self._window(sparse_pos, sparse_rot))[0].astype(np.float64)

    def infer(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray) -> np.ndarray:
        """Local rotations (J, 4) of the current (last) frame, the network's: one session.run."""
        self._tick_window(sparse_pos, sparse_rot)
        local = self._run_tick(self._tick_local)[0]
        self._prev = local = _aligned(local.astype(np.float64), self._prev)
        return local

    def infer_reach(self, sparse_pos: np.ndarray, sparse_rot: np.ndarray, reach_weight: np.ndarray,
                    steady: tuple[np.ndarray, np.ndarray] | None = None,
                    hold: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """With the reach step in the graph (``reach_settings`` not None): the network's local
        rotations (J, 4) and the reached ones, the limbs and head of the sensors eased by
        ``reach_weight`` (6,) onto the window's last frame (``ReachStep.solve``): one session.run.

        With the pulls in the graph (``pulls_in_graph``), the reach from the network's pose steadied
        (``steady``: the pose to steady from (J, 4) and each joint's weight (J,), 1: the network's) and then
        held (``hold``: the calibration pose (J, 4) and each joint's weight (J,), 0: none), as
        ``TrackingState.steady`` and ``CalibrationHold.apply`` change it; None: not changed."""
        if self.reach_settings is None:
            raise RuntimeError(f"{self.path.name}: this model's tick graph has no reach step (re-export it)")
        if (steady is not None or hold is not None) and not self.pulls_in_graph:
            raise RuntimeError(f"{self.path.name}: this model's tick graph has no steadying or hold (format "
                               f"{self.metadata.format_version}; re-export it)")
        self._tick_window(sparse_pos, sparse_rot)
        np.copyto(self._b_weight, self._weights(reach_weight))
        try:
            if steady is not None:
                self._pull_in(self._b_steady_from, self._b_steady_w, steady, "steady")
            if hold is not None:
                self._pull_in(self._b_hold_pose, self._b_hold_w, hold, "hold")
            net, reached = self._run_tick(self._tick_both)
        finally:
            self._b_weight[:] = 0.0  # the network's pose, for infer
            self._b_steady_w[:] = 1.0  # no pulls, for the next call
            self._b_hold_w[:] = 0.0
        self._prev = net = _aligned(net.astype(np.float64), self._prev)
        self._prev_reached = reached = _aligned(reached.astype(np.float64), self._prev_reached)
        return net, reached

    @property
    def sign_anchor(self) -> np.ndarray | None:
        """(6, 4) the sign anchor the next tick starts from (``shift_ensemble.anchored_sign``; the
        identity: none yet), or None for a file without one (format 4 and older)."""
        return self._b_anchor.copy() if self.sign_band and self._feed is not None else None

    def _run_tick(self, bound: _BoundRun | None) -> list[np.ndarray]:
        """A tick's run (its outputs' first: the network's pose), in the bound buffers. With the smoothing
        in the graph, the filter runs from its last output (none yet: passed through, and it starts), and
        this output is kept as its past; with the sign anchor, this tick's is kept for the next (the
        outputs' last, not returned). The outputs are the binding's buffers: the caller copies them."""
        if bound is None:
            raise RuntimeError("OnnxPoseEngine: call set_skeleton(offsets) first")
        t0 = time.perf_counter()
        outs = bound.run()
        self.last_ms = (time.perf_counter() - t0) * 1000.0
        if self.sign_band:
            anchor = outs[-1]
            # a window that was not finite must not anchor the next: the next starts canonical instead
            np.copyto(self._b_anchor, anchor if np.isfinite(anchor).all() else self._no_anchor)
            outs = outs[:-1]
        if self.smoothing_settings is not None:
            self._keep_smoothed(outs[0])
        return outs

    @property
    def _smoothed(self) -> np.ndarray | None:
        """The filter's last output (float32), or None: it starts afresh."""
        return self._b_prev if self._filtering else None

    def _keep_smoothed(self, local: np.ndarray) -> None:
        # a pose that is not finite must not become the filter's past for good: it starts afresh instead
        self._set_filter(local if np.isfinite(local).all() else None)

    def _set_filter(self, last: np.ndarray | None) -> None:
        """The bound filter inputs: from ``last`` (the filter on), or afresh (identity, alpha 1: off)."""
        self._filtering = last is not None
        np.copyto(self._b_prev, self._identity if last is None else last)
        np.copyto(self._b_alpha, self._alpha_on if self._filtering else self._alpha_off)

    def _pull_in(self, pose_buf: np.ndarray, weight_buf: np.ndarray, pull: tuple[np.ndarray, np.ndarray],
                 what: str) -> None:
        pose, weight = (np.asarray(a, dtype=np.float64) for a in pull)
        if pose.shape != pose_buf.shape or weight.shape != weight_buf.shape:
            raise ValueError(f"{what}: expected shapes {pose_buf.shape} and {weight_buf.shape}, found {pose.shape} "
                             f"and {weight.shape}")
        np.copyto(pose_buf, pose)
        np.copyto(weight_buf, weight)

    @staticmethod
    def _weights(w: np.ndarray) -> np.ndarray:
        w = np.ascontiguousarray(w, dtype=np.float64)
        if w.shape != (N_SPARSE,):
            raise ValueError(f"reach_weight: expected shape ({N_SPARSE},), found {w.shape}")
        return w

    def describe(self) -> str:
        m = self.metadata
        return (f"SparsePoser ONNX {self.path.name} ({m.model_version}, window {m.window}, "
                f"{self.phases} phase{'s' if self.phases != 1 else ''}, "
                f"{'the reach step in the graph, ' if self.reach_settings else ''}"
                f"{f'smoothing {self.smoothing:g}, ' if self.smoothing_settings else ''}"
                f"{self.threads} thread{'s' if self.threads != 1 else ''})")


def _aligned(local: np.ndarray, prev: np.ndarray | None) -> np.ndarray:
    """quat.align_hemisphere, inlined (in place): the receivers see a continuous stream."""
    if prev is not None:
        local *= np.where(np.einsum("ij,ij->i", local, prev) < 0.0, -1.0, 1.0)[:, None]
    return local
