"""``haul eval``: held-out references at fixed masses, the reference paper's metrics.

Trials cycle through the held-out references (seeds never used in training)
and through start points 0, 10, 20 s … into them (deterministic rollouts
of the same reference from the same start would only repeat each other),
without randomization or noise, with the policy's mean action, and run until
the reference ends or a termination (fall, object lost, drop). Success is the
reference paper's: the object carried for over 30 s without being dropped (or the
robot falling). Completion: the whole reference. On path: a success with the
torso never more than PATH_BOUND_M from the reference's, which the paper's
criterion does not ask (the object is judged in the robot's heading frame).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
from pathlib import Path

import numpy as np
import torch

from datagen.sim.figure2 import FRAME, object_angles
from datagen.sim.rig import CONTROL_DT
from learning.carry_env import CarryEnv, CarryEnvConfig, CurriculumConfig, recorded_overrides
from learning.rollouts import RolloutRecorder
from learning.run_record import RunRecord

log = logging.getLogger(__name__)
SUCCESS_S = 30.0
EVAL_BATCH = 8  # trials simulated at once: each scene holds about a quarter of a GB
START_STRIDE_S = 10.0
# A success on the path: the torso never farther than this from the reference's
# (residual_loco_3100 carries 5 kg with the torso 5-7 m away on average, which
# the paper's success criterion does not see).
PATH_BOUND_M = 1.0


def trial_starts(lengths: list[int], trials: int) -> list[tuple[int, int]]:
    """(motion, start frame) per trial: motions in turn, then later starts, each
    start leaving more than the 30-s success window of reference."""
    out = []
    stride = int(START_STRIDE_S / CONTROL_DT)
    need = int((SUCCESS_S + 1.0) / CONTROL_DT)
    for i in range(trials):
        m = i % len(lengths)
        start = (i // len(lengths)) * stride
        last = max(lengths[m] - need, 0)
        out.append((m, start % (last + 1) if last else 0))
    return out


def is_success(carried_s: float, *, completed: bool = False) -> bool:
    """Carried over 30 s without a drop or fall (a trial that completes a shorter
    reference also counts)."""
    return carried_s > SUCCESS_S or completed


END_CAUSES = ("completed", "dropped", "fell", "object_position", "object_rotation")


def end_cause(*, timed_out: bool, dropped: bool, fell: bool, pos_error: float,
              rot_error: float, max_pos_error: float, max_rot_error: float) -> str:
    """Why a trial ended, one of END_CAUSES. A drop (the grip let go) is named
    before a fall, and a fall before the object drifting from its reference,
    since each of the earlier ones brings the later ones with it."""
    if timed_out:
        return "completed"
    if dropped:
        return "dropped"
    if fell:
        return "fell"
    if pos_error > max_pos_error:
        return "object_position"
    if rot_error > max_rot_error:
        return "object_rotation"
    raise ValueError("the trial ended without a timeout or a termination")


def breaking_mass(per_mass: dict[float, float], *, threshold: float = 0.5) -> float | None:
    """Heaviest mass at which at least ``threshold`` of trials succeed."""
    ok = [m for m, s in per_mass.items() if s >= threshold]
    return max(ok) if ok else None


def checkpoint_budget(checkpoint: Path, meta: RunRecord) -> tuple[int, int]:
    """(iterations, env-steps) behind ``checkpoint``. haul names checkpoints
    model_<iterations>.pt; the run's haul_run.json holds its latest count,
    which is later than an earlier checkpoint's while the run goes on."""
    its, steps = int(meta.iterations), int(meta.env_steps)
    stem = Path(checkpoint).stem
    if stem.startswith("model_") and stem[6:].isdigit() and its > 0:
        n = int(stem[6:])
        return n, steps // its * n
    return its, steps


class CheckpointPolicy:
    """A carrying checkpoint's mean action for a ``CarryEnv`` (None: the base alone)."""

    def __init__(self, checkpoint: Path | None, env: CarryEnv, meta: RunRecord) -> None:
        """``meta``: the checkpoint's run record."""
        self.actor = None
        if checkpoint is not None:
            from learning.ppo import PPOConfig, load_checkpoint, make_runner

            ppo = PPOConfig(**{k: tuple(v) if isinstance(v, list) else v
                               for k, v in meta.ppo.items()})
            # rsl-rl prints its model summaries at every load (once an episode in
            # heavy generation): kept at debug level, off stdout (--json) and the
            # progress bar.
            summary = io.StringIO()
            with contextlib.redirect_stdout(summary):
                runner = make_runner(env, ppo, checkpoint.parent / "eval_tmp",
                                     zero_last_layer=False)
                load_checkpoint(runner, checkpoint)
            log.debug("%s", summary.getvalue())
            self.actor = runner.get_inference_policy()

    def __call__(self, obs) -> torch.Tensor:
        if self.actor is None:  # the base alone: zero residual
            return torch.zeros(obs["actor"].shape[0], 29)
        with torch.inference_mode():
            return self.actor(obs)


