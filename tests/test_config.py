"""The YAML config: defaults, the example file, errors that name the file and key, overrides."""
from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from tracker_daemon.app.config import (  # noqa: E402
    ConfigError,
    apply_overrides,
    config_from_dict,
    load_config,
    parse_output_spec,
)
from tracker_daemon.outputs import make_output  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
WALK = REPO / "examples" / "walk.jsonl.gz"



def test_config_defaults_and_example_file_load():
    cfg = load_config(None)
    assert cfg.rate_hz == 60 and cfg.engine == "onnx" and cfg.backend == "openvr"
    assert [o.kind for o in cfg.outputs] == ["vmc", "vrchat"]
    ex = load_config(REPO / "examples" / "config.yaml")
    assert ex.source.endswith("config.yaml")
    assert {o.kind for o in ex.outputs} == {"vmc", "vrchat"}


def test_config_unknown_key_and_wrong_type_name_file_and_key(tmp_path):
    f = tmp_path / "cfg.yaml"
    f.write_text("rate_hz: 60\nrat_hz: 90\n")
    with pytest.raises(ConfigError) as e:
        load_config(f)
    msg = str(e.value)
    assert "\n" not in msg and str(f) in msg and "rat_hz" in msg and "unknown key" in msg
    f.write_text("rate_hz: fast\n")
    with pytest.raises(ConfigError, match=r"cfg.yaml: rate_hz: must be a number, found 'fast'"):
        load_config(f)
    f.write_text("outputs:\n  - kind: vrchat\n    port: nine\n")
    with pytest.raises(ConfigError, match=r"cfg.yaml: outputs\[0\]\.port: must be an integer"):
        load_config(f)
    f.write_text("outputs:\n  - kind: vrchat\n    trackers: [hip, tail]\n")
    with pytest.raises(ConfigError, match=r"outputs\[0\]\.trackers: .*tail"):
        load_config(f)
    f.write_text("outputs:\n  - kind: vmc\n    colour: red\n")
    with pytest.raises(ConfigError, match=r"outputs\[0\]\.colour: unknown option"):
        load_config(f)
    f.write_text("outputs:\n  - {kind: vmc, host: vmc..local}\n")
    with pytest.raises(ConfigError, match=r"cfg.yaml: outputs\[0\]\.host: 'vmc..local' is not a valid host name"):
        load_config(f)
    f.write_text("quiet: 1\n")
    with pytest.raises(ConfigError, match="quiet: must be true or false"):
        load_config(f)
    f.write_text("rate_hz: 60\nquiet: true\nrate_hz: 90\n")  # the second would silently win in plain YAML
    with pytest.raises(ConfigError, match=r"cfg.yaml: line 3: 'rate_hz' is given twice \(first on line 1\)"):
        load_config(f)
    f.write_text("outputs:\n  - &o {kind: vrchat, host: 192.168.1.20}\n  - <<: *o\n    kind: vmc\n")
    merged = load_config(f)  # YAML merge keys are not duplicates
    assert [(o.kind, o.host) for o in merged.outputs] == [("vrchat", "192.168.1.20"), ("vmc", "192.168.1.20")]
    f.write_text("hold_s: 1" + "0" * 400 + "\n")
    with pytest.raises(ConfigError, match=r"cfg.yaml: hold_s: .* is out of range"):
        load_config(f)
    f.write_bytes("rate_hz: 60\n".encode("utf-16"))
    with pytest.raises(ConfigError, match=r"cfg.yaml: not UTF-8 text .*save it as UTF-8"):
        load_config(f)
    f.write_text("rate_hz: [\n")
    with pytest.raises(ConfigError, match=r"cfg.yaml: line \d+"):
        load_config(f)


