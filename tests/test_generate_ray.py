"""``haul generate --ray ADDRESS`` on a real Ray cluster: a head and a second node.

The cluster is Ray's own (``ray.cluster_utils.Cluster``: a GCS, two raylets,
their worker processes), started by the test on this machine in a private
temp folder so no other Ray session on the machine sees it or is touched.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

ROOT = Path(__file__).resolve().parent.parent

pytestmark = pytest.mark.slow


@pytest.fixture
def ray_cluster(monkeypatch):
    ray = pytest.importorskip("ray")
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    # A short private root: Ray's socket paths must stay under the OS limit,
    # and the cluster's address file stays out of other sessions' /tmp/ray.
    tmp = tempfile.mkdtemp(prefix="hr", dir="/tmp")
    monkeypatch.setenv("RAY_TMPDIR", tmp)
    monkeypatch.setenv("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
    cluster = Cluster(initialize_head=True,
                      head_node_args={"num_cpus": 1, "include_dashboard": False})
    cluster.add_node(num_cpus=1)
    cluster.wait_for_nodes()
    raylets = [n.all_processes[ray_constants.PROCESS_TYPE_RAYLET][0].process.pid
               for n in cluster.list_all_nodes()]
    try:
        yield cluster, raylets
    finally:
        cluster.shutdown()
        del ray
        shutil.rmtree(tmp, ignore_errors=True)


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = [int(x) for x in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            kids = []
        out += kids
        todo += kids
    return out


def _title(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _running_attempts(raylets: list[int]) -> dict[int, list[int]]:
    """Per raylet, its worker processes executing ``run_attempt`` now."""
    return {r: [p for p in _descendants(r) if _title(p).startswith("ray::run_attempt")]
            for r in raylets}


def _episodes(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "meta" / "haul_episodes.jsonl").read_text()
            .splitlines()]


def _data(path: Path) -> pd.DataFrame:
    files = sorted((path / "data").rglob("*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files]).sort_values("index")


def test_ray_cluster_matches_local_and_survives_a_killed_worker(ray_cluster, short_dataset,
                                                                short_recipe_text, tmp_path):
    cluster, raylets = ray_cluster
    recipe = tmp_path / "r.toml"
    recipe.write_text(short_recipe_text)
    out = tmp_path / "ray"
    # No --workers: with --ray the run keeps as many attempts in flight as the
    # cluster has CPUs (one on each node here).
    proc = subprocess.Popen([sys.executable, "-m", "datagen.cli", "generate", str(recipe),
                             "--ray", cluster.address, "--out", str(out), "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim = None
    deadline = time.time() + 300
    while victim is None and time.time() < deadline and proc.poll() is None:
        busy = _running_attempts(raylets)
        if all(busy.values()):
            time.sleep(2.0)  # both nodes are simulating an attempt
            busy = _running_attempts(raylets)
            if all(busy.values()):
                victim, survivor = busy[raylets[1]][0], busy[raylets[0]][0]
        else:
            time.sleep(0.2)
    assert victim is not None, "the cluster never ran an attempt on both nodes at once"
    os.kill(victim, signal.SIGKILL)
    # The other node's worker is not disturbed: it is still there when the
    # first accepted episode lands (its own, or after it moved on to the next).
    shards = out.parent / f".{out.name}.haul-work" / "shards"
    while proc.poll() is None and not list(shards.glob("ep_*/haul_episode.json")):
        time.sleep(0.1)
    survivor_lived = Path(f"/proc/{survivor}").exists()
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    summary = json.loads(stdout)
    assert summary["accepted"] == 2 and summary["rejected"] == 0
    assert summary["workers"] == 2
    assert survivor_lived
    # The same dataset a local run makes for the same seed: the retried attempt
    # is the same episode seed, simulated again to the same frames.
    local, remote = _episodes(short_dataset), _episodes(out)
    keys = ("seed", "frames", "object", "build_hash", "duration_s", "gates", "start_yaw")
    assert [{k: e[k] for k in keys} for e in remote] == [{k: e[k] for k in keys} for e in local]
    a, b = _data(short_dataset), _data(out)
    for col in ("observation.state", "action", "observation.object_pose", "episode_index"):
        np.testing.assert_array_equal(np.stack(a[col]), np.stack(b[col]))
    haul = json.loads((out / "meta" / "haul.json").read_text())
    assert haul["complete"] and haul["generation"]["executor"] == "ray"
