"""End-to-end: a pose log through the mock OpenVR (ReplayBackend, fast) into the real daemon, its OSC
received on localhost UDP sockets, decoded with python-osc, the body rebuilt from the VMC bones by FK
(Unity -> canonical), and scored against the log's ground truth.

The engine is the product's (the ONNX SparsePoser engine) when a model is bundled under model/default/,
else the analytic IK engine; the IK engine and a T-pose-only daemon are the yardsticks.
"""
from __future__ import annotations

import gzip
import json
import logging
import math
import os
import socket
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from osc_collector import OSCCollector  # noqa: E402
from output_frames import unity_fk, unity_matrix  # noqa: E402

from tracker_daemon.app.session import calibrate_from_stream  # noqa: E402
from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.daemon import Daemon  # noqa: E402
from tracker_daemon.engines.ik_engine import IKPoseEngine  # noqa: E402
from tracker_daemon.kinematics import fk, quat  # noqa: E402
from tracker_daemon.kinematics.skeleton import (  # noqa: E402
    JOINT_INDEX,
    JOINT_NAMES,
    N_JOINTS,
    PARENTS,
)
from tracker_daemon.outputs import make_output  # noqa: E402
from tracker_daemon.outputs.unity import (  # noqa: E402
    from_unity_offset,
    from_unity_position,
    from_unity_quat,
    from_unity_world_quat,
    unity_quat_from_euler_deg,
)
from tracker_daemon.tools.ground_truth import load_ground_truth  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
VARIED = EXAMPLES / "varied.jsonl.gz"
WALK = EXAMPLES / "walk.jsonl.gz"
# The product's model; SPARSEPOSER_TEST_MODEL points the tests at another export.
MODEL = Path(os.environ.get("SPARSEPOSER_TEST_MODEL", REPO / "model" / "default"))

# Across a tracking loss and its return, no joint of the lost device's limb may move more per frame than
# the truth's fastest per-frame motion in that stretch plus this (a snap back would be tens of cm).
JUMP_SLACK_M = 0.05
# Stated bounds (cm): mean joint position error over the motion, of what arrives on the wire. Measured on
# examples/varied with the shipped model and the reach step: 1.09 cm (product, ONNX; 1.64 cm with
# `--reach off`), 2.22 cm (the IK-baseline daemon); the bounds leave ~30 % for another platform's
# onnxruntime, and the product's is below what the IK daemon does.
PRODUCT_BOUND_CM = 1.45
IK_BOUND_CM = 3.0


def product_engine():
    """The product: the bundled ONNX model (committed; a missing one is a failure, not a skip)."""
    from tracker_daemon.engines.onnx_engine import OnnxPoseEngine

    assert any(MODEL.glob("*.onnx")), f"no ONNX model in {MODEL}"
    return OnnxPoseEngine(MODEL, threads=1)


class TPoseEngine:
    """The yardstick: a T-pose turned with the pelvis sensor (the daemon places the root)."""

    window = 64

    def set_skeleton(self, offsets):
        pass

    def infer(self, sparse_pos, sparse_rot):
        local = quat.identity((N_JOINTS,))
        local[0] = sparse_rot[-1, 0]
        return local


# --------------------------------------------------------------------------- harness


@dataclass
class Run:
    gt: object
    daemon: Daemon
    vmc: list  # decoded VMC packets, in order
    vrc: list  # decoded VRChat packets
    sample_t: np.ndarray  # (N,) log time of each sent frame
    sent_pos: np.ndarray  # (N, J, 3) what the daemon built (canonical)
    calibration_frames: int = 0
    hmd: np.ndarray | None = None  # (N, 3, 4) the headset's pose (OpenVR) of each sent frame  # frames the in-memory calibration consumed before the daemon started


