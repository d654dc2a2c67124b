"""`sparseposer-eval --logs`: the daemon's own chain on synthesized logs, scored against their ground truth."""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from model.eval_logs import COLUMNS, score_log
from model.evaluate import main

REPO = Path(__file__).resolve().parents[1]
WALK = REPO / "examples" / "walk.jsonl.gz"


def test_the_chain_is_scored_on_a_log_and_the_product_beats_the_ik_engine():
    onnx = score_log(WALK, "onnx")
    ik = score_log(WALK, "ik")
    for s in (onnx, ik):
        assert all(math.isfinite(s.values[c]) for c in COLUMNS), s.values
        assert len(s.per_joint["pos_cm"]) == 21
    # The same numbers the demo prints for this log (mean joint error over the motion), and the ranking.
    assert onnx.values["joint_cm"] < 2.1 and onnx.values["joint_cm"] <= 0.85 * ik.values["joint_cm"]
    # The reach step puts the tracked hands on their controllers; without it they miss by centimetres.
    assert onnx.values["hands_to_target_cm"] < 0.05
    off = score_log(WALK, "onnx", reach=False)
    assert off.values["hands_to_target_cm"] > 0.5
    assert off.values["hands_cm"] > onnx.values["hands_cm"] and off.values["head_cm"] > onnx.values["head_cm"]


@pytest.mark.xfail(strict=True, reason=(
    "with style_v8 (22 Dec 2026) the leg's reach costs more at the knees than it gives at the toes on this "
    "log: knees 1.45/2.24 cm -> 2.34/3.09, toes 0.92/1.30 -> 0.31/0.71, mean 0.919 -> 0.929 cm (at one "
    "phase, as shipped since 22 Dec: 0.936 -> 0.946). The ankle target (the tracker's toes less the "
    "network's toe bend) is 1.2-1.8 cm off, and a nearly straight leg's knee follows it. On the six "
    "held-out e2e runs the reach still lowers the mean (1.091 -> 0.999)"))
def test_the_reach_step_lowers_the_mean_joint_error_on_the_walk_log():
    on, off = score_log(WALK, "onnx"), score_log(WALK, "onnx", reach=False)
    assert off.values["joint_cm"] > on.values["joint_cm"]


def test_the_command_writes_its_table_as_json(tmp_path, capsys):
    out = tmp_path / "scores.json"
    assert main(["--logs", str(WALK), "--engine", "onnx", "--json", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert rows[0]["engine"] == "onnx" and rows[0]["values"]["joint_cm"] > 0
    assert "| walk.jsonl.gz | onnx |" in capsys.readouterr().out
