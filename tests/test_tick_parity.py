"""The per-tick fast paths (issue 15) give the very floats and bytes of the step-by-step code they stand for.

Each fast path is checked against its reference: the OSC bundles against the per-message encoder on
real frames (a calibrated replay through the daemon), the tracking state's all-tracking path against
its sensor-by-sensor loop and the gate's screen against its full check on a replay with faults, and
the plain-float rewrites against the numpy functions they replace.
"""
from __future__ import annotations

import copy
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from calibration.apply import quats_from_matrices  # noqa: E402
from tracker_daemon.app.session import calibrate_from_stream  # noqa: E402
from tracker_daemon.backends.poselog import parse_device  # noqa: E402
from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.daemon import Daemon  # noqa: E402
from tracker_daemon.engines.ik_engine import IKPoseEngine  # noqa: E402
from tracker_daemon.kinematics import quat  # noqa: E402
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, SPARSE_JOINTS  # noqa: E402
from tracker_daemon.outputs import make_output  # noqa: E402
from tracker_daemon.outputs.osc_sender import (  # noqa: E402
    FloatBundle,
    encode_bundle,
    encode_floats,
    encode_message,
)
from tracker_daemon.outputs.unity import (  # noqa: E402
    to_unity_offset,
    to_unity_position,
    to_unity_quat,
    to_unity_world_quat,
    unity_euler_deg,
    world_euler_deg,
)
from tracker_daemon.outputs.vmc_pose import VMCPose  # noqa: E402
from tracker_daemon.tracking.gate import PlausibilityGate  # noqa: E402
from tracker_daemon.tracking.sensors import HEAD, ROLES, DeviceClass  # noqa: E402
from tracker_daemon.tracking.state import TrackingState  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WALK = REPO / "examples" / "walk.jsonl.gz"


@pytest.fixture(scope="module")
def walk():
    """The bundled walk, calibrated: (calibration, the frames after calibration, the BodyFrames sent)."""
    b = ReplayBackend(WALK, realtime=False)
    b.open()
    cal, _ = calibrate_from_stream(b)
    samples, frames = [], []
    d = Daemon(b, cal, IKPoseEngine(), [], paced=False,
               on_tick=lambda r: (samples.append(copy.deepcopy(r.sample)), frames.append(r.frame)))
    d.run(max_ticks=300)
    d.close()
    return cal, samples, [f for f in frames if f is not None]


# --------------------------------------------------------------------------- outputs


def _reference_vmc(out, frame) -> bytes | None:
    """VMCOutput.encode as it was: the pose in numpy, one message at a time."""
    local = np.asarray(frame.local_rotations, dtype=float)
    wrot = np.asarray(frame.world_rotations, dtype=float)
    local = local / np.linalg.norm(local, axis=-1, keepdims=True)
    wrot = wrot / np.linalg.norm(wrot, axis=-1, keepdims=True)
    hips, offsets = np.asarray(frame.root_position, dtype=float), np.asarray(frame.offsets, dtype=float)
    p = out.poser
    if p.avatar is None and p.mode == "none":
        rot = to_unity_quat(local)
        rot[0] = to_unity_world_quat(wrot[0])
        pos = to_unity_offset(offsets)
        rest = np.array([0.0, p.user_hips_height(offsets), 0.0])
        pos[0] = rest - np.zeros(3)
        pose = VMCPose(1.0 * to_unity_position(hips) - rest, np.array([0.0, 0.0, 0.0, 1.0]), p.names,
                       np.concatenate([pos, rot], axis=-1))
    else:
        pose = p.pose(local, wrot, hips, offsets, np.asarray(frame.world_positions, dtype=float))
    msgs = [encode_floats("/VMC/Ext/Root/Pos", np.concatenate([pose.root_position, pose.root_rotation]).tolist(),
                          leading_string="root")]
    for name, row in zip(pose.names, pose.bones.tolist()):
        msgs.append(encode_floats("/VMC/Ext/Bone/Pos", row, leading_string=name))
    msgs.append(encode_message("/VMC/Ext/OK", [("i", v) for v in (out.loaded, out.calibration_state,
                                                                  out.calibration_mode, out.tracking)]))
    msgs.append(encode_message("/VMC/Ext/T", [("f", float(frame.t) - out._t0)]))
    return encode_bundle(msgs)