def run_log(log_path, engine, max_ticks=None, lost_policy="follow", source=None, reach=True):
    """Replay ``log_path`` fast through the daemon into two real localhost OSC receivers."""
    backend = ReplayBackend(source if source is not None else log_path, realtime=False, on_error="skip")
    backend.open()
    calibration, n_cal = calibrate_from_stream(backend)
    ts, ps, hmd = [], [], []

    def on_tick(r):
        if r.frame is not None:
            ts.append(r.sample.t)
            ps.append(r.frame.world_positions.copy())
            hmd.append(next((d.matrix for d in r.sample.devices if d.device_class == "HMD"), np.full((3, 4), np.nan)))

    with OSCCollector() as rx_vmc, OSCCollector() as rx_vrc:
        # all eight trackers (the default is three: see test_outputs_vrchat), so every slot is checked here
        outs = [make_output("vmc", "127.0.0.1", rx_vmc.port),
                make_output("vrchat", "127.0.0.1", rx_vrc.port, trackers="all")]
        d = Daemon(backend, calibration, engine, outs, paced=False, lost_policy=lost_policy, on_tick=on_tick,
                   reach=reach)
        d.run(max_ticks=max_ticks)
        d.close()
        n = len(ts)
        vmc = rx_vmc.wait_for(n, timeout=10.0)
        vrc = rx_vrc.wait_for(n, timeout=10.0)
        assert not rx_vmc.errors and not rx_vrc.errors
    gt = load_ground_truth(log_path)
    return Run(gt, d, vmc, vrc, np.array(ts), np.array(ps), n_cal, np.array(hmd))


def decode_vmc(pkt):
    """One VMC bundle -> (t_rel, root_unity (3,), bones {name: (pos_unity (3,), quat_unity xyzw (4,))})."""
    by = pkt.by_address()
    root = by["/VMC/Ext/Root/Pos"][0]
    bones = {}
    for m in by["/VMC/Ext/Bone/Pos"]:
        bones[m.args[0]] = (np.array(m.args[1:4]), np.array(m.args[4:8]))
    t = by["/VMC/Ext/T"][0].args[0]
    return t, np.array(root.args[1:4]), np.array(root.args[4:8]), bones


def vmc_world_positions(pkt):
    """Rebuild the canonical world joint positions from one VMC bundle, by FK on its bones."""
    _, root_u, root_q, bones = decode_vmc(pkt)
    assert np.allclose(root_q, [0, 0, 0, 1])  # the root object is placed, not turned
    local = np.stack([from_unity_quat(bones[n][1]) for n in JOINT_NAMES])
    local[0] = from_unity_world_quat(bones["Hips"][1])  # the Hips' local rotation is its world one (root: identity)
    offsets = np.stack([from_unity_offset(bones[n][0]) for n in JOINT_NAMES])
    hips = from_unity_position(root_u + bones["Hips"][0])  # root rotation is identity
    pos, _ = fk.forward_kinematics(quat.normalize(local), hips, offsets, PARENTS)
    return pos


def score(run: Run, packets=None, sample_t=None):
    """Mean joint error (m) over the motion of the bodies rebuilt from the received VMC."""
    gt = run.gt
    pk = run.vmc if packets is None else packets
    st = run.sample_t if sample_t is None else sample_t
    assert len(pk) == len(st), (len(pk), len(st))
    t0 = run.sample_t[0]
    errs = []
    for p in pk:
        t_rel = decode_vmc(p)[0]
        t = t0 + t_rel
        i = int(np.argmin(np.abs(gt.t - t)))
        if i < gt.motion_start:
            continue
        errs.append(np.linalg.norm(vmc_world_positions(p) - gt.positions[i], axis=-1).mean())
    assert len(errs) > 100
    return float(np.mean(errs))


@pytest.fixture(scope="module")
def varied_run():
    return run_log(VARIED, product_engine())


@pytest.fixture(scope="module")
def varied_tpose_run():
    return run_log(VARIED, TPoseEngine(), reach=False)  # the yardstick: a T-pose, nothing solved


@pytest.fixture(scope="module")
def varied_ik_run():
    return run_log(VARIED, IKPoseEngine())  # the fallback engine, and the yardstick (~20 s: numpy IK)


# --------------------------------------------------------------------------- accuracy


def test_reconstruction_beats_tpose(varied_run, varied_tpose_run):
    err = score(varied_run)
    err_t = score(varied_tpose_run)
    print(f"mean joint error over the wire: product engine {err * 100:.2f} cm, T-pose-only {err_t * 100:.2f} cm")
    assert err * 100 < PRODUCT_BOUND_CM
    assert err < 0.5 * err_t  # clearly better than a T-pose-only daemon


