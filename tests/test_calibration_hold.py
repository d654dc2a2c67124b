"""The calibration pose while the user still stands in it (tracker_daemon/tracking/calibration_hold.py):
held while every device is where the calibration saw it, let go for good as they move, never back."""
from __future__ import annotations

import numpy as np
import pytest

from model.eval_logs import DEFAULT_MODEL_DIR, _chain, score_log
from tracker_daemon.app.session import calibrate_from_stream
from tracker_daemon.backends.replay import ReplayBackend
from tracker_daemon.daemon import Daemon
from tracker_daemon.engines.onnx_engine import OnnxPoseEngine
from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.fk import local_from_global
from tracker_daemon.kinematics.skeleton import N_JOINTS, PARENTS
from tracker_daemon.paths import EXAMPLES_DIR
from tracker_daemon.tracking.calibration_hold import HELD, CalibrationHold

WALK = EXAMPLES_DIR / "walk.jsonl.gz"
REST = np.array([[0.0, 0.9, 0.0], [-0.1, 0.05, 0.0], [0.1, 0.05, 0.0], [0.0, 1.6, 0.0], [-0.7, 1.4, 0.0],
                 [0.7, 1.4, 0.0]])


def _hold() -> CalibrationHold:
    rng = np.random.default_rng(0)
    return CalibrationHold(REST, quat.normalize(quat.from_rotvec(rng.normal(0.0, 0.1, (N_JOINTS, 3)))))


def test_held_near_the_calibration_places_let_go_as_a_device_moves_and_never_taken_back():
    h = _hold()
    assert h.update(REST + np.array([0.01, 0.01, 0.0]), True) == 1.0  # within 2 cm: the calibration pose, whole
    away = REST.copy()
    weights = []
    for d in np.linspace(0.0, 0.1, 51):  # the right hand moves 10 cm out
        away[5] = REST[5] + np.array([d, 0.0, 0.0])
        weights.append(h.update(away, True))
    weights = np.array(weights)
    assert weights[10] == 1.0 and 0.0 < weights[25] < 1.0 and weights[40] == 0.0  # 2 cm, 5 cm, 8 cm
    assert np.all(np.diff(weights) <= 0.0)
    assert np.abs(np.diff(weights)).max() < 0.1  # a smoothstep over 6 cm: 2 mm steps move it by < 0.1
    quick = _hold()
    assert quick.update(REST, True) == 1.0
    assert [round(quick.update(REST + [[0.0, 0.0, 0.3]], True), 6) for _ in range(3)] == [0.933333, 0.866667, 0.8]
    # (a 30 cm first move: let go over let_go_frames ticks, 15 by default, not at once)
    elsewhere = _hold()  # `run` with a saved calibration, the user already away from its places: no hold at all
    net = quat.identity((N_JOINTS,))
    assert elsewhere.update(REST + [[0.5, 0.0, 0.0]], True) == 0.0 and elsewhere.apply(net) is net
    assert h.update(REST, True) == 0.0  # back in the T-pose: the network's pose, no snap back


def test_a_device_that_stops_tracking_ends_the_hold_and_apply_blends_towards_the_rest_pose():
    h = _hold()
    net = quat.identity((N_JOINTS,))
    held = h.apply(net)
    assert np.array_equal(held[HELD], h.rest_local[HELD])  # the torso is the calibration's
    limbs = np.setdiff1d(np.arange(N_JOINTS), HELD)
    assert np.array_equal(held[limbs], net[limbs])  # the limbs the network's (the reach solves them)
    away = REST.copy()
    away[4, 1] += 0.05  # halfway through the let-go
    w = h.update(away, True)
    half = h.apply(net)
    np.testing.assert_allclose(quat.angle_between(half, net)[HELD], w * quat.angle_between(h.rest_local, net)[HELD],
                               atol=1e-9)
    assert h.update(REST, False) == 0.0 and h.apply(net) is net
    with pytest.raises(ValueError, match="near_m < far_m"):
        CalibrationHold(REST, net, near_m=0.1, far_m=0.05)


def test_the_daemon_starts_in_the_calibration_pose_with_the_devices_on_and_lets_it_go_smoothly(onnx_model):
    """The bundled walk: calibrated on its T-pose, the first ticks are the calibration's own body (the
    reach then fits hands, feet and head to their devices); as the user starts walking it is let go,
    once, without a jump, and the held ticks jitter no more than the free ones."""
    b = ReplayBackend(WALK, realtime=False, on_error="skip")
    b.open()
    cal, _ = calibrate_from_stream(b)
    tp, tq = cal.tpose_joints()
    rest = local_from_global(tq, PARENTS)
    d = Daemon(b, cal, OnnxPoseEngine(onnx_model["dir"]), [], paced=False)
    weights, local = [], []

    def on_tick(r) -> None:
        weights.append(d.hold.weight)
        local.append(r.frame.local_rotations)

    d.on_tick = on_tick
    d.run(max_ticks=400)
    weights, local = np.array(weights), np.array(local)
    assert weights[0] == 1.0 and weights[-1] == 0.0 and np.all(np.diff(weights) <= 0.0)
    # held: the torso is the calibration's (the reach's head aim and clavicle turn move it by a degree
    # or two; the network alone holds this log's neck 15 degrees off and its clavicles 4-16)
    assert np.degrees(quat.angle_between(local[:10, HELD], rest[None, HELD])).max() < 3.0
    # let go without a jump: no joint turns faster in the let-go than the network turns it once free
    going = (weights > 0.0) & (weights < 1.0)
    assert going.sum() >= 3
    step = np.degrees(quat.angle_between(local[1:], local[:-1]))  # (ticks - 1, J)
    free = weights[1:] == 0.0
    assert step[going[1:]].max() <= max(3.0, np.percentile(step[free], 99))
    held_ticks = weights[1:] == 1.0
    assert held_ticks.sum() >= 10
    assert step[held_ticks].mean() <= step[free].mean()
    # the graph solves the reach again once the hold is gone
    assert d.reach_graph_ticks >= free.sum() - 30


def test_the_first_second_improves_and_nothing_after_it_changes():
    on, off = score_log(WALK, "onnx"), score_log(WALK, "onnx", calibration_hold=False)
    assert off.engine == "onnx (no calibration hold)"
    assert on.values["first_second_cm"] < 0.8 * off.values["first_second_cm"], (on.values, off.values)
    for k in ("joint_cm", "worst_frame_cm", "jitter", "hands_cm"):
        assert on.values[k] == pytest.approx(off.values[k], abs=0.01), k
    # --reach off is the paper's chain: no hold
    _, _, plain = _chain(WALK, "onnx", DEFAULT_MODEL_DIR, reach=False)
    assert plain.hold is None

