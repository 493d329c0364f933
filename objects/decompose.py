"""Convex decomposition with CoACD, cached by a hash of the mesh and the parameters."""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from .errors import ObjectError

log = logging.getLogger(__name__)

#: Bumped when the way hulls are produced changes, so old cache entries are not reused.
DECOMPOSITION_VERSION = 2
PREPROCESS_MODES = ("auto", "on", "off")


def cache_root() -> Path:
    """The haul cache folder: ``$HAUL_CACHE_DIR``, else ``$XDG_CACHE_HOME/haul``, else
    ``~/.cache/haul``. CoACD results live in ``<root>/coacd``, default builds in
    ``<root>/builds``."""
    env = os.environ.get("HAUL_CACHE_DIR")
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "haul"


@dataclass(frozen=True)
class CoacdParams:
    """The CoACD parameters haul exposes (names as in ``coacd.run_coacd``)."""

    threshold: float = 0.05
    max_convex_hull: int = 32
    preprocess_mode: str = "auto"
    preprocess_resolution: int = 50
    resolution: int = 2000
    mcts_nodes: int = 20
    mcts_iterations: int = 150
    mcts_max_depth: int = 3
    merge: bool = True
    max_ch_vertex: int = 256
    seed: int = 0

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def make_coacd_params(
    *,
    threshold: float = 0.05,
    max_convex_hull: int = 32,
    preprocess_mode: str = "auto",
    preprocess_resolution: int = 50,
    resolution: int = 2000,
    mcts_nodes: int = 20,
    mcts_iterations: int = 150,
    mcts_max_depth: int = 3,
    merge: bool = True,
    max_ch_vertex: int = 256,
    seed: int = 0,
) -> CoacdParams:
    """Validated :class:`CoacdParams` factory."""

    def rng(name: str, v: float, lo: float, hi: float, integer: bool = False) -> None:
        if integer and (isinstance(v, bool) or int(v) != v):
            raise ObjectError(f"invalid CoACD {name}={v!r}: must be an integer in [{lo}, {hi}]")
        if not (lo <= v <= hi):
            raise ObjectError(f"invalid CoACD {name}={v!r}: valid range is {lo} <= {name} <= {hi}")

    rng("threshold", threshold, 0.01, 1.0)
    if max_convex_hull != -1:
        rng("max_convex_hull", max_convex_hull, 1, 1024, True)
    if preprocess_mode not in PREPROCESS_MODES:
        raise ObjectError(
            f"invalid CoACD preprocess_mode={preprocess_mode!r}: valid choices are "
            + ", ".join(PREPROCESS_MODES)
        )
    rng("preprocess_resolution", preprocess_resolution, 20, 100, True)
    rng("resolution", resolution, 100, 100000, True)
    rng("mcts_nodes", mcts_nodes, 1, 1000, True)
    rng("mcts_iterations", mcts_iterations, 10, 10000, True)
    rng("mcts_max_depth", mcts_max_depth, 1, 10, True)
    rng("max_ch_vertex", max_ch_vertex, 4, 10000, True)
    rng("seed", seed, 0, 2**31 - 1, True)
    return CoacdParams(
        float(threshold),
        int(max_convex_hull),
        preprocess_mode,
        int(preprocess_resolution),
        int(resolution),
        int(mcts_nodes),
        int(mcts_iterations),
        int(mcts_max_depth),
        bool(merge),
        int(max_ch_vertex),
        int(seed),
    )


def coacd_version() -> str:
    from importlib.metadata import version

    return version("coacd")


def mesh_digest(mesh: trimesh.Trimesh) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype="<f8").tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype="<i8").tobytes())
    return h.hexdigest()


def cache_key(mesh: trimesh.Trimesh, params: CoacdParams) -> str:
    h = hashlib.sha256()
    h.update(mesh_digest(mesh).encode())
    h.update(repr(sorted(params.to_dict().items())).encode())
    h.update(f"coacd={coacd_version()};v={DECOMPOSITION_VERSION}".encode())
    return h.hexdigest()


