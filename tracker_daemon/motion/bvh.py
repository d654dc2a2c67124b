"""BVH reading and writing (plain or gzip), any hierarchy, channel order and unit.

A parsed file becomes a :class:`BVHMotion`: joint names, parents, offsets, the
channels of each joint, and per frame the local rotations (quaternions, w x y z)
and local positions (offsets, or the position channels where a joint has them).
"""
from __future__ import annotations

import gzip
import io
import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracker_daemon.files.atomic import write_atomic
from tracker_daemon.kinematics import quat

log = logging.getLogger(__name__)


class BVHError(ValueError):
    """A malformed or truncated BVH file; the message names the file and line."""


@dataclass
class BVHMotion:
    names: list[str]
    parents: np.ndarray  # (J,) int, -1 for the root
    offsets: np.ndarray  # (J, 3), file units
    channels: list[list[str]]  # per joint, e.g. ["Xposition", ..., "Yrotation"]
    rotations: np.ndarray  # (T, J, 4) local, w x y z
    positions: np.ndarray  # (T, J, 3) local translation of each joint (offset unless channels move it)
    frame_time: float
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)  # joint index -> end offset
    source: str = ""

    @property
    def n_frames(self) -> int:
        return self.rotations.shape[0]

    @property
    def fps(self) -> float:
        # Files write 1/30 s as 0.0333333: snap to the whole rate it stands for.
        fps = 1.0 / self.frame_time
        return float(round(fps)) if abs(fps - round(fps)) < 1e-3 * fps else fps

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"{self.source or 'BVH'}: no joint named {name!r}") from None


def _open_text(path: Path) -> str:
    with open(path, "rb") as f:
        head = f.read(2)
    try:
        if head == b"\x1f\x8b":
            with gzip.open(path, "rb") as f:
                data = f.read()
        else:
            data = path.read_bytes()
    except (OSError, EOFError) as e:  # truncated gzip stream, unreadable file
        raise BVHError(f"{path}: cannot read ({e})") from None
    return data.decode("utf-8-sig", errors="replace")  # -sig: Windows tools write a BOM


def read_bvh(path: str | Path) -> BVHMotion:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such BVH file")
    return parse_bvh(_open_text(path), source=str(path))


