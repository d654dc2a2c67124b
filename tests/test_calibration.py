"""Walk-In-Avatar calibration on synthesized pose logs (tracker_daemon/tools/synth.py).

Accuracy is scored against the synth's ground truth (true mounts, true joints)
over many seeds: random mounting, heights 1.5 to 1.95 m, a pivot step with the
forearms, neck and chest swaying. Every bad input gets its message checked.
"""
from __future__ import annotations

import copy
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

from calibration.errors import CalibrationError
from calibration.file import (
    CalibrationFileError,
    config_dir,
    load_calibration,
    write_calibration,
)
from calibration.fit import CalibrationResult
from calibration.pivot import fit_pivot
from calibration.roles import CALIBRATION_ORDER, parse_roles
from calibration.session import CalibrationSession, SessionConfig
from tracker_daemon.app.cli import main
from tracker_daemon.backends.base import FrameSample
from tracker_daemon.backends.poselog import read_poselog, write_poselog
from tracker_daemon.backends.replay import ReplayBackend
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import JOINT_INDEX, SPARSE_JOINT_NAMES
from tracker_daemon.tools.synth import synth
from tracker_daemon.tracking.sensors import BY_ROLE, SENSOR_INDEX, Role

# calibration role -> synth role (synth names roles by their sparse joint)
SYN = {r: BY_ROLE[r].joint for r in CALIBRATION_ORDER}
N_SEEDS = 20
CALIB_FRAMES = 300  # 5 s: the T-pose, the press at 1.5 s and the pivot step after it


@pytest.fixture(scope="module")
def synth_logs(tmp_path_factory, walk_file):
    """(log path, ground truth) for N_SEEDS seeds, heights 1.5 .. 1.95 m."""
    d = tmp_path_factory.mktemp("calib_logs")
    out = []
    for seed in range(N_SEEDS):
        h = 1.5 + 0.45 * seed / (N_SEEDS - 1)
        p = d / f"walk_{seed}.jsonl.gz"
        gt = synth(walk_file, p, seed=seed, height=h, compresslevel=1)
        out.append((p, gt))
    return out


@pytest.fixture(scope="module")
def frames0(synth_logs):
    return read_poselog(synth_logs[0][0]).frames


def calibrate(source, **kw) -> CalibrationResult:
    return CalibrationSession(ReplayBackend(source, realtime=False), SessionConfig(enter=False, **kw)).run()


def true_offset(gt, role):
    mq, mt = gt.mount(SYN[role])
    return -quat.rotate(quat.conj(mq), mt), quat.conj(mq)


def edit(frames, fn):
    """A deep copy of frames with fn(device) applied to every device (None drops it)."""
    out = []
    for f in frames:
        g = copy.deepcopy(f)
        g.devices = [d for d in (fn(d) for d in g.devices) if d is not None]
        out.append(g)
    return out


def serial_of(gt, role):
    return gt.role_serial()[SYN[role]]


# ----------------------------------------------------------------------------- accuracy


def test_accuracy_over_seeds(synth_logs):
    t_err, r_err, joint_err, joint_max, heights = [], [], [], [], []
    for path, gt in synth_logs:
        res = calibrate(path)
        for role in CALIBRATION_ORDER:  # roles right every time
            assert res.roles[role].serial == serial_of(gt, role), (gt.seed, role)
        for role in CALIBRATION_ORDER:
            t_true, q_true = true_offset(gt, role)
            t, q = res.offsets[role]
            t_err.append(np.linalg.norm(t - t_true))
            r_err.append(np.degrees(quat.angle_between(q, q_true)))
        heights.append(res.dimensions["height"] - gt.height)
        # Sparse joints from devices x recovered offsets, through the whole log.
        cal = res.to_calibration()
        jidx = [JOINT_INDEX[n] for n in SPARSE_JOINT_NAMES]
        valid = gt.valid_mask()
        errs = []
        replay = ReplayBackend(path, realtime=False)
        replay.open()
        i = -1
        while (f := replay.poll()) is not None:
            i += 1
            sj = cal.apply(f)
            ok = sj.valid & valid[i]
            e = np.linalg.norm(sj.positions - gt.positions[i, jidx], axis=1)
            errs.append(np.where(ok, e, np.nan))
        replay.close()
        assert i == gt.n_frames - 1
        errs = np.array(errs)
        joint_err.append(np.nanmean(errs))
        joint_max.append(np.nanmax(errs))
    t_err = np.array(t_err) * 100
    r_err = np.array(r_err)
    print(f"\noffsets over {N_SEEDS} seeds: translation mean {t_err.mean():.2f} cm, p90 {np.percentile(t_err, 90):.2f}, "
          f"max {t_err.max():.2f}, within 1.5 cm {np.mean(t_err <= 1.5) * 100:.0f}%; rotation max {r_err.max():.2f} deg; "
          f"sparse joints mean {np.mean(joint_err) * 100:.2f} cm, max {np.max(joint_max) * 100:.2f} cm; "
          f"height error max {np.max(np.abs(heights)) * 100:.1f} cm")
    # The targets: every offset within 1.5 cm and 5 degrees, the sparse joints within
    # 2 cm through the whole motion (the pivot step measures the head and wrist joints).
    assert r_err.max() <= 5.0
    assert t_err.max() <= 1.5
    assert np.max(joint_max) <= 0.02
    assert np.mean(joint_err) < 0.01
    assert np.max(np.abs(heights)) < 0.02


