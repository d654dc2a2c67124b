"""The live view as the daemon sees it: an :class:`~tracker_daemon.outputs.base.Output` whose
``send`` and tick callback only copy arrays into the feed (the drawing is another thread's)."""
from __future__ import annotations

import importlib.util
import logging
import multiprocessing
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from tracker_daemon.outputs.base import BodyFrame
from tracker_daemon.tracking.sensors import N_SENSORS, SENSORS
from tracker_daemon.view.feed import ViewFeed

log = logging.getLogger(__name__)


class ViewError(ValueError):
    """The live view cannot start (viser missing, the port taken); ``str`` is one line."""


@dataclass
class ViewStats:
    frames_in: int = 0  # ticks handed to the view
    frames_shown: int = 0  # drawn (the rest were dropped: the view draws at most 30 a second)
    clients: int = 0  # browsers connected at the end

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _serve(*args: Any) -> None:
    """The view process's entry: viser is imported there only, never in the daemon's process."""
    from tracker_daemon.view.scene import serve

    serve(*args)


class LiveView:
    """Serves the live 3D view on ``http://host:port`` (127.0.0.1 by default), drawn by a process of
    its own; the loop's part is a copy into shared memory."""

    name = "view"
    destination = None  # it listens; it sends nothing over the network by itself

    def __init__(self, host: str = "127.0.0.1", port: int = 8080, max_fps: float = 30.0) -> None:
        self.host, self.port = host, int(port)
        self.max_fps = float(max_fps)
        self.feed = ViewFeed()
        self._stats = ViewStats()
        self._serials: tuple[str, ...] = ("",) * N_SENSORS
        self._daemon: Any = None
        self._proc: Any = None
        self._states: tuple[str, ...] = ("missing",) * N_SENSORS
        self._last_frame: BodyFrame | None = None

    # -- life cycle
    def start(self, timeout_s: float = 60.0) -> None:
        """Start the drawing process and wait until its server listens."""
        try:
            missing = importlib.util.find_spec("viser") is None
        except (ValueError, ImportError):
            missing = True
        if missing:
            self.feed.close()
            raise ViewError("the live view needs viser: pip install 'sparseposer-daemon[view]'")
        ctx = multiprocessing.get_context("spawn")  # the same on every platform (Windows has only spawn)
        here, there = ctx.Pipe(duplex=False)
        self._proc = ctx.Process(target=_serve, args=(self.feed.name, self.host, self.port, self.max_fps, there),
                                 name="sparseposer-view", daemon=True)
        self._proc.start()
        there.close()
        if not here.poll(timeout_s):
            self._stop_process()
            self.feed.close()
            raise ViewError(f"the live view did not start within {timeout_s:.0f} s")
        try:
            kind, value = here.recv()
        except EOFError:
            kind, value = "error", "the live view's process ended while starting"
        here.close()
        if kind != "ready":
            self._stop_process()
            self.feed.close()
            raise ViewError(str(value))
        asked, self.port = self.port, int(value)
        if self.port != asked:  # viser moves on from a taken (or privileged) port: say where, even when quiet
            log.warning("the live view's port %d was taken: it is on %s instead", asked, self.url)
        else:
            log.info("live view on %s", self.url)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def attach(self, daemon: Any) -> None:
        """Know the devices by the daemon's calibration (serials) and read its tracking states."""
        self._daemon = daemon
        self._serials = tuple(daemon.calibration.serials_in_sensor_order())

    def tick_callback(self, then: Callable[[Any], None] | None = None) -> Callable[[Any], None]:
        """The daemon's ``on_tick``: feed the view, then call ``then`` (a callback already there)."""
        def on_tick(res: Any) -> None:
            self.on_tick(res)
            if then is not None:
                then(res)
        return on_tick

    # -- the Output protocol
    @property
    def stats(self) -> ViewStats:
        if self._proc is not None:
            self._stats.frames_shown = self.feed.shown
            self._stats.clients = self.feed.clients
        return self._stats

    def send(self, frame: BodyFrame) -> None:
        self._last_frame = frame  # the tick callback, right after, publishes it with the devices

    def set_state(self, *, tracking: bool) -> None:
        """Nothing to do: each device's own state is shown (from the daemon's tracking)."""

    def close(self) -> None:
        if self._proc is not None:
            self.stats  # the last counts, before the feed goes
            self._stop_process()
            self.feed.close()

    def _stop_process(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        self.feed.request_stop()
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(timeout=2.0)

    # -- per tick (the loop's thread: copies only)
    def on_tick(self, res: Any) -> None:
        frame = res.frame if res.frame is not None else self._last_frame
        if frame is None:
            return
        if self._proc is None:
            return
        self._stats.frames_in += 1
        devices = np.full((N_SENSORS, 3, 4), np.nan)
        valid = np.zeros(N_SENSORS, dtype=bool)
        by_serial = {d.serial: d for d in res.sample.devices}
        for k, serial in enumerate(self._serials):
            d = by_serial.get(serial) if serial else None
            if d is None and SENSORS[k].device_class == "HMD":  # the headset is found by its class
                d = next((x for x in res.sample.devices if x.device_class == "HMD"), None)
            if d is not None:
                devices[k] = d.matrix
                valid[k] = bool(d.ok)
        if self._daemon is not None:
            summary = self._daemon.tracking.summary()
            self._states = tuple(summary.get(s.short_name, "missing") for s in SENSORS)
        self.feed.put(res.sample.t, np.array(frame.world_positions, dtype=float), devices, valid, self._states)
