"""Every output: the Output protocol, the factory, full frames against python-osc's builders,
and robustness (no NaN on the wire, unreachable or unresolvable destinations)."""
from __future__ import annotations

import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder

sys.path.insert(0, str(Path(__file__).parent))
from osc_collector import OSCCollector, decode_datagram  # noqa: E402
from output_frames import free_udp_port, left_arm_raised_frame, make_frame  # noqa: E402

from tracker_daemon.outputs import DEFAULT_PORTS, OUTPUT_ALIASES, Output, make_output  # noqa: E402
from tracker_daemon.outputs.osc_sender import OSCSender, encode_bundle, encode_message  # noqa: E402
from tracker_daemon.outputs.vmc import VMCOutput  # noqa: E402
from tracker_daemon.outputs.vrchat import VRChatOutput  # noqa: E402


@pytest.fixture
def rx():
    c = OSCCollector()
    yield c
    c.close()


# ---------------------------------------------------------------- the Output protocol

@pytest.mark.parametrize("kind", ["vmc", "vrchat"])
def test_every_output_has_the_whole_protocol(rx, kind):
    out = make_output(kind, "127.0.0.1", rx.port)
    assert isinstance(out, Output)
    assert out.name == kind and out.destination == f"127.0.0.1:{rx.port}"
    out.set_state(tracking=False)
    out.send(make_frame())
    out.set_state(tracking=True)
    out.send(make_frame(t=1001.0))
    assert len(rx.wait_for(2)) == 2
    d = out.stats.as_dict()
    assert d["frames_in"] == 2 and d["frames_sent"] == 2 and d["send_errors"] == 0
    out.close()
    out.send(make_frame())  # closed: inert
    assert out.stats.as_dict()["frames_sent"] == 2


def test_vrchat_set_state_changes_nothing_on_the_wire(rx):
    out = VRChatOutput("127.0.0.1", rx.port)
    out.send(make_frame())
    out.set_state(tracking=False)
    out.send(make_frame())
    a, b = rx.wait_for(2)
    assert a.messages == b.messages


def test_aliases_name_known_kinds():
    assert set(OUTPUT_ALIASES.values()) <= {"vmc", "vrchat"}
    assert isinstance(make_output("unity", "127.0.0.1", 9), VMCOutput)
    assert isinstance(make_output("VRC", "127.0.0.1", 9), VRChatOutput)


@pytest.mark.parametrize("kind", ["vmc", "vrchat"])
def test_whole_frames_bytes_equal_python_osc_builders(kind):
    """Each frame's datagram is byte for byte what python-osc's builders make of the same messages."""
    out = make_output(kind, "127.0.0.1", 9)
    for frame in (make_frame(head=True), left_arm_raised_frame()):
        dgram = out.encode(frame)
        bb = OscBundleBuilder(IMMEDIATELY)
        for m in decode_datagram(dgram).messages:
            mb = OscMessageBuilder(m.address)
            for tag, arg in zip(m.typetags, m.args):
                mb.add_arg(arg, tag)
            bb.add_content(mb.build())
        assert dgram == bb.build().dgram
    out.close()


# ---------------------------------------------------------------- robustness

@pytest.mark.parametrize("kind", ["vmc", "vrchat"])
@pytest.mark.parametrize("where", ["local_rotations", "world_positions", "root_position", "head_position", "overflow"])
def test_nonfinite_frame_never_reaches_the_wire(rx, kind, where, caplog):
    bad = make_frame(head=True)
    if where == "overflow":
        bad.root_position = np.array([1e39, 0.9, 0.0])  # finite in float64, not in OSC's float32
        bad.world_positions = bad.world_positions + np.array([1e39, 0, 0])
    elif where == "head_position":
        bad.head_position = np.array([np.nan, 1.6, 0.0])
    else:
        getattr(bad, where)[..., 0] = np.nan
    good = make_frame(t=1001.0)
    out = make_output(kind, "127.0.0.1", rx.port)
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.outputs"):
        out.send(bad)
        out.send(good)
        out.send(bad)
    pkts = rx.wait_for(1)
    pkts = rx.settle()
    # (VMC does not send the head fields, but a frame with a NaN anywhere is dropped all the same)
    assert len(pkts) == 1, [p.messages[:2] for p in pkts]
    assert all(np.all(np.isfinite(np.array([a for a in m.args if isinstance(a, float)])))
               for m in pkts[0].messages)
    assert out.stats.frames_dropped_nonfinite == 2 and out.stats.frames_sent == 1
    assert sum("non-finite" in r.getMessage() for r in caplog.records) == 1  # reported once


def test_a_frame_checked_once_is_checked_again_when_a_field_is_set(rx):
    # The daemon's check and each output share one finiteness answer per frame (BodyFrame.numbers_finite):
    # a field set after that answer must be asked again, not passed on the old answer.
    from tracker_daemon.daemon import validate_frame

    frame = make_frame(head=True)
    assert validate_frame(frame) is None and frame.numbers_finite()
    out = make_output("vrchat", "127.0.0.1", rx.port)
    out.send(frame)
    bad = frame.world_positions.copy()
    bad[5, 1] = np.nan
    frame.world_positions = bad
    assert not frame.numbers_finite() and validate_frame(frame) == "not finite"
    out.send(frame)
    frame.t = float("inf")
    frame.world_positions = np.nan_to_num(bad)
    assert validate_frame(frame) == "time not finite"
    pkts = rx.wait_for(1)
    pkts = rx.settle()
    assert len(pkts) == 1 and out.stats.frames_sent == 1 and out.stats.frames_dropped_nonfinite == 1
    out.close()