def test_facing_any_yaw_and_no_controller_roles(synth_logs, tmp_path, walk_file):
    """The user may face any way in the room; controllers without a hand role go by side."""
    path, gt = synth_logs[4]
    frames = read_poselog(path).frames[:CALIB_FRAMES]
    base = calibrate(frames)
    for deg in (90.0, -135.0, 180.0):
        R = quat.to_matrix(quat.from_yaw(np.radians(deg)))

        def turn(d):
            m = np.asarray(d.matrix)
            d.matrix = np.concatenate([R @ m[:, :3], (R @ m[:, 3])[:, None]], axis=1)
            d.role = None
            return d

        res = calibrate(edit(frames, turn))
        for role in CALIBRATION_ORDER:
            assert res.roles[role].serial == serial_of(gt, role), (deg, role)
            assert np.linalg.norm(res.offsets[role][0] - base.offsets[role][0]) < 1e-3
            assert np.degrees(quat.angle_between(res.offsets[role][1], base.offsets[role][1])) < 0.1
        assert abs(np.degrees(np.angle(np.exp(1j * (res.yaw - base.yaw - np.radians(deg)))))) < 0.1


def test_flags_override_dimensions(synth_logs):
    path, gt = synth_logs[7]
    frames = read_poselog(path).frames[:CALIB_FRAMES]
    res = calibrate(frames, height=gt.height)
    assert abs(res.dimensions["height"] - gt.height) < 0.005
    res = calibrate(frames, height=1.9)
    assert abs(res.dimensions["height"] - 1.9) < 0.005
    res = calibrate(frames, height=gt.height, arm_span=gt.height + 0.10)  # arms 5 cm longer each
    assert abs(res.dimensions["arm_span"] - (gt.height + 0.10)) < 0.01
    assert res.scales["arms"] > res.scales["torso"] * 1.05
    # --roles: the right mapping changes nothing; a wrong one is obeyed.
    right = {serial_of(gt, r): r for r in ("LeftFoot", "RightFoot", "Hips")}
    res2 = calibrate(frames, overrides=right)
    assert {r: d.serial for r, d in res2.roles.items()} == {r: serial_of(gt, r) for r in CALIBRATION_ORDER}
    swapped = {serial_of(gt, "LeftFoot"): "RightFoot", serial_of(gt, "RightFoot"): "LeftFoot"}
    res3 = calibrate(frames, overrides=swapped, force=True)  # feet "crossed": a T-pose check, forced past
    assert res3.roles["LeftFoot"].serial == serial_of(gt, "RightFoot")
    assert res3.roles["RightFoot"].serial == serial_of(gt, "LeftFoot")
    assert res3.roles["Hips"].serial == serial_of(gt, "Hips")


# ----------------------------------------------------------------------------- pivot step


def _turning_device(o: np.ndarray, c: np.ndarray, axes: list[np.ndarray], n: int = 150, amp_deg: float = 30.0):
    """Poses (n, 3, 4) of a device turning about world point c, with the pivot at o in its frame."""
    t = np.arange(n) / 60.0
    q = quat.identity((n,))
    for k, ax in enumerate(axes):
        ang = np.radians(amp_deg) * np.sin(2 * np.pi * (0.6 + 0.37 * k) * t)
        q = quat.mul(q, quat.from_axis_angle(np.broadcast_to(ax, (n, 3)), ang))
    R = quat.to_matrix(q)
    p = c - np.einsum("nij,j->ni", R, o)
    return np.concatenate([R, p[:, :, None]], axis=2)


