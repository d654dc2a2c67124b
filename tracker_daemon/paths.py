"""Where the bundled files are: the default model and the examples, beside the packages.

One place, so that moving a module never moves what it finds.
"""
from __future__ import annotations

from pathlib import Path

# The repository (or the site-packages folder) that holds tracker_daemon/, model/ and examples/.
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_MODEL_DIR = REPO_ROOT / "model" / "default"
EXAMPLES_DIR = REPO_ROOT / "examples"
# Files the runtime itself ships (not a model's): the reach step's graph for the IK engine.
ASSETS_DIR = Path(__file__).resolve().parent / "assets"
REACH_GRAPH = ASSETS_DIR / "reach.onnx"