class CheckpointActor:
    """A carrying checkpoint (None: the base alone) as an evaluation actor. An
    actor (this, or ``learning.lerobot_actor.LeRobotActor``) gives the trials'
    env config and, per batch of trials, the callable mapping the env's
    observation to its action."""

    def __init__(self, checkpoint: Path | None, meta: RunRecord, *, base: str = "loco") -> None:
        self.checkpoint, self.meta, self.base = checkpoint, meta, base
        self.policy: CheckpointPolicy | None = None

    def env_config(self, *, mass: float, max_s: float) -> CarryEnvConfig:
        return trial_config(self.meta if self.checkpoint else None, mass=mass, max_s=max_s,
                            base=self.base)

    def start(self, env: CarryEnv) -> CheckpointPolicy:
        if self.policy is None:
            self.policy = CheckpointPolicy(self.checkpoint, env, self.meta)
        return self.policy

    def close(self) -> None:
        """Nothing held beyond the loaded policy."""


def held_out_references(datasets: list[Path]) -> tuple[list, list[int], dict, object]:
    """The held-out motions of each dataset, each motion's dataset index, the
    held-out episodes (a list for one dataset, by resolved path for several)
    and the object build, which every dataset must share: one policy, one
    object."""
    from learning.train import TrainError, dataset_build, split_motions

    builds = [dataset_build(ds) for ds in datasets]
    for ds, other in zip(datasets[1:], builds[1:], strict=True):
        if Path(other.dir).name != Path(builds[0].dir).name:
            raise TrainError(f"{ds} holds object build {Path(other.dir).name}, "
                             f"{datasets[0]} holds {Path(builds[0].dir).name}: evaluate one "
                             "object at a time")
    motions, source, held_by = split_motions(datasets, held_out_side=True)
    held_out = next(iter(held_by.values())) if len(datasets) == 1 else held_by
    return motions, source, held_out, builds[0]


@dataclasses.dataclass
class _Trials:
    """Per-trial outcomes of one batch of trials at one mass."""
    length: np.ndarray
    completed: np.ndarray
    ends: list[str]
    sums: dict[str, np.ndarray]
    counts: np.ndarray
    max_anchor: np.ndarray
    rpy: list[list[np.ndarray]]
    frames: list[dict]


@dataclasses.dataclass
class _Shared:
    """Built by an evaluation's first batch, used by the rest: the references'
    replayed gait phases."""
    gait_tracks: list | None = None


def _run_trials(trials: list[tuple[int, int]], *, motions: list, build, cfg: CarryEnvConfig,
                mass: float, actor, max_s: float, record: bool, shared: _Shared) -> _Trials:
    """Run ``trials`` (motion, start frame) side by side in one env of as many
    scenes, until each ends or ``max_s``."""
    n = len(trials)
    env = CarryEnv(motions, build, dataclasses.replace(cfg, num_envs=n), eval_mass=mass,
                   gait_tracks=shared.gait_tracks)
    shared.gait_tracks = env.gait_tracks
    obs = env.reset_to(np.array([m for m, _ in trials]), np.array([s for _, s in trials]))
    policy = actor.start(env)
    alive = np.ones(n, dtype=bool)
    length = np.zeros(n)
    completed = np.zeros(n, dtype=bool)
    ends = ["completed"] * n
    sums = {k: np.zeros(n) for k in ("anchor", "joint", "obj_rot")}
    counts = np.zeros(n)
    max_anchor = np.zeros(n)
    rpy: list[list[np.ndarray]] = [[] for _ in range(n)]
    horizon = min(int(max_s / CONTROL_DT), max(mo.length for mo in motions))
    recorder = RolloutRecorder(env, horizon) if record else None
    for _ in range(horizon):
        act = policy(obs)
        if recorder is not None:
            recorder.record(alive, env.targets_for(act.numpy().astype(np.float64)))
        obs, _, done, extras = env.step(act)
        m = env.last_metrics
        d = done.numpy()
        # As the step left them: an ended trial's world is reset by now.
        angles = object_angles(m["root_quat"], m["object_quat"])
        for e in np.nonzero(alive)[0]:
            sums["anchor"][e] += m["anchor_pos_error"][e]
            max_anchor[e] = max(max_anchor[e], m["anchor_pos_error"][e])
            sums["joint"][e] += m["joint_error"][e]
            sums["obj_rot"][e] += m["object_rot_error"][e]
            counts[e] += 1
            rpy[e].append(angles[e])
            if d[e]:
                timeout = bool(extras["time_outs"][e])
                alive[e] = False
                length[e] = counts[e] * CONTROL_DT
                completed[e] = timeout
                ends[e] = end_cause(
                    timed_out=timeout, dropped=bool(m["dropped"][e]),
                    fell=bool(m["fell"][e]), pos_error=float(m["object_pos_error"][e]),
                    rot_error=float(m["object_rot_error"][e]),
                    max_pos_error=cfg.max_object_error,
                    max_rot_error=cfg.max_object_rot_error)
        if not alive.any():
            break
    length[alive] = counts[alive] * CONTROL_DT
    completed[alive] = True
    frames = [recorder.frames(e, mass) for e in range(n)] if recorder is not None else []
    env.close()
    return _Trials(length, completed, ends, sums, counts, max_anchor, rpy, frames)