def test_pivot_fit():
    o, c = np.array([0.01, 0.03, 0.08]), np.array([0.5, 1.4, 0.2])
    x, y = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    piv = fit_pivot(_turning_device(o, c, [x, y]), "LeftHand")
    assert piv.ok, piv.problem
    assert np.allclose(piv.local, o, atol=1e-9) and np.allclose(piv.world, c, atol=1e-9) and piv.rms_m < 1e-9
    # Turning about one axis only leaves the pivot free along it.
    assert "too little turning" in fit_pivot(_turning_device(o, c, [x]), "LeftHand").problem
    # Waving from the elbow: a clean pivot, but 30 cm from the controller.
    elbow = fit_pivot(_turning_device(np.array([0.0, 0.0, 0.3]), c, [x, y]), "LeftHand")
    assert "30 cm from the device" in elbow.problem
    rng = np.random.default_rng(0)
    noisy = _turning_device(o, c, [x, y])
    noisy[:, :, 3] += rng.normal(0, 0.03, (len(noisy), 3))  # the forearm flails as much as the hand turns
    assert "did not turn about one point" in fit_pivot(noisy, "LeftHand").problem
    assert "only 10 tracked frames" in fit_pivot(noisy[:10], "LeftHand").problem


def test_without_pivot_step(tmp_path, walk_file, synth_logs):
    """A log without the pivot step still calibrates, on typical mounts, and says so; --no-pivot skips it."""
    p = tmp_path / "nopivot.jsonl.gz"
    gt = synth(walk_file, p, seed=5, height=1.7, pivot_s=0, compresslevel=1)
    res = calibrate(p)
    assert not any(piv.ok for piv in res.pivots.values())
    text = " | ".join(res.warnings)
    for what in ("left-hand controller", "right-hand controller", "headset (HMD)"):
        assert f"{what} ({serial_of(gt, {'left-hand controller': 'LeftHand', 'right-hand controller': 'RightHand', 'headset (HMD)': 'Head'}[what])}): " in text
    assert "pivot not used" in text and "a typical mount is assumed instead" in text
    for role in CALIBRATION_ORDER:  # the typical-mount accuracy, not the pivot's
        assert np.linalg.norm(res.offsets[role][0] - true_offset(gt, role)[0]) < 0.05
    skipped = calibrate(synth_logs[5][0], pivot_s=0.0)
    assert skipped.pivots == {} and not any("pivot" in w for w in skipped.warnings)
    used = calibrate(synth_logs[5][0])
    assert all(used.pivots[r].ok for r in ("Head", "LeftHand", "RightHand"))
    err = lambda r: np.linalg.norm(r.offsets["LeftHand"][0] - true_offset(synth_logs[5][1], "LeftHand")[0])  # noqa: E731
    assert err(used) < err(skipped)


# ----------------------------------------------------------------------------- bad input


def test_missing_devices(frames0, synth_logs):
    gt = synth_logs[0][1]
    for role, text in (("RightFoot", "no right-foot tracker"), ("LeftFoot", "no left-foot tracker"),
                       ("Hips", "no pelvis tracker"), ("Head", "no headset"),
                       ("LeftHand", "no left-hand controller")):
        s = serial_of(gt, role)
        frames = edit(frames0[:150], lambda d: None if d.serial == s else d)
        with pytest.raises(CalibrationError, match=f"missing device: {text}"):
            calibrate(frames)
    # A device that is not tracking counts as missing.
    s = serial_of(gt, "Hips")

    def lost(d):
        if d.serial == s:
            d.pose_valid = False
        return d

    with pytest.raises(CalibrationError, match="missing device: no pelvis tracker"):
        calibrate(edit(frames0[:150], lost))


def test_devices_whose_rotation_is_not_a_rotation_are_not_calibrated_on(frames0, synth_logs):
    # The daemon's gate refuses such poses on every frame: calibrating on them would write offsets it never
    # uses. Left out, the device is missing, and the error says why (it was connected and tracking).
    gt = synth_logs[0][1]
    s = serial_of(gt, "LeftHand")

    def zero_rotation(d):
        if d.serial == s:
            m = np.array(d.matrix)
            m[:, :3] = 0.0
            d.matrix = m
        return d

    with pytest.raises(CalibrationError, match=rf"^missing device: no left-hand controller .*tracking but left out, "
                                               rf"their rotation blocks not rotations .*: {s} in \d+ of \d+ frames$"):
        calibrate(edit(frames0[:150], zero_rotation))
    # one mirrored sample among good ones is left out of the average and counted, not fatal
    from calibration.devices import tracked_samples

    frames = frames0[:60]
    mirrored = np.array(next(d for d in frames[40].devices if d.serial == s).matrix)
    mirrored[:, 0] *= -1.0
    frames = edit(frames, lambda d: d)  # copies
    next(d for d in frames[40].devices if d.serial == s).matrix = mirrored
    counts: dict[str, int] = {}
    kept = tracked_samples(frames, counts)[s][1]
    assert counts == {s: 1} and len(kept) == 59 and not any(np.array_equal(m, mirrored) for m in kept)


