"""The README's first command, `sparseposer-daemon demo`, run to its end as a user runs it (here in fast mode):
it streams VMC and VRChat OSC to the ports it is given, writes demo_output.bvh where it is started, and prints
the body's error against the log's ground truth. Needs only the bundled files (examples/, model/default/)."""
from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from osc_collector import OSCCollector  # noqa: E402

from tracker_daemon.kinematics.skeleton import JOINT_NAMES  # noqa: E402
from tracker_daemon.motion.bvh import read_bvh  # noqa: E402


def test_the_demo_streams_both_outputs_writes_the_bvh_and_scores_the_body(tmp_path):
    with OSCCollector() as vmc, OSCCollector() as vrchat:
        r = subprocess.run([sys.executable, "-m", "tracker_daemon", "demo", "--fast", "--quiet",
                            "--vmc-port", str(vmc.port), "--vrchat-port", str(vrchat.port)],
                           cwd=tmp_path, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        vmc_packets, vrchat_packets = vmc.settle(), vrchat.settle()
    frames = int(re.search(r"^frames (\d+) in", r.stdout, re.M).group(1))
    assert frames > 1000  # the whole bundled log (1,710 frames), not a few ticks
    # Each tick sends one bundle to each (UDP on localhost: allow a handful lost to a busy machine).
    assert len(vmc_packets) >= 0.99 * frames and len(vrchat_packets) >= 0.99 * frames
    bones = {m.args[0] for m in vmc_packets[-1].messages if m.address == "/VMC/Ext/Bone/Pos"}
    assert {"Hips", "Head", "LeftHand", "RightFoot"} <= bones
    trackers = {m.address for m in vrchat_packets[-1].messages}
    assert "/tracking/trackers/1/position" in trackers and "/tracking/trackers/head/rotation" in trackers
    bvh = read_bvh(tmp_path / "demo_output.bvh")
    assert bvh.names == list(JOINT_NAMES) and bvh.n_frames == frames
    err_cm = float(re.search(r"mean joint error vs ground truth: ([\d.]+) cm", r.stdout).group(1))
    assert err_cm < 1.3  # the README says 1.02 cm; the IK engine (--engine ik) scores 1.43 on this log
