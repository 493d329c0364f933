"""``haul generate``: many Stage-1 episodes, in parallel, into one LeRobot dataset.

Each attempt (an episode seed) is planned, simulated and gated in a worker;
accepted episodes are written by that worker as complete one-episode shards,
so writing scales with the workers. The main process keeps the published
dataset current by aggregating complete shards (lerobot's own aggregation)
into a staging folder and swapping it in: a run killed at any moment leaves
a dataset of complete episodes, and ``--resume`` picks up from the shards.
The dataset is the first N accepted attempts in seed order, whatever the
number of workers, so serial, ``--workers`` and Ray runs agree.
"""

from __future__ import annotations

import dataclasses
import gc
import hashlib
import json
import logging
import math
import os
import shutil
import sys
import time
from collections import Counter
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.dataset.provenance import HAUL_FORMAT, REPO_PREFIX, package_versions
from datagen.dataset.validate import placement_accuracy, placement_text
from datagen.demos.errors import DemoError
from datagen.demos.recipe import Recipe, parse_recipe, recipe_summary

log = logging.getLogger(__name__)

# A run whose workers keep dying (out of memory, say) stops, resumable, after this.
MAX_POOL_RESTARTS = 3


class GenerateError(DemoError):
    """Generation cannot start or continue as asked."""


# Seconds between partial-dataset publishes at least (see ``generate``).
CHECKPOINT_MIN_S = 60.0

def work_dir(out: Path) -> Path:
    return out.parent / f".{out.name}.haul-work"


def _shard_name(attempt: int) -> str:
    return f"ep_{attempt:06d}"


# -- worker side ------------------------------------------------------------------
_WORKER: dict = {}


def _worker_state(recipe: Recipe | str, recipe_name: str, policy=None):
    # Workers get the resolved Recipe (with --seed/--episodes and any other
    # overrides applied), not its TOML text; text is still accepted.
    if isinstance(recipe, str):
        recipe = parse_recipe(recipe, name=recipe_name)
    key = repr((recipe, policy))
    if _WORKER.get("key") != key:
        from datagen.demos.episode import EpisodeRunner

        _WORKER.clear()
        runner = EpisodeRunner(recipe) if policy is None else policy.runner(recipe)
        _WORKER.update(key=key, recipe=recipe, runner=runner, builds={})
    return _WORKER


def _build_for(state: dict, params: dict):
    from objects import build_object

    recipe: Recipe = state["recipe"]
    o = recipe.object
    key = json.dumps(params, sort_keys=True)
    if key not in state["builds"]:
        if o.mesh:
            from datagen.sim.carry_plan import plan_build

            # Without given grasps the mesh gets the best planned grasp that
            # passes the rig's reach and gait-collision checks.
            make = build_object if o.grasps else plan_build
            state["builds"][key] = make(Path(o.mesh), params=params, mass=o.mass,
                                        units=o.units, grasps=o.grasps, progress=False)
        else:
            state["builds"][key] = build_object(o.kind, params=params, progress=False)
    return state["builds"][key]


def _build_first_object(recipe: Recipe) -> None:
    """Build the first attempt's object in this process before any worker
    starts: a mesh that cannot be built or offers no grasp fails in seconds
    rather than after the workers' start-up, and the workers find the build in
    the object cache instead of each making it (a user mesh's decomposition
    and grasp checks take tens of seconds)."""
    from datagen.demos.episode import episode_object_params

    _build_for({"recipe": recipe, "builds": {}}, episode_object_params(recipe, 0))