def test_output_spec_takes_bracketed_ipv6_and_reaches_it():
    o = parse_output_spec("vmc:[::1]:39540")
    assert (o.kind, o.host, o.port) == ("vmc", "::1", 39540)
    assert parse_output_spec("vrchat:[fe80::1]").host == "fe80::1"
    with pytest.raises(ConfigError, match=r"expected KIND:\[IPv6\]:PORT"):
        parse_output_spec("vmc:[::1")
    try:
        rx = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        rx.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback on this machine")
    with rx:
        rx.settimeout(5.0)
        o = parse_output_spec(f"vrchat:[::1]:{rx.getsockname()[1]}")
        out = make_output(o.kind, o.host, o.port)
        assert out.sender.send(b"/x\0\0,\0\0\0") and rx.recv(64) == b"/x\0\0,\0\0\0"
        out.close()


def test_config_paths_relative_to_the_file_and_cli_overrides(tmp_path):
    f = tmp_path / "sub" / "cfg.yaml"
    f.parent.mkdir()
    f.write_text("calibration: me.yaml\nengine: ik\noutputs:\n  - vrchat:192.168.1.5:9001\n"
                 "  - {kind: vmc, port: 39540, root: origin}\n")
    cfg = load_config(f)
    assert Path(cfg.calibration) == f.parent / "me.yaml"
    assert (cfg.outputs[0].kind, cfg.outputs[0].host, cfg.outputs[0].port) == ("vrchat", "192.168.1.5", 9001)
    assert cfg.outputs[1].options == {"root": "origin"}
    cfg = apply_overrides(cfg, engine="onnx", rate_hz=90.0, quiet=None)
    assert cfg.engine == "onnx" and cfg.rate_hz == 90.0 and cfg.quiet is False
    with pytest.raises(ConfigError, match="engine"):
        apply_overrides(cfg, engine="magic")
    with pytest.raises(ConfigError, match="log"):
        config_from_dict({"backend": "replay"}, "x.yaml")
    before = apply_overrides(cfg, quiet=True)
    after = apply_overrides(before, rate_hz=60.0)
    after.outputs[0].host = "10.0.0.9"
    after.outputs.append(after.outputs[0])
    assert before.outputs[0].host == "192.168.1.5" and len(before.outputs) == 2  # a new config, not a view
    for key, bad in (("duration_s", float("nan")), ("hold_s", float("nan")), ("hold_s", -1.0), ("duration_s", 0.0)):
        with pytest.raises(ConfigError, match=rf"{key}: must be"):
            apply_overrides(cfg, **{key: bad})


def test_a_flag_for_one_kind_of_output_overrides_each_such_output_and_says_when_there_is_none(tmp_path, caplog):
    """``--avatar`` once lost to an output's own ``avatar:`` in the file (the command line overrides the file),
    and ``--trackers`` with no VRChat output was dropped without a word."""
    from tracker_daemon.app.cli import build_parser
    from tracker_daemon.app.options import config_from_args

    f = tmp_path / "cfg.yaml"
    f.write_text("outputs:\n  - {kind: vmc, avatar: mine.vrm}\n  - {kind: vmc, port: 39540}\n")
    args = build_parser().parse_args(["run", "--config", str(f), "--avatar", "other.vrm", "--bone-positions", "hips"])
    cfg = config_from_args(args)
    assert [o.options.get("avatar") for o in cfg.outputs] == ["other.vrm", "other.vrm"]
    assert [o.options.get("bone_positions") for o in cfg.outputs] == ["hips", "hips"]
    assert config_from_args(build_parser().parse_args(["run", "--config", str(f)])).outputs[0].options["avatar"] \
        == str(tmp_path / "mine.vrm")  # (without the flag, the file's, relative to it)
    caplog.set_level("WARNING", logger="tracker_daemon.app.options")
    config_from_args(build_parser().parse_args(["run", "--config", str(f), "--trackers", "hip,left_foot"]))
    assert "--trackers applies to vrchat outputs, and there is none (outputs: vmc, vmc): ignored" in caplog.text

