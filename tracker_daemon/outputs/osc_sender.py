"""Shared OSC-over-UDP sending for the outputs: one bundle per frame, never raises.

Wire format: OSC 1.0 (https://opensoundcontrol.stanford.edu/spec-1_0.html), the
same bytes python-osc's ``OscMessageBuilder``/``OscBundleBuilder`` produce
(``tests/test_osc_encoding.py`` checks byte equality and decodes everything with
python-osc's ``OscBundle``/``OscMessage``). The encoder is written out here
because python-osc's builders re-parse every datagram they build: about 1.1 ms
for one VMC frame (24 messages) on these machines, against ~0.05 ms here, on a
60 Hz loop whose whole tick budget is 5 ms.

Every argument carries an explicit OSC type tag (``"f"`` float32, ``"i"`` int32,
``"s"`` string): a value is never typed by guessing from its Python type, so a
numpy float stays ``f`` and a count stays ``i``.

Network trouble (nothing listening -> ICMP port unreachable -> ECONNREFUSED on
the next send of a connected UDP socket; a host that does not resolve; no
route; a full send buffer) is counted, logged ONCE as a warning, and never
raised. After ``rearm_after_s`` seconds without errors the destination is
declared reachable again (logged once at INFO) and a later outage is reported
again, once.
"""
from __future__ import annotations

import logging
import math
import re
import socket
import struct
import threading
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from tracker_daemon.outputs.base import BodyFrame

log = logging.getLogger(__name__)

# OSC time tag 1 = "immediately" (python-osc: osc_types.IMMEDIATELY).
IMMEDIATELY = 1
_BUNDLE_HEAD = b"#bundle\x00"
_RETRY_RESOLVE_S = 5.0

OscArg = tuple[str, Any]  # (type tag, value)


class NonFiniteError(ValueError):
    """A float argument is NaN, infinite or beyond float32: it must not be sent."""


def _osc_string(s: str) -> bytes:
    b = s.encode("utf-8") + b"\x00"
    return b + b"\x00" * (-len(b) % 4)


@lru_cache(maxsize=512)
def _header(address: str, tags: str) -> bytes:
    if not address.startswith("/"):
        raise ValueError(f"OSC address must start with '/': {address!r}")
    return _osc_string(address) + _osc_string("," + tags)


def encode_message(address: str, args: Sequence[OscArg] = ()) -> bytes:
    """One OSC message. ``args`` are (tag, value) pairs with tag in f, i, s.

    Raises ValueError for an unknown tag and :class:`NonFiniteError` for a
    non-finite float or one beyond float32 (OSC floats are 32-bit; NaN must
    never reach the wire)."""
    tags = "".join(t for t, _ in args)
    out = [_header(address, tags)]
    for tag, value in args:
        if tag == "f":
            v = float(value)
            if not math.isfinite(v):
                raise NonFiniteError(f"{address}: non-finite float argument {v!r}")
            try:
                out.append(struct.pack(">f", v))
            except OverflowError:
                raise NonFiniteError(f"{address}: float argument {v!r} exceeds float32") from None
        elif tag == "i":
            out.append(struct.pack(">i", int(value)))
        elif tag == "s":
            out.append(_osc_string(str(value)))
        else:
            raise ValueError(f"{address}: unsupported OSC type tag {tag!r}")
    return b"".join(out)


@lru_cache(maxsize=1024)
def _float_prefix(address: str, n: int, leading_string: str | None) -> tuple[bytes, struct.Struct]:
    tags = ("s" if leading_string is not None else "") + "f" * n
    head = _header(address, tags)
    if leading_string is not None:
        head += _osc_string(leading_string)
    return head, struct.Struct(f">{n}f")


def encode_floats(address: str, values: Sequence[float], leading_string: str | None = None) -> bytes:
    """Fast path for the common shape ``[s] f f f ...`` (VMC transforms, VRChat vectors).

    The caller has checked the values are finite in float32 (:func:`all_finite_f32`)."""
    head, packer = _float_prefix(address, len(values), leading_string)
    return head + packer.pack(*values)


def encode_bundle(messages: Iterable[bytes], timetag: int = IMMEDIATELY) -> bytes:
    """An OSC bundle of already-encoded messages (each prefixed by its int32 size)."""
    parts = [_BUNDLE_HEAD, struct.pack(">Q", timetag)]
    for m in messages:
        parts.append(struct.pack(">i", len(m)))
        parts.append(m)
    return b"".join(parts)


