"""The calibration file: versioned, human-readable YAML (see docs/calibration.md).

::

    format: sparseposer-calibration
    version: 2
    created: '2025-01-01T12:00:00+00:00'
    skeleton:
      joints: [Hips, Spine, ...]        # must be the canonical JOINT_NAMES, in order
      offsets: {Hips: [0, 0, 0], Spine: [0, 0.16, 0], ...}   # metres, parent frame, T-pose
    dimensions: {height: 1.75, arm_span: 1.74, hip_height: 0.95, eye_height: 1.64, ...}
    placement: {root: [x, y, z], yaw_deg: 12.0}
    devices:
      Head: {serial: LHR-..., class: HMD, joint: Head, translation: [x, y, z], rotation: [w, x, y, z],
             pivot: {used: true, distance_cm: 9.8, rms_mm: 2.1, turn_deg: 14.0, frames: 150, problem: ''}}
      ...

``translation``/``rotation`` are the device-to-joint offset: the joint's pose in
the device's frame, so that ``joint = device x offset`` every frame. ``pivot``
(head and hands, when the pivot step ran) records how that step went: whether
the measured joint was used, or the problem that made the device fall back to a
typical mount. It is informational: the offsets alone drive the daemon, and a
file without it (older, or calibrated with ``--no-pivot``) is just as valid.

Writing is atomic (a temporary file beside the target, renamed over it);
loading validates everything and raises :class:`CalibrationFileError`, whose
text is one line naming the file and the field. Its default place is the
per-user configuration folder (:func:`default_calibration_path`).
"""
from __future__ import annotations

import datetime
import logging
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from calibration.apply import Calibration, DeviceOffset
from calibration.roles import CALIBRATION_ORDER
from tracker_daemon.files.atomic import write_atomic
from tracker_daemon.files.yaml_loader import (
    AliasError,
    DuplicateKeyError,
    TagError,
    error_line,
    load_yaml,
    unknown_key,
)
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_NAMES, PARENTS, Skeleton
from tracker_daemon.tracking.sensors import BY_ROLE, Role

log = logging.getLogger(__name__)

FORMAT = "sparseposer-calibration"
VERSION = 2  # 2: the T-pose's feet stand flat (skeleton.TPOSE_LOCAL); 1: level feet, read and upgraded
CALIBRATION_NAME = "calibration.yaml"


def config_dir() -> Path:
    """Per-user configuration folder: %APPDATA%\\sparseposer on Windows, else
    $XDG_CONFIG_HOME/sparseposer or ~/.config/sparseposer."""
    if sys.platform.startswith("win"):
        base = os.environ.get("APPDATA")
        return (Path(base) if base else Path.home() / "AppData" / "Roaming") / "sparseposer"
    xdg = os.environ.get("XDG_CONFIG_HOME")
    return (Path(xdg) if xdg else Path.home() / ".config") / "sparseposer"


def default_calibration_path() -> Path:
    """Where `sparseposer-daemon calibrate` writes, and the daemon reads, by default."""
    return config_dir() / CALIBRATION_NAME


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used; ``str`` is one line naming file and field."""

    def __init__(self, path: str | Path, field: str | None, message: str):
        self.path = str(path)
        self.field = field
        where = f"{self.path}: {field}" if field else self.path
        super().__init__(f"{where}: {message}")


def _r(x: float, nd: int = 6) -> float:
    v = round(float(x), nd)
    return 0.0 if v == 0 else v


def _vec(v: Any, nd: int = 6) -> list[float]:
    return [_r(x, nd) for x in np.asarray(v, dtype=float).ravel()]


def to_dict(cal: Calibration) -> dict[str, Any]:
    """The YAML document of a :class:`calibration.apply.Calibration`."""
    doc: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "created": cal.created or datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "skeleton": {
            "joints": list(cal.skeleton.names),
            "offsets": {n: _vec(o) for n, o in zip(cal.skeleton.names, cal.skeleton.offsets)},
        },
        "dimensions": {k: _r(v, 4) for k, v in cal.dimensions.items()},
        "placement": {"root": _vec(cal.root, 4), "yaw_deg": _r(cal.yaw_deg, 3)},
        "devices": {},
    }
    for role, d in cal.devices.items():
        doc["devices"][str(role)] = {  # plain strings: YAML's safe dumper knows no enums
            "serial": d.serial,
            "class": str(d.device_class),
            "joint": d.joint,
            "translation": _vec(d.translation),
            "rotation": _vec(d.rotation, 7),
        }
        if d.pivot is not None:
            doc["devices"][str(role)]["pivot"] = dict(d.pivot)
    if cal.warnings:
        doc["warnings"] = list(cal.warnings)
    return doc


def write_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write atomically: the old file (if any) stays untouched until the new one is complete, and is
    not replaced by one the daemon would refuse (:class:`CalibrationFileError`, naming the field)."""
    text = "# SparsePoser Walk-In-Avatar calibration (sparseposer-daemon calibrate)\n"
    text += yaml.safe_dump(to_dict(cal), sort_keys=False, default_flow_style=None, width=120)
    parse_calibration(text, path)
    return write_atomic(path, text)


