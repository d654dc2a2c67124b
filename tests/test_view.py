"""The live view: the page it serves and the data stream a browser gets, from the real daemon.

A real daemon (the bundled example replayed in real time through calibration and the IK engine: the
view draws whatever engine runs) feeds a real viser server on 127.0.0.1; the test is a browser's
two halves without the WebGL: an HTTP GET of the page, and a websocket client that decodes viser's
stream (zstd-compressed msgpack plus raw arrays) and checks that the body it draws is the daemon's,
moving, with the six devices at their poses and their tracking states.
"""
from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

viser = pytest.importorskip("viser", reason="the live view needs the [view] extra (viser)")
zstandard = pytest.importorskip("zstandard")
msgpack = pytest.importorskip("msgspec.msgpack")
ws_client = pytest.importorskip("websockets.sync.client")

from tracker_daemon.app.session import calibrate_from_stream  # noqa: E402
from tracker_daemon.backends.replay import ReplayBackend  # noqa: E402
from tracker_daemon.daemon import Daemon  # noqa: E402
from tracker_daemon.engines.ik_engine import IKPoseEngine  # noqa: E402
from tracker_daemon.tracking.sensors import SENSORS  # noqa: E402
from tracker_daemon.view import start_view  # noqa: E402
from tracker_daemon.view.feed import ViewFeed  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
VARIED = REPO / "examples" / "varied.jsonl.gz"


def free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def decode_viser(raw: bytes) -> list[dict]:
    """One viser websocket message -> its scene messages, arrays restored (numpy).

    Layout (viser/infra/_infra.py, _message_producer): 8 bytes msgpack size, 8 bytes compressed size,
    the zstd-compressed msgpack, then the raw arrays, each 8-byte aligned."""
    size, comp = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = msgpack.decode(zstandard.ZstdDecompressor().decompress(raw[16:16 + comp], max_output_size=size))
    buffers, offset = [], 16 + comp
    for n in inner["binaryBufferLengths"]:
        offset += -offset % 8
        buffers.append(raw[offset:offset + n])
        offset += n

    def restore(v):
        if isinstance(v, dict) and "__binary_index" in v:
            return np.frombuffer(buffers[v["__binary_index"]], dtype=np.dtype(v["dtype"]))
        if isinstance(v, dict):
            return {k: restore(x) for k, x in v.items()}
        if isinstance(v, list):
            return [restore(x) for x in v]
        return v

    return [restore(m) for m in inner["messages"]]


def test_feed_keeps_only_the_newest():
    feed = ViewFeed()
    assert feed.take() is None
    for k in range(3):
        feed.put(float(k), np.full((21, 3), k), np.zeros((6, 3, 4)), np.ones(6, bool), ("ok",) * 6)
    snap = feed.take()
    assert snap.seq == 3 and snap.t == 2.0 and snap.joints[0, 0] == 2
    assert feed.take(after=snap.seq) is None  # nothing newer
    assert feed.published == 3 and feed.shown == 1 and feed.dropped == 2
    other = ViewFeed(feed.name)  # the drawing process's side of the same shared memory
    feed.put(9.0, np.ones((21, 3)), np.full((6, 3, 4), np.nan), np.zeros(6, bool), ("ok", "held", "lost",
                                                                                     "missing", "resuming", "ok"))
    snap = other.take(after=3)
    assert snap.seq == 4 and snap.states[1:5] == ("held", "lost", "missing", "resuming")
    assert np.isnan(snap.devices).all() and not snap.device_valid.any() and feed.shown == 2
    other.close()
    feed.close()