class FloatBundle:
    """One bundle whose layout never changes: each message's address, type tags and leading string are
    fixed and only its float arguments are new each frame (a VMC or VRChat frame). The datagram is
    built once with the encoders above; :meth:`pack` writes the frame's floats into it as big-endian
    float32 in one numpy step (~2 us against ~15 us for 24 messages one by one, and ~6 us for one
    ``struct`` pack of the whole bundle). numpy's float64 -> float32 is C's conversion, the same as
    struct's ``>f``: the bytes are :func:`encode_bundle` 's (``tests/test_tick_parity.py``).

    ``messages``: ``(address, number of floats, leading string or None)``, or an encoded message
    that stays as it is (VMC's ``/VMC/Ext/OK``)."""

    def __init__(self, messages: Sequence[tuple[str, int, str | None] | bytes], timetag: int = IMMEDIATELY) -> None:
        encoded, at = [], []
        offset = 16 + 4  # the bundle's head, then each message's size
        for m in messages:
            if isinstance(m, bytes):
                msg, n = m, 0
            else:
                address, n, leading = m
                msg = encode_floats(address, [0.0] * n, leading_string=leading)
            start = offset + len(msg) - 4 * n  # the floats end each message
            at.extend(range(start, start + 4 * n))
            encoded.append(msg)
            offset += len(msg) + 4
        self._buf = np.frombuffer(encode_bundle(encoded, timetag), dtype=np.uint8).copy()
        self._at = np.array(at, dtype=np.intp)
        self.n_floats = len(at) // 4

    def pack(self, values: Any) -> bytes:
        """The datagram with ``values`` (``n_floats`` of them, in message order), which the caller has
        checked are finite in float32 (:func:`all_finite_f32`)."""
        v = np.asarray(values, dtype=float).reshape(-1)
        if v.size != self.n_floats:
            raise ValueError(f"this bundle carries {self.n_floats} floats, got {v.size}")
        self._buf[self._at] = v.astype(">f4").view(np.uint8)
        return self._buf.tobytes()


@dataclass
class OutputStats:
    """Counters every OSC output keeps (the daemon prints them at shutdown)."""

    frames_in: int = 0
    frames_sent: int = 0
    frames_dropped_nonfinite: int = 0
    send_errors: int = 0
    bytes_sent: int = 0
    last_error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def host_name_problem(host: str) -> str | None:
    """Why ``host`` cannot be resolved at all (say, an empty or 64+ character label), or None.
    The same check getaddrinfo's IDNA step makes, without a lookup."""
    host = str(host)
    odd = next((c for c in host if c.isspace() or c in _NOT_IN_HOSTS), None)
    if odd is not None:
        return f"{odd!r} cannot be in a host name or an address"
    if _DOTTED_QUAD.fullmatch(host) and any(int(n) > 255 for n in host.split(".")):
        return "not an IPv4 address (each of its four numbers is 0 to 255)"
    try:
        host.encode("idna")
    except UnicodeError as e:
        return str(e)
    return None


# ASCII punctuation that no host name, IPv4 or IPv6 address (with its %zone) holds
_NOT_IN_HOSTS = frozenset('!"#$&\'()*+,/;<=>?@\\^`{|}~')
_DOTTED_QUAD = re.compile(r"\d+\.\d+\.\d+\.\d+")