def test_two_devices_with_one_serial_are_refused(frames0, synth_logs):
    gt = synth_logs[0][1]
    feet = {serial_of(gt, "LeftFoot"), serial_of(gt, "RightFoot")}

    def no_serial(d):
        if d.serial in feet:
            d.serial = ""
        return d

    with pytest.raises(CalibrationError, match=r"^devices \d+ \(GenericTracker\) and \d+ \(GenericTracker\) both "
                                               r"report no serial number: devices are told apart by their serials"):
        calibrate(edit(frames0[:150], no_serial))


def test_two_devices_fighting_for_a_role(frames0, synth_logs):
    gt = synth_logs[0][1]
    s = serial_of(gt, "RightHand")

    def left(d):
        if d.serial == s:
            d.role = "LeftHand"
        return d

    with pytest.raises(CalibrationError, match="two devices fighting for LeftHand"):
        calibrate(edit(frames0[:150], left))
    with pytest.raises(CalibrationError, match="two devices fighting for Hips"):
        parse_roles(f"{serial_of(gt, 'LeftFoot')}=Hips,{serial_of(gt, 'RightFoot')}=pelvis")
    with pytest.raises(CalibrationError, match="no tracked device with serial LHR-NOPE"):
        calibrate(frames0[:150], overrides={"LHR-NOPE": "Hips"})
    with pytest.raises(CalibrationError, match="unknown role 'Elbow'"):
        parse_roles("LHR-1=Elbow")
    with pytest.raises(CalibrationError, match="--roles: '=Head' has no serial before the '='"):
        parse_roles("=Head")


def _move(serial, dp):
    def fn(d):
        if d.serial == serial:
            m = np.array(d.matrix)
            m[:, 3] += dp
            d.matrix = m
        return d
    return fn


def test_not_a_tpose(frames0, synth_logs):
    frames = frames0[:150]
    res = calibrate(frames)
    left = quat.rotate(quat.from_yaw(np.array(res.yaw)), np.array([1.0, 0, 0]))
    hand = res.roles["LeftHand"]
    # Arm down: the left controller beside the hip.
    down = np.array([0.0, 0.9 - hand.position[1], 0.0]) - 0.45 * left
    with pytest.raises(CalibrationError, match="not a T-pose: left arm is lowered"):
        calibrate(edit(frames, _move(hand.serial, down)))
    # Feet far apart.
    lf = res.roles["LeftFoot"].serial
    with pytest.raises(CalibrationError, match=r"not a T-pose: feet 0\.\d\d m apart"):
        calibrate(edit(frames, _move(lf, 0.7 * left)))
    # Feet crossed: the left-foot tracker (kept as such by --roles) right of the right one.
    cross = {lf: "LeftFoot", res.roles["RightFoot"].serial: "RightFoot"}
    with pytest.raises(CalibrationError, match="not a T-pose: feet crossed"):
        calibrate(edit(frames, _move(lf, -0.3 * left)), overrides=cross)
    # Controllers swapped between hands (or arms crossed).
    def swap(d):
        if d.role in ("LeftHand", "RightHand"):
            d.role = "RightHand" if d.role == "LeftHand" else "LeftHand"
        return d
    with pytest.raises(CalibrationError, match="arms crossed, or controllers swapped"):
        calibrate(edit(frames, swap))
    # --force accepts it with a warning.
    res = calibrate(edit(frames, _move(lf, 0.7 * left)), force=True)
    assert any("feet" in w for w in res.warnings)


def _turn_yaw(serial, deg):
    """The device's rotation turned ``deg`` about the vertical (its position kept)."""
    c, s_ = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    turn = np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])

    def fn(d):
        if d.serial == serial:
            m = np.array(d.matrix)
            m[:, :3] = turn @ m[:, :3]
            d.matrix = m
        return d
    return fn


