"""Policy rollouts saved as haul datasets, so ``haul view ROLLOUTS --compare REFERENCE``
shows what a policy did next to the demonstration it tracked.

Each evaluated trial is recorded with Stage 1's own recorder (``datagen.sim.recorder``)
from the carry scene's state, so a rollout has every column a generated
demonstration has (robot, object, hands, feet, contacts, CoM, capture point,
support margin) and loads with ``LeRobotDataset`` like one. Its
``haul_episodes.jsonl`` row names the policy, the mass, the reference episode
and start, and how the trial ended.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from datagen.dataset.provenance import HAUL_FORMAT, REPO_PREFIX, package_versions
from datagen.sim.recorder import Contacts, EpisodeRecorder


class RolloutRecorder:
    """Frames of every env of an evaluation ``CarryEnv``, while each is alive."""

    def __init__(self, env, steps: int) -> None:
        self.env = env
        self.recs = [EpisodeRecorder(steps + 1) for _ in range(env.num_envs)]
        self.contacts = Contacts(env.scene)
        self.k = np.zeros(env.num_envs, dtype=int)

    def record(self, alive: np.ndarray, targets: np.ndarray) -> None:
        """The current state of the live envs, with the joint targets about to be sent."""
        env = self.env
        ref = env.ref_now
        for e in np.nonzero(alive)[0]:
            rec, k = self.recs[e], self.k[e]
            if k >= rec.n:
                continue
            sc, d = env.scene, env.sim.datas[e]
            rec.observe(k, sc, d, self.contacts)
            rec.action[k] = targets[e]
            rec.torque[k] = sc.rig.joint_torques(d)
            rec.command[k] = ref["command"][e]
            rec.hands_closed[k] = not env.dropped[e]
            if "hand_poses" in ref:
                rec.targets[k] = ref["hand_poses"][e]
            self.k[e] += 1

    def frames(self, e: int, mass: float) -> dict[str, np.ndarray]:
        rec = self.recs[e]
        rec.truncate(max(int(self.k[e]), 1))
        return rec.finish(self.env.scene, self.env.build, mass=mass)


def write_rollout_dataset(out: Path, *, reference: Path, episodes: list[tuple[dict, dict]],
                          policy: str) -> Path:
    """A haul dataset at ``out`` of ``(frames, info)`` rollouts, written like a
    generated one (one shard per episode, aggregated, swapped in atomically)."""
    from datagen.dataset.reader import open_dataset

    ref_meta = {int(e["episode_index"]): e
                for e in open_dataset(reference, need_haul=True).haul_episodes}
    rows = []
    for frames, info in episodes:
        src = dict(ref_meta.get(int(info["reference_episode"]), {}))
        src.update(info)
        src["simulated_mass"] = info["mass"]
        rows.append((frames, src, f"policy rollout: {info.get('kind', 'policy')}"))
    src_objects = Path(reference) / "meta" / "objects"
    objects = {d.name: d for d in src_objects.iterdir()} if src_objects.is_dir() else {}
    recipe = Path(reference) / "recipe.toml"
    return write_episodes(out, repo_id=f"{REPO_PREFIX}/rollouts", episodes=rows, haul={
        "kind": "policy-rollouts", "policy": policy,
        "reference_dataset": str(Path(reference).resolve())},
        objects=objects, recipe=recipe if recipe.is_file() else None)


def write_episodes(out: Path, *, repo_id: str, episodes: list[tuple[dict, dict, str]],
                   haul: dict, objects: dict[str, Path], recipe: Path | str | None = None
                   ) -> Path:
    """A haul dataset at ``out`` of ``(frames, haul_episodes row, task)``
    episodes (one shard each, aggregated, swapped in atomically), with
    ``haul`` in its ``meta/haul.json``, the object build folders ``objects``
    in ``meta/objects`` under their names (build hashes) and ``recipe`` (a
    file, or its text) beside it."""
    from datagen.dataset.card import write_card
    from datagen.dataset.reader import write_jsonl
    from datagen.dataset.writer import aggregate, swap_in, write_json, write_shard

    out = Path(out)
    work = out.with_name(out.name + ".work")
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    shards, rows = [], []
    for i, (frames, info, task) in enumerate(episodes):
        shard = work / f"ep{i:05d}"
        write_shard(shard, repo_id=repo_id, frames=frames, task=task)
        shards.append(shard)
        row = dict(info)
        row["episode_index"] = i
        row["frames"] = int(len(frames["timestamp"]))
        row["duration_s"] = float(row["frames"]) / 50.0
        rows.append(row)
    staging = aggregate(shards, out, repo_id=repo_id)
    meta = staging / "meta"
    write_jsonl(meta / "haul_episodes.jsonl", rows)
    write_json(meta / "haul.json", {"format": HAUL_FORMAT, **haul,
                                    "versions": package_versions(), "complete": True})
    for name, src in objects.items():
        if Path(src).is_dir():
            shutil.copytree(src, meta / "objects" / name)
    if isinstance(recipe, Path):
        shutil.copy(recipe, staging / "recipe.toml")
    elif recipe:
        (staging / "recipe.toml").write_text(recipe)
    write_card(staging)
    swap_in(staging, out)
    shutil.rmtree(work, ignore_errors=True)
    return out