def parse_bvh(text: str, source: str = "<string>") -> BVHMotion:
    lines = text.splitlines()
    pos = 0  # index of the next line to read

    def fail(msg: str, line_no: int | None = None) -> BVHError:
        n = line_no if line_no is not None else pos
        return BVHError(f"{source}:{n}: {msg}")

    def next_tokens() -> tuple[int, list[str]]:
        nonlocal pos
        while pos < len(lines):
            pos += 1
            toks = lines[pos - 1].split()
            if toks:
                return pos, toks
        raise fail("unexpected end of file in the HIERARCHY section", len(lines))

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}

    ln, toks = next_tokens()
    if toks[0].upper() != "HIERARCHY":
        raise fail(f"expected HIERARCHY, found {toks[0]!r}", ln)

    stack: list[int] = []  # joint indices; -2 marks an End Site block
    pending: int | None = None  # joint whose '{' we expect next
    while True:
        ln, toks = next_tokens()
        key = toks[0].upper()
        if key in ("ROOT", "JOINT"):
            if key == "ROOT" and stack:
                raise fail("ROOT inside another joint", ln)
            if key == "JOINT" and not stack:
                raise fail("JOINT outside any ROOT", ln)
            if len(toks) < 2:
                raise fail(f"{key} without a name", ln)
            names.append(" ".join(toks[1:]))
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending = len(names) - 1
        elif key == "END":
            if not stack or stack[-1] < 0:
                raise fail("End Site outside a joint", ln)
            pending = -2
        elif key == "{":
            if pending is None:
                raise fail("'{' without a joint", ln)
            stack.append(pending)
            pending = None
        elif key == "}":
            if not stack:
                raise fail("unbalanced '}'", ln)
            stack.pop()
            if not stack:
                # A root closed: MOTION follows, or another ROOT (the retargeting refuses
                # two skeletons in one file, with its own message).
                ln, toks = next_tokens()
                if toks[0].upper() != "ROOT":
                    break
                pos -= 1
        elif key == "OFFSET":
            if len(toks) != 4:
                raise fail(f"OFFSET needs 3 numbers, found {len(toks) - 1}", ln)
            try:
                off = [float(t) for t in toks[1:]]
            except ValueError:
                raise fail(f"OFFSET has a non-number: {' '.join(toks[1:])}", ln) from None
            if stack and stack[-1] == -2:
                end_sites[stack[-2]] = np.array(off)
            elif stack:
                offsets[stack[-1]] = off
            else:
                raise fail("OFFSET outside a joint", ln)
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise fail("CHANNELS outside a joint", ln)
            try:
                n = int(toks[1])
            except (IndexError, ValueError):
                raise fail("CHANNELS needs a count", ln) from None
            chans = toks[2:]
            if len(chans) != n:
                raise fail(f"CHANNELS says {n} but lists {len(chans)}", ln)
            for c in chans:
                if c.lower() not in _CHANNEL_NAMES:
                    raise fail(f"unknown channel {c!r}", ln)
            channels[stack[-1]] = chans
        elif key == "MOTION":
            raise fail("MOTION before the hierarchy closed", ln)
        else:
            raise fail(f"unexpected {toks[0]!r} in HIERARCHY", ln)

    if not names:
        raise fail("no joints in the hierarchy")

    if toks[0].upper() != "MOTION":
        raise fail(f"expected MOTION, found {toks[0]!r}", ln)
    ln, toks = next_tokens()
    if toks[0].rstrip(":").lower() != "frames" or len(toks) < 2:
        raise fail("expected 'Frames: N'", ln)
    try:
        n_frames = int(toks[-1])
    except ValueError:
        raise fail(f"bad frame count {toks[-1]!r}", ln) from None
    if n_frames <= 0:
        raise fail("no frames", ln)
    ln, toks = next_tokens()
    if " ".join(toks[:2]).rstrip(":").lower() != "frame time" or len(toks) < 3:
        raise fail("expected 'Frame Time: dt'", ln)
    try:
        frame_time = float(toks[-1])
    except ValueError:
        raise fail(f"bad frame time {toks[-1]!r}", ln) from None
    if not frame_time > 0:
        raise fail(f"frame time must be positive, found {frame_time}", ln)

    n_chan = sum(len(c) for c in channels)
    data_lines = [(i + 1, l) for i, l in enumerate(lines[pos:], start=pos) if l.strip()]
    if len(data_lines) < n_frames:
        raise BVHError(
            f"{source}:{len(lines)}: truncated: header says {n_frames} frames, found {len(data_lines)}"
        )
    if len(data_lines) > n_frames:
        log.warning("%s: %d extra frame lines ignored", source, len(data_lines) - n_frames)
    data = _frame_values(data_lines[:n_frames], n_chan, source)
    if not np.all(np.isfinite(data)):
        bad = int(np.argwhere(~np.isfinite(data))[0, 0])
        raise BVHError(f"{source}:{data_lines[bad][0]}: frame {bad} has a non-finite value")

    J = len(names)
    offsets_a = np.array(offsets, dtype=float)
    positions = np.broadcast_to(offsets_a, (n_frames, J, 3)).copy()
    rotations = quat.identity((n_frames, J))
    col = 0
    by_order: dict[str, tuple[list[int], list[list[int]]]] = {}  # rotation order -> joints, their columns
    for j, chans in enumerate(channels):
        rot_order = ""
        rot_cols = []
        for c in chans:
            cl = c.lower()
            if cl.endswith("position"):
                positions[:, j, "xyz".index(cl[0])] = data[:, col]
            else:
                rot_order += cl[0]
                rot_cols.append(col)
            col += 1
        if rot_order:
            joints, cols = by_order.setdefault(rot_order, ([], []))
            joints.append(j)
            cols.append(rot_cols)
    # One Euler conversion per rotation order (most files have one) instead of one per joint.
    for rot_order, (joints, cols) in by_order.items():
        rotations[:, joints] = quat.from_euler(data[:, np.array(cols)], rot_order)
    return BVHMotion(
        names=names,
        parents=np.array(parents, dtype=int),
        offsets=offsets_a,
        channels=channels,
        rotations=rotations,
        positions=positions,
        frame_time=frame_time,
        end_sites=end_sites,
        source=source,
    )