def _reference_vrchat(out, frame) -> bytes:
    """VRChatOutput.encode as it was: numpy's Euler angles, one message at a time."""
    wpos, wrot = np.asarray(frame.world_positions), np.asarray(frame.world_rotations)
    pos, rot = wpos[out._pos_idx], wrot[out._rot_idx]
    addresses = list(out._addresses)
    if out.send_head:
        pos = np.concatenate([pos, np.reshape(frame.head_position, (1, 3))])
        rot = np.concatenate([rot, np.reshape(frame.head_rotation, (1, 4))])
        addresses.append(("/tracking/trackers/head/position", "/tracking/trackers/head/rotation"))
    p_rows, e_rows = to_unity_position(pos).tolist(), unity_euler_deg(to_unity_world_quat(rot)).tolist()
    msgs = []
    for (a_pos, a_rot), p, e in zip(addresses, p_rows, e_rows):
        msgs += [encode_floats(a_pos, p), encode_floats(a_rot, e)]
    return encode_bundle(msgs)


@pytest.mark.parametrize("kind, options", [
    ("vmc", {}), ("vmc", {"bone_positions": "hips"}), ("vmc", {"bone_positions": "all", "root": "origin"}),
    ("vrchat", {}), ("vrchat", {"trackers": "all"}), ("vrchat", {"trackers": "hip,left_knee", "send_head": False}),
])
def test_bundles_are_the_per_message_encoders_bytes_on_real_frames(walk, kind, options):
    out = make_output(kind, "127.0.0.1", 9, **options)
    reference = _reference_vmc if kind == "vmc" else _reference_vrchat
    frames = walk[2]
    # and a few frames near gimbal lock (VRChat's Euler angles), tilted in all directions
    for k, pitch in enumerate((89.95, -89.99, 90.0, 45.0)):
        f = copy.copy(frames[k])
        f.world_rotations = frames[k].world_rotations.copy()
        f.world_rotations[JOINT_INDEX["Chest"]] = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(pitch))
        f.head_rotation = quat.from_axis_angle(np.array([1.0, 0.0, 0.2]), np.radians(pitch))
        frames = frames + [f]
    assert len(frames) > 200
    for i, frame in enumerate(frames):
        if kind == "vmc" and i == 100:
            out.set_state(tracking=False)  # the state message is part of the layout
        assert out.encode(frame) == reference(out, frame), i
    out.close()


def test_float_bundle_is_encode_bundle_for_any_float32():
    rng = np.random.default_rng(3)
    layout = [("/VMC/Ext/Root/Pos", 7, "root"), ("/a", 3, None), encode_message("/VMC/Ext/OK", [("i", 1), ("i", 3)]),
              ("/VMC/Ext/Bone/Pos", 7, "LeftUpperArm"), ("/t", 1, None)]
    b = FloatBundle(layout)
    special = [0.0, -0.0, 1e-45, -1e-40, 3.4028234e38, -3.4028234663852886e38, 1.0000000596046448, 1 / 3, 1e-7]
    for trial in range(300):
        v = rng.normal(size=b.n_floats) * 10.0 ** rng.integers(-8, 8)
        if trial < len(special):
            v[:] = special[trial]
        want = encode_bundle([m if isinstance(m, bytes) else encode_floats(m[0], v[s:s + m[1]].tolist(), m[2])
                              for m, s in zip(layout, (0, 7, 10, 10, 17))])
        assert b.pack(v) == want
    with pytest.raises(ValueError):
        b.pack(np.zeros(b.n_floats + 1))


