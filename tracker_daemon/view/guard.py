"""What the live view's server answers, before viser sees a request (the view process only).

Listening on 127.0.0.1 keeps other machines out, not other web pages: any site open in the user's
browser may open a websocket to ``ws://127.0.0.1:8080`` (browsers do not apply the same-origin
rule to websockets) and read the body stream, or, through a DNS name that resolves to 127.0.0.1
(DNS rebinding), fetch the view's pages as its own. So:

* the ``Host`` a request names must be an IP address or ``localhost``: a DNS name is a rebinding;
* a websocket's ``Origin`` (browsers always send one) must be the page's own: this server's address;
* a page path must not hold a drive (``C:``) or a backslash: viser joins the path onto its client
  folder with pathlib, and on Windows ``folder / "C:/Windows/win.ini"`` is ``C:/Windows/win.ini``.

:func:`install` wraps ``websockets.asyncio.server.serve`` (which viser calls) so that every server the
process starts checks requests with :func:`refusal` first.
"""
from __future__ import annotations

import http
import ipaddress
import logging
import urllib.parse
from typing import Any

log = logging.getLogger(__name__)


def _host_name(authority: str) -> str | None:
    """The host of a ``host[:port]`` (IPv6 in brackets), lower case; None when it is not one."""
    parts = urllib.parse.urlsplit("//" + authority.strip())
    try:
        parts.port  # noqa: B018 (a port that is not a number raises)
    except ValueError:
        return None
    return (parts.hostname or "").lower() or None


def _is_ip_or_localhost(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def refusal(path: str, headers: Any) -> str | None:
    """Why a request is refused (a short reason), or None to let viser answer it. ``headers``: a
    mapping with ``get`` (websockets' ``Headers``)."""
    host_header = headers.get("Host") or ""
    host = _host_name(host_header)
    if host is None or not _is_ip_or_localhost(host):
        return f"Host {host_header[:60]!r} is not an address of this machine"
    if (headers.get("Upgrade") or "").lower() == "websocket":
        origin = headers.get("Origin")
        if origin is not None:  # (a browser's: one of its pages, from this server, or another site's)
            o = urllib.parse.urlsplit(origin)
            if o.scheme not in ("http", "https") or o.netloc.lower() != host_header.strip().lower():
                return f"websocket from the page of another site ({origin[:60]!r})"
        return None
    target = urllib.parse.unquote(path.partition("?")[0])
    if ":" in target or "\\" in target or "\x00" in target:
        return "not a page of the view"
    return None


def guarded(process_request):
    """``process_request`` (viser's file server, or None) behind :func:`refusal`."""
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    def check(connection, request):
        why = refusal(request.path, request.headers)
        if why is not None:
            log.debug("live view: refused %s (%s)", request.path[:80], why)
            status = http.HTTPStatus.FORBIDDEN if "websocket" in why or "Host" in why else http.HTTPStatus.NOT_FOUND
            return Response(status, status.phrase, Headers({"Content-Length": "0"}), b"")
        return process_request(connection, request) if process_request is not None else None

    return check


def install() -> None:
    """Make every websockets server this process starts check its requests first (idempotent)."""
    import websockets.asyncio.server as ws_server

    serve = ws_server.serve
    if getattr(serve, "_sparseposer_guard", False):
        return

    def guarded_serve(*args: Any, process_request=None, **kwargs: Any):
        return serve(*args, process_request=guarded(process_request), **kwargs)

    guarded_serve._sparseposer_guard = True  # type: ignore[attr-defined]
    ws_server.serve = guarded_serve
