"""``haul view DIR``: the viewer's subcommand.

``register`` only adds the parser; viser, MuJoCo meshes and pyarrow are
imported inside the handler, so other ``haul`` subcommands never pay for them.
"""

from __future__ import annotations

import argparse
import logging
import signal
import socket
import threading
import time

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    """Add ``view`` to ``haul``'s subcommands."""
    v = subparsers.add_parser("view", help="browse a dataset in the browser (viser)")
    v.add_argument("dir", nargs="?",
                   help="dataset folder (LeRobot v3.0, written by haul generate)")
    v.add_argument("--object", metavar="BUILD_DIR",
                   help="instead of a dataset: an object build held by the standing robot, "
                   "with its grasp frames, carry pose and grasp plan")
    v.add_argument("--host", default="127.0.0.1",
                   help="address to bind (default loopback only; 0.0.0.0 for all interfaces)")
    v.add_argument("--port", type=int, default=8080,
                   help="port to serve on; a busy port moves to the next free one")
    v.add_argument("--episode", type=int, default=0, help="episode shown first")
    v.add_argument("--compare", metavar="DIR2",
                   help="a second dataset of the same reference, drawn as a ghost")
    v.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="let pages from ORIGIN (e.g. https://proxy.example) open the viewer's "
                   "WebSocket besides its own page; '*' for any (off by default: other web "
                   "pages in your browser could otherwise read and drive the viewer)")
    v.set_defaults(func=run)


def check_host(host: str) -> None:
    """Refuse a host this machine cannot bind, before viser tries (it would
    retry forever on an unresolvable name)."""
    from web.errors import ViewerError

    try:
        infos = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
    except OSError as exc:
        raise ViewerError(f"--host {host!r} does not resolve ({exc.strerror or exc}); use "
                          "127.0.0.1 (this machine only) or 0.0.0.0 (all interfaces)") from None
    family, _, _, _, addr = infos[0]
    with socket.socket(family, socket.SOCK_STREAM) as s:
        try:
            s.bind((addr[0], 0))
        except OSError:
            raise ViewerError(f"--host {host!r} is not an address of this machine; use "
                              "127.0.0.1 (this machine only) or 0.0.0.0 (all interfaces)") from None


def run(args: argparse.Namespace, *, ready=None) -> int:
    """Open the datasets, start the server, print its URL and serve until
    interrupted. ``ready(viewer)`` (tests) is called once the first frame is up
    and ends the run when it returns True."""
    from web.episode_store import EpisodeStore
    from web.errors import ViewerError

    t0 = time.perf_counter()
    if not 0 <= args.port <= 65535:
        raise ViewerError(f"--port {args.port} is not a TCP port (0..65535)")
    build_dir = getattr(args, "object", None)
    if (args.dir is None) == (build_dir is None):
        raise ViewerError("haul view takes a dataset folder or --object BUILD_DIR (one of them)")
    if build_dir is not None:
        return _run_build_view(args, ready=ready)
    store = EpisodeStore(args.dir)
    store.check_index(args.episode)
    compare = EpisodeStore(args.compare) if args.compare else None
    if compare is not None and len(compare) != len(store):
        log.warning("%s has %d episodes and %s has %d; episodes pair by index", store.name,
                    len(store), compare.name, len(compare))
    check_host(args.host)
    from web.app import Viewer

    viewer = Viewer(store, compare=compare, host=args.host, port=args.port,
                    episode=args.episode, allow_origins=getattr(args, "allow_origin", []))
    elapsed = time.perf_counter() - t0
    lines = []
    if args.port and viewer.port != args.port:
        lines.append(f"port {args.port} is busy; serving on port {viewer.port} instead")
    lines.append(f"{store.name} ({len(store)} episodes) at {viewer.url} "
                 f"(first frame ready in {elapsed:.1f} s; Ctrl-C to stop)")
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        lines.append(f"bound to {args.host}: reachable from other machines")
    return _serve(viewer, ready, lines)


def _serve(viewer, ready, lines: list[str]) -> int:
    """Print ``lines``, then serve until interrupted, or until ``ready(viewer)`` (tests)
    returns True; the viewer is closed either way."""
    _stop_on_sigterm()
    try:
        for line in lines:
            print(f"haul view: {line}", flush=True)
        while not (ready is not None and ready(viewer)):
            time.sleep(0.2)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return 0


def _run_build_view(args: argparse.Namespace, *, ready=None) -> int:
    check_host(args.host)
    from web.build_view import BuildViewer

    viewer = BuildViewer(args.object, host=args.host, port=args.port,
                         allow_origins=getattr(args, "allow_origin", []))
    return _serve(viewer, ready,
                  [f"{viewer.build.name} held in its carry pose at {viewer.url} (Ctrl-C to stop)"])


def _stop_on_sigterm() -> None:
    """SIGTERM (and SIGINT where a background shell ignored it) end the
    server like Ctrl-C does."""
    if threading.current_thread() is not threading.main_thread():
        return

    def stop(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
