"""Only pages this viewer served may open its WebSocket.

Browsers let any web page open a WebSocket to ``127.0.0.1``; without a check,
a page the user has open elsewhere could read and drive a local viewer. On
each upgrade the ``Host`` header must name this server (an IP address,
``localhost`` or this machine's name, on the served port: a DNS-rebinding
name fails), and a browser's ``Origin`` must be that same host. Clients that
send no ``Origin`` are not browsers and are let through. ``--allow-origin``
adds origins (a reverse proxy's), or ``*`` for any.

viser 1.1.1 has no public hook on the handshake, so :func:`guard_origins`
puts a check first among its WebSocket server's connect callbacks, which run
after the handshake and before the server sends or reads a single message;
a refused client is closed (1008) there. Without those internals the viewer
refuses to start unless ``--allow-origin '*'`` is given.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
from collections.abc import Sequence
from urllib.parse import urlsplit

from web.errors import ViewerError

log = logging.getLogger(__name__)

ANY_ORIGIN = "*"


class OriginRefused(Exception):
    """A WebSocket client whose Origin or Host is not this server's."""


def _split_host(value: str) -> tuple[str, int | None]:
    parts = urlsplit(f"//{value}")
    try:
        return (parts.hostname or "").lower(), parts.port
    except ValueError:  # a port that is not a number
        return (parts.hostname or "").lower(), -1


def own_names() -> set[str]:
    """Names (besides IP addresses) a browser may use for this machine."""
    names = {"localhost"}
    for n in (socket.gethostname(), socket.getfqdn()):
        if n:
            names.add(n.lower())
    return names


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def refusal(host: str | None, origin: str | None, *, port: int,
            allow: Sequence[str] = (), names: set[str] | None = None) -> str | None:
    """Why a WebSocket upgrade with these headers is refused, or None to accept it."""
    if ANY_ORIGIN in allow or (origin is not None and origin.rstrip("/") in
                               {a.rstrip("/") for a in allow}):
        return None
    if not host:
        return "no Host header"
    name, p = _split_host(host)
    if p is None:
        p = 80
    if p != port or not (_is_ip(name) or name in (names or own_names())):
        return f"Host {host!r} is not this viewer (port {port})"
    if origin is None:
        return None
    o = urlsplit(origin)
    if o.scheme != "http" or (o.netloc or "").lower() != host.lower():
        return f"Origin {origin!r} is not this viewer's page (http://{host})"
    return None


def guard_origins(server, *, allow: Sequence[str] = ()) -> None:
    """Refuse WebSocket clients of the viser ``server`` that :func:`refusal` refuses."""
    if ANY_ORIGIN in allow:
        return
    ws = getattr(server, "_websock_server", None)
    callbacks = getattr(ws, "_client_connect_cb", None)
    live = getattr(ws, "_live_connections", None)
    if not isinstance(callbacks, list) or not isinstance(live, dict):
        raise ViewerError("this viser version offers no way to check a browser's Origin; pass "
                          "--allow-origin '*' to serve without that check")
    names = own_names()
    _quiet_refusals()

    async def check(conn) -> None:
        raw = live.get(conn.client_id)
        request = getattr(raw, "request", None)
        headers = request.headers if request is not None else {}
        why = refusal(headers.get("Host"), headers.get("Origin"), port=server.get_port(),
                      allow=allow, names=names)
        if why is None:
            return
        log.warning("refused a viewer connection: %s (haul view --allow-origin adds origins)",
                    why)
        live.pop(conn.client_id, None)
        getattr(ws, "_client_state_from_id", {}).pop(conn.client_id, None)
        await raw.close(1008, "origin not allowed")
        # Raising ends viser's handler here: no later callback runs, and no
        # message is sent to or read from this client.
        raise OriginRefused(why)

    callbacks.insert(0, check)


class _DropRefusals(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, OriginRefused)


def _quiet_refusals() -> None:
    # websockets logs a handler's exception with its traceback; a refusal
    # was already logged as one line.
    lg = logging.getLogger("websockets.server")
    if not any(isinstance(f, _DropRefusals) for f in lg.filters):
        lg.addFilter(_DropRefusals())