def test_wire_matches_what_the_daemon_built(varied_run):
    """The Unity conversion and back is exact up to float32: what arrives is what was built."""
    idx = np.linspace(0, len(varied_run.vmc) - 1, 40).astype(int)
    for i in idx:
        pos = vmc_world_positions(varied_run.vmc[i])
        assert np.abs(pos - varied_run.sent_pos[i]).max() < 1e-4


def test_onnx_engine_beats_ik_engine(varied_run, varied_ik_run):
    """Over the whole log, the learned model beats the IK-baseline daemon, which is itself usable."""
    assert len(varied_ik_run.vmc) == len(varied_run.vmc)
    e_onnx, e_ik = score(varied_run), score(varied_ik_run)
    print(f"mean joint error: ONNX {e_onnx * 100:.2f} cm, IK {e_ik * 100:.2f} cm")
    assert e_ik * 100 < IK_BOUND_CM
    assert e_onnx < 0.85 * e_ik


# --------------------------------------------------------------------------- conventions on the wire


def test_vrchat_addresses_and_types(varied_run):
    pkts = varied_run.vrc
    assert len(pkts) == len(varied_run.sample_t)
    expected = []
    for slot in range(1, 9):
        expected += [f"/tracking/trackers/{slot}/position", f"/tracking/trackers/{slot}/rotation"]
    expected += ["/tracking/trackers/head/position", "/tracking/trackers/head/rotation"]
    for p in pkts[:: max(1, len(pkts) // 50)]:
        assert p.is_bundle
        assert [m.address for m in p.messages] == expected
        for m in p.messages:
            assert m.typetags == "fff"
            assert all(isinstance(a, float) and math.isfinite(a) for a in m.args)
            if m.address.endswith("/rotation"):
                assert all(0.0 <= a < 360.0 for a in m.args)  # Unity's eulerAngles range


def test_vrchat_trackers_are_the_body(varied_run):
    """Slot 1 is the hip: its position is the Hips joint in Unity coordinates; its Euler angles,
    applied in Unity's order (Z, X, Y), give the Hips' world rotation."""
    run = varied_run
    for i in np.linspace(0, len(run.vrc) - 1, 20).astype(int):
        by = run.vrc[i].by_address()
        p_u = np.array(by["/tracking/trackers/1/position"][0].args)
        assert np.abs(from_unity_position(p_u) - run.sent_pos[i][JOINT_INDEX["Hips"]]).max() < 1e-4
        e = np.array(by["/tracking/trackers/1/rotation"][0].args)
        q_u = unity_quat_from_euler_deg(e)
        _, _, _, bones = decode_vmc(run.vmc[i])
        q_hips_u = bones["Hips"][1]  # Hips' local = world rotation (the VMC root is not turned)
        assert abs(abs(float(np.dot(q_u, q_hips_u))) - 1.0) < 1e-4


def test_left_hand_raised_arrives_raised_and_on_the_left(varied_run):
    run = varied_run
    gt = run.gt
    J = JOINT_INDEX
    lh, rh, hd = (gt.positions[:, J[n]] for n in ("LeftHand", "RightHand", "Head"))
    raised = np.flatnonzero((lh[:, 1] > hd[:, 1] + 0.05) & (rh[:, 1] < gt.positions[:, J["Chest"], 1]))
    assert len(raised) > 10  # the example raises its left hand alone
    t0 = run.sample_t[0]
    hits = 0
    for p in run.vmc:
        t = t0 + decode_vmc(p)[0]
        i = int(np.argmin(np.abs(gt.t - t)))
        if i not in set(raised.tolist()):
            continue
        _, root_u, _, bones = decode_vmc(p)
        # in Unity (SteamVR's frame), as a receiver rebuilds it
        wp, wm = unity_fk([*root_u, 0.0, 0.0, 0.0, 1.0], {n: [*bones[n][0], *bones[n][1]] for n in JOINT_NAMES})
        hand_u, head_u, hips_u = wp["LeftHand"], wp["Head"], wp["Hips"]
        left_u = wm["Hips"] @ np.array([-1.0, 0.0, 0.0])  # a Unity humanoid's left
        assert hand_u[1] > head_u[1], "the raised left hand arrives raised"
        assert np.dot(hand_u - hips_u, left_u) > 0.05, "the raised left hand arrives on the avatar's left"
        assert np.dot(wp["RightHand"] - hips_u, left_u) < 0, "and the right hand on its right"
        hits += 1
    assert hits > 10


def _yaw_deg(v):
    """Heading of a direction (..., 3) about +Y, in degrees (any right-handed convention, compared alike)."""
    return np.degrees(np.arctan2(v[..., 0], v[..., 2]))


def _yaw_gap_deg(a, b):
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


def test_received_head_and_facing_match_the_hmd_the_steamvr_way(varied_run):
    """What a SteamVR scene sees: the received Head (VMC, rebuilt as a receiver does, and VRChat's head
    tracker), converted back the SteamVR way ((x, y, z) -> (x, y, -z)), lies within 15 cm of the
    headset (the head joint sits ~13 cm behind and below the lenses; the VMC Head is rebuilt from the
    hips through the reconstructed spine, so it gets the spine's error too: typically), and the avatar faces within 45
    degrees of where the headset looks. The body may turn away from the head for a moment (a look over
    the shoulder): its facing is held to the mocap body's own, the head's to the headset, on every frame."""
    run, gt = varied_run, varied_run.gt
    head_d, face_d, body_d, head_yaw, vrc_d, vrc_yaw = [], [], [], [], [], []
    fwd_z = np.array([0.0, 0.0, 1.0])
    for i in np.linspace(0, len(run.vmc) - 1, 200).astype(int):
        m = run.hmd[i]
        hmd_pos, hmd_yaw = m[:, 3], _yaw_deg(-m[:, 2])  # an OpenVR headset looks along its -Z
        _, root_u, root_q, bones = decode_vmc(run.vmc[i])
        wp, wm = unity_fk([*root_u, *root_q], {n: [*bones[n][0], *bones[n][1]] for n in JOINT_NAMES})
        head_d.append(np.linalg.norm(from_unity_position(wp["Head"]) - hmd_pos))
        facing = _yaw_deg(from_unity_position(wm["Hips"] @ fwd_z))  # a Unity humanoid faces its +Z
        face_d.append(_yaw_gap_deg(facing, hmd_yaw))
        k = int(np.argmin(np.abs(gt.t - run.sample_t[i])))
        body_d.append(_yaw_gap_deg(facing, _yaw_deg(quat.rotate(gt.rotations[k, 0], fwd_z))))
        head_yaw.append(_yaw_gap_deg(_yaw_deg(from_unity_position(wm["Head"] @ fwd_z)), hmd_yaw))
        by = run.vrc[i].by_address()
        vrc_d.append(np.linalg.norm(from_unity_position(by["/tracking/trackers/head/position"][0].args) - hmd_pos))
        q_u = unity_quat_from_euler_deg(np.array(by["/tracking/trackers/head/rotation"][0].args))
        vrc_yaw.append(_yaw_gap_deg(_yaw_deg(from_unity_position(unity_matrix(q_u) @ fwd_z)), hmd_yaw))
    p95 = lambda a: float(np.percentile(a, 95))  # noqa: E731
    print(f"received head to HMD: VMC median {np.median(head_d) * 100:.1f} cm (max {max(head_d) * 100:.1f}), VRChat head "
          f"max {max(vrc_d) * 100:.1f} cm; avatar facing vs HMD heading: median {np.median(face_d):.1f}, p95 "
          f"{p95(face_d):.1f}, vs the mocap body max {max(body_d):.1f} deg; head bone vs HMD max {max(head_yaw):.1f}, "
          f"VRChat head max {max(vrc_yaw):.1f} deg")
    assert max(vrc_d) < 0.15 and np.median(head_d) < 0.15 and max(head_d) < 0.20
    assert p95(face_d) < 45.0 and max(body_d) < 45.0
    assert max(head_yaw) < 45.0 and max(vrc_yaw) < 45.0


# --------------------------------------------------------------------------- robustness


# The joints a device's sparse joint moves directly (its limb).
LIMB_OF_ROLE = {
    "Hips": ("Hips", "Spine", "LeftUpperLeg", "RightUpperLeg"),
    "Head": ("Neck", "Head"),
    "LeftHand": ("LeftUpperArm", "LeftLowerArm", "LeftHand"),
    "RightHand": ("RightUpperArm", "RightLowerArm", "RightHand"),
    "LeftToes": ("LeftLowerLeg", "LeftFoot", "LeftToes"),
    "RightToes": ("RightLowerLeg", "RightFoot", "RightToes"),
}


def _max_jump(pos):
    """Largest frame-to-frame displacement of any joint (m) in (N, J, 3)."""
    return float(np.linalg.norm(np.diff(pos, axis=0), axis=-1).max())


def test_short_losses_in_the_log_give_no_jump(varied_run):
    run = varied_run
    gt = run.gt
    assert len(gt.losses) > 0
    for k, a, b in gt.losses:
        lo, hi = a - 5, b + 20
        sel = [i for i, t in enumerate(run.sample_t) if lo <= int(np.argmin(np.abs(gt.t - t))) < hi]
        limb = [JOINT_INDEX[n] for n in LIMB_OF_ROLE[gt.roles[k]]]
        pos = np.stack([vmc_world_positions(run.vmc[i]) for i in sel])[:, limb]
        true_jump = _max_jump(gt.positions[lo:hi][:, limb])
        jump = _max_jump(pos)
        assert jump < true_jump + JUMP_SLACK_M, (k, a, b, jump, true_jump)


def _rewrite_log(src: Path, dst: Path, edit):
    """Copy a pose log line by line through ``edit(lineno, obj) -> obj | str | None``."""
    with gzip.open(src, "rt", encoding="utf-8") as f, gzip.open(dst, "wt", encoding="utf-8") as g:
        for i, line in enumerate(f):
            if i == 0:
                g.write(line)
                continue
            out = edit(i, json.loads(line))
            if out is None:
                continue
            g.write(out if isinstance(out, str) else json.dumps(out) + "\n")


LOST_FROM, LOST_TO = 700, 790  # a 1.5 s loss of the left controller during the walk


def test_long_tracking_loss_is_announced_once_and_resumes_without_a_jump(tmp_path, caplog):
    gt = load_ground_truth(WALK)
    serial = gt.serials[gt.roles.index("LeftHand")]
    dst = tmp_path / "walk_lost.jsonl.gz"

    def edit(i, obj):
        if LOST_FROM <= i - 1 < LOST_TO:  # frame index = line - 1
            for d in obj["devices"]:
                if d["serial"] == serial:
                    d["pose_valid"] = False
                    d["tracking_result"] = "Running_OutOfRange"
        return obj

    _rewrite_log(WALK, dst, edit)
    (tmp_path / "walk_lost.gt.npz").write_bytes((EXAMPLES / "walk.gt.npz").read_bytes())
    caplog.set_level(logging.INFO, logger="tracker_daemon.tracking.state")
    run = run_log(dst, product_engine(), max_ticks=LOST_TO + 120 - 100)
    msgs = [r.getMessage() for r in caplog.records if r.name == "tracker_daemon.tracking.state"]
    lost_msgs = [m for m in msgs if "lost tracking" in m and "left controller" in m]
    assert len(lost_msgs) == 1, msgs  # said once, not per frame
    assert any("tracking again" in m for m in msgs)
    assert run.daemon.tracking.losses[4] == 1
    # no jump on the wire across the loss and the return
    gi = np.array([int(np.argmin(np.abs(gt.t - t))) for t in run.sample_t])
    sel = np.flatnonzero((gi >= LOST_FROM - 10) & (gi < LOST_TO + 40))
    # the lost device's limb (the rest of the body is the engine's business, checked elsewhere)
    arm = [JOINT_INDEX[n] for n in ("LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand")]
    pos = np.stack([vmc_world_positions(run.vmc[i]) for i in sel])[:, arm]
    jump = _max_jump(pos)
    true_jump = _max_jump(gt.positions[LOST_FROM - 10: LOST_TO + 40][:, arm])
    print(f"largest per-frame joint motion across the loss: {jump * 100:.1f} cm (truth {true_jump * 100:.1f} cm)")
    assert jump < true_jump + JUMP_SLACK_M
    # during the loss the hand stays with the body: within arm's reach of the hips
    during = np.flatnonzero((gi >= LOST_FROM + 40) & (gi < LOST_TO))
    assert len(during) == LOST_TO - LOST_FROM - 40  # every frame of that stretch was received
    for i in during:
        p = vmc_world_positions(run.vmc[i])
        assert np.linalg.norm(p[JOINT_INDEX["LeftHand"]] - p[JOINT_INDEX["Hips"]]) < 1.0


def test_garbage_and_nan_log_runs_to_the_end(tmp_path):
    """Malformed lines are skipped, NaN poses count as lost; the daemon runs to the end and nothing
    non-finite reaches the wire."""
    n_frames = 700
    dst = tmp_path / "garbage.jsonl.gz"
    rng = np.random.default_rng(3)
    garbage = ["{not json\n", "\n", "[1, 2, 3]\n", '{"t": "soon", "devices": []}\n', "\x00\x01\x02\n",
               '{"t": 1e999, "devices": [{"index": 0}]}\n']
    expected_skips = 0
    kept = 0

    def edit(i, obj):
        nonlocal expected_skips, kept
        if i - 1 >= n_frames:
            return None
        kept += 1
        out = json.dumps(obj) + "\n"
        if i > 150 and i % 37 == 0:
            g = garbage[rng.integers(len(garbage))]
            if g.strip():
                expected_skips += 1
            out = g + out
        if i > 150 and i % 23 == 0:
            d = obj["devices"][int(rng.integers(len(obj["devices"])))]
            d["matrix"][int(rng.integers(3))][int(rng.integers(4))] = float("nan")
            out = json.dumps(obj) + "\n"  # json writes the NaN token, as a buggy recorder would
        return out

    _rewrite_log(VARIED, dst, edit)
    (tmp_path / "garbage.gt.npz").write_bytes((EXAMPLES / "varied.gt.npz").read_bytes())
    run = run_log(dst, product_engine())
    backend = run.daemon.backend
    assert backend.skipped >= expected_skips - 1 > 0
    assert backend.invalid_poses > 0
    assert run.daemon.stats.ticks + run.calibration_frames == kept  # every frame, to the end
    for p in run.vmc + run.vrc:
        for m in p.messages:
            for a in m.args:
                if isinstance(a, float):
                    assert math.isfinite(a)


# The full 10-minute run takes minutes of CPU on these 2-core machines (about 36,000 ticks); by default
# the test replays the first LOG_MINUTES (2 with the ONNX engine, 1 with the slower IK fallback) of the
# same looped log (same code path, the example looped), and SPARSEPOSER_LONG=1 runs all ten minutes.
# benchmarks/daemon.md has the full 10-minute real-time run (0.00 MB growth).
LONG = os.environ.get("SPARSEPOSER_LONG", "") not in ("", "0")
LOG_MINUTES = 10.0 if LONG else float(os.environ.get("SPARSEPOSER_MEMORY_MINUTES", "2.0"))


def test_ten_minute_log_fast_keeps_memory_flat():
    """A 10-minute log (the example looped) replayed fast: resident memory after warm-up vs at the end."""
    from tracker_daemon.stats import rss_bytes

    if rss_bytes() is None:
        pytest.skip("no cheap RSS reading on this platform")
    ticks = int(LOG_MINUTES * 60 * 60)
    backend = ReplayBackend(WALK, realtime=False, loop=True, on_error="skip")
    backend.open()
    calibration, _ = calibrate_from_stream(backend)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a real receiver that never reads (cheap)
    sink.bind(("127.0.0.1", 0))
    port = sink.getsockname()[1]
    outs = [make_output("vmc", "127.0.0.1", port), make_output("vrchat", "127.0.0.1", port)]
    d = Daemon(backend, calibration, product_engine(), outs, paced=False)
    rss = []
    warm = min(3000, ticks // 3)
    done = 0
    try:
        while done < ticks:
            step = min(500, ticks - done)
            d.run(max_ticks=step)
            done += step
            if done >= warm:
                rss.append(rss_bytes())
    finally:
        d.close()
        sink.close()
    growth_mb = (rss[-1] - rss[0]) / 2**20
    print(f"RSS after warm-up {rss[0] / 2**20:.1f} MB, at the end {rss[-1] / 2**20:.1f} MB, "
          f"growth {growth_mb:.2f} MB over {ticks} ticks ({backend.loops} loops of the example)")
    assert d.stats.ticks == ticks and backend.loops >= int(ticks / gt_frames(WALK)) - 1
    assert growth_mb < 2.0
    assert max(rss) - rss[0] < 3 * 2**20


def gt_frames(log_path) -> int:
    return load_ground_truth(log_path).n_frames
