"""The dataset card: ``README.md`` with Hugging Face YAML front matter.

It documents the schema (units and joint names, from ``FEATURES``), how the
data was made (recipe, seed, versions), the quality-gate statistics, and how
to filter episodes by object or mass with ``meta/haul_episodes.jsonl``.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

from datagen.dataset.reader import NO_OBJECT, open_dataset

log = logging.getLogger(__name__)

LICENSE = "apache-2.0"
TAGS = ("LeRobot", "humanoid", "unitree-g1", "construction", "synthetic")

_FILTER_SNIPPET = '''```python
import json
from pathlib import Path

from lerobot.datasets.lerobot_dataset import LeRobotDataset

root = Path("{root_hint}")
meta = [json.loads(line) for line in (root / "meta" / "haul_episodes.jsonl").open()]
wanted = [e["episode_index"] for e in meta
          if e["object"] == "{object_hint}" and 2.0 <= e["nominal_mass"] <= 4.0]
ds = LeRobotDataset("{repo_hint}", root=root, episodes=wanted)
print(ds.num_episodes, "episodes,", ds.num_frames, "frames")
```'''


def _fmt(x, nd: int = 3) -> str:
    if x is None:
        return "n/a"
    x = float(x)
    if not math.isfinite(x):
        return "none up to 30 kg" if x > 0 else "-inf"
    return f"{x:.{nd}f}"


_STAGE1_METHOD = (
    "A pretrained locomotion policy drives the legs and waist, bimanual inverse kinematics "
    "drives the arms, and the object is simulated with negligible mass (its nominal mass is "
    "recorded and used for the stability figures).")
_HEAVY_METHOD = (
    "Heavy-payload demonstrations: each episode's massless Stage-1 reference was carried "
    "with the object at its real mass (`simulated_mass` in `meta/haul_episodes.jsonl`) by "
    "the carrying policy `{policy}`; the frames are the simulated trajectory, `action` the "
    "joint targets it applied, `observation.wrist_wrench` each hand's load and "
    "`observation.reference_*` the reference it followed.")


def card_text(root: Path, *, repo_id: str | None = None) -> str:
    from datagen.dataset.validate import dataset_info, placement_text
    from datagen.dataset.writer import FEATURES, feature_table, is_heavy

    ds = open_dataset(root)
    doc = dataset_info(root)
    repo = repo_id or ds.repo_id
    tags = "\n".join(f"- {t}" for t in TAGS)
    n_frames = doc["frames"]
    size = ("n<1K" if n_frames < 1_000 else "1K<n<10K" if n_frames < 10_000
            else "10K<n<100K" if n_frames < 100_000 else "100K<n<1M" if n_frames < 1_000_000
            else "n>1M")
    lines = [
        "---",
        f"license: {LICENSE}",
        "task_categories:",
        "- robotics",
        "tags:",
        tags,
        "size_categories:",
        f"- {size}",
        "configs:",
        "- config_name: default",
        "  data_files: data/*/*.parquet",
        "---",
        "",
        f"# {repo}",
        "",
        "Synthetic Unitree G1 (29 DoF) loco-manipulation demonstrations of carrying "
        "construction objects, generated in MuJoCo by **haul** and stored as a "
        f"[LeRobot](https://github.com/huggingface/lerobot) v{str(doc['codebase_version'])[1:]} "
        "dataset. " + (_HEAVY_METHOD.format(policy=(ds.haul.get("policy") or {}).get(
            "checkpoint", "a carrying policy")) if is_heavy(ds.features) else _STAGE1_METHOD),
        "",
        "## Summary",
        "",
        "| | |",
        "|---|---|",
        f"| episodes | {doc['episodes']} |",
        f"| frames | {n_frames} ({_fmt(doc['duration_s'], 1)} s at {doc['fps']:g} fps) |",
        f"| robot | {doc['robot_type']} |",
        f"| objects | {', '.join(doc['objects']) or 'n/a'} |",
        f"| nominal mass (kg) | {_fmt(doc['masses_kg']['min'], 2)} – "
        f"{_fmt(doc['masses_kg']['max'], 2)} |",
        f"| cameras | {', '.join(doc['videos']) or 'none'} |",
        "",
        "Tasks:",
        "",
        *[f"- {t}" for t in doc["tasks"]],
        "",
        "## Per object",
        "",
        "The critical mass is the smallest nominal mass at which the combined "
        "robot + object capture point leaves the support polygon along a demo "
        "(minimum over the object's episodes; 'none up to 30 kg' when it never does).",
        "",
        "| object | episodes | mass (kg) | smallest support margin (m) | critical mass (kg) |",
        "|---|---|---|---|---|",
    ]
    for name, o in doc["objects"].items():
        crit = "none up to 30 kg" if o["never_critical"] else _fmt(o["critical_mass_kg"], 2)
        lines.append(f"| {name} | {o['episodes']} | {_fmt(o['mass_kg']['min'], 2)} – "
                     f"{_fmt(o['mass_kg']['max'], 2)} | {_fmt(o['min_support_margin_m'])} | "
                     f"{crit} |")
    lines += ["", "## Schema", "",
              "One frame per control step. Quaternions are (w, x, y, z); positions in metres, "
              "world frame unless stated.", "",
              "| feature | shape | meaning |", "|---|---|---|"]
    for name, (_, names, meaning) in feature_table(heavy=is_heavy(ds.features)).items():
        lines.append(f"| `{name}` | {len(names)} | {meaning} |")
    for k, v in doc["videos"].items():
        lines.append(f"| `{k}` | {v['shape']} | rendered camera stream ({v['codec']}) |")
    from datagen.sim import g1

    lines += ["", "Joint order (`observation.state`, `observation.velocity`, "
              "`observation.effort`, `action`):", "",
              ", ".join(f"`{j}`" for j in g1.JOINT_NAMES), ""]
    pose_names = FEATURES["observation.hand_poses"][1]
    lines += ["Pose feature element names, e.g. `observation.hand_poses`: "
              + ", ".join(f"`{n}`" for n in pose_names), ""]
    if doc["videos"]:
        lines += ["Videos are stored at the dataset fps; when a lower render rate was asked "
                  "for, each rendered image is held until the next one.", ""]
    lines += ["## How it was made", ""]
    haul = ds.haul
    if haul.get("recipe"):
        lines += [f"- recipe `{haul['recipe'].get('name')}` (digest "
                  f"`{haul['recipe'].get('digest')}`, full text in `recipe.toml` and "
                  "`meta/haul.json`)",
                  f"- seed {haul.get('seed')}; episodes requested "
                  f"{haul.get('episodes_requested')}, complete: {haul.get('complete')}"]
    if haul.get("source"):
        lines.append(f"- {haul['source']}")
    if haul.get("versions"):
        lines.append("- versions: " + ", ".join(f"{k} {v}" for k, v in haul["versions"].items()))
    gen = haul.get("generation") or {}
    if gen.get("accepted") is not None:
        lines.append(f"- quality gates: {gen.get('accepted')} episodes accepted, "
                     f"{gen.get('rejected')} rejected "
                     f"({json.dumps(gen.get('reasons', {}))})")
    if doc.get("placement_m"):
        lines.append(f"- {placement_text(doc['placement_m'])}")
    if not haul:
        lines.append("- (no meta/haul.json: provenance unknown)")
    if doc["gates"]:
        lines += ["", "### Gate figures over the accepted episodes", "",
                  "| figure | min | mean | max |", "|---|---|---|---|"]
        for g, s in doc["gates"].items():
            lines.append(f"| {g} | {_fmt(s['min'], 4)} | {_fmt(s['mean'], 4)} | "
                         f"{_fmt(s['max'], 4)} |")
    obj_hint = next((o for o in doc["objects"] if o != NO_OBJECT), "scaffold_frame")
    lines += [
        "", "## Filtering episodes by object or mass", "",
        "`meta/haul_episodes.jsonl` has one JSON object per episode (`episode_index`, "
        "`object`, `build_hash`, `nominal_mass`, `dimensions`, `grasp_frames`, `task`, "
        "`seed`, `gates`, `min_support_margin`, `critical_mass`, `phases`: the task "
        "script's phases by name with their start and end times, which "
        "`observation.task_phase` numbers, ...). Object builds "
        "(meshes, convex hulls, MJCF, USD) are in `meta/objects/<build_hash>/`. Episodes "
        f"without an object (imported motions) have `object` = `\"{NO_OBJECT}\"`; their "
        "object pose features are zeros with an identity quaternion.", "",
        _FILTER_SNIPPET.format(root_hint=f"path/to/{ds.root.name}", object_hint=obj_hint,
                               repo_hint=repo),
        "",
        "The `haul` command does the same: `haul dataset split DIR --out OUT --where "
        f"object={obj_hint},mass=2..4`.",
        "",
    ]
    return "\n".join(lines)


def write_card(root: Path, *, repo_id: str | None = None) -> Path:
    """Write ``README.md`` (the dataset card) into the dataset folder ``root``."""
    root = Path(root)
    path = root / "README.md"
    tmp = path.with_name("README.md.tmp")
    tmp.write_text(card_text(root, repo_id=repo_id))
    tmp.replace(path)
    return path