@pytest.fixture(scope="module")
def live():
    """The daemon replaying the example in real time for 4 s into a live view, and a browser's stream."""
    view = start_view(free_tcp_port())
    backend = ReplayBackend(VARIED, realtime=True, on_error="skip")
    backend.open()
    calibration, _ = calibrate_from_stream(backend)
    frames, hmd = [], []

    def record(res):
        if res.frame is not None:
            frames.append(res.frame.world_positions.copy())
            hmd.append(next(d.matrix[:, 3] for d in res.sample.devices if d.device_class == "HMD"))

    d = Daemon(backend, calibration, IKPoseEngine(), [view], paced=True, on_tick=view.tick_callback(record))
    view.attach(d)
    runner = threading.Thread(target=d.run, kwargs={"duration_s": 4.0})
    runner.start()
    time.sleep(0.5)
    page = urllib.request.urlopen(view.url + "/", timeout=10)
    html, content_type = page.read(), page.headers.get("Content-Type", "")
    messages = []
    with ws_client.connect(f"ws://127.0.0.1:{view.port}", subprotocols=[f"viser-v{viser.__version__}"],
                           max_size=None, open_timeout=10) as ws:
        t_end = time.monotonic() + 2.5
        while time.monotonic() < t_end:
            try:
                messages.extend(decode_viser(ws.recv(timeout=0.5)))
            except TimeoutError:
                continue
    refusals = _try_other_sites(view.port)
    runner.join()
    stats = view.stats.as_dict()
    d.close()  # closes the view too (it is one of the daemon's outputs)
    return {"view": view, "html": html, "content_type": content_type, "messages": messages,
            "frames": np.array(frames), "hmd": np.array(hmd), "stats": stats, "refusals": refusals}


def _try_other_sites(port: int) -> dict[str, object]:
    """What the running view answers to another site's page, a DNS-rebinding name and a Windows drive path."""
    import http.client

    from websockets.exceptions import InvalidStatus

    out: dict[str, object] = {}

    def get(path: str, host: str) -> int:
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        c.request("GET", path, headers={"Host": host})
        status = c.getresponse().status
        c.close()
        return status

    here = f"127.0.0.1:{port}"
    out["page"] = get("/", here)
    out["rebinding"] = get("/", f"attacker.example:{port}")
    out["drive"] = get("/C:/Windows/win.ini", here)
    out["drive_escaped"] = get("/C:%5CWindows%5Cwin.ini", here)
    for key, origin in (("own_origin", f"http://{here}"), ("other_origin", "http://evil.example")):
        try:
            with ws_client.connect(f"ws://{here}", origin=origin, subprotocols=[f"viser-v{viser.__version__}"],
                                   max_size=None, open_timeout=10) as ws:
                ws.recv(timeout=5)
                out[key] = "open"
        except InvalidStatus as e:
            out[key] = e.response.status_code
    return out


def test_view_refuses_other_sites_pages_rebinding_and_drive_paths(live):
    """127.0.0.1 kept other machines out, not other sites open in the user's browser: one could read the body
    stream over a websocket (any Origin was accepted), and on Windows ``/C:/...`` escaped the client's folder."""
    r = live["refusals"]
    assert r["page"] == 200 and r["own_origin"] == "open"
    assert r["other_origin"] == 403 and r["rebinding"] == 403
    assert r["drive"] == 404 and r["drive_escaped"] == 404


def test_view_serves_its_page_from_the_package(live):
    assert live["view"].host == "127.0.0.1" and live["view"].url.startswith("http://127.0.0.1:")
    assert "text/html" in live["content_type"]
    html = live["html"].decode("utf-8", "replace")
    assert html.lstrip().lower().startswith("<!doctype html") and len(live["html"]) > 100_000  # the whole client
    # nothing is fetched from the internet: no script, style or link elsewhere than this server
    assert not re.search(r"""<(script|link|img)[^>]+(src|href)=["']?https?://""", html, re.I)


def test_view_streams_the_moving_body_the_daemon_built(live):
    joints = [m["updates"]["points"].reshape(-1, 3) for m in live["messages"]
              if m["type"] == "SceneNodeUpdateMessage" and m.get("name") == "/body/joints"
              and "points" in m.get("updates", {})]
    assert len(joints) >= 20, len(joints)  # ~30 a second for 2.5 s
    frames = live["frames"]
    for j in joints:  # each drawn body is one the daemon built (float32 on the wire)
        assert j.shape == (21, 3)
        assert np.abs(frames - j[None]).max(axis=(1, 2)).min() < 1e-5
    distinct = {tuple(np.round(j[0], 4)) for j in joints}
    assert len(distinct) >= 10  # a moving body, not one pose redrawn
    span = np.ptp(np.stack([j for j in joints]), axis=0).max()
    assert span > 0.02, span  # something moved by more than 2 cm
    bones = [m for m in live["messages"] if m.get("name") == "/body/bones" and "points" in m.get("updates", {})]
    assert bones and bones[-1]["updates"]["points"].reshape(-1, 2, 3).shape == (20, 2, 3)
    s = live["stats"]
    assert s["frames_in"] >= 200 and 0 < s["frames_shown"] < s["frames_in"]  # drawn at <= 30 Hz, the rest dropped


