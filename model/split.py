"""Train/validation splits: random by file name (the model of 12 Dec's), or whole styles held out (the shipped
model's, style_v8).

The Bandai Namco files are named ``dataset-N_<content>_<style>_<id>.bvh[.gz]``; a style is
written as in the dataset's ``style_label.txt``: ``dataset-1_old``. The style-held-out split
puts every file of the listed styles into validation and none into training, so that the
validation measures motion the model has never seen a take of (the random split puts other
takes of the same content and style into training).

The held-out styles (``DEFAULT_VAL_STYLES``) were chosen before any result on them was
looked at, and are not to be tuned on:
- ``dataset-1_old`` and ``dataset-2_elderly``: the one style concept recorded in both
  datasets with its own dynamics (slow, small, bent), held out in both so that neither
  dataset leaks it; ``elderly`` is also dataset-2's smallest style (282 of 2,619 files),
  so the split keeps ~89 % of dataset-2 for training, close to the random split's 90 %.
- ``dataset-1_chimpira`` (a swaggering thug): a dataset-1 style with no dataset-2
  counterpart whose stylization is large and exaggerated in both the arms and the gait,
  the opposite end from old/elderly.
``normal`` (the base style every other is read against) and the styles with a counterpart
that would stay in training were left out of the choice.
"""
from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

SPLITS = ("style", "random")
DEFAULT_VAL_STYLES: tuple[str, ...] = ("dataset-1_old", "dataset-1_chimpira", "dataset-2_elderly")
# dataset-N _ content (no underscore) _ style (no underscore) _ take number
_NAME = re.compile(r"^(?P<dataset>[^_]+)_(?P<content>[^_]+)_(?P<style>[^_]+)_(?P<take>\d+)\.bvh(\.gz)?$", re.I)


def _name_hash(path: Path) -> int:
    return int(hashlib.sha1(path.name.encode()).hexdigest()[:8], 16)


def split_files(files: list[Path], val_fraction: float = 0.1) -> tuple[list[Path], list[Path]]:
    """The random split: deterministic by file name (independent of order or folder)."""
    val = [f for f in files if (_name_hash(Path(f)) % 10_000) < val_fraction * 10_000]
    vset = set(val)
    train = [f for f in files if f not in vset]
    return train, val


def split_hash(files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in sorted(Path(x).name for x in files):
        h.update(f.encode() + b"\n")
    return h.hexdigest()[:16]


@dataclass(frozen=True)
class Label:
    dataset: str
    content: str
    style: str

    @property
    def style_key(self) -> str:
        """The style as the dataset's style_label.txt writes it: ``dataset-1_old``."""
        return f"{self.dataset}_{self.style}"


def parse_label(path: str | Path) -> Label | None:
    """(dataset, content, style) from a Bandai-style file name (a ``#mirror`` suffix and the
    folder are ignored); None for a name that does not follow the pattern."""
    name = Path(str(path).split("#", 1)[0]).name
    m = _NAME.match(name)
    if not m:
        return None
    return Label(m["dataset"].lower(), m["content"].lower(), m["style"].lower())


def style_of(path: str | Path) -> str:
    """The style key of a file (``dataset-1_old``), or ``other`` for a name without one."""
    lab = parse_label(path)
    return lab.style_key if lab else "other"


def parse_styles(text: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """``dataset-1_old,dataset-2_elderly`` (or a list) -> a tuple of style keys, checked."""
    items = text.split(",") if isinstance(text, str) else list(text)
    out = tuple(s.strip().lower() for s in items if s.strip())
    bad = [s for s in out if not re.fullmatch(r"[^_\s]+_[^_\s]+", s)]
    if bad:
        raise ValueError(f"held-out style {bad[0]!r}: expected <dataset>_<style>, e.g. dataset-1_old")
    if not out:
        raise ValueError("no held-out styles given (e.g. dataset-1_old,dataset-2_elderly)")
    return out


def split_by_style(files: list[Path], styles: tuple[str, ...]) -> tuple[list[Path], list[Path]]:
    """Every file of the held-out ``styles`` to validation, the rest to training."""
    held = set(styles)
    val = [f for f in files if style_of(f) in held]
    vset = set(val)
    return [f for f in files if f not in vset], val


@dataclass
class Split:
    kind: str  # "style" or "random"
    train: list[Path]
    val: list[Path]
    styles: tuple[str, ...] = ()  # the held-out styles (kind "style")
    missing: tuple[str, ...] = field(default=())  # held-out styles with no file in the data

    @property
    def hash(self) -> str:
        return split_hash(self.train)

    def describe(self) -> str:
        what = f"styles held out: {', '.join(self.styles)}" if self.kind == "style" else "random by file name"
        return f"{self.kind} split ({what}): {len(self.train)} train, {len(self.val)} validation files"

    def to_dict(self) -> dict:
        return {"kind": self.kind, "styles": list(self.styles), "hash": self.hash,
                "n_train_files": len(self.train), "n_val_files": len(self.val)}


def make_split(files: list[Path], kind: str, styles: tuple[str, ...] = DEFAULT_VAL_STYLES) -> Split:
    """The train/validation split of ``files``: ``style`` (whole styles held out) or ``random``
    (10 % by a hash of the file name: the split of the model of 12 Dec, reproducible)."""
    files = [Path(f) for f in files]
    if kind == "random":
        tr, va = split_files(files)
        return Split("random", tr, va)
    if kind != "style":
        raise ValueError(f"unknown split {kind!r}; choose from {', '.join(SPLITS)}")
    styles = parse_styles(styles)
    present = {style_of(f) for f in files}
    tr, va = split_by_style(files, styles)
    return Split("style", tr, va, styles, tuple(s for s in styles if s not in present))