def run_attempt(recipe_text: Recipe | str, recipe_name: str, attempt: int,
                shard_root: str, policy=None) -> dict:
    """Plan, simulate, gate and (if accepted) write one attempt. Runs in a worker.

    ``recipe_text`` is a resolved ``Recipe`` or a recipe's TOML text. ``policy``:
    a carrying policy (``learning.heavy_demos.CarryingPolicy``) whose runner
    carries the object at its mass along the Stage-1 reference; its ``judge``
    adds the heavy episode's gates and record fields."""
    from datagen.demos.gl import choose_gl

    # A Ray worker is a fresh process: choose before this attempt imports mujoco.
    choose_gl()
    from datagen.dataset.writer import write_shard
    from datagen.demos import gates as gates_mod
    from datagen.demos.episode import plan_episode
    from datagen.sim import g1, stability

    state = _worker_state(recipe_text, recipe_name, policy)
    recipe: Recipe = state["recipe"]
    t0, cpu0 = time.perf_counter(), time.process_time()
    ep, build = plan_episode(recipe, attempt, lambda p: _build_for(state, p))
    res = state["runner"].run(ep, build)
    place = ep.rest_poses[1][0] if len(ep.rest_poses) > 1 else None
    gate_list = gates_mod.evaluate(res, recipe.gates,
                                   effort_limit=state["runner"].effort_limit, place_pose=place)
    heavy: dict = {}
    if policy is not None:
        gate_list, heavy = state["runner"].judge(res, build, gate_list)
    fails = gates_mod.failures(gate_list)
    f = res.frames
    per_frame = stability.frame_critical_masses(
        robot_mass=float(f["robot_mass"]), robot_com=f["robot_com"],
        robot_com_vel=f["robot_com_vel"], object_com=f["object_com"],
        object_com_vel=f["object_com_vel"], polygons=f["_static_polygons"],
    )
    crit, used = stability.critical_mass(per_frame, len(f["_static_polygons"]))
    crit_any = float(per_frame.min()) if len(per_frame) else float("inf")
    info = {
        "attempt": attempt,
        "seed": ep.seed,
        "accepted": not fails,
        "reasons": fails,
        "task": ep.task,
        "mode": ep.mode,
        "object": build.name,
        "build_hash": build.build_hash,
        "object_params": ep.object_params,
        "nominal_mass": ep.nominal_mass,
        "simulated_mass": 1e-5,
        "dimensions": [float(x) for x in build.extents],
        "grasp_frames": {k: {"pos": v[0].tolist(), "quat": v[1].tolist()}
                         for k, v in build.grasp_frames.items()},
        "floor_friction": ep.floor_friction,
        "stands": [st.to_dict() for st in ep.stands],
        "build_dir": str(build.dir),
        "start_yaw": ep.start[2],
        "frames": int(len(f["timestamp"])),
        "duration_s": float(res.sim_s),
        "gates": gates_mod.figures(gate_list),
        "joint_divergence": dict(zip(g1.JOINT_NAMES,
                                     gates_mod.joint_divergence(f).round(4).tolist(),
                                     strict=True)),
        "min_support_margin": float(np.nanmin(f["support_margin"])),
        "path_end_error": float(np.linalg.norm(f["root_pose"][-1, :2]
                                               - f["ref_pose"][-1, :2])),
        "phases": res.phase_times,
        "rejected_phases": gates_mod.failed_phases(gate_list),
        "figures": res.figures,
        "critical_mass": crit,
        "critical_mass_any_frame": crit_any,
        "critical_mass_frames_used": used,
        "sim_wall_s": res.wall_s,
        "physics_steps": res.physics_steps,
        **heavy,
    }
    if not fails:
        shard = Path(shard_root) / _shard_name(attempt)
        if shard.is_dir() and not (shard / "haul_episode.json").is_file():
            # Left by a try of this attempt killed between its two writes.
            shutil.rmtree(shard)
        videos = extra = None
        if recipe.video is not None:
            from datagen.demos.render import render_for_recipe

            videos, extra, info["render"] = render_for_recipe(recipe.video, f, build,
                                                              stands=info["stands"])
        write_shard(shard, repo_id=f"{REPO_PREFIX}/{recipe.name}", frames=f, task=ep.task,
                    videos=videos, extra_features=extra)
        (shard / "haul_episode.json").write_text(json.dumps(info, default=float))
    info["wall_s"] = time.perf_counter() - t0
    # This process's CPU time on the attempt: against wall_s, the share of a
    # core the worker got (a busy or shared machine shows here, not in the code).
    info["cpu_s"] = time.process_time() - cpu0
    return info