def _with_extra_tracker(frames, like: str, serial: str, dp: np.ndarray):
    """frames with one more tracker: a copy of ``like`` moved by dp, under its own serial and index."""
    out = []
    for f in frames:
        g = copy.deepcopy(f)
        src = next(d for d in g.devices if d.serial == like)
        extra = copy.deepcopy(src)
        extra.serial, extra.index, extra.role = serial, 1 + max(d.index for d in g.devices), None
        extra.matrix = np.array(src.matrix)
        extra.matrix[:, 3] += dp
        g.devices.append(extra)
        out.append(g)
    return out


def test_misassigned_or_misplaced_devices_are_refused_or_found(frames0, synth_logs):
    """Each of these once calibrated with exit 0 into a wrong body (an upside-down one, the pelvis 20 cm
    off, a chest tracker taken for the pelvis) or into a file the daemon then refused to load."""
    frames = frames0[:150]
    res = calibrate(frames)
    left = quat.rotate(quat.from_yaw(np.array(res.yaw)), np.array([1.0, 0, 0]))
    ahead = quat.rotate(quat.from_yaw(np.array(res.yaw)), np.array([0, 0, 1.0]))
    lh, rh = res.roles["LeftHand"].serial, res.roles["RightHand"].serial
    # --roles naming the right controller the left hand: its side says otherwise (this made scale -0.56).
    with pytest.raises(CalibrationError, match=f"not a T-pose: --roles makes {rh} the left-hand controller, but it "
                                               f"is on your right side: check --roles"):
        calibrate(frames, overrides={rh: "LeftHand"})
    # Both arms held forward, 0.6 m ahead of a T-pose (about 35 degrees).
    with pytest.raises(CalibrationError, match=r"not a T-pose: arms held \d\d degrees forward"):
        calibrate(edit(frames, lambda d: _move(lh, 0.6 * ahead)(_move(rh, 0.6 * ahead)(d))))
    # The head turned 30 degrees to the left of the arms (the facing comes from the headset).
    with pytest.raises(CalibrationError, match=r"not a T-pose: head turned about \d\d degrees to the left"):
        calibrate(edit(frames, _turn_yaw(res.roles["Head"].serial, 30.0)))
    # A device without a serial number: the daemon could not find it again.
    hips = res.roles["Hips"].serial

    def no_serial(d):
        if d.serial == hips:
            d.serial = ""
        return d
    with pytest.raises(CalibrationError, match=r"the pelvis tracker \(device \d+, GenericTracker\) reports no serial"):
        calibrate(edit(frames, no_serial))
    # A chest tracker, knee trackers, a spare tracker on the floor 2 m away: the six roles as without them.
    hmd = res.roles["Head"].position
    chest = _with_extra_tracker(frames, hips, "LHR-CHEST", np.array([0.0, 0.35, 0.0]))
    knees = _with_extra_tracker(_with_extra_tracker(frames, res.roles["LeftFoot"].serial, "LHR-KNEE-L",
                                                    np.array([0.0, 0.4, 0.05])),
                                res.roles["RightFoot"].serial, "LHR-KNEE-R", np.array([0.0, 0.4, 0.05]))
    spare = _with_extra_tracker(frames, res.roles["LeftFoot"].serial, "LHR-SPARE",
                                2.0 * left + np.array([0.0, -0.05, 0.0]))
    shins = _with_extra_tracker(_with_extra_tracker(frames, res.roles["LeftFoot"].serial, "LHR-SHIN-L",
                                                    np.array([0.0, 0.3, 0.02])),
                                res.roles["RightFoot"].serial, "LHR-SHIN-R", np.array([0.0, 0.3, 0.02]))
    for extra, names in ((chest, "LHR-CHEST"), (knees, "LHR-KNEE-L, LHR-KNEE-R"), (spare, "LHR-SPARE"),
                         (shins, "LHR-SHIN-L, LHR-SHIN-R")):
        got = calibrate(extra)
        assert {r: d.serial for r, d in got.roles.items()} == {r: d.serial for r, d in res.roles.items()}, names
        assert any("ignoring" in w for w in got.warnings), got.warnings
    assert hmd[1] > 1.0  # (the chest tracker sat at a chest's height: 0.35 m above the pelvis)


def test_user_moved(tmp_path, walk_file):
    p = tmp_path / "moved.jsonl"
    synth(walk_file, p, seed=1, trigger_s=4.5, pivot_s=0, losses=False)  # the press comes in the middle of the walk
    with pytest.raises(CalibrationError, match="you moved during calibration: device LHR-[0-9A-F]+ moved"):
        calibrate(p)


def test_log_ends_before_trigger_and_countdown(frames0):
    with pytest.raises(CalibrationError, match="ended before a trigger press"):
        calibrate(frames0[:60])
    res = calibrate(frames0[:80], countdown=0.5)
    assert res.roles["Head"].device_class == "HMD"


