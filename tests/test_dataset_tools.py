"""haul dataset info / validate / split / merge / push, the card, and LeRobot loading."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from datagen.cli import main
from datagen.dataset.ops import parse_where, push_files
from datagen.dataset.reader import DatasetError, open_dataset
from datagen.dataset.validate import validate


def _lerobot(path: Path, **kw):
    from datagen.dataset.writer import quiet_lerobot

    quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("haul/test", root=path, video_backend="pyav", **kw)


def _copy(src: Path, tmp_path: Path, name: str = "ds") -> Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _status(rep: dict) -> dict[str, str]:
    return {c["name"]: c["status"] for c in rep["checks"]}


def _failures(rep: dict, name: str) -> list[dict]:
    return next(c for c in rep["checks"] if c["name"] == name)["failures"]


def _data_file(root: Path) -> Path:
    return sorted((root / "data").rglob("*.parquet"))[0]


def _rewrite_column(path: Path, column: str, fn) -> None:
    t = pq.read_table(path)
    vals = t.column(column).to_pylist()
    fn(vals)
    i = t.column_names.index(column)
    t = t.set_column(i, t.schema.field(i), pa.array(vals, type=t.schema.field(i).type))
    pq.write_table(t, path)


def test_info_json_is_one_document(short_dataset, capsys):
    assert main(["dataset", "info", str(short_dataset), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["episodes"] == 2 and doc["frames"] > 400 and doc["fps"] == 50
    obj = doc["objects"]["scaffold_frame"]
    meta = [json.loads(x) for x in (short_dataset / "meta" / "haul_episodes.jsonl")
            .read_text().splitlines()]
    crit = min(e["critical_mass"] for e in meta)
    if np.isfinite(crit):
        assert obj["critical_mass_kg"] == pytest.approx(crit)
    else:
        assert obj["critical_mass_kg"] is None and obj["never_critical"]
    assert obj["min_support_margin_m"] == pytest.approx(min(e["min_support_margin"]
                                                            for e in meta))
    assert "p95_weld_error" in doc["gates"] and doc["versions"]["lerobot"] == "0.6.1"
    assert doc["tasks"] and doc["masses_kg"]["min"] == pytest.approx(3.0)
    assert main(["dataset", "info", str(short_dataset)]) == 0
    text = capsys.readouterr().out
    assert "critical mass" in text and "scaffold_frame" in text


def test_info_critical_mass_inf_is_printed_clearly(short_dataset, tmp_path, capsys):
    ds = _copy(short_dataset, tmp_path)
    p = ds / "meta" / "haul_episodes.jsonl"
    eps = [json.loads(x) for x in p.read_text().splitlines()]
    for e in eps:
        e["critical_mass"] = float("inf")
    p.write_text("".join(json.dumps(e) + "\n" for e in eps))
    assert main(["dataset", "info", str(ds)]) == 0
    assert "none up to 30 kg" in capsys.readouterr().out
    assert main(["dataset", "info", str(ds), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["objects"]["scaffold_frame"]["never_critical"] is True


def test_validate_passes_clean_dataset(short_dataset, capsys):
    assert main(["dataset", "validate", str(short_dataset), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["ok"], rep
    assert set(_status(rep).values()) <= {"pass"}


def test_validate_catches_nan(short_dataset, tmp_path, capsys):
    ds = _copy(short_dataset, tmp_path)

    def plant(vals):
        vals[30][4] = float("nan")
    _rewrite_column(_data_file(ds), "observation.state", plant)
    assert main(["dataset", "validate", str(ds)]) == 1
    out = capsys.readouterr().out
    assert "FAIL finite" in out
    f = _failures(validate(ds), "finite")[0]
    assert f["episode"] == 0 and f["frame"] == 30 and "left_ankle_pitch_joint" in f["message"]


def test_validate_catches_non_unit_quaternion(short_dataset, tmp_path):
    ds = _copy(short_dataset, tmp_path)
    n0 = open_dataset(short_dataset).episodes[0]["length"]

    def plant(vals):
        vals[n0 + 12][3] *= 1.2  # episode 1, frame 12, object quaternion w
    _rewrite_column(_data_file(ds), "observation.object_pose", plant)
    rep = validate(ds)
    assert not rep["ok"] and _status(rep)["unit_quaternions"] == "fail"
    f = _failures(rep, "unit_quaternions")[0]
    assert (f["episode"], f["frame"]) == (1, 12) and "observation.object_pose" in f["message"]
    assert _status(rep)["finite"] == "pass"


def test_validate_reports_truncated_parquet(short_dataset, tmp_path, capsys):
    ds = _copy(short_dataset, tmp_path)
    f = _data_file(ds)
    f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])
    assert main(["dataset", "validate", str(ds)]) == 1
    cap = capsys.readouterr()
    assert "Traceback" not in cap.out + cap.err
    rep = validate(ds)
    fail = _failures(rep, "files")[0]
    assert fail["file"] == str(f.relative_to(ds)) and "truncated or corrupt" in fail["message"]
    assert _status(rep)["finite"] == "skipped"
    # Other commands say the same in one line, exit 2.
    assert main(["dataset", "export", str(ds), "--format", "unitree-csv", "--out",
                 str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("haul: ") and err.count("\n") == 1 and "parquet" in err


def test_validate_catches_episode_mismatch(short_dataset, tmp_path):
    ds = _copy(short_dataset, tmp_path)

    def plant(vals):
        for i in range(len(vals) - 20, len(vals)):
            vals[i] = 5
    _rewrite_column(_data_file(ds), "episode_index", plant)
    rep = validate(ds)
    assert _status(rep)["episode_index"] == "fail"
    msgs = " ".join(f["message"] for f in _failures(rep, "episode_index"))
    assert "5" in msgs
    # And a haul metadata file that disagrees with LeRobot's.
    ds2 = _copy(short_dataset, tmp_path, "ds2")
    p = ds2 / "meta" / "haul_episodes.jsonl"
    lines = p.read_text().splitlines()
    p.write_text(lines[0] + "\n")
    rep2 = validate(ds2)
    assert _status(rep2)["episode_index"] == "fail"
    assert _failures(rep2, "episode_index")[0]["file"] == "meta/haul_episodes.jsonl"


def test_missing_dataset_is_one_line_error(tmp_path, capsys):
    assert main(["dataset", "info", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("haul: ") and "does not exist" in err and err.count("\n") == 1
    rep = validate(tmp_path / "nope")
    assert not rep["ok"] and _status(rep)["files"] == "fail"


def test_card_front_matter_schema_and_filter_snippet(short_dataset):
    text = (short_dataset / "README.md").read_text()
    head = text.split("---")[1]
    import yaml

    fm = yaml.safe_load(head)
    assert fm["license"]
    assert {"LeRobot", "humanoid", "unitree-g1", "construction", "synthetic"} <= set(fm["tags"])
    assert "left_knee_joint" in text and "`observation.root_pose`" in text and "(rad)" in text
    assert "seed 7" in text and "p95_weld_error" in text
    assert "LeRobotDataset(" in text and "episodes=wanted" in text
    # The snippet's filter, run for real.
    meta = [json.loads(x) for x in (short_dataset / "meta" / "haul_episodes.jsonl").open()]
    wanted = [e["episode_index"] for e in meta
              if e["object"] == "scaffold_frame" and 2.0 <= e["nominal_mass"] <= 4.0][:1]
    ds = _lerobot(short_dataset, episodes=wanted)
    assert ds.num_episodes == 1


def test_card_sections_figure_following_licence_and_loading(short_dataset):
    import re

    text = (short_dataset / "README.md").read_text()
    for section in ("## Schema", "## How it was made", "### Gate figures over the accepted",
                    "## Actions and what the robot reached", "## Loading", "## Licence"):
        assert section in text, section
    assert "| `observation.environment_state` | 14 |" in text
    assert "max_joint_divergence" in text and "apache-2.0" in text and "mjlab" in text
    # The Figure-2 image: a real PNG, linked from the card and sent by a push.
    fig = short_dataset / "meta" / "figure2.png"
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and fig.stat().st_size > 10_000
    assert "](meta/figure2.png)" in text and "meta/figure2.png" in push_files(short_dataset)
    # The joint table's waist-pitch row is the data's own figures.
    row = next(r for r in text.splitlines() if r.startswith("| `waist_pitch_joint` |"))
    mean_abs = float(row.strip("|").split("|")[-1])
    from datagen.dataset.fidelity import joint_following

    jf = joint_following(open_dataset(short_dataset))
    assert mean_abs == pytest.approx(jf.mean_abs[14], abs=1e-3) and 0.2 < mean_abs < 0.7
    # The loading snippet, run for real against the folder.
    code = re.search(r"## Loading.*?```python\n(.*?)```", text, re.S).group(1)
    code = code.replace(f"path/to/{short_dataset.name}", str(short_dataset))
    scope: dict = {}
    exec(code, scope)
    assert scope["frame"]["observation.environment_state"].shape == (14,)
    assert scope["chunks"][0]["action"].shape == (50, 29)
    assert "lerobot-train --dataset.repo_id=" in text and "--policy.type=act" in text


def test_dataloader_with_action_chunks(short_dataset):
    import torch

    dt = 1 / 50
    ds = _lerobot(short_dataset, delta_timestamps={
        "action": [k * dt for k in range(8)],
        "observation.state": [-dt, 0.0],
    })
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, num_workers=0)
    batch = next(iter(loader))
    assert batch["action"].shape == (16, 8, 29)
    assert batch["observation.state"].shape == (16, 2, 29)
    assert "action_is_pad" in batch
    assert torch.isfinite(batch["action"]).all()


def test_where_syntax():
    w = parse_where("object=scaffold_frame,mass=2..4")
    assert w.matches({"object": "scaffold_frame", "nominal_mass": 3.0})
    assert not w.matches({"object": "scaffold_frame", "nominal_mass": 4.5})
    assert not w.matches({"object": "ladder", "nominal_mass": 3.0})
    assert parse_where("mass=..5").matches({"object": "x", "nominal_mass": 1})
    assert parse_where("object=a|b").matches({"object": "b"})
    for bad in ("", "colour=red", "mass=heavy", "mass=4..2", "object"):
        with pytest.raises(DatasetError, match="--where"):
            parse_where(bad)


def _episode_states(root: Path) -> list[np.ndarray]:
    ds = open_dataset(root)
    st = ds.column("observation.state")
    return [st[sl] for _, sl in sorted(ds.episode_slices().items())]


def _check_loads(root: Path, n_eps: int) -> None:
    ds = _lerobot(root)
    assert ds.num_episodes == n_eps
    _ = ds[len(ds) - 1]
    he = [json.loads(x) for x in (root / "meta" / "haul_episodes.jsonl").read_text()
          .splitlines()]
    assert [e["episode_index"] for e in he] == list(range(n_eps))
    assert validate(root)["ok"]


def test_split_and_merge_keep_every_frame_once(short_dataset, tmp_path, capsys):
    orig = _episode_states(short_dataset)
    src_meta = [json.loads(x) for x in (short_dataset / "meta" / "haul_episodes.jsonl")
                .read_text().splitlines()]
    out = tmp_path / "split"
    assert main(["dataset", "split", str(short_dataset), "--out", str(out),
                 "--val-fraction", "0.5", "--seed", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    parts = doc["parts"]
    assert sorted(parts) == ["train", "validation"]
    seen = []
    for name, p in parts.items():
        _check_loads(out / name, p["episodes"])
        states = _episode_states(out / name)
        he = [json.loads(x) for x in (out / name / "meta" / "haul_episodes.jsonl").read_text()
              .splitlines()]
        for new_i, old_i in enumerate(p["source_episodes"]):
            np.testing.assert_array_equal(states[new_i], orig[old_i])
            assert he[new_i]["seed"] == src_meta[old_i]["seed"]
            seen.append(old_i)
        assert (out / name / "README.md").is_file()
    assert sorted(seen) == list(range(len(orig)))

    merged = tmp_path / "merged"
    assert main(["dataset", "merge", str(out / "train"), str(out / "validation"),
                 "--out", str(merged)]) == 0
    capsys.readouterr()
    _check_loads(merged, len(orig))
    m_states = _episode_states(merged)
    order = parts["train"]["source_episodes"] + parts["validation"]["source_episodes"]
    for new_i, old_i in enumerate(order):
        np.testing.assert_array_equal(m_states[new_i], orig[old_i])
    assert sum(len(s) for s in m_states) == sum(len(s) for s in orig)
    objs = list((merged / "meta" / "objects").iterdir())
    assert objs and objs[0].name == src_meta[0]["build_hash"]

    wh = tmp_path / "where"
    assert main(["dataset", "split", str(short_dataset), "--out", str(wh),
                 "--where", "object=scaffold_frame,mass=2..4"]) == 0
    capsys.readouterr()
    assert not (wh / "rest").exists()
    assert sum(len(s) for s in _episode_states(wh / "selected")) == sum(len(s) for s in orig)
    assert main(["dataset", "split", str(short_dataset), "--out", str(tmp_path / "w2"),
                 "--where", "object=ladder"]) == 2
    assert "matches no episode" in capsys.readouterr().err


def test_merge_rejects_other_schema(short_dataset, tmp_path, capsys):
    other = _copy(short_dataset, tmp_path)
    info = json.loads((other / "meta" / "info.json").read_text())
    info["features"].pop("observation.effort")
    (other / "meta" / "info.json").write_text(json.dumps(info))
    assert main(["dataset", "merge", str(short_dataset), str(other), "--out",
                 str(tmp_path / "m")]) == 2
    err = capsys.readouterr().err
    assert "different schemas" in err and "observation.effort" in err


def test_push_sends_the_dataset_and_card(short_dataset, tmp_path, capsys, monkeypatch):
    src = _copy(short_dataset, tmp_path)
    target = tmp_path / "hub"
    assert main(["dataset", "push", str(src), "--repo-id", "someone/haul-short",
                 "--local-target", str(target), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    files = set(doc["files"])
    want = {"README.md", "meta/info.json", "meta/haul.json", "meta/haul_episodes.jsonl",
            "meta/stats.json", "meta/tasks.parquet", "recipe.toml"}
    assert want <= files
    assert any(f.startswith("data/") for f in files)
    assert any(f.startswith("meta/episodes/") for f in files)
    assert any(f.startswith("meta/objects/") for f in files)
    assert not any(f.endswith(".tmp") or "/." in f or f.startswith(".") for f in files)
    sent = {p.relative_to(target).as_posix() for p in target.rglob("*") if p.is_file()}
    assert sent == files
    assert "# someone/haul-short" in (target / "README.md").read_text()
    _lerobot(target)  # what would be sent loads as a LeRobot dataset
    # No token: one clear line, exit 2, before any network use.
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf_home"))
    monkeypatch.setattr("huggingface_hub.get_token", lambda: None)
    assert main(["dataset", "push", str(src), "--repo-id", "someone/haul-short"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("haul: no Hugging Face token")
    assert main(["dataset", "push", str(src), "--repo-id", "not a repo"]) == 2
    assert "OWNER/NAME" in capsys.readouterr().err


def test_push_without_network_says_so(short_dataset, tmp_path, capsys, monkeypatch):
    import huggingface_hub.constants as hc

    src = _copy(short_dataset, tmp_path)
    monkeypatch.setattr("huggingface_hub.get_token", lambda: "hf_not_a_real_token")
    monkeypatch.setattr(hc, "HF_HUB_OFFLINE", True)
    assert main(["dataset", "push", str(src), "--repo-id", "someone/haul-short"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("haul: cannot reach the Hugging Face Hub") and err.count("\n") == 1