def warm_up(recipe: Recipe, recipe_name: str, policy=None) -> None:
    """A worker's one-time costs, paid before its first attempt: the imports of
    simulation, writing and rendering, the episode runner (its ONNX session),
    and with cameras an offscreen GL context. A worker takes many attempts, so
    these are start-up, not a share of each episode."""
    from datagen.demos.gl import check_gl, choose_gl

    choose_gl()
    try:
        from datagen.dataset.writer import load_backends

        load_backends()
        _worker_state(recipe, recipe_name, policy)
        if recipe.video is not None:
            import datagen.demos.render  # noqa: F401

            check_gl()
    except Exception as exc:  # noqa: BLE001 - the attempt itself reports what is wrong
        # A failure here would break the pool with no word of its cause; the
        # first attempt meets the same fault and fails with it, as before.
        log.debug("worker warm-up stopped: %s", exc)


def _pool_init(recipe: Recipe, recipe_name: str, policy=None) -> None:
    # Each worker runs single-threaded; parallelism is across processes. That
    # includes Mesa's software rasterizer (llvmpipe, under EGL without a GPU),
    # which otherwise starts a thread per core in every worker; set before
    # the warm-up opens the first GL context.
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("LP_NUM_THREADS", "0")
    logging.getLogger().setLevel(logging.WARNING)
    warm_up(recipe, recipe_name, policy)
    # The warm-up's objects (torch, lerobot, datasets: about 400k of them) live
    # as long as the worker; frozen, the collector stops walking them, and a
    # full collection during an episode no longer costs about 0.2 CPU-s.
    gc.freeze()


# -- main side --------------------------------------------------------------------
def rejections_by_phase(infos: list[dict]) -> dict[str, int]:
    """Rejected attempts counted by ``gate@phase`` (``gate`` for whole-episode figures)."""
    out: Counter = Counter()
    for i in infos:
        if i.get("accepted"):
            continue
        for gate, phase in (i.get("rejected_phases") or {}).items():
            out[f"{gate}@{phase}" if phase else gate] += 1
    return dict(out)


