"""Bad files, bad models and bad sessions: one clear line and a clean exit, nothing half-written or
replaced, no traceback (issue 14)."""
from __future__ import annotations

import json
import logging
import os
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import faults as F  # noqa: E402

from calibration.file import CalibrationFileError, load_calibration  # noqa: E402
from tracker_daemon.app.config import DaemonConfig  # noqa: E402
from tracker_daemon.app.errors import UserError  # noqa: E402
from tracker_daemon.app.session import calibrate_from_stream, finish, make_engine  # noqa: E402
from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.daemon import Daemon  # noqa: E402
from tracker_daemon.engines.ik_engine import IKPoseEngine  # noqa: E402
from tracker_daemon.backends.poselog import read_poselog  # noqa: E402
from tracker_daemon.files.atomic import write_atomic  # noqa: E402
from tracker_daemon.files.destination_lock import DestinationLock, claim_destinations  # noqa: E402
from tracker_daemon.files.yaml_loader import AliasError, load_yaml  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
M0 = F.motion_start()


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "tracker_daemon.app.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=300)


def _one_line_error(r: subprocess.CompletedProcess, words: str) -> None:
    err = [line for line in r.stderr.splitlines() if line.strip()]
    assert r.returncode == 2, r.stderr
    assert err and err[-1].startswith("sparseposer-daemon ") and ": error: " in err[-1], r.stderr
    assert words in err[-1], r.stderr
    assert "Traceback" not in r.stderr


# --------------------------------------------------------------------------- files


def _alias_bomb(levels: int = 9) -> str:
    lines = ["a0: &a0 [lol, lol, lol, lol, lol, lol, lol, lol, lol]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def test_a_yaml_alias_bomb_is_refused_before_it_expands(tmp_path):
    with pytest.raises(AliasError, match="alias bomb"):
        load_yaml(_alias_bomb())
    assert load_yaml("base: &b {x: 1}\nother:\n  <<: *b\n  y: 2\n")["other"] == {"x": 1, "y": 2}  # merge keys work


def test_a_calibration_file_refuses_aliases_in_one_line(tmp_path):
    p = tmp_path / "calibration.yaml"
    p.write_text("format: sparseposer-calibration\nversion: 1\nwarnings: " + "\n" + _alias_bomb(4)
                 + "more: *a3\n")
    with pytest.raises(CalibrationFileError, match="aliases") as e:
        load_calibration(p)
    assert str(p) in str(e.value) and "\n" not in str(e.value)


def test_absurdly_nested_files_are_one_line_not_a_traceback(tmp_path):
    log = tmp_path / "deep.jsonl"
    log.write_text(json.dumps({"format": "sparseposer-poselog", "version": 1, "rate_hz": 60}) + "\n"
                   + "[" * 100_000 + "]" * 100_000 + "\n")
    pl = read_poselog(log, on_error="skip")
    assert pl.skipped == 1
    with pytest.raises(ValueError, match="nested too deeply"):
        read_poselog(log)
    cfg = tmp_path / "deep.yaml"
    cfg.write_text("a: " + "[" * 5000 + "]" * 5000 + "\n")
    r = _cli("run", "--config", str(cfg), "--log", str(REPO / "examples" / "walk.jsonl.gz"), "--fast")
    _one_line_error(r, "nested too deeply")


@pytest.mark.skipif(not Path("/dev/null").exists(), reason="needs a device node (/dev/null)")
def test_the_atomic_writer_never_replaces_a_device_node():
    before = os.stat("/dev/null")
    with pytest.raises(OSError, match="not a regular file"):
        write_atomic("/dev/null", "{}")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode) and os.stat("/dev/null").st_ino == before.st_ino
    r = _cli("demo", "--fast", "--quiet", "--output", "none", "--stats-json", "/dev/null")
    _one_line_error(r, "not a regular file")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)


def test_statistics_that_cannot_be_written_are_still_printed_and_the_real_target_named(tmp_path, capsys):
    backend = ReplayBackend(REPO / "examples" / "walk.jsonl.gz", realtime=False)
    backend.open()
    calibration, _ = calibrate_from_stream(backend)
    daemon = Daemon(backend, calibration, IKPoseEngine(), [], paced=False)
    daemon.run(max_ticks=10)
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    target = blocker / "stats.json"
    cfg = DaemonConfig(stats_json=str(target))
    with pytest.raises(UserError) as e:
        finish(daemon, cfg, None)
    assert str(target) in str(e.value) and ".tmp" not in str(e.value)
    assert "frames 10 in " in capsys.readouterr().out  # printed before the write failed


