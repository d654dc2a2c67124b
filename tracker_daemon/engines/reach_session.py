"""The reach step's graph alone, through onnxruntime: the IK engine's reach in one ``session.run``.

The ONNX engine's tick graph carries the reach step (``export/reach_graph.py``, the twin of
``engines/reach.py``). The IK engine has no graph of its own, and the numpy step costs it
1.7-2.5 ms a tick, most of it numpy's per-call overhead on one frame. So the same reach graph,
exported alone (``sparseposer-export --reach-graph``), ships with the runtime as
``tracker_daemon/assets/reach.onnx``: it takes no weights, only the skeleton as an input, so one
file serves every user and every model.

The daemon runs it too, for the ticks whose reach the engine's graph cannot serve: with a tick graph older
than format 6 (which steadies and holds the pose itself), where the tracking state or the calibration hold
changed the network's pose, and where the network's pose had rows replaced, it reaches from the changed pose
through this graph (``Daemon.reach_after``; ~0.4 ms where numpy's step costs ~2).

The file says which settings it solves with (metadata ``reach``, ``ReachStep.settings()``); the
daemon hands it the solve only when they are its own, as for the tick graph (``engines/base.py``).
"""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from tracker_daemon.engines.onnx_engine import session_options
from tracker_daemon.kinematics.skeleton import N_JOINTS, SPARSE_JOINTS
from tracker_daemon.paths import REACH_GRAPH

log = logging.getLogger(__name__)

REACH_FORMAT = "sparseposer-reach"
REACH_FORMAT_VERSION = 1
# the graph's inputs: local (J, 4) the pose to reach from, target_pos (6, 3) and target_rot (6, 4) the
# sensors' fed joints (the root at target_pos[0]), offsets (J, 3) the skeleton, weight (6,) per sensor
REACH_INPUTS = ("local", "target_pos", "target_rot", "offsets", "weight")
REACH_OUTPUT = "local_rotations"
N_SPARSE = len(SPARSE_JOINTS)


class ReachGraphError(ValueError):
    """A reach graph file that cannot be used: missing, unreadable, or of another format."""


def reach_props(settings: dict, opset: int, producer: str) -> dict[str, str]:
    """The metadata the exporter writes on the file (what :class:`ReachSession` checks)."""
    return {"format": REACH_FORMAT, "format_version": str(REACH_FORMAT_VERSION),
            "reach": json.dumps(settings, sort_keys=True), "opset": str(int(opset)), "producer": producer}


class ReachSession:
    """``solve(local, target_pos, target_rot, weight)`` = ``ReachStep(offsets, **settings).solve(local,
    target_pos[0], target_pos, target_rot, weight)``, float64 (but for its float32 atans: well under
    a micrometre), through one onnxruntime session on one thread."""

    def __init__(self, path: str | Path = REACH_GRAPH, threads: int = 1) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ReachGraphError(f"{self.path}: no reach graph there (sparseposer-export --reach-graph writes it)")
        try:
            self._session = ort.InferenceSession(str(self.path), session_options(threads),
                                                 providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own types, with messages over several lines
            first = (str(e).splitlines() or [""])[0]
            raise ReachGraphError(f"{self.path}: not a readable ONNX file ({first})") from None
        props = dict(self._session.get_modelmeta().custom_metadata_map)
        if props.get("format") != REACH_FORMAT:
            raise ReachGraphError(f"{self.path}: metadata field 'format' expected {REACH_FORMAT!r}, "
                                  f"found {props.get('format')!r}")
        if props.get("format_version") != str(REACH_FORMAT_VERSION):
            raise ReachGraphError(f"{self.path}: metadata field 'format_version' expected {REACH_FORMAT_VERSION}, "
                                  f"found {props.get('format_version')!r} (re-export it)")
        try:
            settings = json.loads(props.get("reach", ""))
        except ValueError:
            settings = None
        if not isinstance(settings, dict):
            raise ReachGraphError(f"{self.path}: metadata field 'reach' is not a JSON object")
        names = tuple(x.name for x in self._session.get_inputs())
        if sorted(names) != sorted(REACH_INPUTS):
            raise ReachGraphError(f"{self.path}: inputs {', '.join(names)}, expected {', '.join(REACH_INPUTS)}")
        outs = tuple(x.name for x in self._session.get_outputs())
        if outs != (REACH_OUTPUT,):
            raise ReachGraphError(f"{self.path}: outputs {', '.join(outs)}, expected {REACH_OUTPUT}")
        self.settings: dict = settings
        # Inputs and output in buffers of our own, bound once (onnxruntime's IOBinding: a call converts and
        # allocates nothing); each solve copies its arrays in.
        self._in = {"local": np.zeros((N_JOINTS, 4)), "target_pos": np.zeros((N_SPARSE, 3)),
                    "target_rot": np.zeros((N_SPARSE, 4)), "offsets": np.zeros((N_JOINTS, 3)),
                    "weight": np.zeros(N_SPARSE)}
        self._out = np.zeros((N_JOINTS, 4))
        self._binding = self._session.io_binding()
        self._values = [ort.OrtValue.ortvalue_from_numpy(a) for a in (*self._in.values(), self._out)]
        for name, v in zip(self._in, self._values):
            self._binding.bind_ortvalue_input(name, v)
        self._binding.bind_ortvalue_output(REACH_OUTPUT, self._values[-1])

    def set_offsets(self, offsets: np.ndarray) -> None:
        """The calibrated user's skeleton (J, 3); once per calibration."""
        self._copy_in("offsets", offsets)

    def _copy_in(self, name: str, a: np.ndarray) -> None:
        buf = self._in[name]
        a = np.asarray(a, dtype=np.float64)
        if a.shape != buf.shape:
            raise ValueError(f"reach graph: {name} expected shape {buf.shape}, found {a.shape}")
        np.copyto(buf, a)

    def solve(self, local: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray,
              weight: np.ndarray) -> np.ndarray:
        """The reached local rotations (J, 4), a new array."""
        self._copy_in("local", local)
        self._copy_in("target_pos", target_pos)
        self._copy_in("target_rot", target_rot)
        self._copy_in("weight", weight)
        self._session.run_with_iobinding(self._binding)
        return self._out.copy()


def open_reach_session(path: str | Path | None = REACH_GRAPH) -> ReachSession | None:
    """The shipped reach graph, or None (with a warning: the numpy step then runs instead, the same
    body at a higher cost) where it is missing or unusable; ``path`` None: none asked for."""
    if path is None:
        return None
    try:
        return ReachSession(path)
    except (ReachGraphError, ImportError) as e:
        log.warning("%s; the reach runs in numpy", e)
        return None
