"""One sender per destination: a lock file per OSC destination, held while a daemon streams to it.

Two daemons streaming to the same port (a second `run` left in another window) interleave
their frames at the receiver, which then sees time go backwards hundreds of times a second.
UDP cannot tell a sender that another one is there, so each daemon holds an OS lock on a
small file named after the destination, in the temporary folder; a second daemon that cannot
take it warns once. The OS releases the lock when a process ends, however it ends, so a
crashed daemon never leaves a stale lock. Nothing is opened on the network.
"""
from __future__ import annotations

import logging
import re
import sys
import tempfile
from pathlib import Path
from typing import IO

log = logging.getLogger(__name__)


def lock_folder() -> Path:
    return Path(tempfile.gettempdir()) / "sparseposer-daemon"


class DestinationLock:
    """Held while streaming to ``destination`` ("host:port"); ``held`` False: another daemon has it."""

    def __init__(self, destination: str, folder: Path | None = None) -> None:
        self.destination = destination
        name = re.sub(r"[^A-Za-z0-9._-]", "_", destination) + ".lock"
        self.path = (folder or lock_folder()) / name
        self._f: IO[bytes] | None = None
        self.held = False

    def acquire(self) -> bool:
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            f = open(self.path, "a+b")  # noqa: SIM115 - kept open while the lock is held
        except OSError as e:  # a read-only temp folder: no check, no harm
            log.debug("cannot open %s (%s): not checking for another sender", self.path, e)
            return True
        try:
            _lock(f)
        except OSError:
            f.close()
            self.held = False
            return False
        self._f = f
        self.held = True
        return True

    def release(self) -> None:
        if self._f is not None:
            try:
                _unlock(self._f)
            except OSError:
                pass
            self._f.close()
            self._f = None
        self.held = False


def claim_destinations(destinations: list[str], folder: Path | None = None) -> list[DestinationLock]:
    """Take a lock for each destination (in ``folder``, default :func:`lock_folder`); warn once for each
    that another daemon streams to."""
    locks = []
    for dest in dict.fromkeys(d for d in destinations if d):
        lock = DestinationLock(dest, folder=folder)
        if lock.acquire():
            locks.append(lock)
        else:
            log.warning("another sparseposer-daemon is already streaming to %s: the receiver will get both "
                        "streams interleaved; stop the other one, or send to another port", dest)
    return locks


if sys.platform == "win32":
    import msvcrt

    def _lock(f: IO[bytes]) -> None:
        f.seek(0)
        msvcrt.locking(f.fileno(), msvcrt.LK_NBLCK, 1)  # type: ignore[attr-defined]

    def _unlock(f: IO[bytes]) -> None:
        f.seek(0)
        msvcrt.locking(f.fileno(), msvcrt.LK_UNLCK, 1)  # type: ignore[attr-defined]
else:
    import fcntl

    def _lock(f: IO[bytes]) -> None:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)

    def _unlock(f: IO[bytes]) -> None:
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)

