"""Faults during ``haul generate``: a killed worker process, a full disk.

Either the run finishes (the lost attempt retried) or it stops with one
sentence and a state ``--resume`` completes.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _episodes(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "meta" / "haul_episodes.jsonl").read_text()
            .splitlines()]


def test_killed_worker_is_replaced_and_its_attempt_retried(short_recipe_text, short_dataset,
                                                           tmp_path):
    recipe = tmp_path / "r.toml"
    recipe.write_text(short_recipe_text)
    out = tmp_path / "two"
    proc = subprocess.Popen([sys.executable, "-m", "datagen.cli", "generate", str(recipe),
                             "--out", str(out), "--workers", "2", "--json"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Kill one pool worker (a spawned child running multiprocessing's
    # spawn_main), never the parent, while attempts are in flight.
    victim = None
    deadline = time.time() + 180
    while victim is None and time.time() < deadline and proc.poll() is None:
        workers = [c for c in _children(proc.pid) if "spawn_main" in _cmdline(c)]
        if len(workers) == 2:
            time.sleep(4.0)  # past start-up: the attempt is being simulated
            victim = workers[0]
        else:
            time.sleep(0.2)
    assert victim is not None, "the run started no worker pair"
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr[-3000:]
    assert "Traceback" not in stderr
    assert "a worker process died" in stderr
    assert json.loads(stdout)["accepted"] == 2
    # The same episodes a serial run makes: the retried attempt is the same seed.
    got = [(e["seed"], e["frames"]) for e in _episodes(out)]
    assert got == [(e["seed"], e["frames"]) for e in _episodes(short_dataset)]


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                       capture_output=True, text=True)
    return r.returncode == 0


# Slow (80 s): .ci/run runs it after the default suite.
@pytest.mark.slow
def test_full_disk_stops_in_one_sentence_and_resumes(short_recipe_text, short_dataset,
                                                      tmp_path):
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "3m"):
        pytest.skip("cannot mount a tmpfs here (needs root)")
    try:
        recipe = tmp_path / "r.toml"
        recipe.write_text(short_recipe_text)
        out = disk / "full"
        cmd = [sys.executable, "-m", "datagen.cli", "generate", str(recipe), "--out", str(out)]
        r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
        assert r.returncode == 2, r.stderr[-3000:]
        last = r.stderr.strip().splitlines()[-1]
        assert "Traceback" not in r.stderr, r.stderr[-3000:]
        assert last.startswith("haul: writing ") and "No space left on device" in last, last
        assert "--resume" in last
        # Room again: --resume completes it, the same episodes as a run that never failed.
        subprocess.run(["mount", "-o", "remount,size=256m", str(disk)], check=True)
        r = subprocess.run(cmd + ["--resume"], cwd=ROOT, capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, r.stderr[-3000:]
        got = [(e["seed"], e["frames"]) for e in _episodes(out)]
        assert got == [(e["seed"], e["frames"]) for e in _episodes(short_dataset)]
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)