def test_skipped_lines_are_counted_not_logged_one_by_one(tmp_path, caplog):
    src = (REPO / "examples" / "walk.jsonl.gz")
    log = F.rewrite(tmp_path / "garbage.jsonl.gz", lambda i, obj: "garbage\n" if 400 <= i < 450 else obj, src=src)
    caplog.set_level(logging.WARNING)
    pl = read_poselog(log, on_error="skip")
    assert pl.skipped == 50
    assert sum("skipping" in r.getMessage() for r in caplog.records) <= 5


def test_json_errors_read_plainly(tmp_path):
    p = tmp_path / "bad.jsonl"
    p.write_text(json.dumps({"format": "sparseposer-poselog", "version": 1, "rate_hz": 60}) + "\n"
                 + '{"t": 0.0, "devices": [{"class": "HMD, "serial": "x"}]}\n')
    with pytest.raises(ValueError) as e:
        read_poselog(p)
    assert " at at " not in str(e.value) and "at column" in str(e.value)


# --------------------------------------------------------------------------- sessions


def test_a_crouched_calibration_is_refused_unless_forced(tmp_path):
    serials = set(F.serials()[i] for i in (F.PELVIS, F.HMD, F.LHAND, F.RHAND))

    def crouch(i: int, obj: dict) -> dict:  # everything but the feet 35 cm lower: bent knees
        for d in obj["devices"]:
            if d["serial"] in serials:
                d["matrix"][1][3] -= 0.35
        return obj

    log = F.rewrite(tmp_path / "crouched.jsonl.gz", crouch, keep_lines=M0)
    out = tmp_path / "cal.yaml"
    r = _cli("calibrate", "--log", str(log), "--out", str(out))
    _one_line_error(r, "crouching")
    assert not out.exists()
    r = _cli("calibrate", "--log", str(log), "--out", str(out), "--force")
    assert r.returncode == 0, r.stderr
    assert out.exists() and "crouching" in r.stdout + r.stderr


def test_a_second_sender_to_the_same_destination_is_told_once(tmp_path, caplog):
    first = DestinationLock("127.0.0.1:9000", folder=tmp_path)
    assert first.acquire()
    caplog.set_level(logging.WARNING)
    locks = claim_destinations(["127.0.0.1:9000", "127.0.0.1:9000", "127.0.0.1:39539"], folder=tmp_path)
    assert [lk.destination for lk in locks] == ["127.0.0.1:39539"]
    assert sum("already streaming to 127.0.0.1:9000" in r.getMessage() for r in caplog.records) == 1
    first.release()
    again = DestinationLock("127.0.0.1:9000", folder=tmp_path)
    assert again.acquire()  # free again once the first let go
    again.release()
    for lk in locks:
        lk.release()


# --------------------------------------------------------------------------- models and flags