def trial_config(meta: RunRecord | None, *, mass: float, max_s: float,
                 base: str = "loco") -> CarryEnvConfig:
    """The env a checkpoint's trials run in: its recorded action scales and
    limits, no randomization, at ``mass``. ``meta`` None: the base alone (a
    residual env fed zero residuals) on ``base``."""
    from learning.train import kind_config

    recorded = recorded_overrides(meta.env_config) if meta is not None else {}
    base = meta.env_config.get("base", "loco") if meta is not None else base
    return kind_config(meta.kind if meta is not None else "residual",
                       CarryEnvConfig(num_envs=1, randomize=False, episode_s=max_s, base=base,
                                      curriculum=CurriculumConfig(target_mass=max(mass, 0.1)),
                                      **recorded))


def evaluate(checkpoint: Path | None, *, dataset: Path | list[Path], masses: list[float],
             episodes: int = 4, run_meta: RunRecord | None = None, max_s: float = 120.0,
             base: str | None = None, rollouts: Path | None = None,
             batch: int | None = EVAL_BATCH, actor=None) -> dict:
    """``dataset``: one or several datasets of the same object; trials cycle
    through all their held-out references. ``base``: the frozen base for
    ``checkpoint=None`` (the base alone); a checkpoint's own run records its
    base. ``rollouts``: also save every trial as a haul dataset there.
    ``batch``: trials simulated at once (None: all); the worlds of a batch share
    one model per thread, and a batch of 8 takes about 0.45 GB. ``actor``: act
    with another kind of policy instead of ``checkpoint`` (with it None), such
    as ``learning.lerobot_actor.LeRobotActor``."""
    from learning.train import TrainError

    datasets = [Path(d) for d in dataset] if isinstance(dataset, list | tuple) else [Path(dataset)]
    if rollouts is not None and len(datasets) > 1:
        raise TrainError("--rollouts saves trials against one reference dataset; "
                         f"got {len(datasets)}")
    if actor is not None and checkpoint is not None:
        raise TrainError("evaluate one policy at a time: a checkpoint or an actor, not both")
    motions, source, held, build = held_out_references(datasets)
    trials = trial_starts([mo.length for mo in motions], episodes)
    if actor is None:
        meta = run_meta or (RunRecord.of_checkpoint(checkpoint) if checkpoint
                            else RunRecord(kind="base"))
        base = (meta.env_config.get("base", "loco") if checkpoint else base) or "loco"
        actor = CheckpointActor(checkpoint, meta, base=base)
        results: dict = {"checkpoint": str(checkpoint) if checkpoint else "base-only",
                         "kind": meta.kind, "base": base}
        results["iterations"], results["env_steps"] = (
            checkpoint_budget(checkpoint, meta) if checkpoint else (0, 0))
    else:
        results = actor.describe()
    results |= {"masses": {}, "held_out_episodes": held}

    def where(mi: int) -> dict:
        """A trial's reference; its dataset too when there are several."""
        ref = {"reference_episode": motions[mi].episode_index}
        if len(datasets) > 1:
            ref["reference_dataset"] = str(datasets[source[mi]])
        return ref
    if batch is not None and batch < 1:
        raise TrainError(f"evaluation batch must be at least 1 trial, got {batch}")
    results["trial_batch"] = min(batch or len(trials), len(trials))
    traces = {}
    saved: list[tuple[dict, dict]] = []
    size = batch or len(trials)
    shared = _Shared()
    for mass in masses:
        cfg = actor.env_config(mass=mass, max_s=max_s)
        parts = [_run_trials(trials[i:i + size], motions=motions, build=build, cfg=cfg,
                             mass=mass, actor=actor, max_s=max_s,
                             record=rollouts is not None, shared=shared)
                 for i in range(0, len(trials), size)]
        n = len(trials)
        length = np.concatenate([p.length for p in parts])
        completed = np.concatenate([p.completed for p in parts])
        counts = np.concatenate([p.counts for p in parts])
        max_anchor = np.concatenate([p.max_anchor for p in parts])
        ends = [x for p in parts for x in p.ends]
        rpy = [x for p in parts for x in p.rpy]
        sums = {k: np.concatenate([p.sums[k] for p in parts]) for k in parts[0].sums}
        if rollouts is not None:
            frames = [f for p in parts for f in p.frames]
            for e, (mi, st) in enumerate(trials):
                saved.append((frames[e], {
                    "kind": results["kind"], "mass": mass, "trial": e,
                    "reference_episode": motions[mi].episode_index,
                    "reference_start_s": st * CONTROL_DT, "carried_s": float(length[e]),
                    "completed": bool(completed[e]),
                    "success": is_success(length[e], completed=completed[e])}))
        succ = [is_success(length[e], completed=completed[e]) for e in range(n)]
        kept_path = [succ[e] and max_anchor[e] <= PATH_BOUND_M for e in range(n)]
        c = np.maximum(counts, 1)
        results["masses"][str(mass)] = {
            "success_rate": float(np.mean(succ)),
            "on_path_rate": float(np.mean(kept_path)),
            "completion_rate": float(np.mean(completed)),
            "avg_length_s": float(np.mean(length)),
            "anchor_pos_error_m": float(np.mean(sums["anchor"] / c)),
            "joint_pos_error_rad": float(np.mean(sums["joint"] / c)),
            "object_rot_error_rad": float(np.mean(sums["obj_rot"] / c)),
            "trials": n,
            "ends": {c: ends.count(c) for c in END_CAUSES},
            "trial_results": [{**where(mi), "start_s": st * CONTROL_DT,
                               "carried_s": float(length[e]), "end": ends[e],
                               "max_anchor_pos_error_m": float(max_anchor[e])}
                              for e, (mi, st) in enumerate(trials)],
        }
        traces[str(mass)] = [np.asarray(r).tolist() for r in rpy[:1]]
    per = {float(k): v["success_rate"] for k, v in results["masses"].items()}
    results["breaking_mass"] = breaking_mass(per)
    results["_traces"] = traces
    results["trial_starts_s"] = [[motions[m].episode_index, st * CONTROL_DT] for m, st in trials]
    if len(datasets) > 1:
        results["trial_datasets"] = [str(datasets[source[m]]) for m, _ in trials]
    if rollouts is not None:
        from learning.rollouts import write_rollout_dataset

        write_rollout_dataset(Path(rollouts), reference=datasets[0], episodes=saved,
                              policy=results["checkpoint"])
        results["rollouts"] = str(Path(rollouts).resolve())
    return results


