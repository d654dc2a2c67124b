"""The metadata schema of the exported SparsePoser ONNX files (torch-free).

Written by ``export/onnx_export.py`` into each file's ``metadata_props`` (string
key -> string value; lists and arrays as JSON) and checked by
``tracker_daemon/engines/onnx_engine.py`` before a session is used, so that a model trained
for another skeleton, window or sensor set is refused with a one-line message
naming the field, what was expected and what was found, instead of producing
garbage.

Three graphs make one model (see ``benchmarks/inference.md``):

* ``static_encoder`` - offsets (1, J, 3) metres -> ``static_0..static_{L-1}``,
  the decoder's per-block skeleton terms; run once per calibration.
* ``realtime`` - the tick graph, everything one tick computes:
  ``window_pos`` (W, 6, 3) and ``window_rot`` (W, 6, 4), float64, the six sparse
  joints' world transforms (oldest frame first), ``offsets`` (1, J, 3) and the static
  terms -> ``local_rotations`` (J, 4) of the current frame; also ``dq`` (J, 8) its
  root-space dual quaternions, ``phase_dq`` / ``generator_dq`` (K, J, 8) each phase's
  estimate after / before the learned IK, and ``q_sparse`` (K, W, 6, 8) /
  ``displacement`` (K, W, 3), the network's input as the graph prepared it.
  With the reach step in the graph (metadata ``reach``: the settings of
  ``tracker_daemon/engines/reach.py`` it solves with, ``{}`` or absent: none), one more input,
  ``reach_weight`` (6,) float64, the per-sensor easing weights (0: the network's pose), and one
  more output, ``network_local_rotations`` (J, 4), the rotations before the reach;
  ``local_rotations`` is then the reached pose.
  With the pose smoothing in the graph too (metadata ``smoothing``: ``{"open_chord": c}``, and from
  21 Dec 2026 the hips' ``root_power`` and ``root_open_chord`` (absent: 1 and ``open_chord``),
  ``tracker_daemon/engines/smoothing.py``; only beside the reach), two more inputs:
  ``smooth_prev`` (J, 4) float32, the filter's last output (its ``network_local_rotations``), and
  ``smooth_alpha_min`` (1,) float32 (1: off, the network's pose as it is); the network's rotations
  are filtered before the reach, and ``network_local_rotations`` is the filtered pose.
  With the sign anchor (metadata ``sign_band`` > 0, ``shift_ensemble.anchored_sign``), one more input,
  last of the graph's own, ``sign_ref`` (6, 4) float64 (the tick before's anchor; the identity at
  the first), and one more output, last, ``sign_anchor`` (6, 4) float64, this tick's.
  With the pulls in the graph (metadata ``pulls``: ``["steady", "hold"]``, only beside the reach and the
  smoothing), four more inputs after the smoothing's: ``steady_from`` (J, 4) and ``steady_weight`` (J,),
  float64, the tracking state's steadying (``TrackingState.steady``: each joint slerped from
  ``steady_from`` to the network's rotation by its weight; 1: the network's), and ``hold_pose`` (J, 4)
  and ``hold_weight`` (J,), float64, the calibration hold (``CalibrationHold.apply``: each joint slerped
  towards ``hold_pose`` by its weight; 0: none), both on the network's filtered pose before the reach,
  as the daemon does them; with every weight neutral the graph is the one without them, bit for bit.
  ``phases`` K is the shift ensemble (tracker_daemon/engines/shift_ensemble.py): K
  phase windows, their estimates blended in the graph; K = 1 is the paper's plain
  inference.
* ``network`` (``sparseposer_batch.onnx``, offline) - the network alone on prepared
  windows: ``q_sparse`` (B, W, 6, 8) raw root-space dual quaternions, ``displacement``
  (B, W, 3) metres, ``offsets`` (B, J, 3) and the static terms -> ``dq`` (B, J, 8) after
  the learned IK, ``generator_dq`` before it; B symbolic (``batch`` "dynamic"), in
  groups of K windows of one moment, element k of a group giving its frame W-1-k.

Format version 2 is the one with the tick graph, 3 the one whose tick graph may carry the reach
step, 4 the one whose tick graph may also carry the pose smoothing, 5 the one whose tick graph holds its
sign convention from tick to tick, 6 the one whose tick graph may also steady and hold the pose before
the reach (all five read); version-1 files
(the network as the real-time graph) are refused: re-export the checkpoint with ``sparseposer-export``.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from tracker_daemon.kinematics.skeleton import (
    JOINT_NAMES,
    PARENTS,
    REFERENCE_OFFSETS,
    SPARSE_JOINTS,
)

FORMAT = "sparseposer-onnx"
# 6: the tick graph may steady and hold the pose before the reach (inputs steady_from, steady_weight,
# hold_pose, hold_weight, metadata field pulls; 5 and older: the daemon does both in numpy, then the reach
# graph, on the ticks that need them);
# 5: the tick graph's sign convention is anchored and held (input sign_ref, output sign_anchor, metadata
# field sign_band; 4 and older: each window canonical at its own last frame, still read);
# 4: the tick graph may carry the pose smoothing (inputs smooth_prev, smooth_alpha_min, metadata field
# smoothing); 3: the reach step (input reach_weight, metadata field reach), no smoothing (still read: the
# pose goes unsmoothed); 2: neither (still read: the daemon runs the reach in numpy after it);
# 1: the network as the real-time graph (refused)
FORMAT_VERSION = 6
SUPPORTED_FORMAT_VERSIONS = (2, 3, 4, 5, 6)

GRAPH_REALTIME = "realtime"
GRAPH_STATIC = "static_encoder"
GRAPH_NETWORK = "network"

# File names of the default export (model/default/).
REALTIME_FILE = "sparseposer.onnx"
STATIC_FILE = "sparseposer_static.onnx"
BATCH_FILE = "sparseposer_batch.onnx"

# Graph I/O names. The tick graph (realtime):
IN_WINDOW_POS = "window_pos"
IN_WINDOW_ROT = "window_rot"
IN_OFFSETS = "offsets"
OUT_LOCAL = "local_rotations"
OUT_DQ = "dq"
OUT_PHASE_DQ = "phase_dq"
OUT_GENERATOR_DQ = "generator_dq"
OUT_Q_SPARSE = "q_sparse"
OUT_DISPLACEMENT = "displacement"
TICK_OUTPUTS = (OUT_LOCAL, OUT_DQ, OUT_PHASE_DQ, OUT_GENERATOR_DQ, OUT_Q_SPARSE, OUT_DISPLACEMENT)
# with the reach step in the tick graph (metadata ``reach``)
IN_REACH_WEIGHT = "reach_weight"
OUT_NETWORK_LOCAL = "network_local_rotations"
REACH_TICK_OUTPUTS = TICK_OUTPUTS + (OUT_NETWORK_LOCAL,)
REACH_SETTINGS = ("legs", "head_passes", "twist_share")  # the keys of metadata ``reach``
# with the pose smoothing in the tick graph (metadata ``smoothing``)
IN_SMOOTH_PREV = "smooth_prev"
IN_SMOOTH_ALPHA = "smooth_alpha_min"
SMOOTHING_SETTINGS = ("open_chord",)  # the keys of metadata ``smoothing`` (and, from 21 Dec 2026, root_power, root_open_chord)
# with the sign anchor in the tick graph (metadata ``sign_band``)
IN_SIGN_REF = "sign_ref"
OUT_SIGN_ANCHOR = "sign_anchor"
# with the pulls in the tick graph (metadata ``pulls``)
IN_STEADY_FROM = "steady_from"
IN_STEADY_WEIGHT = "steady_weight"
IN_HOLD_POSE = "hold_pose"
IN_HOLD_WEIGHT = "hold_weight"
PULL_INPUTS = (IN_STEADY_FROM, IN_STEADY_WEIGHT, IN_HOLD_POSE, IN_HOLD_WEIGHT)
PULLS = ["steady", "hold"]  # the metadata's ``pulls``: the two, in their order
# the network graph (offline, dynamic batch): outputs OUT_DQ and OUT_GENERATOR_DQ
IN_Q_SPARSE = "q_sparse"
IN_DISPLACEMENT = "displacement"
STATIC_PREFIX = "static_"

OFFSET_TOLERANCE = 1e-5  # metres: reference offsets compared with this slack


class MetadataError(ValueError):
    """A model file's metadata is missing, unreadable or does not match: one line."""