# ----------------------------------------------------------------------------- file and CLI


def test_file_round_trip_and_apply(synth_logs, tmp_path):
    path, gt = synth_logs[2]
    frames = read_poselog(path).frames
    cal = calibrate(frames).to_calibration()
    out = write_calibration(cal, tmp_path / "cal.yaml")
    assert not list(tmp_path.glob(".*tmp"))
    back = load_calibration(out)
    assert back.serials == cal.serials
    np.testing.assert_allclose(back.skeleton.offsets, cal.skeleton.offsets, atol=1e-6)
    f = frames[400]
    a, b = cal.apply(f), back.apply(f)
    np.testing.assert_allclose(a.positions, b.positions, atol=1e-5)
    assert a.all_valid and a.positions.shape == (6, 3) and a.rotations.shape == (6, 4)
    # Applying only measures: a lost device is flagged and NaN, the others as measured (holding a
    # lost one and placing a never-seen one are the tracking state's, tests/test_tracking.py).
    s = serial_of(gt, "LeftFoot")
    g = copy.deepcopy(frames[401])
    for d in g.devices:
        if d.serial == s:
            d.pose_valid = False
            d.matrix = np.full((3, 4), np.nan)
    sj, whole = back.apply(g), back.apply(frames[401])
    k = SENSOR_INDEX[Role.LEFT_FOOT]
    others = np.arange(6) != k
    assert not sj.valid[k] and np.all(np.isnan(sj.positions[k])) and np.all(np.isnan(sj.rotations[k]))
    assert sj.valid[others].all() and whole.all_valid
    np.testing.assert_allclose(sj.positions[others], whole.positions[others])
    sj = load_calibration(out).apply(FrameSample(t=0.0, devices=[]))
    assert not sj.valid.any() and np.all(np.isnan(sj.positions))
    # The pivot step is on record, per device: used for head and hands, absent for the trackers.
    doc = yaml.safe_load(out.read_text())
    for role in CALIBRATION_ORDER:
        piv = doc["devices"][role].get("pivot")
        if role in ("Head", "LeftHand", "RightHand"):
            assert piv["used"] is True and piv["problem"] == "" and piv["frames"] >= 100
            true_cm = np.linalg.norm(true_offset(gt, role)[0]) * 100  # the joint's true distance from the device
            assert abs(piv["distance_cm"] - true_cm) < 1.5 and 0 < piv["rms_mm"] < 25 and piv["turn_deg"] >= 9.7
            assert back.devices[role].pivot == piv
        else:
            assert piv is None and back.devices[role].pivot is None


