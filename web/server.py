"""The viser server a haul viewer serves on: started quietly, Origin-guarded, and its URL."""

from __future__ import annotations

import contextlib
import io
import logging
from collections.abc import Sequence


def open_server(*, host: str, port: int, allow_origins: Sequence[str] = ()):
    """A ``viser.ViserServer`` on ``host:port`` whose WebSocket refuses foreign
    origins (``web.origin``); viser's banner is kept off stdout (haul prints the URL)."""
    import viser

    from web.origin import guard_origins

    logging.getLogger("websockets").setLevel(logging.WARNING)
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host=host, port=port, verbose=False)
    try:
        guard_origins(server, allow=allow_origins)
    except BaseException:
        server.stop()
        raise
    return server


def server_url(server) -> str:
    """The address a browser on this machine (or, bound to all interfaces, another
    machine) opens."""
    host = server.get_host()
    if host in ("0.0.0.0", "::", ""):
        import socket

        host = socket.gethostname()
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{int(server.get_port())}"


class Served:
    """What a haul viewer has of its viser server (``self.server``): port, URL and a
    stop that keeps viser's "Server stopped" off stdout."""

    server: object

    @property
    def port(self) -> int:
        return int(self.server.get_port())

    @property
    def url(self) -> str:
        return server_url(self.server)

    def stop_server(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()