def test_world_euler_deg_is_unity_euler_deg_of_the_world_quaternion():
    rng = np.random.default_rng(4)
    for trial in range(3000):
        q = rng.normal(size=(int(rng.integers(1, 9)), 4)) * 10.0 ** rng.integers(-3, 3)
        if trial % 5 == 0:  # at and near gimbal lock
            q[0] = quat.from_axis_angle(np.array([1.0, 0.0, 0.0]), np.radians(rng.choice([90.0, -90.0, 89.93, -89.97])))
        if trial % 7 == 0:
            q[-1] = (1.0, 0.0, 0.0, 0.0)
        assert np.array_equal(world_euler_deg(q), unity_euler_deg(to_unity_world_quat(q)))
    assert world_euler_deg(np.array([1.0, 0.0, 0.0, 0.0])).shape == (3,)


# --------------------------------------------------------------------------- calibration, pose log


def test_quats_from_matrices_is_quat_from_matrix():
    rng = np.random.default_rng(5)
    for trial in range(2000):
        m = quat.to_matrix(quat.normalize(rng.normal(size=(6, 4))))
        if trial % 3 == 0:
            m = m * rng.uniform(0.5, 2.0, size=(6, 1, 1)) + 0.1 * rng.normal(size=(6, 3, 3))  # not rotations
        if trial % 4 == 0:
            m[int(rng.integers(0, 6))] = np.nan
        if trial % 9 == 0:
            m[0] = np.diag([-1.0, -1.0, 1.0])[rng.permutation(3)]  # each of Shepperd's branches, ties
        valid = np.all(np.isfinite(m), axis=(1, 2))
        assert np.array_equal(quats_from_matrices(m, valid), quat.from_matrix(m), equal_nan=True)
        assert np.array_equal(quats_from_matrices(m), quat.from_matrix(m), equal_nan=True)


def _reference_apply(cal, frame):
    """Calibration.apply as it was: device by device (DeviceSample.ok), quat.from_matrix."""
    r_off = np.stack([quat.to_matrix(cal.devices[r].rotation) for r in ROLES])
    t_off = np.stack([np.asarray(cal.devices[r].translation, dtype=float) for r in ROLES])
    by_serial = {d.serial: d for d in frame.devices}
    hmds = [d for d in frame.devices if d.device_class == DeviceClass.HMD]
    mats, valid = np.full((6, 3, 4), np.nan), np.zeros(6, dtype=bool)
    for k, r in enumerate(ROLES):
        dev = by_serial.get(cal.devices[r].serial)
        if dev is None and k == HEAD and len(hmds) == 1:
            dev = hmds[0]
        if dev is not None and dev.ok:
            mats[k], valid[k] = dev.matrix, True
    with np.errstate(invalid="ignore", over="ignore"):
        pos = mats[:, :, 3] + np.einsum("kij,kj->ki", mats[:, :, :3], t_off)
        rot = quat.from_matrix(mats[:, :, :3] @ r_off)
    return pos, rot, valid, mats[:, :, :3]


def test_calibration_apply_is_the_device_by_device_one(walk):
    cal, samples, _ = walk
    for k, f in enumerate(_faulty(samples[:150], seed=2)):
        if k % 10 == 3:  # another headset (found as the only HMD), or two of them (none is)
            hmd = next(d for d in f.devices if d.device_class == DeviceClass.HMD)
            if k % 20 == 3:
                f.devices.append(copy.deepcopy(hmd))
            hmd.serial = "ANOTHER-HMD"
        sj = cal.apply(f)
        for got, want in zip((sj.positions, sj.rotations, sj.valid, sj.device_rotations), _reference_apply(cal, f)):
            assert np.array_equal(got, want, equal_nan=True), k


def test_parse_device_reads_ints_and_floats_alike():
    d = {"index": 1, "class": "GenericTracker", "serial": "S", "role": None,
         "matrix": [[1, 0, 0, 0.5], [0, 1, 0, 1], [0, 0, 1, 2]], "pose_valid": True}
    a, bad_a = parse_device(d, 0)
    b, bad_b = parse_device({**d, "matrix": [[float(x) for x in r] for r in d["matrix"]]}, 0)
    assert np.array_equal(a.matrix, b.matrix) and a.pose_valid and b.pose_valid and not bad_a and not bad_b
    c, bad_c = parse_device({**d, "matrix": [[1.0, 0.0, 0.0, float("nan")], [0.0] * 4, [0.0] * 4]}, 0)
    assert bad_c and not c.pose_valid
    h, bad_h = parse_device({**d, "matrix": [[1e308, 1e308, 0.0, 0.0], [0.0] * 4, [0.0] * 4]}, 0)  # a sum overflows
    assert not bad_h and h.pose_valid


