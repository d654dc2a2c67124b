"""Metadata of the exported ONNX files: the schema lives in ``tracker_daemon/engines/metadata.py``
(torch-free, the engine checks it); this module builds it from a checkpoint and
reads / writes it on ONNX files."""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from tracker_daemon.engines.metadata import (  # noqa: F401 (re-exported)
    FORMAT,
    FORMAT_VERSION,
    GRAPH_NETWORK,
    GRAPH_REALTIME,
    GRAPH_STATIC,
    MetadataError,
    ModelMetadata,
)
from tracker_daemon.kinematics.skeleton import (
    JOINT_NAMES,
    PARENTS,
    REFERENCE_OFFSETS,
    SPARSE_JOINTS,
)

FPS = 60.0


def weights_digest(state_dicts) -> str:
    """A short hash of the weights (and norm stats): the ``model_version`` suffix."""
    h = hashlib.sha256()
    for sd in state_dicts:
        for k in sorted(sd):
            v = sd[k]
            arr = v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)
            h.update(k.encode())
            h.update(np.ascontiguousarray(arr, dtype=np.float32 if arr.dtype.kind == "f" else arr.dtype).tobytes())
    return h.hexdigest()[:12]


def metadata_for(loaded, graph: str, *, batch: str = "1", static_graph: str = "", static_outputs=(),
                 opset: int = 0, producer: str = "", phases: int = 1, reach: dict | None = None,
                 smoothing: dict | None = None, sign_band: float = 0.0, pulls=()) -> ModelMetadata:
    """The metadata of one exported graph of a :class:`model.checkpoint.Loaded`; ``reach`` and
    ``smoothing``: the reach step's and the pose smoothing's settings when the tick graph carries them;
    ``sign_band``: its sign anchor's band (0: none); ``pulls``: the steadying and the hold it carries."""
    norm = {k: np.asarray(v) for k, v in loaded.norm.as_dict().items()}
    digest = weights_digest([loaded.generator.state_dict(), loaded.ik.state_dict(), norm])
    return ModelMetadata(
        graph=graph,
        joint_names=list(JOINT_NAMES),
        parents=[int(p) for p in PARENTS],
        reference_offsets=np.asarray(REFERENCE_OFFSETS, dtype=float).tolist(),
        sparse_joints=[int(j) for j in SPARSE_JOINTS],
        window=int(loaded.config.window),
        fps=FPS,
        future_frames=0,
        model_version=f"step{loaded.step}-{digest}",
        training_split_hash=str(loaded.split_hash),
        format_version=FORMAT_VERSION,
        batch=batch,
        static_graph=static_graph,
        static_outputs=list(static_outputs),
        opset=int(opset),
        producer=producer,
        phases=int(phases),
        reach=dict(reach or {}),
        smoothing=dict(smoothing or {}),
        sign_band=float(sign_band),
        pulls=list(pulls),
        config=loaded.config.to_dict(),
    )


def write_metadata(model, meta: ModelMetadata | dict[str, str]) -> None:
    """Replace an ``onnx.ModelProto``'s metadata_props with ``meta`` (a model's, or the props of
    another kind of file: the reach graph's)."""
    del model.metadata_props[:]
    for k, v in (meta.to_props() if isinstance(meta, ModelMetadata) else meta).items():
        p = model.metadata_props.add()
        p.key, p.value = k, v


def read_metadata(path: str | Path) -> ModelMetadata:
    import onnx

    m = onnx.load(str(path), load_external_data=False)
    return ModelMetadata.from_props({p.key: p.value for p in m.metadata_props}, Path(path).name)
