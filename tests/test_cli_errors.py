"""Every bad input gets one sentence on stderr and exit 2, and touches nothing.

Most cases run in-process through ``datagen.cli.main.main(argv)``; a few go
through a subprocess for the real exit path (``python -m datagen.cli``).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from datagen.cli.main import main

ROOT = Path(__file__).resolve().parent.parent

RECIPE = """
episodes = 1
seed = 0
[object]
kind = "scaffold_frame"
[task]
mode = "start-grasped"
[path]
mode = "segments"
segments = [{type = "walk", distance = 0.5, speed = 0.4}]
"""


def snapshot(root: Path) -> dict[str, tuple[int, int, bytes | None]]:
    """Every path under ``root`` with its size, mtime and (for files) bytes."""
    out = {}
    for p in sorted(root.rglob("*")):
        st = p.lstat()
        out[p.relative_to(root).as_posix()] = (
            st.st_size if p.is_file() else -1, st.st_mtime_ns,
            p.read_bytes() if p.is_file() else None)
    return out


def refused(capsys, argv: list[str], root: Path, match: str) -> str:
    """Run ``haul argv``; assert one line on stderr, exit 2, ``match`` in it, and
    ``root`` unchanged. Returns the line."""
    before = snapshot(root)
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err
    assert err.startswith("haul: ") and err.count("\n") == 1, err
    assert match in err, err
    assert snapshot(root) == before, "a refused command changed the file system"
    return err


@pytest.fixture
def thesis(tmp_path) -> Path:
    """A user's folder that is not haul output."""
    d = tmp_path / "thesis"
    (d / "chapters").mkdir(parents=True)
    (d / "chapters" / "one.tex").write_text("\\chapter{One}\n")
    (d / "notes.txt").write_text("do not delete\n")
    return d


@pytest.fixture
def recipe(tmp_path) -> Path:
    p = tmp_path / "r.toml"
    p.write_text(RECIPE)
    return p


# -- data loss ----------------------------------------------------------------------
def test_resume_into_a_folder_that_is_not_a_haul_run_is_refused(capsys, tmp_path, thesis,
                                                                 recipe):
    refused(capsys, ["generate", str(recipe), "--out", str(thesis), "--resume"], tmp_path,
            "not a haul dataset")
    refused(capsys, ["generate", str(recipe), "--out", str(thesis)], tmp_path,
            "already exists and is not a haul dataset")


def test_resume_onto_a_file_is_refused(capsys, tmp_path, recipe):
    f = tmp_path / "results.csv"
    f.write_text("a,b\n1,2\n")
    refused(capsys, ["generate", str(recipe), "--out", str(f), "--resume"], tmp_path,
            "is a file")
    refused(capsys, ["generate", str(recipe), "--out", str(f)], tmp_path, "already exists")
    assert not (tmp_path / "results.csv.old").exists()


def test_resume_of_a_dataset_without_its_run_record_is_refused(capsys, tmp_path, recipe):
    ds = tmp_path / "merged"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "haul.json").write_text('{"format": "haul-dataset/1"}')
    refused(capsys, ["generate", str(recipe), "--out", str(ds), "--resume"], tmp_path,
            "not its run record")


def test_resume_mismatch_names_the_field(capsys, tmp_path, recipe):
    from datagen.demos.generate import run_record, work_dir
    from datagen.demos.recipe import load_recipe

    out = tmp_path / "run"
    work = work_dir(out.resolve())
    work.mkdir()
    (work / "run.json").write_text(json.dumps(run_record(load_recipe(recipe))))
    err = refused(capsys, ["generate", str(recipe), "--out", str(out), "--resume",
                           "--seed", "5"], tmp_path, "seed: 0 then, 5 now")
    assert "digest" not in err