def test_unreachable_destination_reported_once_never_raises(caplog):
    port = free_udp_port()  # nothing listens there: ICMP port unreachable -> ECONNREFUSED
    out = VMCOutput("127.0.0.1", port)
    vrc = VRChatOutput("127.0.0.1", port)
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.outputs"):
        for k in range(40):
            out.send(make_frame(t=k / 60))
            vrc.send(make_frame(t=k / 60))
            time.sleep(0.001)
    assert out.stats.send_errors >= 5 and vrc.stats.send_errors >= 5
    assert "Refused" in out.stats.last_error or "Reset" in out.stats.last_error
    warnings = [r for r in caplog.records if "cannot send" in r.getMessage()]
    assert len(warnings) == 2  # once per output, not per frame
    assert all(f"127.0.0.1:{port}" in r.getMessage() for r in warnings)
    out.close()
    vrc.close()
    out.send(make_frame())  # a closed output is inert, still never raises


def test_unreachable_then_listener_appears_recovers_and_rearms(caplog):
    port = free_udp_port()
    clock = [0.0]
    sender = OSCSender("127.0.0.1", port, name="t", rearm_after_s=5.0, clock=lambda: clock[0])
    dgram = encode_bundle([encode_message("/x", [("i", 1)])])
    with caplog.at_level(logging.INFO, logger="tracker_daemon.outputs"):
        for _ in range(10):
            sender.send(dgram)
            time.sleep(0.002)
        assert sender.stats.send_errors >= 1
        with OSCCollector(port=port) as c:
            clock[0] = 10.0
            for _ in range(3):
                assert sender.send(dgram)
            assert len(c.wait_for(3)) == 3
            assert c.packets[0].messages[0].args == [1]
    msgs = [r.getMessage() for r in caplog.records]
    assert sum("cannot send" in m for m in msgs) == 1
    assert sum("reachable again" in m for m in msgs) == 1
    sender.close()


def test_malformed_host_is_a_clear_error():
    for host in ("a..b", "x" * 64 + ".lan"):
        with pytest.raises(ValueError, match=r"vrchat: host '.*' is not a valid host name"):
            VRChatOutput(host, 9000)


def test_unresolvable_host_never_raises(caplog):
    with caplog.at_level(logging.WARNING, logger="tracker_daemon.outputs"):
        out = VRChatOutput("no-such-host.invalid", 9000)
        for _ in range(5):
            out.send(make_frame())
    assert out.stats.send_errors >= 5 and out.stats.frames_sent == 0
    assert sum("cannot send" in r.getMessage() for r in caplog.records) == 1


def test_unresolvable_host_is_retried_off_the_loop(caplog):
    """A host that does not resolve is reported once; retries run in a background thread."""
    now = [0.0]
    with caplog.at_level(logging.WARNING):
        s = OSCSender("no-such-host.invalid", 9000, name="vrchat", clock=lambda: now[0])
        assert s.send(b"x") is False
        assert s._retry is None  # the first resolve (at construction) failed; no retry yet
        assert s.send(b"x") is False and s._retry is None  # within the retry interval: no new resolve
        now[0] = 10.0  # past the retry interval: the next send starts a background resolve
        assert s.send(b"x") is False
        retry = s._retry
        assert isinstance(retry, threading.Thread) and retry is not threading.current_thread()
        assert retry.ident is not None and retry.name == "vrchat-resolve"  # started, off the loop's thread
        retry.join(30.0)  # .invalid never resolves (RFC 6761): NXDOMAIN, or a resolver timeout
        assert not retry.is_alive() and s._sock is None
        assert s.send(b"x") is False and s._retry is retry  # the next retry waits for its interval
    warnings = [r for r in caplog.records if "cannot send to no-such-host.invalid:9000" in r.getMessage()]
    assert len(warnings) == 1 and "does not resolve" in warnings[0].getMessage()
    assert s.stats.send_errors >= 3
    s.close()


# ---------------------------------------------------------------- factory

def test_make_output_factory_defaults_and_errors(rx):
    vmc = make_output("VMC", None, None)
    vrc = make_output("vrchat", "127.0.0.1", None)
    assert (vmc.host, vmc.port) == ("127.0.0.1", 39539) == ("127.0.0.1", DEFAULT_PORTS["vmc"])
    assert (vrc.host, vrc.port) == ("127.0.0.1", 9000)
    vmc.close()
    vrc.close()
    with pytest.raises(ValueError, match="unknown output kind"):
        make_output("osc-magic", "127.0.0.1", 1234)
    with pytest.raises(TypeError, match="vrchat"):
        make_output("vrchat", "127.0.0.1", 1234, no_such_option=True)
    with pytest.raises(ValueError, match="port"):
        make_output("vmc", "127.0.0.1", 70000)
    # several outputs at once, one frame each
    outs = [make_output("vmc", "127.0.0.1", rx.port), make_output("vrchat", "127.0.0.1", rx.port, trackers=["hip"])]
    for o in outs:
        o.send(make_frame())
    pkts = rx.wait_for(2)
    assert sorted(p.messages[0].address for p in pkts) == ["/VMC/Ext/Root/Pos", "/tracking/trackers/1/position"]