def test_view_streams_the_devices_and_their_states(live):
    msgs = live["messages"]
    hmd_pos = [np.array(m["position"]) for m in msgs if m["type"] == "SetPositionMessage"
               and m.get("name") == "/devices/hmd"]
    assert len(hmd_pos) >= 20
    for p in hmd_pos:  # the headset drawn where the log's headset was on some tick
        assert np.linalg.norm(live["hmd"] - p[None], axis=1).min() < 1e-3
    for s in SENSORS:
        names = {m.get("name") for m in msgs if m["type"] == "SetOrientationMessage"}
        assert f"/devices/{s.short_name}" in names
        labels = [m for m in msgs if m.get("name") == f"/devices/{s.short_name}/label"]
        texts = [m.get("props", {}).get("text") or m.get("updates", {}).get("text") for m in labels]
        assert f"{s.short_name}: ok" in texts, (s.short_name, labels[-1:] if labels else None)


def test_view_without_viser_is_one_line(tmp_path):
    """No viser installed: `demo --view` stops with one line saying what to install, exit code 2."""
    code = ("import sys; sys.modules['viser'] = None\n"
            "from tracker_daemon.app.cli import main\n"
            "sys.exit(main(['demo', '--view', '--engine', 'ik', '--quiet', '--duration', '1']))\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    err = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and "sparseposer-daemon[view]" in err[0], r.stderr


def test_a_taken_port_moves_the_view_and_says_where(caplog):
    """viser moves on from a taken port; the new address is a warning (seen with --quiet too), not only the
    URL line that --quiet leaves out."""
    import logging
    import socket

    held = socket.socket()
    held.bind(("127.0.0.1", 0))
    held.listen(1)
    port = held.getsockname()[1]
    try:
        with caplog.at_level(logging.WARNING, logger="tracker_daemon.view.output"):
            view = start_view(port)
        try:
            assert view.port != port
            assert any(f"port {port} was taken: it is on http://127.0.0.1:{view.port} instead" in r.getMessage()
                       for r in caplog.records)
        finally:
            view.close()
    finally:
        held.close()


def test_a_windows_drive_path_is_not_a_page_of_the_view():
    """viser joins the path onto its client folder with pathlib: on Windows ``folder / "C:/x"`` is ``C:/x``
    (checked here on the guard itself, whatever this machine's paths are)."""
    from tracker_daemon.view.guard import refusal

    here = {"Host": "127.0.0.1:8080"}
    for path in ("/C:/Windows/win.ini", "/C:%5CWindows%5Cwin.ini", "/assets%5C..%5C..%5Cx", "/a%00b"):
        assert refusal(path, here) == "not a page of the view", path
    assert refusal("/", here) is None and refusal("/assets/index-abc.js?v=1", here) is None
    assert refusal("/", {"Host": "localhost:8080"}) is None and refusal("/", {"Host": "[::1]:8080"}) is None
    assert "not an address" in refusal("/", {"Host": "attacker.example"})
    ws = {"Host": "127.0.0.1:8080", "Upgrade": "websocket"}
    assert refusal("/", {**ws, "Origin": "http://127.0.0.1:8080"}) is None and refusal("/", ws) is None
    assert "another site" in refusal("/", {**ws, "Origin": "http://127.0.0.1:9999"})


def test_the_view_process_ends_with_a_daemon_killed_outright(tmp_path):
    """A daemon killed (a crash, the task manager) never asked its view to stop: the view kept the port and
    served a frozen body, and the next start moved to another port."""
    code = ("import sys, time\n"
            "from tracker_daemon.view import start_view\n"
            "v = start_view(port=0)\n"
            "print(v.port, flush=True)\n"
            "time.sleep(600)\n")
    # (stderr: its resource tracker, orphaned with it, says it cleaned up the view's shared memory)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            cwd=str(Path(__file__).resolve().parents[1]))
    try:
        port = int(proc.stdout.readline())
        socket.create_connection(("127.0.0.1", port), timeout=5).close()  # listening
    finally:
        proc.kill()
        proc.wait(timeout=10)
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
        except OSError:
            return  # the port is free: the view process is gone
        time.sleep(0.2)
    pytest.fail(f"the view still listens on {port} 15 s after its daemon was killed")
