"""``benchmarks/tick_stages.py``: the shipped bench with each stage of the tick timed. Run for real (the
bundled log, the shipped model, onnxruntime, two local UDP sinks) so that a renamed stage of the daemon
breaks it here and not in the hands of whoever measures next."""
from __future__ import annotations

import json
import subprocess
import sys

from tests.conftest import REPO

STAGES = ("poll", "calibration", "tracking.update", "ring", "engine.infer_reach", "FK (build_frame)",
          "validation", "vmc encode + send", "vrchat encode + send", "rest")


def test_every_stage_of_a_fast_bench_is_timed_and_they_add_up_to_the_tick(tmp_path):
    stages, bench = tmp_path / "stages.json", tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "benchmarks/tick_stages.py", "--stages-json", str(stages),
                        "--json", str(bench), "--quiet", "--duration", "10"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    rep, res = json.loads(stages.read_text()), json.loads(bench.read_text())
    n = res["ticks"]
    assert rep["ticks"] == n == 600 and rep["tick"]["n"] == n
    for name in STAGES:
        assert name in rep["stages"], name
    for name in ("poll", "calibration", "tracking.update", "FK (build_frame)", "validation", "vmc encode + send"):
        assert rep["stages"][name]["n"] == n, name  # once a tick
    assert rep["stages"]["ring"]["n"] == 2 * rep["stages"]["tracking.update"]["n"]  # a push and a window a tick
    # the stages ran inside the tick: none of them takes longer than the tick, and the rest is not negative
    tick_mean = rep["tick"]["mean_us"]
    assert 0 < sum(rep["stages"][s]["mean_us"] * rep["stages"][s]["n"] for s in rep["stages"]) / n <= tick_mean * 1.001
    assert rep["stages"]["rest"]["mean_us"] >= 0
    # the bench's own tick p50 and this report's agree (the same ticks, the daemon's own clock)
    assert abs(rep["tick"]["p50_us"] / 1000 - res["tick_ms"]["p50"]) <= 0.01
    paths = rep["by_path"]  # every tick took one path: with the shipped model (format 6), one call each
    assert "engine.infer" not in rep["stages"] and "reach after the engine" not in rep["stages"]
    assert rep["stages"]["engine.infer_reach"]["n"] == n
    assert sum(p["ticks"] for p in paths.values()) == n
    assert paths["one call, steadied or held in it (network, pulls and reach)"]["ticks"] > 0  # the log's T-pose
    assert sum(p["in_slowest_1pct"] for p in paths.values()) == rep["tick_after_warmup"]["slowest_1pct_ticks"]
    assert "tick p50" in r.stdout and "the slowest 1 %" in r.stdout