def test_a_failed_runs_work_folder_is_named_not_hidden(capsys, tmp_path, recipe):
    from datagen.demos.generate import work_dir

    out = tmp_path / "o"
    shard = work_dir(out.resolve()) / "shards" / "ep_000000"
    shard.mkdir(parents=True)
    (shard / "haul_episode.json").write_text('{"attempt": 0, "accepted": true}')
    refused(capsys, ["generate", str(recipe), "--out", str(out)], tmp_path, ".o.haul-work")


@pytest.mark.parametrize("flag", ["split", "merge", "import", "export"])
def test_dataset_commands_refuse_a_folder_that_is_not_theirs(capsys, tmp_path, thesis, flag):
    src = str(tmp_path / "src")
    argv = {
        "split": ["dataset", "split", src, "--out", str(thesis), "--val-fraction", "0.5"],
        "merge": ["dataset", "merge", src, src, "--out", str(thesis)],
        "import": ["dataset", "import", src, "--format", "unitree-csv", "--out", str(thesis)],
        "export": ["dataset", "export", src, "--format", "unitree-csv", "--out", str(thesis)],
    }[flag]
    refused(capsys, argv, tmp_path, "already exists and is not empty")


def test_learning_commands_refuse_a_folder_that_is_not_theirs(capsys, tmp_path, thesis):
    ds = str(tmp_path / "ds")
    refused(capsys, ["train", "residual", "--dataset", ds, "--out", str(thesis)], tmp_path,
            "already exists and is not empty")
    refused(capsys, ["train", "residual", "--dataset", ds, "--resume", str(thesis)], tmp_path,
            "does not hold a haul training run")
    refused(capsys, ["eval", "base", "--dataset", ds, "--out", str(thesis)], tmp_path,
            "or one holding a haul evaluation")
    refused(capsys, ["eval", "base", "--dataset", ds, "--out", str(tmp_path / "e"),
                     "--rollouts", str(thesis)], tmp_path, "--rollouts")
    refused(capsys, ["objects", "build", "scaffold_frame", "--out", str(thesis)], tmp_path,
            "or one holding a haul object build")