# --------------------------------------------------------------------------- tracking


class _SensorBySensor(TrackingState):
    """The tracking state without its fast paths: every frame through the gate's full check and the loop."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.gate._all_believed = lambda *a: False

    def _update_all_tracking(self, t, positions, rotations):
        return self._update_each(t, positions, rotations, np.ones(6, dtype=bool))


def _faulty(samples, seed):
    """The samples with faults: dropped frames, NaN, teleports, non-rotations, a device gone a while."""
    rng = np.random.default_rng(seed)
    gone = None
    for s in samples:
        f = copy.deepcopy(s)
        if rng.random() < 0.02:
            gone = None if gone else f.devices[int(rng.integers(0, len(f.devices)))].serial
        f.devices = [d for d in f.devices if d.serial != gone]
        for d in f.devices:
            if rng.random() < 0.05:
                kind = int(rng.integers(0, 6))
                if kind == 0:
                    d.pose_valid = False
                elif kind == 1:
                    d.matrix[1, 3] = np.nan
                elif kind == 2:
                    d.matrix[:, 3] += 2.0  # too fast / off the body
                elif kind == 3:
                    d.matrix[:, :3] *= 1.5  # not a rotation
                elif kind == 4:
                    d.matrix[:, 3] += 40.0  # out of the room
                else:
                    d.matrix[:, 3] += 0.03
        yield f


@pytest.mark.parametrize("policy, hold_s", [("follow", 0.5), ("hold", 0.1), ("freeze", 0.2)])
def test_all_tracking_path_is_the_sensor_by_sensor_loop(walk, policy, hold_s):
    cal, samples, _ = walk
    tp, tq = cal.tpose_joints()
    kw = dict(hold_s=hold_s, policy=policy, rest_positions=tp[SPARSE_JOINTS], rest_rotations=tq[SPARSE_JOINTS])
    fast, ref = TrackingState(**kw), _SensorBySensor(**kw)
    local = np.tile([1.0, 0.0, 0.0, 0.0], (21, 1))
    states = set()
    for k, f in enumerate(_faulty(samples, seed=len(policy))):
        sj = cal.apply(f)
        rot = sj.rotations.copy()
        rot[k % 6] *= -1.0 if k % 3 == 0 else 1.0  # the other hemisphere: flipped back onto the previous one
        a = fast.update(sj.t, sj.positions, rot, sj.valid, sj.device_rotations)
        b = ref.update(sj.t, sj.positions, rot, sj.valid, sj.device_rotations)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
        assert fast.states == ref.states and fast.summary() == ref.summary()
        assert np.array_equal(fast.steady(local, local), ref.steady(local, local))
        states.update(fast.states)
    assert fast.statistics() == ref.statistics()
    assert {"ok", "held", "resuming"} <= {str(s) for s in states}
    assert fast.statistics()["rejected_poses"]  # the gate refused some


def test_gate_screen_agrees_with_the_full_check(walk):
    cal, samples, _ = walk
    fast, full = PlausibilityGate(), PlausibilityGate()
    full._all_believed = lambda *a: False
    for f in _faulty(samples, seed=7):
        sj = cal.apply(f)
        a = fast.check(sj.t, sj.positions, sj.rotations, sj.valid, sj.device_rotations)
        b = full.check(sj.t, sj.positions, sj.rotations, sj.valid, sj.device_rotations)
        assert np.array_equal(a, b)
        for name in ("_last_p", "_last_t", "_cand_p", "_cand_t", "_cand_since"):
            assert np.array_equal(getattr(fast, name), getattr(full, name), equal_nan=True)
    assert {r: c.tolist() for r, c in fast.refused.items()} == {r: c.tolist() for r, c in full.refused.items()}