KIND_NAMES = {"base": "base alone", "residual": "residual", "scratch": "learn from scratch",
              "finetune": "fine-tuning", "lerobot": "LeRobot"}


def method_label(r: dict) -> str:
    """"residual on the Stage-2 tracker", "base alone: locomotion prior",
    "LeRobot act (act_stage1), 2000 steps", …"""
    kind = r.get("kind", "residual")
    if kind == "lerobot":
        return (f"LeRobot {r.get('policy_type', 'policy')} ({r.get('name', '?')}), "
                f"{r.get('iterations', 0)} steps")
    base = "locomotion prior" if r.get("base", "loco") == "loco" else "Stage-2 tracker"
    if kind == "base":
        return f"base alone: {base}"
    its = f", {r['iterations']} it" if r.get("iterations") else ""
    if kind == "scratch":
        return KIND_NAMES[kind] + its
    return f"{KIND_NAMES.get(kind, kind)} ({base}){its}"


def on_path(v: dict) -> str:
    """The share of trials that succeed on the path, '-' for evaluations saved
    before it was measured."""
    return f"{100 * v['on_path_rate']:.0f} %" if "on_path_rate" in v else "-"


def table(results: list[dict]) -> str:
    lines = ["| method | mass (kg) | success | completion | on path | avg length (s) | "
             "anchor pos (m) | joint pos (rad) | object rot (rad) | env-steps | iterations | "
             "breaking mass |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        for mass, v in r["masses"].items():
            bm = r["breaking_mass"]
            lines.append(
                f"| {method_label(r)} | {mass} | {100 * v['success_rate']:.0f} % | "
                f"{100 * v['completion_rate']:.0f} % | {on_path(v)} | {v['avg_length_s']:.2f} | "
                f"{v['anchor_pos_error_m']:.3f} | {v['joint_pos_error_rad']:.3f} | "
                f"{v['object_rot_error_rad']:.3f} | {_or_dash(r['env_steps'])} | {r['iterations']} | "
                f"{'-' if bm is None else f'{bm:.1f}'} |")
    return "\n".join(lines)


def _or_dash(v) -> str:
    """A figure, or '-' where a method has none (a LeRobot policy's env-steps)."""
    return "-" if v is None else str(v)


def ends_table(results: list[dict]) -> str:
    """How the trials ended, per method and mass (evaluations saved before
    end causes were recorded are left out)."""
    names = [c.replace("_", " ") for c in END_CAUSES]
    lines = ["| method | mass (kg) | " + " | ".join(names) + " | when they ended (s) |",
             "|---|---|" + "---|" * (len(names) + 1)]
    for r in results:
        for mass, v in r["masses"].items():
            if "ends" not in v:
                continue
            times = ", ".join(f"{t['carried_s']:.1f}" for t in v.get("trial_results", [])
                              if t["end"] != "completed")
            lines.append(f"| {method_label(r)} | {mass} | "
                         + " | ".join(str(v["ends"][c]) for c in END_CAUSES)
                         + f" | {times or '-'} |")
    return "\n".join(lines)


def figure(results: list[dict], path: Path, *, mass: float | None = None) -> Path:
    """The Figure-2 object roll, pitch, yaw (``datagen.sim.figure2``), one panel
    per method, at ``mass`` (default: each result's first mass), the first trial's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(results), 1, figsize=(8, 2.5 * len(results)), squeeze=False)
    for ax, r in zip(axes[:, 0], results, strict=True):
        traces = r["_traces"]
        key = str(float(mass)) if mass is not None else next(iter(traces))
        if key not in traces:
            raise ValueError(f"{method_label(r)} was not evaluated at {mass} kg; it has "
                             f"{', '.join(traces)}")
        tr = traces[key]
        a = np.asarray(tr[0]) if tr and len(tr[0]) else np.zeros((1, 3))
        t = np.arange(len(a)) * CONTROL_DT
        for i, name in enumerate(("roll", "pitch", "yaw")):
            ax.plot(t, a[:, i], label=name)
        ax.set_title(f"{method_label(r)} ({key} kg)")
        ax.set_ylabel(f"object angle (rad)\n{FRAME}", fontsize=8)
        ax.legend(loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def save(results: dict, out: Path) -> Path:
    """results.json, traces.json (the figure's orientation traces), table.md, figure.png."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(as_json(results))
    (out / "traces.json").write_text(json.dumps(results["_traces"]))
    (out / "table.md").write_text(table([results]) + "\n\n" + ends_table([results]) + "\n")
    figure([results], out / "figure.png")
    return out


def load(folder: Path) -> dict:
    """An evaluation saved by ``save`` (``haul eval --out``)."""
    folder = Path(folder)
    try:
        res = json.loads((folder / "results.json").read_text())
        res["_traces"] = json.loads((folder / "traces.json").read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{folder} does not hold a haul eval (results.json and traces.json): "
                         f"{exc}") from None
    return res


def report(folders: list[Path], out: Path, *, mass: float | None = None) -> str:
    """One table and one Figure-2 panel set over several evaluations."""
    results = [load(f) for f in folders]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    md = table(results) + "\n\n" + ends_table(results)
    (out / "table.md").write_text(md + "\n")
    figure(results, out / "figure.png", mass=mass)
    return md


def strip(results: dict) -> dict:
    return {k: v for k, v in results.items() if not k.startswith("_")}


def as_json(results: dict) -> str:
    return json.dumps(strip(results), indent=2, default=lambda o: dataclasses.asdict(o)
                      if dataclasses.is_dataclass(o) else str(o))