def test_cuda_training_without_a_gpu_is_refused_before_any_output(capsys, tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    ds = str(tmp_path / "ds")
    for kind in ("residual", "scratch", "finetune", "base"):
        refused(capsys, ["train", kind, "--dataset", ds, "--device", "cuda", "--out",
                         str(tmp_path / "run")], tmp_path, "no CUDA device is visible")
    refused(capsys, ["bench", "train", "--device", "cuda", "--json"], tmp_path,
            "no CUDA device is visible")
    refused(capsys, ["bench", "datagen", "--device", "cuda"], tmp_path,
            "applies to haul bench train only")


def test_unwritable_out_is_one_sentence(capsys, tmp_path, recipe):
    refused(capsys, ["generate", str(recipe), "--out", "/proc/x"], tmp_path, "cannot write")
    refused(capsys, ["dataset", "merge", "a", "b", "--out", "/proc/x/y"], tmp_path,
            "cannot write")


def test_push_local_target_is_not_the_dataset_or_a_file(capsys, tmp_path):
    ds = tmp_path / "ds"
    (ds / "meta").mkdir(parents=True)
    f = tmp_path / "file.bin"
    f.write_bytes(b"\0")
    base = ["dataset", "push", str(ds), "--repo-id", "someone/x", "--local-target"]
    refused(capsys, base + [str(ds)], tmp_path, "inside the dataset")
    refused(capsys, base + [str(ds / "meta")], tmp_path, "inside the dataset")
    refused(capsys, base + [str(tmp_path)], tmp_path, "holds the dataset")
    refused(capsys, base + [str(f)], tmp_path, "is a file")


def test_failed_push_leaves_the_source_untouched(capsys, tmp_path, short_dataset,
                                                 monkeypatch):
    import huggingface_hub.constants as hc

    src = tmp_path / "src"
    shutil.copytree(short_dataset, src)
    (src / "README.md").write_text("my own notes\n")
    monkeypatch.setattr("huggingface_hub.get_token", lambda: "hf_not_a_real_token")
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", True)
    refused(capsys, ["dataset", "push", str(src), "--repo-id", "someone/haul-short"], tmp_path,
            "cannot reach the Hugging Face Hub")
    assert (src / "README.md").read_text() == "my own notes\n"


# -- bad inputs ---------------------------------------------------------------------
@pytest.mark.parametrize("extra, match", [
    (["--episodes", "0"], "episodes (--episodes) must be >= 1"),
    (["--episodes", "-1"], "episodes (--episodes) must be >= 1"),
    (["--seed", "-1"], "seed (--seed) must be in [0, 2^32)"),
])
def test_generate_counts_and_seeds(capsys, tmp_path, recipe, extra, match):
    refused(capsys, ["generate", str(recipe), "--out", str(tmp_path / "o"), *extra], tmp_path,
            match)


def test_unknown_object_kind_leaves_nothing_behind(capsys, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(RECIPE.replace("scaffold_frame", "grand_piano"))
    for _ in range(2):  # the rerun says the same, not "already exists"
        refused(capsys, ["generate", str(bad), "--out", str(tmp_path / "o")], tmp_path,
                "unknown object 'grand_piano'")


def test_recipe_that_is_not_utf8(capsys, tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(RECIPE.replace("seed = 0", "# Gerüst\nseed = 0").encode("latin-1"))
    refused(capsys, ["generate", str(bad), "--out", str(tmp_path / "o")], tmp_path,
            "is not UTF-8 text (byte 0xfc")


def test_recipe_without_the_required_keys(capsys, tmp_path):
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    err = refused(capsys, ["generate", str(empty), "--out", str(tmp_path / "o")], tmp_path,
                  "lacks object.kind")
    assert "task.mode" in err
    no_mode = tmp_path / "no_mode.toml"
    no_mode.write_text('[object]\nkind = "scaffold_frame"\n')
    refused(capsys, ["generate", str(no_mode), "--out", str(tmp_path / "o")], tmp_path,
            "lacks task.mode")


def test_refused_motion_import_leaves_no_work_folder(capsys, tmp_path):
    bad = tmp_path / "walk.csv"
    bad.write_text("1,2,3\n4,5,6\n")
    out = tmp_path / "imported"
    before = set(tmp_path.iterdir())
    assert main(["dataset", "import", str(bad), "--format", "unitree-csv", "--out",
                 str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert set(tmp_path.iterdir()) == before


def test_internal_error_is_one_line_unless_verbose(capsys, tmp_path, monkeypatch):
    import datagen.cli.dataset as cli_dataset

    def broken(args):
        raise KeyError("frames")

    monkeypatch.setattr(cli_dataset, "cmd_info", broken)
    assert main(["dataset", "info", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err == ("haul: internal error: KeyError: 'frames' (run with -v for the "
                   "traceback)\n")
    with pytest.raises(KeyError):
        main(["-v", "dataset", "info", str(tmp_path)])


# -- the real exit path ---------------------------------------------------------------
def _haul(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "datagen.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120, **kw)


def test_subprocess_resume_into_a_thesis_keeps_it(tmp_path, thesis, recipe):
    before = snapshot(tmp_path)
    r = _haul("generate", str(recipe), "--out", str(thesis), "--resume")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.count("\n") == 1, r.stderr
    assert snapshot(tmp_path) == before


def test_subprocess_unwritable_out(tmp_path, recipe):
    r = _haul("generate", str(recipe), "--out", "/proc/x")
    assert r.returncode == 2 and r.stderr.startswith("haul: cannot write")
    assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


@pytest.mark.parametrize("command", ["info", "validate"])
def test_piped_into_head(short_dataset, command):
    # The reader is gone before haul writes, as with `| head` on a long listing.
    p = subprocess.Popen([sys.executable, "-m", "datagen.cli", "dataset", command,
                          str(short_dataset)], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    p.stdout.close()
    err = p.stderr.read()
    rc = p.wait(timeout=120)
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert rc == 0, err


def test_video_recipe_renders_without_mujoco_gl(tmp_path):
    """A [video] recipe in a fresh process with MUJOCO_GL unset: haul picks the
    offscreen backend itself, before mujoco is imported."""
    r = tmp_path / "v.toml"
    r.write_text(RECIPE + "\n[video]\ncameras = ['head']\nwidth = 32\nheight = 32\nfps = 2\n")
    out = tmp_path / "v"
    # A failed earlier run with nothing finished left its work folder: a plain
    # rerun clears it.
    (tmp_path / ".v.haul-work" / "shards").mkdir(parents=True)
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM")}
    res = subprocess.run([sys.executable, "-m", "datagen.cli", "generate", str(r), "--out",
                          str(out), "--json"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600, env=env)
    assert res.returncode == 0, res.stderr[-3000:]
    assert json.loads(res.stdout)["accepted"] == 1
    assert any((out / "videos").rglob("*.mp4"))


def test_demo_starts_over_only_on_a_haul_dataset(capsys, tmp_path, thesis):
    refused(capsys, ["demo", "--out", str(thesis)], tmp_path, "is not a haul dataset")


def test_check_output_lets_a_command_rewrite_or_resume_its_own_folder(tmp_path):
    from datagen.dataset.output_dir import OutputError, check_output

    exp = tmp_path / "exp"
    exp.mkdir()
    (exp / "episode_000000.csv").write_text("t\n")
    assert check_output(exp, kind="export") == exp.resolve()
    run = tmp_path / "run"
    run.mkdir()
    (run / "haul_run.json").write_text("{}")
    assert check_output(run, kind="run", resume=True) == run.resolve()
    with pytest.raises(OutputError, match="pass --resume"):
        check_output(run, kind="run", resume=False)
    with pytest.raises(OutputError, match="does not hold a haul motion export"):
        check_output(run, kind="export", resume=True)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert check_output(empty, kind="dataset") == empty.resolve()


def test_carry_goals_may_start_with_a_minus_sign():
    """``--to -2.5,1`` is a goal behind and to the left, not an unknown option."""
    from datagen.cli.main import attach_signed_values, build_parser

    argv = ["carry", "cp.pt", "--object", "walk_board", "--mass", "3", "--to", "-2.5,1",
            "--to", "-.5,-3,90", "--to", "2,-1", "--json"]
    args = build_parser().parse_args(attach_signed_values(argv))
    assert args.to == ["-2.5,1", "-.5,-3,90", "2,-1"]
    assert args.mass == 3.0 and args.json
    assert attach_signed_values(["carry", "--to"]) == ["carry", "--to"]


def test_unreadable_checkpoints_are_one_sentence(capsys, tmp_path, frame_dataset3):
    run = tmp_path / "run"
    run.mkdir()
    delivered = Path("learning/checkpoints/residual_catalog_13000")
    shutil.copy(delivered / "haul_run.json", run / "haul_run.json")
    whole = (delivered / "model_13000.pt").read_bytes()
    (run / "model_13000.pt").write_bytes(whole[: len(whole) // 2])
    garbage = tmp_path / "model_1.pt"
    garbage.write_text("garbage\n")
    ds = str(frame_dataset3)
    for cp in (garbage, run / "model_13000.pt"):
        refused(capsys, ["eval", str(cp), "--dataset", ds, "--masses", "1", "--episodes", "1",
                         "--out", str(tmp_path / "eval")], tmp_path,
                "is not a readable PyTorch checkpoint")
    # A resume loads through the runner (rsl-rl's torch.load of the file).
    import torch

    from learning.ppo import CheckpointError, load_checkpoint

    class Runner:
        def load(self, path: str) -> None:
            torch.load(path, weights_only=False)

    with pytest.raises(CheckpointError, match="is not a readable PyTorch checkpoint"):
        load_checkpoint(Runner(), run / "model_13000.pt")