def _write_doc(path: Path, doc) -> Path:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def test_bad_calibration_files(synth_logs, tmp_path):
    cal = calibrate(read_poselog(synth_logs[0][0]).frames[:150]).to_calibration()
    good = write_calibration(cal, tmp_path / "good.yaml")
    doc = yaml.safe_load(good.read_text())
    cases = []
    d = copy.deepcopy(doc); d["version"] = 3
    cases.append((d, r"v2\.yaml: version: version 3 is not supported"))
    d = copy.deepcopy(doc); d["skeleton"]["joints"] = [n.lower() for n in d["skeleton"]["joints"]]
    cases.append((d, r"skeleton\.joints: made for another skeleton"))
    d = copy.deepcopy(doc); del d["devices"]["LeftFoot"]
    cases.append((d, r"devices\.LeftFoot: missing"))
    d = copy.deepcopy(doc); d["devices"]["Head"]["rotation"] = [1, 2, 3]
    cases.append((d, r"devices\.Head\.rotation: must be a list of 4 numbers"))
    d = copy.deepcopy(doc); d["format"] = "something-else"
    cases.append((d, r"format: not a calibration file"))
    d = copy.deepcopy(doc); d["devices"]["Hips"]["translation"] = [10 ** 400, 0, 0]
    cases.append((d, r"devices\.Hips\.translation: must be a list of 3 finite numbers"))
    d = copy.deepcopy(doc); d["placement"]["root"] = [1e300, 0, 0]
    cases.append((d, r"placement\.root: more than 1 km"))
    d = copy.deepcopy(doc); d["devices"]["RightHand"]["pivot"] = "yes"
    cases.append((d, r"devices\.RightHand\.pivot: must be a mapping, found str"))
    d = copy.deepcopy(doc); d["dimensions"]["height"] = -1
    cases.append((d, r"dimensions\.height: must be a positive length or scale \(at most 5\), found -1"))
    # A misspelt key once read as its default (the root at the origin, the hips at height 0).
    d = copy.deepcopy(doc); d["placment"] = d.pop("placement")
    cases.append((d, r"placment: unknown key \(did you mean 'placement'\?\)"))
    d = copy.deepcopy(doc); d["placement"]["yaw"] = d["placement"].pop("yaw_deg")
    cases.append((d, r"placement\.yaw: unknown key \(did you mean 'yaw_deg'\?\)"))
    d = copy.deepcopy(doc); d["devices"]["Head"]["offset"] = [0, 0, 0]
    cases.append((d, r"devices\.Head\.offset: unknown key"))
    for i, (d, msg) in enumerate(cases):
        p = _write_doc(tmp_path / ("v2.yaml" if i == 0 else f"bad{i}.yaml"), d)
        with pytest.raises(CalibrationFileError, match=msg) as e:
            load_calibration(p)
        assert str(p) in str(e.value) and "\n" not in str(e.value)
    (tmp_path / "twice.yaml").write_text(good.read_text() + "version: 1\n")
    with pytest.raises(CalibrationFileError, match=r"twice.yaml: line \d+: 'version' is given twice"):
        load_calibration(tmp_path / "twice.yaml")
    (tmp_path / "utf16.yaml").write_bytes(good.read_text().encode("utf-16"))  # PowerShell 5's `>`
    with pytest.raises(CalibrationFileError, match=r"utf16.yaml: not UTF-8 text"):
        load_calibration(tmp_path / "utf16.yaml")
    (tmp_path / "broken.yaml").write_text("format: [unclosed\n")
    with pytest.raises(CalibrationFileError, match="broken.yaml: line 2: not valid YAML"):
        load_calibration(tmp_path / "broken.yaml")
    with pytest.raises(CalibrationFileError, match="no calibration file.*sparseposer-daemon calibrate"):
        load_calibration(tmp_path / "none.yaml")
    # A calibration the loader would refuse is not written: the old file stays.
    bad = copy.deepcopy(cal)
    bad.dimensions["scale_torso"] = -0.55
    with pytest.raises(CalibrationFileError, match=r"good.yaml: dimensions.scale_torso: must be a positive length"):
        write_calibration(bad, good)
    before = good.read_text()
    with pytest.raises(CalibrationFileError):
        write_calibration(bad, good)
    assert good.read_text() == before and load_calibration(good).dimensions["scale_torso"] > 0


def _cli(*argv: str) -> int:
    return main(["calibrate", *argv])


def test_cli_overwrites_only_on_success(synth_logs, frames0, tmp_path, capsys):
    out = tmp_path / "cal.yaml"
    out.write_text("previous calibration\n")
    gt = synth_logs[0][1]
    s = serial_of(gt, "Hips")
    bad = tmp_path / "bad.jsonl"
    write_poselog(bad, edit(frames0[:150], lambda d: None if d.serial == s else d))
    assert _cli("--log", str(bad), "--out", str(out)) == 2
    err = capsys.readouterr().err.strip()
    assert "missing device: no pelvis tracker" in err and "was not changed" in err and "\n" not in err
    assert out.read_text() == "previous calibration\n"
    lf, rf = serial_of(gt, "LeftFoot"), serial_of(gt, "RightFoot")
    assert _cli("--log", str(synth_logs[0][0]), "--out", str(out), "--roles", f"{lf}=right_foot,{rf}=LeftFoot",
                "--force") == 0  # a wrong mapping is obeyed (the user said so); "waist"-style aliases too
    text = capsys.readouterr().out
    assert lf in text and "height" in text and f"wrote {out}" in text
    assert "nod and shake your head and roll both wrists" in text and text.count("(pivot)") == 3
    back = load_calibration(out)
    assert back.devices["RightFoot"].serial == lf and back.devices["LeftFoot"].serial == rf
    assert back.devices["Hips"].serial == s
    assert _cli("--log", str(synth_logs[0][0]), "--out", str(out), "--roles", f"{s}=waist") == 0
    assert load_calibration(out).devices["Hips"].serial == s and load_calibration(out).devices["LeftFoot"].serial == lf
    capsys.readouterr()
    assert _cli("--log", str(synth_logs[0][0]), "--out", str(out), "--no-pivot") == 0
    text = capsys.readouterr().out
    assert "(pivot)" not in text and "roll both wrists" not in text
    assert not list(tmp_path.glob(".cal.yaml.*"))
    assert _cli("--log", str(tmp_path / "nope.jsonl"), "--out", str(out)) == 2
    assert config_dir().name == "sparseposer"