def test_a_model_with_nan_weights_is_refused_in_one_line(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import numpy_helper

    src = REPO / "model" / "default"
    dst = tmp_path / "nan_model"
    dst.mkdir()
    for f in src.iterdir():
        if f.suffix == ".onnx":
            m = onnx.load(str(f))
            for init in m.graph.initializer:
                a = numpy_helper.to_array(init)
                if a.dtype.kind == "f" and a.size > 16:
                    init.CopyFrom(numpy_helper.from_array(np.full_like(a, np.nan), init.name))
            onnx.save(m, str(dst / f.name))
        elif f.is_file():
            (dst / f.name).write_bytes(f.read_bytes())
    r = _cli("demo", "--fast", "--quiet", "--output", "none", "--model", str(dst))
    _one_line_error(r, "non-finite")


def test_more_threads_than_cores_are_capped_with_a_warning(caplog):
    caplog.set_level(logging.WARNING)
    cores = os.cpu_count() or 1
    eng = make_engine("onnx", None, threads=64)
    assert eng.threads == min(64, cores)  # what its onnxruntime session was opened with
    assert any("more than this machine" in r.getMessage() for r in caplog.records) == (cores < 64)


def test_an_empty_host_is_refused_on_the_command_line_as_in_a_config_file():
    _one_line_error(_cli("demo", "--fast", "--quiet", "--vmc-host", ""), "not a valid host name")


# --------------------------------------------------------------------------- found by the 25 Dec review


WALK_LOG = REPO / "examples" / "walk.jsonl.gz"


def test_an_empty_path_is_refused_not_read_as_the_default(tmp_path, monkeypatch):
    """``calibrate --out "$CAL"`` with the variable unset must not overwrite the user's calibration (the
    default path); an empty --log must not mean live SteamVR, an empty --model the bundled one."""
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    monkeypatch.setenv("APPDATA", str(tmp_path))
    from calibration.file import default_calibration_path

    mine = default_calibration_path()
    mine.parent.mkdir(parents=True)
    mine.write_text("the user's calibration\n")
    for args, flag in ((["calibrate", "--log", str(WALK_LOG), "--out", ""], "--out"),
                       (["run", "--log", " ", "--duration", "1"], "--log"),
                       (["demo", "--fast", "--model", ""], "--model"),
                       (["demo", "--fast", "--stats-json", ""], "--stats-json"),
                       (["record", "--log", str(WALK_LOG), "--out", ""], "--out")):
        _one_line_error(_cli(*args), f"{flag} was given an empty path")
    assert mine.read_text() == "the user's calibration\n"


def test_a_value_that_does_not_fit_its_yaml_tag_is_one_line_with_its_line(tmp_path):
    """PyYAML's constructors fail with a bare KeyError (``!!bool maybe``) or AttributeError (``!!timestamp``)."""
    for value, words in (("!!bool maybe", "line 3: 'maybe' is not a valid !!bool"),
                         ("!!timestamp soon", "line 3: 'soon' is not a valid !!timestamp"),
                         ("!!float abc", "line 3: 'abc' is not a valid !!float")):
        f = tmp_path / "c.yaml"
        f.write_text(f"engine: ik\nquiet: true\nrate_hz: {value}\n")
        with pytest.raises(ValueError) as e:
            from tracker_daemon.app.config import load_config

            load_config(f)
        assert str(e.value) == f"{f}: {words}"
    cal = tmp_path / "cal.yaml"
    b = ReplayBackend(WALK_LOG, realtime=False)
    b.open()
    c, _ = calibrate_from_stream(b)
    b.close()
    from calibration.file import write_calibration

    write_calibration(c, cal)
    text = cal.read_text().splitlines()
    k = next(i for i, line in enumerate(text) if line.startswith("created:"))
    text[k] = "created: !!timestamp x"
    cal.write_text("\n".join(text) + "\n")
    with pytest.raises(CalibrationFileError, match=rf"line {k + 1}: 'x' is not a valid !!timestamp"):
        load_calibration(cal)


def test_two_outputs_to_one_port_and_an_avatar_that_is_not_a_path_are_refused(tmp_path):
    from tracker_daemon.app.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=r"outputs\[1\]: sends to 127.0.0.1:9000, as outputs\[0\] does"):
        config_from_dict({"outputs": [{"kind": "vmc", "port": 9000}, {"kind": "vrchat"}]}, "c.yaml")
    with pytest.raises(ConfigError, match=r"outputs\[1\]: sends to 127.0.0.1:39539"):
        config_from_dict({"outputs": ["vmc", "vmc"]}, "c.yaml")
    assert len(config_from_dict({"outputs": ["vmc", "vmc:127.0.0.1:39540", "vrchat"]}, "c.yaml").outputs) == 3
    with pytest.raises(ConfigError, match=r"outputs\[0\].avatar: must be the path of a .vrm file, found 5"):
        config_from_dict({"outputs": [{"kind": "vmc", "avatar": 5}]}, "c.yaml")


def test_record_refuses_decimals_that_would_round_the_poses_away(tmp_path):
    out = tmp_path / "r.jsonl"
    for d in ("0", "-1", "2", "18"):
        _one_line_error(_cli("record", "--log", str(WALK_LOG), "--out", str(out), "--decimals", d),
                        "--decimals must be 3 to 17")
    assert not out.exists()
    r = _cli("record", "--log", str(WALK_LOG), "--out", str(out), "--decimals", "3")
    assert r.returncode == 0, r.stderr
    assert len(read_poselog(out).frames) > 100


def test_a_host_that_no_lookup_could_answer_is_refused_when_the_config_is_read():
    """Spaces and punctuation, or an IPv4 number over 255, used to pass and only warn once running."""
    from tracker_daemon.app.config import ConfigError, config_from_dict

    for host, words in (("bad host!", "' ' cannot be in a host name"), ("256.1.1.1", "not an IPv4 address"),
                        ("pc;rm", "';' cannot be in a host name")):
        with pytest.raises(ConfigError, match=rf"outputs\[0\].host: {host!r} is not a valid host name"):
            config_from_dict({"outputs": [{"kind": "vrchat", "host": host}]}, "c.yaml")
        from tracker_daemon.outputs.osc_sender import host_name_problem

        assert words in host_name_problem(host)
    for host in ("localhost", "my-pc.local", "192.168.0.9", "::1", "fe80::1%eth0", "bücher.example"):
        assert config_from_dict({"outputs": [{"kind": "vrchat", "host": host}]}, "c.yaml").outputs[0].host == host


def test_a_number_yaml_reads_as_text_says_how_to_write_it():
    from tracker_daemon.app.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=r"rate_hz: must be a number, found '1e3' \(YAML reads it as text: "
                                          r"write 1000.0\)"):
        config_from_dict({"rate_hz": "1e3"}, "c.yaml")