def _is_finite_number(x: Any) -> bool:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return False
    try:
        return math.isfinite(float(x))
    except OverflowError:  # an integer beyond any float
        return False


def _numbers(path: Path, field: str, v: Any, n: int) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        raise CalibrationFileError(path, field, f"must be a list of {n} numbers, found {v!r}")
    out = []
    for x in v:
        if not _is_finite_number(x):
            raise CalibrationFileError(path, field, f"must be a list of {n} finite numbers, found {v!r}")
        out.append(float(x))
    return np.array(out)


def _table(path: Path, field: str | None, v: Any, keys: tuple[str, ...] | None = None) -> dict:
    """``v`` as a mapping; with ``keys``, one whose keys are all among them (a misspelt optional key
    would otherwise read as its default, silently)."""
    if not isinstance(v, dict):
        raise CalibrationFileError(path, field, f"must be a mapping, found {type(v).__name__}")
    bad = unknown_key(v, keys) if keys is not None else None
    if bad is not None:
        raise CalibrationFileError(path, f"{field}.{bad[0]}" if field else bad[0], f"unknown key ({bad[1]})")
    return v


_TOP_KEYS = ("format", "version", "created", "skeleton", "dimensions", "placement", "devices", "warnings")
_SKELETON_KEYS = ("joints", "offsets")
_PLACEMENT_KEYS = ("root", "yaw_deg")
_DEVICE_KEYS = ("serial", "class", "joint", "translation", "rotation", "pivot")


