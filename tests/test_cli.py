"""The haul command line: contract subcommands, JSON output, clear errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONTRACT = ("objects", "generate", "demo", "rig", "dataset", "view", "train", "eval", "bench")


def _haul(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "datagen.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def test_help_lists_every_subcommand():
    r = _haul("--help")
    assert r.returncode == 0
    for cmd in CONTRACT:
        assert cmd in r.stdout, cmd


def test_rig_walk_json_is_one_document():
    r = _haul("rig", "walk", "--vx", "0.5", "--seconds", "3", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    for key in ("distance", "heading_drift", "real_time_factor", "bare_mj_step_per_s",
                "loop_cost_vs_bare", "fell"):
        assert key in doc
    assert doc["fell"] is False and doc["distance"] > 0.5


def test_rig_walk_errors_are_one_sentence():
    r = _haul("rig", "walk", "--vx", "3.0", "--seconds", "1")
    assert r.returncode == 2
    assert "outside the policy's ranges" in r.stderr and "Traceback" not in r.stderr
    r = _haul("rig", "walk", "--policy", "/no/such.onnx", "--seconds", "1")
    assert r.returncode == 2 and "neither a built-in" in r.stderr


def test_generate_bad_recipe_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[task]\nmode = 'juggle'\n")
    r = _haul("generate", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 2
    assert "task.mode 'juggle'" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()
    r = _haul("generate", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "does not exist" in r.stderr


def test_objects_list_json():
    r = _haul("objects", "list", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    text = json.dumps(doc)
    assert "scaffold_frame" in text and "ladder" in text


@pytest.mark.slow
def test_bench_datagen_reports_ratios():
    r = _haul("bench", "datagen", "--json", "--episodes", "2", timeout=1500)
    assert r.returncode == 0, r.stderr[-2000:]
    doc = json.loads(r.stdout)
    assert doc["loop_cost_vs_bare"] > 1.0 and doc["loop_cost_vs_own_physics"] > 1.0
    rounds = doc["loop_cost_vs_bare_rounds"]
    assert len(rounds) == 5 and rounds == sorted(rounds)
    assert doc["loop_cost_vs_bare"] == pytest.approx(rounds[2])
    assert doc["speedup_2_workers"] > 0 and doc["speedup_2_workers_with_startup"] > 0
    assert 0.5 < doc["bare_physics_speedup_2_processes"] < 2.5
    assert doc["startup_s_1_worker"] > 0 and doc["startup_s_2_workers"] > 0
    assert doc["generate_episodes"] == 2 and doc["generate_sim_s"] > 2 * 50
    assert doc["cpu_s_per_episode_2_workers"] > 0 and doc["core_share_per_worker_2_workers"] > 0
