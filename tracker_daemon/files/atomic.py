"""Files written whole or not at all, and output paths checked before a run starts.

Every file the daemon writes (calibration, statistics JSON, BVH) goes through
:func:`write_atomic` (or :class:`AtomicFile` for streamed writes): a temporary file beside the target (same folder, so the
rename stays on one volume, as Windows needs), flushed to disk, then renamed
over the target. A failure at any point removes the temporary file and leaves
the target as it was (recordings keep theirs, visible: ``partial=True``), and a
Ctrl+C during the finish waits until it is done (:class:`DeferSignals`).

:func:`check_output_path` runs when a command starts, so that a typo in
``--stats-json`` is reported at once, not after a ten-minute session.
"""
from __future__ import annotations

import errno
import gzip
import logging
import os
import signal
import tempfile
import threading
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def _read_umask() -> int:
    if not hasattr(os, "fchmod"):
        return 0
    mask = os.umask(0o022)  # read at import, before any thread could create files meanwhile
    os.umask(mask)
    return mask


_UMASK = _read_umask()


class AtomicFile:
    """A file that appears at ``path`` whole on :meth:`commit`, or not at all.

    Writes go to a temporary file beside the target (same folder, so the rename stays on
    one volume, as Windows needs); :meth:`commit` flushes it to disk and renames it over
    the target; :meth:`discard` (or an exception inside ``with``) removes it. This is the
    project's one place that renames a file into place: streaming writers (pose logs,
    recordings) and libraries that write to a file object (torch, numpy, matplotlib) use it.

    ``partial=True`` (recordings): the temporary file has a visible name, ``NAME.XXXXXXXX.partial``, so that
    what a crash leaves is findable, and a :meth:`commit` that fails keeps it (closed) instead of removing it.
    ``buffering=0``: :attr:`file` is the unbuffered raw file (a writer that buffers and truncates itself).
    """

    def __init__(self, path: str | Path, partial: bool = False, buffering: int = -1) -> None:
        self.path = Path(path)
        self.partial = partial
        _check_target(self.path)
        prefix, suffix = (f"{self.path.name}.", ".partial") if partial else (f".{self.path.name}.", ".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(prefix=prefix, suffix=suffix, dir=self.path.parent)
        except OSError as e:  # name the file the user asked for, not our temporary one
            raise OSError(e.errno, e.strerror or str(e), str(self.path)) from None
        self.tmp = self.path.parent / Path(tmp).name  # (mkstemp's is absolute; this one reads like the target)
        self.file = os.fdopen(fd, "wb", buffering=buffering)
        if hasattr(os, "fchmod"):  # POSIX: mkstemp makes it 0600; give it what a plain open() would
            os.fchmod(self.file.fileno(), 0o666 & ~_UMASK)
        self.done = False

    def commit(self) -> Path:
        """Flush, sync and rename over the target. Removes the temporary file on failure (``partial``:
        keeps it, closed). A Ctrl+C meanwhile waits until it is done (:class:`DeferSignals`)."""
        if self.done:
            return self.path
        with DeferSignals(self.path):
            try:
                self.file.flush()
                os.fsync(self.file.fileno())
                self.file.close()
                _check_target(self.path)  # it may have become something else meanwhile
                os.replace(self.tmp, self.path)
            except OSError as e:
                self.give_up()
                if e.filename == str(self.path):
                    raise
                raise OSError(e.errno, e.strerror or str(e), str(self.path)) from None
            except BaseException:
                self.give_up()
                raise
            self.done = True
        return self.path

    def give_up(self) -> None:
        """A finish that failed: the temporary file removed (``partial``: kept, closed)."""
        if self.partial:
            self.keep()
        else:
            self.discard()

    def keep(self) -> Path:
        """Close the temporary file and leave it where it is (not renamed): what a failed finish leaves."""
        self.done = True
        try:
            self.file.close()
        except OSError:
            pass
        return self.tmp

    def discard(self) -> None:
        """Forget what was written; the target stays as it was (idempotent)."""
        self.done = True
        try:
            self.file.close()
        except OSError:
            pass
        try:
            os.unlink(self.tmp)
        except OSError:
            pass

    def __enter__(self):  # the binary file object to write to
        return self.file

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


# The signals that would end a finish half-way (a second Ctrl+C, Ctrl+Break, a kill, the terminal closing).
DEFERRED_SIGNALS = tuple(getattr(signal, n) for n in ("SIGINT", "SIGTERM", "SIGBREAK", "SIGHUP") if hasattr(signal, n))


class DeferSignals:
    """``with DeferSignals(path):`` the signals above are held while a file is finished (a gzip trailer, the
    fsync, the rename), then handed to the handler that was in place: an impatient second Ctrl+C no longer
    interrupts the finish and loses the file; it takes effect once the file is safe. Main thread only (Python
    runs signal handlers there); elsewhere a no-op. Nests."""

    def __init__(self, path: str | Path = "") -> None:
        self.path = path
        self._old: dict[int, Any] = {}
        self._held: list[int] = []

    def _hold(self, signum: int, _frame: Any) -> None:
        if not self._held and getattr(self._old.get(signum), "__func__", None) is not DeferSignals._hold:
            log.warning("finishing %s first (a moment)", self.path)  # (said once, by the outermost)
        self._held.append(signum)

    def __enter__(self) -> "DeferSignals":
        if threading.current_thread() is threading.main_thread():
            for s in DEFERRED_SIGNALS:
                if signal.getsignal(s) is None:  # a handler set from C (an embedding program): not ours to hold
                    continue
                try:
                    self._old[s] = signal.signal(s, self._hold)
                except (ValueError, OSError):
                    pass
        return self

    def __exit__(self, *exc: Any) -> None:
        for s, h in self._old.items():
            try:
                signal.signal(s, h)
            except (ValueError, OSError, TypeError):  # (None: a handler not set from Python)
                pass
        held, self._held = self._held, []
        old_handlers, self._old = self._old, {}
        for s in dict.fromkeys(held):  # each signal once, to the handler it was meant for
            old = old_handlers.get(s)
            if callable(old):
                try:
                    old(s, None)
                except KeyboardInterrupt:
                    if exc and exc[0] is not None:  # the finish failed: that error, not "stop now", goes up
                        continue
                    raise
            elif old == signal.SIG_DFL:
                signal.raise_signal(s)


def _check_target(path: Path) -> None:
    """Only regular files are replaced: never a folder, a device node, a pipe or a socket."""
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))
    if path.exists() and not path.is_file():
        raise OSError(errno.EINVAL, "is not a regular file (a device, pipe or socket): not replaced", str(path))