@contextlib.contextmanager
def _stdout_to_stderr() -> Iterator[None]:
    """CoACD's native logger writes to fd 1; keep stdout clean for ``--json``."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _run_coacd(mesh: trimesh.Trimesh, params: CoacdParams, progress: bool) -> list:
    import coacd

    coacd.set_log_level("error")
    result: dict[str, Any] = {}

    def work() -> None:
        try:
            result["parts"] = coacd.run_coacd(
                coacd.Mesh(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, int)),
                threshold=params.threshold,
                max_convex_hull=params.max_convex_hull,
                preprocess_mode=params.preprocess_mode,
                preprocess_resolution=params.preprocess_resolution,
                resolution=params.resolution,
                mcts_nodes=params.mcts_nodes,
                mcts_iterations=params.mcts_iterations,
                mcts_max_depth=params.mcts_max_depth,
                merge=params.merge,
                decimate=True,  # max_ch_vertex is only enforced with decimation on
                max_ch_vertex=params.max_ch_vertex,
                seed=params.seed,
            )
        except Exception as exc:  # re-raised below as ObjectError
            result["error"] = exc

    with _stdout_to_stderr():
        thread = threading.Thread(target=work, daemon=True)
        thread.start()
        if progress:
            from tqdm import tqdm

            with tqdm(
                desc=f"CoACD ({len(mesh.faces)} faces)",
                unit="s",
                file=sys.stderr,
                bar_format="{desc}: {elapsed} elapsed",
                disable=None,
            ) as bar:
                while thread.is_alive():
                    thread.join(0.5)
                    bar.update(0)
                    bar.refresh()
        thread.join()
    if "error" in result:
        raise ObjectError(f"CoACD failed on the mesh: {result['error']}")
    return result["parts"]


def limit_hull_vertices(hull: trimesh.Trimesh, max_vertices: int) -> trimesh.Trimesh:
    """``hull`` with at most ``max_vertices`` vertices, so MuJoCo collision stays fast.

    Keeps the hull's own vertices chosen by farthest-point sampling from its
    extreme points, so the result lies inside the original and loses least where
    the hull is widest.
    """
    v = np.asarray(hull.vertices, float)
    if len(v) <= max_vertices:
        return hull
    centre = v.mean(axis=0)
    chosen = [int(np.argmax(np.linalg.norm(v - centre, axis=1)))]
    dist = np.linalg.norm(v - v[chosen[0]], axis=1)
    for _ in range(max_vertices - 1):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(v - v[i], axis=1))
    return trimesh.Trimesh(v[chosen], process=True).convex_hull


@dataclass
class Decomposition:
    hulls: list[trimesh.Trimesh]
    cache_hit: bool
    seconds: float
    key: str


def decompose(
    mesh: trimesh.Trimesh, params: CoacdParams, *, use_cache: bool = True, progress: bool = True
) -> Decomposition:
    """Convex hulls of ``mesh`` from CoACD, reusing ``<cache>/coacd/<key>.npz`` if present."""
    key = cache_key(mesh, params)
    path = cache_root() / "coacd" / f"{key}.npz"
    t0 = time.perf_counter()
    if use_cache and path.is_file():
        try:
            with np.load(path) as data:
                n = int(data["count"])
                hulls = [
                    trimesh.Trimesh(data[f"v{i}"], data[f"f{i}"], process=False) for i in range(n)
                ]
            log.info("CoACD cache hit %s (%d hulls)", path.name[:16], n)
            return Decomposition(hulls, True, time.perf_counter() - t0, key)
        except (OSError, KeyError, ValueError) as exc:
            log.warning("ignoring unreadable CoACD cache entry %s: %s", path, exc)
    log.info("running CoACD on %d faces with %s", len(mesh.faces), params)
    parts = _run_coacd(mesh, params, progress)
    hulls = []
    for v, f in parts:
        h = trimesh.Trimesh(np.asarray(v, float), np.asarray(f, int), process=True)
        if len(h.faces) >= 4 and h.volume > 0:
            hulls.append(limit_hull_vertices(h.convex_hull, params.max_ch_vertex))
    if not hulls:
        raise ObjectError("CoACD returned no usable convex hulls for the mesh")
    seconds = time.perf_counter() - t0
    if use_cache:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
        arrays: dict[str, np.ndarray] = {"count": np.array(len(hulls))}
        for i, h in enumerate(hulls):
            arrays[f"v{i}"] = np.asarray(h.vertices)
            arrays[f"f{i}"] = np.asarray(h.faces)
        np.savez(tmp, **arrays)
        os.replace(tmp, path)
    log.info("CoACD produced %d hulls in %.1f s", len(hulls), seconds)
    return Decomposition(hulls, False, seconds, key)