@dataclass
class ModelMetadata:
    graph: str
    joint_names: list[str]
    parents: list[int]
    reference_offsets: list[list[float]]
    sparse_joints: list[int]
    window: int
    fps: float
    future_frames: int
    model_version: str
    training_split_hash: str
    format_version: int = FORMAT_VERSION
    batch: str = "1"  # "1" or "dynamic"
    static_graph: str = ""  # realtime and network graphs: the companion static-encoder file name
    static_outputs: list[str] = field(default_factory=list)
    opset: int = 0
    producer: str = ""
    phases: int = 1  # shift-ensemble phases (realtime graphs)
    reach: dict[str, Any] = field(default_factory=dict)  # realtime: the reach step's settings in the graph ({}: none)
    smoothing: dict[str, Any] = field(default_factory=dict)  # realtime: the pose smoothing's settings ({}: none)
    sign_band: float = 0.0  # realtime: the sign anchor's band (0: none, each window canonical at its last frame)
    pulls: list[str] = field(default_factory=list)  # realtime: ["steady", "hold"] in the graph ([]: none)
    config: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, str] = field(default_factory=dict)  # any other metadata_props, as found

    # ------------------------------------------------------------------ (de)serialisation

    def to_props(self) -> dict[str, str]:
        props = {
            "format": FORMAT,
            "format_version": str(int(self.format_version)),
            "graph": self.graph,
            "batch": self.batch,
            "joint_names": json.dumps(list(self.joint_names)),
            "parents": json.dumps([int(p) for p in self.parents]),
            "reference_offsets": json.dumps([[round(float(v), 7) for v in row] for row in self.reference_offsets]),
            "sparse_joints": json.dumps([int(j) for j in self.sparse_joints]),
            "sparse_joint_names": json.dumps([self.joint_names[int(j)] for j in self.sparse_joints]),
            "window": str(int(self.window)),
            "fps": repr(float(self.fps)),
            "future_frames": str(int(self.future_frames)),
            "model_version": self.model_version,
            "training_split_hash": self.training_split_hash,
            "static_graph": self.static_graph,
            "static_outputs": json.dumps(list(self.static_outputs)),
            "opset": str(int(self.opset)),
            "producer": self.producer,
            "phases": str(int(self.phases)),
            "reach": json.dumps(self.reach, sort_keys=True),
            "smoothing": json.dumps(self.smoothing, sort_keys=True),
            "sign_band": repr(float(self.sign_band)),
            "pulls": json.dumps(list(self.pulls)),
            "config": json.dumps(self.config, sort_keys=True),
        }
        props.update({k: v for k, v in self.extra.items() if k not in props})
        return props

    @classmethod
    def from_props(cls, props: Mapping[str, str], source: str = "model") -> "ModelMetadata":
        """Parse ``metadata_props``; a missing or unreadable field is a one-line MetadataError."""
        fmt = props.get("format")
        if fmt != FORMAT:
            raise MetadataError(f"{source}: metadata field 'format' expected {FORMAT!r}, found {fmt!r} "
                                "(not a SparsePoser ONNX export)")
        fv = _parse(props, "format_version", int, source)
        if fv not in SUPPORTED_FORMAT_VERSIONS:
            raise MetadataError(f"{source}: metadata field 'format_version' expected one of "
                                f"{', '.join(map(str, SUPPORTED_FORMAT_VERSIONS))}, found {fv} "
                                + ("(an export of an older version: re-export the checkpoint with sparseposer-export)"
                                   if fv < FORMAT_VERSION else "(unknown format version)"))
        static = props.get("static_graph", "")
        if static and (Path(static).name != static or static in (".", "..")):  # beside this file, nowhere else
            raise MetadataError(f"{source}: metadata field 'static_graph' expected a file name beside it, "
                                f"found {static[:60]!r}")
        known = {"format", "format_version", "graph", "batch", "joint_names", "parents", "reference_offsets",
                 "sparse_joints", "sparse_joint_names", "window", "fps", "future_frames", "model_version",
                 "training_split_hash", "static_graph", "static_outputs", "opset", "producer", "config", "phases",
                 "reach", "smoothing", "sign_band", "pulls"}
        return cls(
            graph=_parse(props, "graph", str, source),
            joint_names=_parse(props, "joint_names", _json_list(str), source),
            parents=_parse(props, "parents", _json_list(int), source),
            reference_offsets=_parse(props, "reference_offsets", _json_list(list), source),
            sparse_joints=_parse(props, "sparse_joints", _json_list(int), source),
            window=_parse(props, "window", int, source),
            fps=_parse(props, "fps", float, source),
            future_frames=_parse(props, "future_frames", int, source),
            model_version=_parse(props, "model_version", str, source),
            training_split_hash=_parse(props, "training_split_hash", str, source),
            format_version=fv,
            batch=props.get("batch", "1"),
            static_graph=static,
            static_outputs=_parse(props, "static_outputs", _json_list(str), source) if "static_outputs" in props else [],
            opset=_parse(props, "opset", int, source) if props.get("opset") else 0,
            producer=props.get("producer", ""),
            phases=_parse(props, "phases", int, source) if "phases" in props else 1,
            reach=_parse(props, "reach", _json_dict, source) if props.get("reach") else {},  # absent: none
            smoothing=_parse(props, "smoothing", _json_dict, source) if props.get("smoothing") else {},
            sign_band=_parse(props, "sign_band", float, source) if props.get("sign_band") else 0.0,
            pulls=_parse(props, "pulls", _json_list(str), source) if props.get("pulls") else [],
            config=_parse(props, "config", _json_dict, source) if props.get("config") else {},
            extra={k: v for k, v in props.items() if k not in known},
        )

    # ------------------------------------------------------------------ validation

    def validate(self, source: str = "model", *, graph: str | None = None, window: int | None = None,
                 joint_names=JOINT_NAMES, parents=PARENTS, sparse_joints=SPARSE_JOINTS,
                 reference_offsets=REFERENCE_OFFSETS, future_frames: int | None = 0) -> None:
        """Refuse a model that does not fit this runtime: one line naming the field,
        expected vs found. ``None`` skips a check."""

        def bad(name: str, exp, found, note: str = "") -> MetadataError:
            return MetadataError(f"{source}: metadata field '{name}' expected {exp}, found {found}{note}")

        if graph is not None and self.graph != graph:
            raise bad("graph", repr(graph), repr(self.graph))
        if self.batch not in ("1", "dynamic"):
            raise bad("batch", "'1' or 'dynamic'", repr(self.batch))
        if joint_names is not None:
            exp = list(joint_names)
            if len(self.joint_names) != len(exp):
                raise bad("joint_names", f"{len(exp)} joints", f"{len(self.joint_names)}")
            for i, (a, b) in enumerate(zip(self.joint_names, exp)):
                if a != b:
                    raise bad("joint_names", f"{b!r} at index {i}", repr(a))
        if parents is not None:
            exp = [int(p) for p in parents]
            if len(self.parents) != len(exp):
                raise bad("parents", f"{len(exp)} entries", f"{len(self.parents)}")
            if list(self.parents) != exp:
                i = next(i for i, (a, b) in enumerate(zip(self.parents, exp)) if a != b)
                raise bad("parents", f"{exp[i]} at joint {i}", f"{self.parents[i]}")
        if sparse_joints is not None:
            exp = [int(j) for j in sparse_joints]
            if list(self.sparse_joints) != exp:
                raise bad("sparse_joints", exp, list(self.sparse_joints))
        if window is not None and self.window != int(window):
            raise bad("window", int(window), self.window)
        if future_frames is not None and self.future_frames != int(future_frames):
            raise bad("future_frames", int(future_frames), self.future_frames,
                      " (the runtime shows the window's last frame)")
        if reference_offsets is not None:
            exp = np.asarray(reference_offsets, dtype=float)
            try:
                found = np.asarray(self.reference_offsets, dtype=float)
            except (TypeError, ValueError):
                raise bad("reference_offsets", f"a {exp.shape[0]}x3 array", "unreadable values") from None
            if found.shape != exp.shape:
                raise bad("reference_offsets", f"shape {exp.shape}", f"shape {found.shape}")
            err = np.abs(found - exp).max(initial=0.0)
            if err > OFFSET_TOLERANCE:
                j = int(np.unravel_index(np.argmax(np.abs(found - exp)), exp.shape)[0])
                raise bad("reference_offsets", f"{exp[j].tolist()} at joint {j}", f"{found[j].tolist()}")
        if not (math.isfinite(self.fps) and self.fps > 0):
            raise bad("fps", "a positive frame rate", self.fps)
        if not 1 <= self.phases <= max(1, self.window // 2):
            raise bad("phases", f"1..{max(1, self.window // 2)}", self.phases)
        if self.reach:
            if self.graph != GRAPH_REALTIME:
                raise bad("reach", "{} (only the tick graph carries the reach step)", self.reach)
            missing = [k for k in REACH_SETTINGS if k not in self.reach]
            if missing:
                raise bad("reach", f"the settings {', '.join(REACH_SETTINGS)}", f"{self.reach} (no {missing[0]})")
        if self.smoothing:
            if not self.reach:
                raise bad("smoothing", "{} (the pose smoothing comes only with the reach step in the graph)",
                          self.smoothing)
            missing = [k for k in SMOOTHING_SETTINGS if k not in self.smoothing]
            if missing:
                raise bad("smoothing", f"the settings {', '.join(SMOOTHING_SETTINGS)}",
                          f"{self.smoothing} (no {missing[0]})")
            for key in ("open_chord", "root_open_chord"):  # the hips' own: files from 21 Dec 2026 on
                chord = self.smoothing.get(key, 1.0)
                if not isinstance(chord, (int, float)) or not 0.0 < float(chord) <= 2.0:
                    raise bad("smoothing", f"{key} in (0, 2]", repr(chord))
            power = self.smoothing.get("root_power", 1.0)
            if not isinstance(power, (int, float)) or not 0.0 < float(power) <= 10.0:
                raise bad("smoothing", "root_power in (0, 10]", repr(power))
        if self.pulls:
            if list(self.pulls) != PULLS:
                raise bad("pulls", PULLS, list(self.pulls))
            if not (self.reach and self.smoothing):
                raise bad("pulls", "[] (the pulls come only with the reach step and the smoothing in the graph)",
                          list(self.pulls))
        if self.sign_band:
            if self.graph != GRAPH_REALTIME:
                raise bad("sign_band", "0 (only the tick graph holds its sign convention)", self.sign_band)
            if not np.isfinite(self.sign_band) or not 0.0 < self.sign_band < 1.0:
                raise bad("sign_band", "in [0, 1)", self.sign_band)


def _parse(props: Mapping[str, str], name: str, kind, source: str):
    if name not in props:
        raise MetadataError(f"{source}: metadata field '{name}' missing")
    raw = props[name]
    try:
        return kind(raw)
    except (TypeError, ValueError) as e:
        raise MetadataError(f"{source}: metadata field '{name}' unreadable ({raw[:60]!r}: {e})") from None


def _json_dict(raw: str) -> dict:
    v = json.loads(raw)
    if not isinstance(v, dict):
        raise ValueError("not a JSON object")
    return v


def _json_list(item):
    def parse(raw: str):
        v = json.loads(raw)
        if not isinstance(v, list):
            raise ValueError("not a JSON list")
        if item is list:
            if not all(isinstance(x, list) for x in v):
                raise ValueError("not a list of lists")
            return v
        return [item(x) for x in v]

    return parse