def write_atomic(path: str | Path, data: bytes | str, gzip_level: int | None = None) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` atomically; gzip it when ``gzip_level`` is given."""
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    if gzip_level is not None:
        raw = gzip.compress(raw, compresslevel=gzip_level, mtime=0)
    out = AtomicFile(path)
    with out as f:
        f.write(raw)
    return out.path


def check_output_path(path: str | Path, what: str) -> str | None:
    """Why ``path`` cannot be written as a file (one line naming ``what``, e.g. the flag), or None.

    Leaves no file behind (on Windows it makes one and removes it: :func:`can_create_in`); a missing parent
    folder is fine when it can be created (``write_atomic`` creates it), so the check walks up to the first
    folder that exists."""
    p = Path(path)
    if p.is_dir():
        return f"{what} {p}: is a folder, not a file"
    if p.exists() and not p.is_file():
        return f"{what} {p}: is not a regular file (a device, pipe or socket)"
    parent = p.parent
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        return f"{what} {p}: {parent} is a file, not a folder"
    if parent.exists() and not can_create_in(parent):
        return f"{what} {p}: cannot write in {parent} (permission denied)"
    return None


def can_create_in(folder: Path) -> bool:
    """Whether a file can be created in ``folder``. On Windows ``os.access`` answers True for every folder
    (it reads only the read-only attribute), so a file is made there and removed at once; elsewhere the
    permission bits (``os.access``) answer."""
    if os.name != "nt":
        return os.access(folder, os.W_OK)
    return _probe(folder)


def _probe(folder: Path) -> bool:
    try:
        with tempfile.TemporaryFile(dir=folder):
            return True
    except OSError:
        return False