_CHANNEL_NAMES = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}


def _frame_values(data_lines: list[tuple[int, str]], n_chan: int, source: str) -> np.ndarray:
    """The MOTION values (frames, channels); a short or long line or a non-number names its line."""
    rows = [line.split() for _, line in data_lines]
    for f, vals in enumerate(rows):
        if len(vals) != n_chan:
            raise BVHError(f"{source}:{data_lines[f][0]}: frame {f} has {len(vals)} values, expected {n_chan}")
    try:  # one conversion of all values: ~2x faster than float() per value
        return np.array([v for vals in rows for v in vals], dtype=float).reshape(len(rows), n_chan)
    except ValueError:
        for f, vals in enumerate(rows):
            bad = next((v for v in vals if not _is_float(v)), None)
            if bad is not None:
                raise BVHError(f"{source}:{data_lines[f][0]}: frame {f} has a non-number {bad!r}") from None
        raise


def _is_float(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


def write_bvh(
    path: str | Path,
    names: list[str],
    parents: np.ndarray,
    offsets: np.ndarray,
    rotations: np.ndarray,
    root_positions: np.ndarray,
    frame_time: float,
    order: str = "zxy",
    end_sites: dict[int, np.ndarray] | None = None,
) -> None:
    """Write a BVH: the root gets 6 channels, the others 3 rotation channels.

    ``rotations`` (T, J, 4) local quaternions, ``root_positions`` (T, 3). The
    file is written to a temporary name and renamed, so it is never half-written.
    """
    path = Path(path)
    parents = np.asarray(parents)
    children: dict[int, list[int]] = {j: [] for j in range(len(names))}
    for j, p in enumerate(parents):
        if p >= 0:
            children[int(p)].append(j)
    axis_name = {"x": "Xrotation", "y": "Yrotation", "z": "Zrotation"}
    rot_chans = " ".join(axis_name[c] for c in order)
    out = io.StringIO()
    out.write("HIERARCHY\n")

    def emit(j: int, depth: int) -> None:
        ind = "  " * depth
        kind = "ROOT" if parents[j] < 0 else "JOINT"
        out.write(f"{ind}{kind} {names[j]}\n{ind}{{\n")
        o = offsets[j]
        out.write(f"{ind}  OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}\n")
        if parents[j] < 0:
            out.write(f"{ind}  CHANNELS 6 Xposition Yposition Zposition {rot_chans}\n")
        else:
            out.write(f"{ind}  CHANNELS 3 {rot_chans}\n")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            e = (end_sites or {}).get(j, np.zeros(3))
            out.write(f"{ind}  End Site\n{ind}  {{\n{ind}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}\n{ind}  }}\n")
        out.write(f"{ind}}}\n")

    for r in np.flatnonzero(parents < 0):
        emit(int(r), 0)
    T = rotations.shape[0]
    out.write(f"MOTION\nFrames: {T}\nFrame Time: {frame_time:.7f}\n")
    eul = quat.to_euler(rotations, order)  # (T, J, 3)
    order_joints = []

    def collect(j: int) -> None:
        order_joints.append(j)
        for c in children[j]:
            collect(c)

    for r in np.flatnonzero(parents < 0):
        collect(int(r))
    for t in range(T):
        vals = []
        for j in order_joints:
            if parents[j] < 0:
                vals.extend(root_positions[t])
            vals.extend(eul[t, j])
        out.write(" ".join(f"{v:.6f}" for v in vals) + "\n")
    write_atomic(path, out.getvalue(), gzip_level=6 if path.suffix == ".gz" else None)
