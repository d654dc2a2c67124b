"""The drawing side of the live view, in a process of its own (:func:`serve`): a viser server and a
thread that draws the feed's newest tick.

viser (https://viser.studio) serves its web client from the installed package (nothing is fetched
from the internet) and streams scene updates over a websocket on the same port. The scene is in
the daemon's own world frame, OpenVR's (metres, Y up): the floor grid is OpenVR's floor.

Drawn: the body (joints as points, bones as lines), each of the six devices as a small axis frame
with a label "<device>: <state>" and a ball coloured by its tracking state, and a panel listing
the states. The thread wakes at most ``max_fps`` times a second and draws only what changed.
"""
from __future__ import annotations

import contextlib
import io
import logging
import multiprocessing
import signal
import threading
import time

import numpy as np
import viser

from tracker_daemon.kinematics import quat
from tracker_daemon.kinematics.skeleton import PARENTS
from tracker_daemon.tracking.sensors import N_SENSORS, SENSORS
from tracker_daemon.view import guard
from tracker_daemon.view.feed import ViewFeed, ViewSnapshot

log = logging.getLogger(__name__)

STATE_COLOURS: dict[str, tuple[int, int, int]] = {
    "ok": (40, 180, 60),
    "resuming": (90, 150, 230),
    "held": (235, 180, 20),
    "lost": (220, 40, 40),
    "missing": (140, 140, 140),
}
BONE_COLOUR = (60, 90, 200)
JOINT_COLOUR = (20, 30, 80)
_BONES = np.array([(p, j) for j, p in enumerate(PARENTS) if p >= 0])


class ViewScene:
    def __init__(self, feed: ViewFeed, host: str, port: int, max_fps: float = 30.0) -> None:
        self.feed = feed
        with contextlib.redirect_stdout(io.StringIO()):  # viser prints a banner; the daemon prints the URL itself
            self.server = viser.ViserServer(host=host, port=port, label="sparseposer-daemon", verbose=False)
        self.port = int(self.server.get_port())
        self.period = 1.0 / max(max_fps, 1.0)
        self._stop = threading.Event()
        self._build()
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    @property
    def clients(self) -> int:
        return len(self.server.get_clients())

    def _build(self) -> None:
        sc = self.server.scene
        sc.set_up_direction("+y")
        sc.add_grid("/floor", width=6.0, height=6.0, plane="xz", cell_size=0.5)
        zeros = np.zeros((len(PARENTS), 3), dtype=np.float32)
        self.joints = sc.add_point_cloud("/body/joints", zeros, JOINT_COLOUR, point_size=0.04,
                                         point_shape="circle", precision="float32")
        self.bones = sc.add_line_segments("/body/bones", np.zeros((len(_BONES), 2, 3), dtype=np.float32),
                                          BONE_COLOUR, thickness=0.025)
        self.frames, self.balls, self.labels = [], [], []
        for s in SENSORS:
            base = f"/devices/{s.short_name}"
            self.frames.append(sc.add_frame(base, axes_length=0.12, axes_radius=0.008, visible=False))
            self.balls.append(sc.add_icosphere(f"{base}/state", radius=0.035, color=STATE_COLOURS["missing"],
                                               subdivisions=2))
            self.labels.append(sc.add_label(f"{base}/label", f"{s.short_name}: missing", position=(0.0, 0.08, 0.0)))
        self.panel = self.server.gui.add_markdown(self._panel_text(("missing",) * N_SENSORS, 0.0))
        self._shown_states: list[str] = ["missing"] * N_SENSORS
        self._panel_t = -1.0

    @staticmethod
    def _panel_text(states: tuple[str, ...], t: float) -> str:
        rows = "\n".join(f"| {s.display_name} | {st} |" for s, st in zip(SENSORS, states))
        return f"**sparseposer-daemon**, t = {t:.1f} s\n\n| device | tracking |\n|---|---|\n{rows}"

    def _run(self) -> None:
        last = 0
        while not self._stop.wait(self.period):
            snap = self.feed.take(after=last)
            if snap is None:
                continue
            last = snap.seq
            try:
                self.draw(snap)
            except Exception as e:  # a drawing problem must never reach the loop; say it once
                log.warning("live view: drawing failed (%s: %s); the view stops updating", type(e).__name__, e)
                return

    def draw(self, snap: ViewSnapshot) -> None:
        j = np.asarray(snap.joints, dtype=np.float32)
        changed = False
        with self.server.atomic():
            self.joints.points = j
            self.bones.points = j[_BONES]
            for k in range(N_SENSORS):
                m = snap.devices[k]
                seen = bool(np.all(np.isfinite(m)))
                frame = self.frames[k]
                if seen:
                    frame.position = m[:, 3]
                    frame.wxyz = quat.normalize(quat.from_matrix(m[:, :3]))
                if frame.visible != seen:
                    frame.visible = seen
                state = snap.states[k]
                if state != self._shown_states[k]:
                    changed = True
                    self._shown_states[k] = state
                    self.balls[k].color = STATE_COLOURS.get(state, STATE_COLOURS["missing"])
                    self.labels[k].text = f"{SENSORS[k].short_name}: {state}"
            if changed or abs(snap.t - self._panel_t) >= 0.5:  # the panel is text: twice a second is plenty
                self._panel_t = snap.t
                self.panel.content = self._panel_text(snap.states, snap.t)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        try:
            with contextlib.redirect_stdout(io.StringIO()):
                self.server.stop()
        except Exception as e:  # stopping must not hide the run's result
            log.debug("live view: stopping the server: %s", e)


def serve(feed_name: str, host: str, port: int, max_fps: float, conn) -> None:
    """The view process: draw the shared feed until the daemon asks it to stop. Reports
    ``("ready", port)`` or ``("error", one line)`` on ``conn``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C is the daemon's: it stops, then stops the view
    guard.install()  # other sites' pages, DNS rebinding, Windows drive paths: refused before viser sees them
    # a client that sends garbage makes the websockets library log a traceback; the daemon's console is no place for it
    logging.getLogger("websockets").setLevel(logging.CRITICAL)
    parent = multiprocessing.parent_process()  # a daemon killed outright never asks the view to stop
    feed = ViewFeed(feed_name)
    try:
        scene = ViewScene(feed, host, port, max_fps)
    except OSError as e:
        conn.send(("error", f"the live view cannot listen on {host}:{port} ({e.strerror or e}): pass --view-port"))
        feed.close()
        return
    conn.send(("ready", scene.port))
    try:
        while not feed.stop_requested and (parent is None or parent.is_alive()):
            feed.set_clients(scene.clients)
            time.sleep(0.1)
    finally:
        scene.stop()
        feed.close()