class OSCSender:
    """A UDP socket to one OSC destination that never raises for network trouble.

    The socket is connected (UDP ``connect`` sends nothing; it only fixes the
    peer) so the OS reports an ICMP "port unreachable" as ECONNREFUSED on a
    later send (Linux, macOS; Windows reports WSAECONNRESET) instead of
    dropping it silently: that is how "VRChat is not running" is noticed.
    The socket is non-blocking: a full send buffer drops the frame rather than
    stalling the tracking loop.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        name: str = "osc",
        stats: OutputStats | None = None,
        rearm_after_s: float = 10.0,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if not isinstance(port, int) or not 0 < port < 65536:
            raise ValueError(f"{name}: OSC port must be an integer in 1..65535, got {port!r}")
        self.host = str(host)
        problem = host_name_problem(self.host)
        if problem:
            raise ValueError(f"{name}: host {self.host!r} is not a valid host name ({problem})")
        self.port = port
        self.name = name
        self.stats = stats if stats is not None else OutputStats()
        self.rearm_after_s = float(rearm_after_s)
        self._clock = clock
        self._sock: socket.socket | None = None
        self._next_resolve = 0.0
        self._reported = False
        self._last_error_t = -math.inf
        self._closed = False
        self._retry: threading.Thread | None = None
        self._open()

    @property
    def destination(self) -> str:
        return f"{self.host}:{self.port}"

    def _open(self) -> None:
        self._next_resolve = self._clock() + _RETRY_RESOLVE_S
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_DGRAM)
            # Prefer IPv4: VRChat and VMC receivers listen on IPv4, and Windows resolves localhost to ::1 first.
            infos.sort(key=lambda i: i[0] != socket.AF_INET)
            af, socktype, proto, _, sa = infos[0]
            sock = socket.socket(af, socktype, proto)
            try:
                sock.setblocking(False)
                sock.connect(sa)
            except OSError:
                sock.close()
                raise
        except OSError as e:  # socket.gaierror is an OSError
            self._error(e)
            return
        self._sock = sock

    def _error(self, e: BaseException) -> None:
        self.stats.send_errors += 1
        self.stats.last_error = f"{type(e).__name__}: {e}"
        self._last_error_t = self._clock()
        if not self._reported:
            self._reported = True
            hint = ""
            if isinstance(e, (ConnectionRefusedError, ConnectionResetError)):
                hint = " (nothing is listening there: is the receiving application running?)"
            elif isinstance(e, socket.gaierror):
                hint = " (the host name does not resolve)"
            elif isinstance(e, BlockingIOError):
                hint = " (send buffer full: frames are being dropped)"
            log.warning(
                "%s: cannot send to %s: %s%s; will keep trying and report this only once",
                self.name, self.destination, e, hint,
            )

    def send(self, datagram: bytes) -> bool:
        """Send one datagram (one bundle). True if the OS accepted it. Never raises."""
        if self._closed:
            return False
        if self._sock is None:
            # Retry in the background: resolving a host name can block for seconds,
            # and this runs in the 60 Hz loop.
            if self._clock() >= self._next_resolve and (self._retry is None or not self._retry.is_alive()):
                self._next_resolve = self._clock() + _RETRY_RESOLVE_S
                self._retry = threading.Thread(target=self._open, name=f"{self.name}-resolve", daemon=True)
                self._retry.start()
            self.stats.send_errors += 1
            return False
        try:
            n = self._sock.send(datagram)
        except OSError as e:
            self._error(e)
            return False
        except Exception as e:  # never let the tracking loop die on an output
            self._error(e)
            return False
        self.stats.bytes_sent += n
        if self._reported and self._clock() - self._last_error_t >= self.rearm_after_s:
            self._reported = False
            log.info("%s: %s reachable again (no send errors for %.0f s)",
                     self.name, self.destination, self.rearm_after_s)
        return True

    def close(self) -> None:
        self._closed = True
        if self._sock is not None:
            try:
                self._sock.close()
            except OSError:
                pass
            self._sock = None


_F32_MAX = float(np.finfo(np.float32).max)


def all_finite_f32(values: Any) -> bool:
    """True if every value is finite and representable as an OSC float32."""
    a = np.asarray(values, dtype=float)
    return a.size == 0 or bool(np.abs(a).max() <= _F32_MAX)  # (NaN: the max is NaN, not <=)


class OSCOutput:
    """Base of the OSC outputs: NaN guard, counters, one bundle per frame.

    Subclasses implement :meth:`encode` (frame -> one bundle datagram) and
    ``set_state`` (the rest of :class:`~tracker_daemon.outputs.base.Output` is here). A frame
    whose values are not all finite float32 never reaches the wire: it is
    dropped, counted in ``stats.frames_dropped_nonfinite`` and reported once.
    """

    kind = "osc"

    def __init__(self, host: str, port: int, *, name: str | None = None, rearm_after_s: float = 10.0) -> None:
        self.name = name or self.kind
        self.stats = OutputStats()
        self.sender = OSCSender(host, port, name=self.name, stats=self.stats, rearm_after_s=rearm_after_s)
        self._nonfinite_reported = False

    @property
    def host(self) -> str:
        return self.sender.host

    @property
    def port(self) -> int:
        return self.sender.port

    @property
    def destination(self) -> str:
        """Where it sends: "host:port"."""
        return self.sender.destination

    def encode(self, frame: BodyFrame) -> bytes | None:  # pragma: no cover - abstract
        """One bundle for ``frame``, or None if the frame has non-finite values."""
        raise NotImplementedError

    @staticmethod
    def frame_is_finite(frame: BodyFrame) -> bool:
        """Every number in the frame is finite (pose, offsets, time, head fields): BodyFrame.numbers_finite."""
        return frame.numbers_finite()

    def _drop_nonfinite(self, frame: BodyFrame) -> None:
        self.stats.frames_dropped_nonfinite += 1
        if not self._nonfinite_reported:
            self._nonfinite_reported = True
            log.warning("%s: dropping a frame with non-finite values (t=%s); "
                        "such frames are never sent, this is reported once",
                        self.name, frame.t)

    def send(self, frame: BodyFrame) -> None:
        self.stats.frames_in += 1
        try:
            datagram = self.encode(frame)
        except NonFiniteError as e:  # encode_message refuses non-finite/overflowing floats
            log.debug("%s: %s", self.name, e)
            datagram = None
        if datagram is None:
            self._drop_nonfinite(frame)
            return
        if self.sender.send(datagram):
            self.stats.frames_sent += 1

    def close(self) -> None:
        self.sender.close()

    def __enter__(self) -> "OSCOutput":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
