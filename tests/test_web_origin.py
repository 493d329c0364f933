"""The viewer lets in only its own page, and loads object builds only from its dataset."""

from __future__ import annotations

import json
import shutil

import pytest

from web.origin import refusal

NAMES = {"localhost", "workstation"}


@pytest.mark.parametrize("host, origin, allow, ok", [
    ("127.0.0.1:8080", "http://127.0.0.1:8080", (), True),
    ("localhost:8080", "http://localhost:8080", (), True),
    ("[::1]:8080", "http://[::1]:8080", (), True),
    ("192.168.1.5:8080", "http://192.168.1.5:8080", (), True),
    ("workstation:8080", "http://workstation:8080", (), True),
    ("127.0.0.1:8080", None, (), True),  # not a browser: no Origin
    ("127.0.0.1:8080", "https://evil.example", (), False),  # another page in the browser
    ("127.0.0.1:8080", "http://localhost:8080", (), False),  # same server, other origin
    ("127.0.0.1:8080", "null", (), False),  # a sandboxed frame or a file:// page
    ("evil.example:8080", "http://evil.example:8080", (), False),  # DNS rebinding
    ("127.0.0.1:9999", "http://127.0.0.1:9999", (), False),  # not this port
    (None, "http://127.0.0.1:8080", (), False),
    ("127.0.0.1:8080", "https://proxy.example", ("https://proxy.example",), True),
    ("proxy.example", "https://proxy.example", ("https://proxy.example/",), True),
    ("evil.example:8080", "https://evil.example", ("*",), True),
])
def test_refusal(host, origin, allow, ok):
    why = refusal(host, origin, port=8080, allow=allow, names=NAMES)
    assert (why is None) == ok, why


def _connect(port: int, origin: str | None):
    import viser
    from websockets.sync.client import connect

    return connect(f"ws://127.0.0.1:{port}", origin=origin, open_timeout=10, max_size=None,
                   subprotocols=[f"viser-v{viser.__version__}"])


def test_viewer_closes_a_foreign_origin_and_serves_its_own(short_dataset):
    from websockets.exceptions import ConnectionClosed

    from web.app import Viewer
    from web.episode_store import EpisodeStore

    v = Viewer(EpisodeStore(short_dataset), port=0)
    try:
        with _connect(v.port, "https://evil.example") as ws:
            with pytest.raises(ConnectionClosed) as err:
                ws.recv(timeout=10)
            assert err.value.rcvd is not None and err.value.rcvd.code == 1008
        with _connect(v.port, f"http://127.0.0.1:{v.port}") as ws:
            assert ws.recv(timeout=10)  # the scene starts arriving
    finally:
        v.close()


def test_viewer_with_allow_origin_serves_any(short_dataset):
    from web.app import Viewer
    from web.episode_store import EpisodeStore

    v = Viewer(EpisodeStore(short_dataset), port=0, allow_origins=["*"])
    try:
        with _connect(v.port, "https://evil.example") as ws:
            assert ws.recv(timeout=10)
    finally:
        v.close()


@pytest.mark.parametrize("build_hash", ["../../elsewhere", "/tmp", "..", "", None, 7])
def test_object_build_only_from_inside_the_dataset(short_dataset, tmp_path, build_hash):
    from web.episode_store import EpisodeStore

    ds = tmp_path / "ds"
    shutil.copytree(short_dataset, ds)
    elsewhere = tmp_path / "elsewhere"
    real = next((ds / "meta" / "objects").iterdir())
    shutil.copytree(real, elsewhere)
    path = ds / "meta" / "haul_episodes.jsonl"
    eps = [json.loads(x) for x in path.read_text().splitlines()]
    for e in eps:
        e["build_hash"] = build_hash
        e["build_dir"] = str(elsewhere)  # an absolute folder outside the dataset
    path.write_text("".join(json.dumps(e) + "\n" for e in eps))
    store = EpisodeStore(ds)
    assert store.object_build_dir(build_hash) is None
    assert store.object_build_dir(real.name) == real  # the dataset's own copy still loads