def load_calibration(path: str | Path) -> Calibration:
    """Load and validate a calibration file -> :class:`calibration.apply.Calibration`."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationFileError(
            path, None, "no calibration file: stand in a T-pose and run `sparseposer-daemon calibrate`"
        ) from None
    except OSError as e:
        raise CalibrationFileError(path, None, f"cannot read ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise CalibrationFileError(path, None, f"not UTF-8 text (byte {e.start}): not a calibration file") from None
    return parse_calibration(text, path)


def parse_calibration(text: str, path: str | Path) -> Calibration:
    """A calibration file's text -> :class:`calibration.apply.Calibration`, validated (errors name ``path``)."""
    path = Path(path)
    try:
        doc = load_yaml(text, allow_aliases=False)  # we never write aliases: one is a hand edit or a bomb
    except yaml.YAMLError as e:
        where = error_line(e)
        what = e.problem if isinstance(e, (DuplicateKeyError, AliasError, TagError)) else "not valid YAML"
        raise CalibrationFileError(path, where, what) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise CalibrationFileError(path, "format", f"not a calibration file (expected format: {FORMAT})")
    _table(path, None, doc, _TOP_KEYS)
    v = doc.get("version")
    if isinstance(v, bool) or not isinstance(v, int):
        raise CalibrationFileError(path, "version", f"must be an integer, found {v!r}")
    if v not in (1, VERSION):
        raise CalibrationFileError(
            path, "version", f"version {v} is not supported (this daemon reads version {VERSION}): calibrate again"
        )
    sk = _table(path, "skeleton", doc.get("skeleton"), _SKELETON_KEYS)
    joints = sk.get("joints")
    if not isinstance(joints, list) or joints != list(JOINT_NAMES):
        raise CalibrationFileError(
            path, "skeleton.joints",
            "made for another skeleton (joint names differ from this daemon's canonical skeleton): calibrate again",
        )
    offs = _table(path, "skeleton.offsets", sk.get("offsets"), tuple(JOINT_NAMES))
    offsets = np.zeros((len(JOINT_NAMES), 3))
    for j, n in enumerate(JOINT_NAMES):
        if n not in offs:
            raise CalibrationFileError(path, f"skeleton.offsets.{n}", "missing")
        offsets[j] = _numbers(path, f"skeleton.offsets.{n}", offs[n], 3)
    lengths = np.linalg.norm(offsets[1:], axis=1)
    if np.any(lengths > 1.0) or np.any(lengths[[6, 7, 10, 11, 13, 14, 17, 18]] < 0.01):
        raise CalibrationFileError(path, "skeleton.offsets", "bone lengths out of range (0.01..1 m)")
    skeleton = Skeleton(offsets=offsets, names=tuple(JOINT_NAMES), parents=PARENTS.copy())

    dims_doc = _table(path, "dimensions", doc.get("dimensions", {}))
    dims: dict[str, float] = {}
    for k, x in dims_doc.items():
        if not _is_finite_number(x):
            raise CalibrationFileError(path, f"dimensions.{k}", f"must be a number, found {x!r}")
        if not 0.0 < float(x) <= 5.0:  # metres (height, spans) or scales near 1: what calibrate writes
            raise CalibrationFileError(path, f"dimensions.{k}", f"must be a positive length or scale (at most 5), "
                                                                 f"found {x!r}")
        dims[str(k)] = float(x)
    pl = _table(path, "placement", doc.get("placement", {"root": [0, 0, 0], "yaw_deg": 0}), _PLACEMENT_KEYS)
    root = _numbers(path, "placement.root", pl.get("root", [0, 0, 0]), 3)
    if np.abs(root).max() > 1000.0:
        raise CalibrationFileError(path, "placement.root", "more than 1 km from the tracking origin")
    yaw = _numbers(path, "placement.yaw_deg", [pl.get("yaw_deg", 0.0)], 1)[0]

    devs = _table(path, "devices", doc.get("devices"))
    devices: dict[Role, DeviceOffset] = {}
    for role in CALIBRATION_ORDER:
        if role not in devs:
            raise CalibrationFileError(path, f"devices.{role}", "missing (a calibration has all six devices)")
    serials: dict[str, Role] = {}
    for name, d in devs.items():
        f = f"devices.{name}"
        if name not in CALIBRATION_ORDER:
            raise CalibrationFileError(path, f, f"unknown role (roles: {', '.join(CALIBRATION_ORDER)})")
        role = Role(name)
        d = _table(path, f, d, _DEVICE_KEYS)
        serial = d.get("serial")
        if not isinstance(serial, str) or not serial:
            raise CalibrationFileError(path, f"{f}.serial", f"must be a non-empty string, found {serial!r}")
        if serial in serials:
            raise CalibrationFileError(path, f"{f}.serial", f"{serial} is also the {serials[serial]} device")
        serials[serial] = role
        want = BY_ROLE[role].joint
        joint = d.get("joint", want)
        if joint != want:
            raise CalibrationFileError(path, f"{f}.joint", f"must be {want}, found {joint!r}")
        t = _numbers(path, f"{f}.translation", d.get("translation"), 3)
        if np.linalg.norm(t) > 1.0:
            raise CalibrationFileError(path, f"{f}.translation", "more than 1 m from the device")
        q = _numbers(path, f"{f}.rotation", d.get("rotation"), 4)
        nq = np.linalg.norm(q)
        if abs(nq - 1.0) > 1e-3:
            raise CalibrationFileError(path, f"{f}.rotation", f"must be a unit quaternion (w, x, y, z), norm {nq:.4f}")
        pivot = d.get("pivot")
        if pivot is not None and not isinstance(pivot, dict):
            raise CalibrationFileError(path, f"{f}.pivot", f"must be a mapping, found {type(pivot).__name__}")
        devices[role] = DeviceOffset(
            role=role, serial=serial, device_class=str(d.get("class", "")), joint=joint,
            translation=t, rotation=q / nq, pivot=pivot,
        )
    if v == 1:
        _upgrade_feet(devices, skeleton)
        log.info("%s: a version-1 calibration (level T-pose feet): its foot offsets read as the flat-foot "
                 "T-pose's (the same devices, the same T-pose); written as version 2 when next saved", path)
    warnings = doc.get("warnings") or []
    if not isinstance(warnings, list):
        warnings = [warnings]  # a hand-edited single warning
    return Calibration(
        skeleton=skeleton, devices=devices, dimensions=dims, root=root, yaw_deg=float(yaw),
        created=str(doc.get("created", "")), warnings=[str(w) for w in warnings], source=str(path),
    )


def _upgrade_feet(devices: dict[Role, DeviceOffset], skeleton: Skeleton) -> None:
    """A version-1 file's foot offsets, as version 2's calibration would have solved them from the same
    T-pose: its level-foot Toes joint (the offsets summed, every frame the facing frame) there becomes the
    flat-foot one (``Skeleton.tpose``), i.e. offset q -> q T and t -> t + q (p_flat - p_level), with T the
    flat Toes joint's rotation and p its position, both in the facing frame (yaw cancels: q = R_dev^-1 R_yaw)."""
    pos, rot = skeleton.tpose()
    level = skeleton.rest_positions()
    for role in (Role.LEFT_FOOT, Role.RIGHT_FOOT):
        d = devices[role]
        j = BY_ROLE[role].joint_index
        d.translation = d.translation + quat.rotate(d.rotation, pos[j] - level[j])
        d.rotation = quat.normalize(quat.mul(d.rotation, rot[j]))