@dataclass
class Summary:
    out: str
    accepted: int
    rejected: int
    reasons: dict[str, int]
    frames: int
    sim_s: float
    wall_s: float
    workers: int
    # Seconds until the first worker began its first attempt (None: nothing ran).
    startup_s: float | None = None
    episodes: list[dict] = field(default_factory=list)
    by_phase: dict[str, int] = field(default_factory=dict)  # rejections per gate@phase
    placement: dict[str, float] | None = None  # placement_accuracy of the accepted episodes

    @property
    def real_time_factor(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def acceptance_rate(self) -> float:
        n = self.accepted + self.rejected
        return self.accepted / n if n else 0.0

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("episodes")
        d["real_time_factor"] = self.real_time_factor
        d["acceptance_rate"] = self.acceptance_rate
        d["view_command"] = f"haul view {self.out}"
        return d

    def text(self) -> str:
        lines = [
            f"haul generate: {self.accepted} episodes accepted, {self.rejected} rejected "
            f"({100 * self.acceptance_rate:.0f} % of attempts accepted), "
            f"{self.frames} frames ({self.sim_s:.0f} s simulated) in {self.wall_s:.1f} s "
            f"({self.real_time_factor:.1f}x real time, {self.workers} worker(s))",
        ]
        if self.placement:
            lines.append("  " + placement_text(self.placement))
        for reason, n in sorted(self.reasons.items(), key=lambda x: -x[1]):
            lines.append(f"  rejected {n}x: {reason}")
        for where, n in sorted(self.by_phase.items(), key=lambda x: -x[1]):
            lines.append(f"  rejected {n}x by phase: {where}")
        lines.append(f"  dataset: {self.out}")
        lines.append(f"  view it: haul view {self.out}")
        return "\n".join(lines)


class _Executor:
    """Serial, process-pool or Ray execution of attempts, in submission order.

    A pool whose worker died (killed, out of memory) fails every attempt in
    flight with ``BrokenProcessPool``; :meth:`restart` replaces the workers so
    those attempts can be submitted again."""

    def __init__(self, workers: int | None, ray_address: str | None,
                 init: tuple = ()) -> None:
        """``init``: ``warm_up``'s arguments, for each local worker as it starts."""
        self.kind = "ray" if ray_address else ("pool" if (workers or 1) > 1 else "serial")
        self.workers = workers or 1
        self._pool = None
        self._init = init
        self._children: set = set()
        self._owns_ray = False
        if self.kind == "pool":
            self._pool = self._new_pool()
        elif self.kind == "serial" and init:
            warm_up(*init)
        elif self.kind == "ray":
            # Ray would otherwise re-create `uv run`'s environment in every
            # worker (and fail offline); the cluster's Python already has haul.
            os.environ.setdefault("RAY_ENABLE_UV_RUN_RUNTIME_ENV", "0")
            import ray

            self._owns_ray = not ray.is_initialized()
            if self._owns_ray:
                try:
                    ray.init(address=ray_address, log_to_driver=False, include_dashboard=False)
                except ConnectionError as exc:
                    raise GenerateError(f"--ray {ray_address}: no Ray cluster answered there "
                                        f"({exc}); start one with `ray start --head` and pass "
                                        "its address (host:6379), or 'local'") from None
            if workers is None:
                # As many attempts in flight as the cluster has CPUs, one a task.
                self.workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
            # A worker process that dies (killed, a lost node) costs only its
            # attempt: Ray runs the task again, up to this many times.
            self._remote = ray.remote(max_retries=3)(run_attempt)

    def _new_pool(self):
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        # Children that exist before the pool are not its workers: close()
        # ends only the processes this pool started.
        self._children = set(mp.active_children())
        return ProcessPoolExecutor(self.workers, mp_context=mp.get_context("spawn"),
                                   initializer=_pool_init, initargs=self._init)

    def submit(self, *args):
        if self.kind == "serial":
            return ("done", run_attempt(*args))
        if self.kind == "pool":
            return ("future", self._pool.submit(run_attempt, *args))
        return ("ray", self._remote.remote(*args))

    @staticmethod
    def ready(handle) -> bool:
        kind, h = handle
        if kind == "done":
            return True
        if kind == "future":
            return h.done()
        import ray

        done, _ = ray.wait([h], timeout=0)
        return bool(done)

    @staticmethod
    def result(handle) -> dict:
        kind, h = handle
        if kind == "done":
            return h
        if kind == "future":
            return h.result()
        import ray

        return ray.get(h)

    def cancel(self, handles: list) -> None:
        """Stop attempts no longer needed (a finished pool's workers are ended by close)."""
        for kind, h in handles:
            if kind == "future":
                h.cancel()
            elif kind == "ray":
                import ray

                ray.cancel(h, force=True)

    def restart(self) -> None:
        self.close()
        self._pool = self._new_pool()

    def close(self) -> None:
        if self.kind == "ray" and self._owns_ray:
            import ray

            # Ends the driver's threads, which print the cluster's messages.
            ray.shutdown()
        if self._pool is None:
            return
        import multiprocessing as mp

        self._pool.shutdown(wait=False, cancel_futures=True)
        for p in set(mp.active_children()) - self._children:
            p.terminate()
            p.join()
        self._pool = None


def _check_shard_schema(work: Path, *, heavy: bool = False) -> None:
    """Refuse to add episodes to finished ones written with other features (a run
    begun by another haul version): lerobot cannot merge them into one dataset."""
    from datagen.dataset.writer import feature_table

    for info in sorted((work / "shards").glob("ep_*/meta/info.json"))[:1]:
        try:
            have = {k for k in json.loads(info.read_text())["features"]
                    if k.startswith("observation.")}
        except (OSError, ValueError, KeyError):
            return  # an unreadable shard is dropped and redone by _completed's caller
        want = {k for k in feature_table(heavy=heavy) if k.startswith("observation.")}
        if have != want:
            diff = ", ".join(sorted(want - have)) or "none"
            extra = ", ".join(sorted(have - want)) or "none"
            raise GenerateError(
                f"the finished attempts in {work} were written with other dataset features "
                f"(missing now: {diff}; no longer written: {extra}), by another haul "
                "version; they cannot be merged with new ones: generate into a new --out, "
                "or delete that folder to start over")


def _completed(work: Path) -> dict[int, dict]:
    """Attempts already finished in an earlier run: accepted shards and rejections."""
    done: dict[int, dict] = {}
    shards = work / "shards"
    if shards.is_dir():
        for d in shards.iterdir():
            meta = d / "haul_episode.json"
            if d.is_dir() and d.name.startswith("ep_") and not d.name.endswith(".tmp") \
                    and meta.is_file():
                try:
                    info = json.loads(meta.read_text())
                except ValueError:
                    continue
                done[int(info["attempt"])] = info
            elif d.name.endswith(".tmp"):
                shutil.rmtree(d, ignore_errors=True)
    rej = work / "rejected.jsonl"
    if rej.is_file():
        for line in rej.read_text().splitlines():
            try:
                info = json.loads(line)
            except ValueError:
                continue  # a line cut by a kill
            done.setdefault(int(info["attempt"]), info)
    return done


def publish(recipe: Recipe, out: Path, work: Path, infos: list[dict], *, target: int,
            stats: dict, policy: dict | None = None) -> None:
    """Aggregate the accepted shards into ``out`` with haul's metadata, atomically."""
    from datagen.dataset.reader import write_jsonl
    from datagen.dataset.writer import aggregate, swap_in, write_json

    shards = [work / "shards" / _shard_name(i["attempt"]) for i in infos]
    if not shards:
        return
    staging = aggregate(shards, out, repo_id=f"{REPO_PREFIX}/{recipe.name}")
    meta = staging / "meta"
    episodes = []
    for idx, info in enumerate(infos):
        e = {k: v for k, v in info.items()
             if k not in ("accepted", "reasons", "wall_s", "cpu_s")}
        e["episode_index"] = idx
        episodes.append(e)
    write_jsonl(meta / "haul_episodes.jsonl", episodes)
    write_json(meta / "haul.json", {
        "format": HAUL_FORMAT,
        "recipe": {"name": recipe.name, "digest": recipe.digest, "source": recipe.source},
        "recipe_resolved": recipe_summary(recipe),
        "seed": recipe.seed,
        "episodes_requested": target,
        "complete": len(infos) >= target,
        "versions": package_versions(),
        "generation": stats,
        **({"kind": "heavy-demonstrations", "policy": policy} if policy else {}),
    })
    (staging / "recipe.toml").write_text(recipe.source)
    # The object builds travel with the dataset (meshes, hulls, MJCF, USD), so
    # the viewer and users can redraw or re-simulate the object.
    for info in infos:
        dst = meta / "objects" / info["build_hash"]
        if not dst.exists() and Path(info.get("build_dir", "")).is_dir():
            shutil.copytree(info["build_dir"], dst)
    from datagen.dataset.card import write_card

    write_card(staging)
    swap_in(staging, out)


def run_record(recipe: Recipe, policy: dict | None = None) -> dict:
    """What a resumed run must share with the first: every resolved field but the
    count, and the carrying policy (by its file's hash) of a heavy run."""
    fields = recipe_summary(dataclasses.replace(recipe, episodes=1, source=""))
    fields.pop("episodes")
    if policy:
        fields["policy_sha256"] = policy["sha256"]
    resolved = hashlib.sha256(repr(dataclasses.replace(recipe, episodes=1)).encode()).hexdigest()
    return {"recipe": recipe.name, "digest": resolved[:16], "seed": recipe.seed,
            "source_digest": recipe.digest, "fields": _flatten(fields)}


def _flatten(doc: dict, prefix: str = "") -> dict:
    flat = {}
    for k, v in doc.items():
        if isinstance(v, dict) and v:
            flat.update(_flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


def _record_difference(prev: dict, now: dict) -> str | None:
    """None if ``now`` continues ``prev``; else which recorded fields differ, in words."""
    if "fields" not in prev:  # a record from before fields were kept: digests only
        same = {k: prev.get(k) for k in ("recipe", "digest", "seed")} == \
            {k: now[k] for k in ("recipe", "digest", "seed")}
        return None if same else (
            f"recipe {prev.get('recipe')!r} seed {prev.get('seed')} (resolved digest "
            f"{prev.get('digest')}), this run recipe {now['recipe']!r} seed {now['seed']} "
            f"(resolved digest {now['digest']})")
    diffs = [k for k in sorted(set(prev["fields"]) | set(now["fields"]))
             if prev["fields"].get(k) != now["fields"].get(k)]
    if diffs:
        shown = "; ".join(
            f"{k}: {_was(prev, k)} then, {_was(now, k)} now" for k in diffs[:4])
        more = f" (and {len(diffs) - 4} more)" if len(diffs) > 4 else ""
        return shown + more
    if prev.get("source_digest") != now["source_digest"]:
        return "the recipe's text (every resolved value is the same: a comment or layout edit?)"
    return None


def _was(doc: dict, key: str) -> str:
    return json.dumps(doc["fields"].get(key, "unset"))


def _check_resume(out: Path, work: Path, run_doc: dict) -> None:
    """``--resume`` continues only what ``haul generate`` started with the same recipe."""
    run_file = work / "run.json"
    if out.exists() and not out.is_dir():
        raise GenerateError(f"--resume: {out} is a file, not a haul dataset; nothing was touched")
    occupied = out.is_dir() and any(out.iterdir())
    if occupied and not (out / "meta" / "haul.json").is_file():
        raise GenerateError(f"--resume: {out} is not a haul dataset (no meta/haul.json); "
                            "--resume continues only a run haul generate started, so nothing "
                            "was touched")
    if not run_file.is_file():
        if occupied:
            raise GenerateError(f"--resume: {out} holds a haul dataset but not its run record "
                                f"({run_file}), so it cannot be continued; choose another --out")
        return  # nothing there yet: the run starts
    try:
        prev = json.loads(run_file.read_text())
    except ValueError:
        raise GenerateError(f"--resume: the run record {run_file} is damaged; delete {work} "
                            "to start over") from None
    diff = _record_difference(prev, run_doc)
    if diff:
        raise GenerateError(f"--resume: {out} was started with another recipe ({diff}); resume "
                            "with the same recipe and --seed, or choose another --out")


def _check_fresh(out: Path, work: Path) -> None:
    """A new run writes only a new or empty folder; a failed run's work folder is
    cleared when it holds nothing finished, else the user picks."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        if (out / "meta" / "haul.json").is_file() and (work / "run.json").is_file():
            raise GenerateError(f"{out} already exists; pass --resume to continue it, or "
                                "choose another --out")
        if (out / "meta" / "haul.json").is_file():
            raise GenerateError(f"{out} already exists (a haul dataset without a run record "
                                "to resume); choose another --out")
        raise GenerateError(f"{out} already exists and is not a haul dataset; choose another "
                            "--out")
    if work.exists():
        if _completed(work):
            raise GenerateError(f"an earlier run of {out} left its finished attempts in {work}; "
                                "pass --resume to continue it, or delete that folder to start "
                                "over")
        log.info("clearing %s, left by an earlier run with no finished attempt", work)
        shutil.rmtree(work)


def _write_failed(out: Path, work: Path, exc: OSError) -> GenerateError:
    where = f" ({exc.filename})" if exc.filename else ""
    return GenerateError(f"writing {out} failed: {exc.strerror or exc}{where}; the episodes "
                         f"finished so far are kept in {work}: fix that and rerun with --resume "
                         "to continue")


def generate(
    recipe: Recipe,
    *,
    out: Path,
    episodes: int | None = None,
    workers: int | None = 1,
    ray_address: str | None = None,
    seed: int | None = None,
    resume: bool = False,
    progress: bool = True,
    checkpoint_every: int | None = None,
    checkpoint_min_s: float = CHECKPOINT_MIN_S,
    policy=None,
) -> Summary:
    """``policy``: a carrying policy (``learning.heavy_demos.load_carrying_policy``)
    for heavy-payload demonstrations: each episode's object is carried at its
    sampled mass along the Stage-1 reference, and the simulated trajectory is
    what is recorded. A loadable partial dataset is published every
    ``checkpoint_every`` accepted episodes (a tenth of the run by default): the
    first as soon as one episode is in, the later ones at most once per
    ``checkpoint_min_s`` seconds: each publish aggregates every
    shard so far and writes the card (seconds of the main process, which would
    otherwise take a core from the workers after every episode of a short run).
    A killed run loses nothing either way: ``--resume`` continues from its shards."""
    from datagen.dataset.output_dir import OutputError, check_writable
    from datagen.dataset.writer import recover

    if episodes is not None:
        recipe = dataclasses.replace(recipe, episodes=int(episodes))
    if seed is not None:
        recipe = dataclasses.replace(recipe, seed=int(seed))
    if workers is not None and workers < 1:
        raise GenerateError(f"--workers must be >= 1, got {workers}")
    out = Path(out).resolve()
    work = work_dir(out)
    recover(out)
    run_file = work / "run.json"
    policy_doc = policy.record() if policy is not None else None
    run_doc = run_record(recipe, policy_doc)
    if resume:
        _check_resume(out, work, run_doc)
    else:
        _check_fresh(out, work)
    try:
        check_writable(out)
    except OutputError as exc:
        raise GenerateError(str(exc)) from None
    if recipe.video is not None:
        from datagen.demos.gl import check_gl

        check_gl()
    if resume:
        _check_shard_schema(work, heavy=policy is not None)
    t0 = time.perf_counter()
    _build_first_object(recipe)
    # Connected before anything is written: a cluster that does not answer
    # leaves no work folder behind.
    executor = _Executor(workers, ray_address, init=(recipe, recipe.name, policy))
    workers = executor.workers
    try:
        (work / "shards").mkdir(parents=True, exist_ok=True)
        run_file.write_text(json.dumps(run_doc))
    except OSError:
        executor.close()
        raise
    done = _completed(work) if resume else {}
    target = recipe.episodes
    max_attempts = int(np.ceil(target * recipe.max_attempts_factor)) + 2
    checkpoint_every = checkpoint_every or max(1, target // 10)
    reasons: Counter = Counter()
    results: dict[int, dict] = dict(done)
    for info in done.values():
        for r in info.get("reasons", []):
            reasons[r.split(" ")[0]] += 1
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=target, desc="episodes", unit="ep", file=sys.stderr,
                   dynamic_ncols=True, disable=False)
    frames_new = 0
    published = -1
    last_publish = -math.inf  # the first partial dataset goes out at once

    def accepted_sorted() -> list[dict]:
        return [results[a] for a in sorted(results) if results[a]["accepted"]][:target]

    def n_accepted_prefix() -> int:
        return len(accepted_sorted())

    if bar:
        bar.update(min(n_accepted_prefix(), target))
    inflight: dict[int, tuple] = {}
    next_attempt = 0
    text = recipe  # the resolved recipe travels to the workers (picklable)
    restarts = 0
    startup: float | None = None
    try:
        while True:
            acc = sum(1 for r in results.values() if r["accepted"])
            need_more = acc + sum(1 for _ in inflight) < target + (workers - 1)
            while (len(inflight) < max(1, workers) and need_more
                   and next_attempt < max_attempts):
                if next_attempt not in results:
                    inflight[next_attempt] = executor.submit(
                        text, recipe.name, next_attempt, str(work / "shards"), policy)
                next_attempt += 1
                acc = sum(1 for r in results.values() if r["accepted"])
                need_more = acc + len(inflight) < target + (workers - 1)
            if not inflight:
                break
            finished = [a for a, h in inflight.items() if executor.ready(h)]
            if not finished:
                time.sleep(0.05)
                continue
            try:
                infos = [(a, executor.result(inflight[a])) for a in finished]
            except BrokenProcessPool:
                restarts += 1
                if restarts > MAX_POOL_RESTARTS:
                    raise GenerateError(
                        f"worker processes died {restarts} times (killed, or out of memory?); "
                        f"the finished episodes are kept in {work}: rerun with --resume to "
                        "continue") from None
                lost = sorted(inflight)
                log.warning("a worker process died; restarting the workers and retrying "
                            "attempt(s) %s", lost)
                executor.restart()
                for a in lost:
                    inflight[a] = executor.submit(text, recipe.name, a, str(work / "shards"),
                                                  policy)
                continue
            for a, info in infos:
                inflight.pop(a)
                results[a] = info
                if startup is None:
                    # Until the first worker began its first attempt: process
                    # start, imports, the runner and the object build.
                    startup = max(0.0, time.perf_counter() - t0 - info["wall_s"])
                if info["accepted"]:
                    frames_new += info["frames"]
                else:
                    for r in info["reasons"]:
                        reasons[r.split(" ")[0]] += 1
                    log.info("attempt %d rejected: %s", a, "; ".join(info["reasons"]))
                    with open(work / "rejected.jsonl", "a") as fh:
                        fh.write(json.dumps(info, default=float) + "\n")
                if bar:
                    n = n_accepted_prefix()
                    bar.n = min(n, target)
                    rej = sum(1 for r in results.values() if not r["accepted"])
                    el = time.perf_counter() - t0
                    bar.set_postfix(rejected=rej, fps=f"{frames_new / max(el, 1e-9):.0f}")
                    bar.refresh()
            n = n_accepted_prefix()
            if n >= target:
                # Attempts still in flight were spares against rejections:
                # the dataset is complete without them, so stop them.
                executor.cancel(list(inflight.values()))
                inflight.clear()
                break
            if (n - published >= checkpoint_every and n < target
                    and time.perf_counter() - last_publish >= checkpoint_min_s):
                # Keep a loadable dataset of the complete episodes so far.
                publish(recipe, out, work, accepted_sorted(), target=target,
                        stats={"partial": True}, policy=policy_doc)
                published = n
                last_publish = time.perf_counter()
    except OSError as exc:
        raise _write_failed(out, work, exc) from None
    finally:
        executor.close()
        if bar:
            bar.close()
    final = accepted_sorted()
    wall = time.perf_counter() - t0
    rejected = sum(1 for r in results.values() if not r["accepted"])
    by_phase = rejections_by_phase(list(results.values()))
    placement = placement_accuracy(final)
    stats = {"accepted": len(final), "rejected": rejected, "reasons": dict(reasons),
             "rejections_by_phase": by_phase, "placement": placement,
             "acceptance_rate": len(final) / max(len(final) + rejected, 1),
             "wall_s": wall, "startup_s": startup, "workers": workers,
             "executor": executor.kind}
    try:
        publish(recipe, out, work, final, target=target, stats=stats, policy=policy_doc)
    except OSError as exc:
        raise _write_failed(out, work, exc) from None
    if len(final) < target:
        where = (f"the dataset at {out} holds those {len(final)}, marked incomplete"
                 if final else f"no dataset was written (nothing at {out}); the rejected "
                 f"attempts are listed in {work / 'rejected.jsonl'}")
        raise GenerateError(
            f"only {len(final)} of {target} episodes passed the gates in {max_attempts} "
            f"attempts (rejections: {dict(reasons)}); {where}"
        )
    sim_s = sum(i["duration_s"] for i in final)
    return Summary(out=str(out), accepted=len(final), rejected=rejected, reasons=dict(reasons),
                   frames=sum(i["frames"] for i in final), sim_s=sim_s, wall_s=wall,
                   workers=workers, startup_s=startup, episodes=final, by_phase=by_phase,
                   placement=placement)