def test_calibrate_then_run_with_the_default_calibration_file(tmp_path):
    # The two commands a user runs, with no paths given: calibrate writes to the per-user folder
    # (%APPDATA%\\sparseposer on Windows, else $XDG_CONFIG_HOME/sparseposer), and run reads it from there.
    import subprocess
    import sys

    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path / "xdg"), "APPDATA": str(tmp_path / "appdata")}
    base = tmp_path / ("appdata" if sys.platform.startswith("win") else "xdg")
    walk = Path(__file__).resolve().parents[1] / "examples" / "walk.jsonl.gz"

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "tracker_daemon", *args], env=env, capture_output=True,
                              text=True, timeout=300)

    run = ("run", "--log", str(walk), "--fast", "--duration", "1", "--output", "none", "--quiet")
    before = cli(*run)
    assert before.returncode == 2
    assert before.stderr.strip().endswith(f"{base / 'sparseposer' / 'calibration.yaml'}: no calibration file: stand "
                                          "in a T-pose and run `sparseposer-daemon calibrate`")
    r = cli("calibrate", "--log", str(walk), "--countdown", "1")
    assert r.returncode == 0, r.stderr
    written = base / "sparseposer" / "calibration.yaml"
    assert f"wrote {written}" in r.stdout + r.stderr and load_calibration(written).devices
    after = cli(*run)
    assert after.returncode == 0, after.stderr
    assert "frames " in after.stdout


def test_cli_rejects_bad_numbers_in_one_line(synth_logs, tmp_path, capsys):
    """A negative or NaN window once made the still-stretch search loop for ever."""
    out = tmp_path / "cal.yaml"
    cases = [("--window", "-1", "must be > 0 seconds"), ("--window", "nan", "must be > 0 seconds"),
             ("--timeout", "0", "must be > 0 seconds"), ("--pivot", "-2", "must be >= 0 seconds"),
             ("--countdown", "soon", "not a number of seconds"), ("--height", "nan", "must be a length of 1 to 2.5 m"),
             ("--height", "175", "must be a length of 1 to 2.5 m"), ("--arm-span", "0.5", "must be a length of 0.9 to 2.7 m")]
    for flag, value, msg in cases:
        with pytest.raises(SystemExit) as e:
            _cli("--log", str(synth_logs[0][0]), "--out", str(out), flag, value)
        assert e.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()[-1]
        assert f"argument {flag}: {msg}" in err, err
    assert not out.exists()
    with pytest.raises(ValueError, match="SessionConfig.window_s"):
        SessionConfig(window_s=0.0)



def test_a_version_1_file_reads_as_the_flat_foot_calibration_of_the_same_t_pose(synth_logs, tmp_path):
    """Version 1 solved the foot offsets against a level foot (the Toes joint at the summed offsets, in
    the facing frame); read back, they are what this version solves from the same devices."""
    res = calibrate(read_poselog(synth_logs[0][0]).frames[:150])
    cal = res.to_calibration()
    doc = yaml.safe_load(write_calibration(cal, tmp_path / "v2.yaml").read_text())
    yaw = quat.from_yaw(np.array(res.yaw))
    for role in (Role.LEFT_FOOT, Role.RIGHT_FOOT):
        j = BY_ROLE[role].joint_index
        chain, k = [], j
        while k > 0:
            chain.append(k)
            k = int(res.skeleton.parents[k])
        level = res.root + quat.rotate(yaw, res.skeleton.offsets[chain].sum(axis=0))  # the level foot's Toes
        dev = res.roles[role]
        q1 = quat.mul(quat.conj(dev.rotation), yaw)
        t1 = quat.rotate(quat.conj(dev.rotation), level - dev.position)
        doc["devices"][str(role)]["translation"] = [float(x) for x in t1]
        doc["devices"][str(role)]["rotation"] = [float(x) for x in (q1 if q1[0] >= 0 else -q1)]
    doc["version"] = 1
    old = load_calibration(_write_doc(tmp_path / "v1.yaml", doc))
    for role in (Role.LEFT_FOOT, Role.RIGHT_FOOT):
        a, b = old.devices[role], cal.devices[role]
        np.testing.assert_allclose(a.translation, b.translation, atol=1e-6)
        assert np.degrees(quat.angle_between(a.rotation, b.rotation)) < 1e-4
        assert np.linalg.norm(a.translation - np.asarray(doc["devices"][str(role)]["translation"])) > 0.03
