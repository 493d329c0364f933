"""``haul dataset info`` and ``haul dataset validate``: what a dataset holds, and is it sound.

``validate`` runs every check and reports each as pass, fail or skipped (when
an earlier failure left nothing to check), with the offending episode, frame
and file. It never lets a Python traceback out: a missing, truncated or
corrupt file is one failed check saying which file and what is wrong.
"""

from __future__ import annotations

import json
import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from datagen.dataset.reader import (
    DatasetError,
    HaulDataset,
    finite_or_none,
    open_dataset,
    read_parquet,
)

log = logging.getLogger(__name__)

QUAT_TOL = 1e-3  # | |q| - 1 | allowed (float32 storage)
JOINT_LIMIT_TOL = 0.05  # rad: MuJoCo's joint limits are soft constraints
ACTION_TOL = 1e-3  # rad beyond the actuator control range
GRASP_POS_TOL = 0.08  # m drift of the object relative to a palm while held
GRASP_ANGLE_TOL = 0.3  # rad
# Heavy demonstrations carry the object at its mass in compliant welds (hand
# compliance, 50 ms): the load turns it in the palms, measured up to 0.48 rad
# (p95 0.40) at 4.8 kg on a completed carry, where the grip's strength, not
# this bound, decides whether the hand holds.
GRASP_ANGLE_TOL_HEAVY = 0.6  # rad
TIMESTAMP_TOL = 1e-4  # s, as lerobot's default tolerance
MAX_REPORTED = 5  # failures listed per check
CRITICAL_MASS_CAP_KG = 30.0

# Pose features whose quaternions must be unit: name -> offsets of each (w, x, y, z).
QUAT_FEATURES: dict[str, tuple[int, ...]] = {
    "observation.root_pose": (3,),
    "observation.anchor_pose": (3,),
    "observation.object_pose": (3,),
    "observation.hand_poses": (3, 10),
    "observation.foot_poses": (3, 10),
}


# -- info -------------------------------------------------------------------------
def _stats(values: list[float]) -> dict:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if not len(v):
        return {"min": None, "mean": None, "max": None}
    return {"min": float(v.min()), "mean": float(v.mean()), "max": float(v.max())}


def placement_accuracy(episodes: list[dict]) -> dict[str, float] | None:
    """Mean, median and 95th percentile of the place error (m) over the episodes
    (per-episode facts) that have one; None when none has (no pick-and-place)."""
    errs = [e["gates"]["place_error"] for e in episodes
            if "place_error" in (e.get("gates") or {})]
    if not errs:
        return None
    return {"episodes": len(errs), "mean": float(np.mean(errs)),
            "median": float(np.median(errs)), "p95": float(np.percentile(errs, 95))}


def placement_text(p: dict[str, float]) -> str:
    """One line of :func:`placement_accuracy`'s figures, in centimetres."""
    return (f"placement error: mean {100 * p['mean']:.1f} cm, median {100 * p['median']:.1f} cm, "
            f"p95 {100 * p['p95']:.1f} cm ({p['episodes']} episodes)")


def dataset_info(path: str | Path | HaulDataset) -> dict:
    """Summary of a dataset (a folder, or one already open): sizes, objects,
    masses, tasks, gate figures, versions."""
    ds = path if isinstance(path, HaulDataset) else open_dataset(path)
    he = ds.haul_episodes
    tasks = sorted({t for e in ds.episodes for t in (e.get("tasks") or [])})
    objects: dict[str, dict] = {}
    by_obj: dict[str, list[dict]] = defaultdict(list)
    for e in he:
        by_obj[str(e.get("object", "unknown"))].append(e)
    for name, eps in sorted(by_obj.items()):
        masses = [float(e["nominal_mass"]) for e in eps if e.get("nominal_mass") is not None]
        crit = [float(e["critical_mass"]) for e in eps if e.get("critical_mass") is not None]
        margins = [float(e["min_support_margin"]) for e in eps
                   if e.get("min_support_margin") is not None]
        cm = min(crit) if crit else None
        objects[name] = {
            "episodes": len(eps),
            "build_hashes": sorted({str(e.get("build_hash")) for e in eps if e.get("build_hash")}),
            "mass_kg": _stats(masses),
            "min_support_margin_m": finite_or_none(min(margins)) if margins else None,
            # JSON has no infinity: null with never_critical = true means the
            # margin never turns negative up to the 30 kg search cap.
            "critical_mass_kg": finite_or_none(cm),
            "never_critical": cm is not None and not math.isfinite(cm),
        }
    gate_names = sorted({k for e in he for k in (e.get("gates") or {})})
    gates = {g: _stats([(e.get("gates") or {}).get(g) for e in he]) for g in gate_names}
    frames = ds.num_frames
    return {
        "path": str(ds.root.resolve()),
        "format": ds.haul.get("format", "lerobot"),
        "codebase_version": ds.info.get("codebase_version"),
        "robot_type": ds.info.get("robot_type"),
        "episodes": ds.num_episodes,
        "frames": frames,
        "fps": ds.fps,
        "duration_s": frames / ds.fps if ds.fps else None,
        "features": len(ds.features),
        "videos": {k: {"shape": ds.features[k].get("shape"),
                       "codec": (ds.features[k].get("info") or {}).get("video.codec")}
                   for k in ds.video_keys},
        "tasks": tasks,
        "objects": objects,
        "masses_kg": _stats([e.get("nominal_mass") for e in he]),
        # Heavy demonstrations simulate the object at its mass, carried by a policy.
        "simulated_masses_kg": _stats([e.get("simulated_mass") for e in he]),
        "policies": list({json.dumps(e["policy"], sort_keys=True): e["policy"] for e in he
                          if isinstance(e.get("policy"), dict)}.values()),
        "gates": gates,
        "placement_m": placement_accuracy(he),
        "recipe": {k: ds.haul.get("recipe", {}).get(k) for k in ("name", "digest")}
        if ds.haul.get("recipe") else None,
        "seed": ds.haul.get("seed"),
        "complete": ds.haul.get("complete"),
        "versions": ds.haul.get("versions", {}),
        "source": ds.haul.get("source"),
    }


def _fmt(x: float | None, unit: str = "", nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}{unit}"


def info_text(doc: dict) -> str:
    lines = [
        f"{doc['path']}: {doc['episodes']} episodes, {doc['frames']} frames at {doc['fps']:g} fps "
        f"({_fmt(doc['duration_s'], ' s', 1)}), {doc['features']} features, "
        f"LeRobot {doc['codebase_version']}, robot {doc['robot_type']}",
    ]
    if doc.get("recipe"):
        lines.append(f"  recipe: {doc['recipe']['name']} (digest {doc['recipe']['digest']}), "
                     f"seed {doc['seed']}, complete: {doc['complete']}")
    if doc.get("source"):
        lines.append(f"  source: {doc['source']}")
    if doc["videos"]:
        lines.append("  videos: " + ", ".join(f"{k} {v['shape']} ({v['codec']})"
                                               for k, v in doc["videos"].items()))
    lines.append("  tasks:")
    lines += [f"    - {t}" for t in doc["tasks"]] or ["    (none)"]
    m = doc["masses_kg"]
    lines.append(f"  nominal masses: {_fmt(m['min'], ' kg', 2)} .. {_fmt(m['max'], ' kg', 2)} "
                 f"(mean {_fmt(m['mean'], ' kg', 2)})")
    sm = doc.get("simulated_masses_kg") or {}
    if doc.get("policies"):
        lines.append(f"  simulated masses: {_fmt(sm.get('min'), ' kg', 2)} .. "
                     f"{_fmt(sm.get('max'), ' kg', 2)} (mean {_fmt(sm.get('mean'), ' kg', 2)}), "
                     "carried by:")
        for pol in doc["policies"]:
            lines.append(f"    {pol.get('checkpoint')} (sha256 {str(pol.get('sha256'))[:16]}, "
                         f"{pol.get('kind')}, {pol.get('iterations')} iterations)")
    lines.append("  objects:")
    for name, o in doc["objects"].items():
        if o["never_critical"]:
            crit = f"none up to {CRITICAL_MASS_CAP_KG:g} kg (capture point never leaves support)"
        else:
            crit = _fmt(o["critical_mass_kg"], " kg", 2)
        lines.append(
            f"    {name}: {o['episodes']} episodes, mass {_fmt(o['mass_kg']['min'], '', 2)}.."
            f"{_fmt(o['mass_kg']['max'], ' kg', 2)}, smallest support margin "
            f"{_fmt(o['min_support_margin_m'], ' m')}, critical mass {crit}")
    if doc.get("placement_m"):
        lines.append("  " + placement_text(doc["placement_m"]))
    if doc["gates"]:
        lines.append("  gate figures (min / mean / max over episodes):")
        for g, s in doc["gates"].items():
            lines.append(f"    {g}: {_fmt(s['min'], '', 4)} / {_fmt(s['mean'], '', 4)} / "
                         f"{_fmt(s['max'], '', 4)}")
    if doc["versions"]:
        lines.append("  made with: " + ", ".join(f"{k} {v}" for k, v in doc["versions"].items()))
    return "\n".join(lines)


# -- validate ---------------------------------------------------------------------
@dataclass
class Check:
    name: str
    description: str
    status: str = "pass"  # pass | fail | skipped
    failures: list[dict] = field(default_factory=list)
    count: int = 0  # failures found (only MAX_REPORTED are listed)
    note: str = ""

    def fail(self, message: str, *, episode: int | None = None, frame: int | None = None,
             file: str | None = None) -> None:
        self.status = "fail"
        self.count += 1
        if len(self.failures) < MAX_REPORTED:
            f: dict = {"message": message}
            if episode is not None:
                f["episode"] = int(episode)
            if frame is not None:
                f["frame"] = int(frame)
            if file is not None:
                f["file"] = file
            self.failures.append(f)

    def skip(self, why: str) -> None:
        if self.status == "pass":
            self.status = "skipped"
            self.note = why

    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description, "status": self.status,
                "failures": self.failures, "failure_count": self.count, "note": self.note}


CHECKS: dict[str, str] = {
    "files": "metadata, data and video files exist and can be read",
    "schema": "features, dtypes and shapes match haul's schema",
    "timestamps": "frame indices consecutive, timestamps monotonic at the declared fps",
    "finite": "no NaN or Inf in any feature",
    "unit_quaternions": "root, anchor, object, hand and foot quaternions have unit norm",
    "joint_limits": "joint positions within the G1's joint limits (± "
                    f"{JOINT_LIMIT_TOL} rad, MuJoCo limits are soft)",
    "action_ranges": "actions within the actuators' control ranges (joint range widened by "
                     "effort limit / stiffness, as mjlab's G1 actuators)",
    "grasp_consistency": "while the hands are closed the object's pose relative to each palm "
                         f"stays within {GRASP_POS_TOL} m / {GRASP_ANGLE_TOL} rad of its pose "
                         f"at the grasp ({GRASP_ANGLE_TOL_HEAVY} rad in heavy demonstrations)",
    "episode_index": "episode indices agree between data, LeRobot metadata and haul metadata",
    "videos": "every episode's video exists, decodes, and has one frame per data frame",
}


def _rel(ds: HaulDataset, p: Path) -> str:
    try:
        return str(p.relative_to(ds.root))
    except ValueError:
        return str(p)


def validate(path: str | Path) -> dict:
    """Run every check; ``{"ok": bool, "checks": [...]}``, never raising on bad data."""
    checks = {name: Check(name, desc) for name, desc in CHECKS.items()}
    try:
        ds = open_dataset(path)
    except DatasetError as exc:
        checks["files"].fail(str(exc))
        for c in list(checks.values())[1:]:
            c.skip("the dataset's metadata cannot be read")
        return _report(path, checks)
    data_ok = True
    for p in ds.data_files():
        try:
            read_parquet(p, columns=["index"])
        except DatasetError as exc:
            checks["files"].fail(str(exc), file=_rel(ds, p))
            data_ok = False
    if data_ok:
        try:
            _ = ds.table
        except DatasetError as exc:
            checks["files"].fail(str(exc))
            data_ok = False
    _check_schema(ds, checks["schema"], data_ok)
    if not data_ok:
        for name in ("timestamps", "finite", "unit_quaternions", "joint_limits",
                     "action_ranges", "grasp_consistency"):
            checks[name].skip("data files cannot be read")
    else:
        _run(checks["timestamps"], _check_timestamps, ds)
        _run(checks["finite"], _check_finite, ds)
        _run(checks["unit_quaternions"], _check_quaternions, ds)
        _run(checks["joint_limits"], _check_joint_limits, ds)
        _run(checks["action_ranges"], _check_actions, ds)
        _run(checks["grasp_consistency"], _check_grasps, ds)
    _run(checks["episode_index"], _check_episode_index, ds, data_ok)
    _run(checks["videos"], _check_videos, ds, checks["files"])
    return _report(path, checks)


def _run(check: Check, fn, *args) -> None:
    try:
        fn(*args, check)
    except DatasetError as exc:
        check.fail(str(exc))
    except (KeyError, ValueError, IndexError, TypeError) as exc:
        check.fail(f"could not be checked: {type(exc).__name__}: {exc}")


def _report(path, checks: dict[str, Check]) -> dict:
    ok = all(c.status != "fail" for c in checks.values())
    return {"path": str(path), "ok": ok, "checks": [c.to_dict() for c in checks.values()]}


def validate_text(rep: dict) -> str:
    lines = [f"{rep['path']}: {'valid' if rep['ok'] else 'INVALID'}"]
    for c in rep["checks"]:
        mark = {"pass": "PASS", "fail": "FAIL", "skipped": "SKIP"}[c["status"]]
        lines.append(f"  {mark} {c['name']}: {c['description']}"
                     + (f" ({c['note']})" if c["note"] else ""))
        for f in c["failures"]:
            where = ", ".join(f"{k} {f[k]}" for k in ("file", "episode", "frame") if k in f)
            lines.append(f"       - {where + ': ' if where else ''}{f['message']}")
        if c["failure_count"] > len(c["failures"]):
            lines.append(f"       ... {c['failure_count'] - len(c['failures'])} more")
    return "\n".join(lines)


def _episode_frame(ds: HaulDataset, row: int) -> tuple[int, int]:
    return int(ds.column("episode_index")[row]), int(ds.column("frame_index")[row])


def _check_schema(ds: HaulDataset, check: Check, data_ok: bool) -> None:
    from datagen.dataset.writer import feature_table, is_heavy

    feats = ds.features
    if ds.haul:
        for name, (_, names, _) in feature_table(heavy=is_heavy(feats)).items():
            f = feats.get(name)
            if f is None:
                check.fail(f"feature {name!r} is missing from meta/info.json")
                continue
            if f.get("dtype") != "float32":
                check.fail(f"feature {name!r} has dtype {f.get('dtype')!r}, expected float32")
            if list(f.get("shape", [])) != [len(names)]:
                check.fail(f"feature {name!r} has shape {f.get('shape')}, expected "
                           f"[{len(names)}]")
            if f.get("names") != names:
                check.fail(f"feature {name!r} has names {f.get('names')}, expected {names}")
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        if k not in feats:
            check.fail(f"feature {k!r} is missing from meta/info.json")
    if not data_ok:
        check.skip("data files cannot be read")
        return
    import pyarrow as pa

    schema = ds.table.schema
    expect = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(),
              "bool": pa.bool_()}
    for name, f in feats.items():
        if f.get("dtype") in ("video", "image"):
            continue
        if name not in schema.names:
            check.fail(f"data has no column for feature {name!r}")
            continue
        t = schema.field(name).type
        base = t.value_type if hasattr(t, "value_type") else t
        want = expect.get(f.get("dtype"))
        if want is not None and base != want:
            check.fail(f"column {name!r} holds {base}, meta/info.json declares {f.get('dtype')}")
            continue
        shape = list(f.get("shape", [1]))
        if shape != [1] and hasattr(t, "value_type"):
            a = ds.column(name)
            if a.ndim != 2 or a.shape[1] != int(np.prod(shape)):
                bad = next((i for i in range(len(a)) if np.size(a[i]) != np.prod(shape)), 0)
                ep, fr = _episode_frame(ds, bad)
                check.fail(f"column {name!r} rows have {a.shape[1:]} values, expected {shape}",
                           episode=ep, frame=fr)


def _check_timestamps(ds: HaulDataset, check: Check) -> None:
    ts = ds.column("timestamp").astype(float)
    fi = ds.column("frame_index")
    dt = 1.0 / ds.fps
    for ep, sl in ds.episode_slices().items():
        t, f = ts[sl], fi[sl]
        bad = np.flatnonzero(f != np.arange(len(f)))
        if len(bad):
            check.fail(f"frame_index {int(f[bad[0]])} at row {bad[0]} of the episode, expected "
                       f"{int(bad[0])}", episode=ep, frame=int(f[bad[0]]))
            continue
        d = np.diff(t)
        nonmono = np.flatnonzero(d <= 0)
        if len(nonmono):
            check.fail(f"timestamp goes from {t[nonmono[0]]:.4f} to {t[nonmono[0] + 1]:.4f} s",
                       episode=ep, frame=int(nonmono[0] + 1))
            continue
        off = np.abs(t - f * dt)
        bad = np.flatnonzero(off > TIMESTAMP_TOL)
        if len(bad):
            check.fail(f"timestamp {t[bad[0]]:.5f} s is not frame {int(f[bad[0]])} at "
                       f"{ds.fps:g} fps ({f[bad[0]] * dt:.5f} s)", episode=ep,
                       frame=int(f[bad[0]]))


def _float_features(ds: HaulDataset) -> list[str]:
    return [k for k, f in ds.features.items() if f.get("dtype") in ("float32", "float64")]


def _check_finite(ds: HaulDataset, check: Check) -> None:
    for name in _float_features(ds):
        a = ds.column(name)
        a2 = a.reshape(len(a), -1)
        bad_rows = np.flatnonzero(~np.isfinite(a2).all(axis=1))
        for r in bad_rows[:MAX_REPORTED]:
            ep, fr = _episode_frame(ds, int(r))
            cols = np.flatnonzero(~np.isfinite(a2[r]))
            names = ds.features[name].get("names") or []
            which = ", ".join(names[c] if c < len(names) else str(c) for c in cols[:3])
            check.fail(f"{name} holds {a2[r, cols[0]]} ({which})", episode=ep, frame=fr)
        check.count += max(0, len(bad_rows) - MAX_REPORTED)


def _check_quaternions(ds: HaulDataset, check: Check) -> None:
    for name, offs in QUAT_FEATURES.items():
        if name not in ds.features:
            continue
        a = ds.column(name).astype(float)
        for o in offs:
            norm = np.linalg.norm(a[:, o:o + 4], axis=1)
            bad = np.flatnonzero(~(np.abs(norm - 1.0) <= QUAT_TOL))
            for r in bad[:MAX_REPORTED]:
                ep, fr = _episode_frame(ds, int(r))
                label = (ds.features[name].get("names") or [""] * (o + 1))[o]
                check.fail(f"{name} quaternion at {label} has norm {norm[r]:.5f}",
                           episode=ep, frame=fr)
            check.count += max(0, len(bad) - MAX_REPORTED)


def _rig_ranges() -> tuple[np.ndarray, np.ndarray]:
    from datagen.sim.kinematics import robot_rig

    rig = robot_rig()
    lim = rig.joint_limits
    delta = rig.effort_limit / np.maximum(rig.kp, 1e-9)
    ctrl = np.stack([lim[:, 0] - delta, lim[:, 1] + delta], axis=1)
    return lim, ctrl


def _check_range(ds: HaulDataset, check: Check, name: str, rng: np.ndarray, tol: float,
                 what: str) -> None:
    if name not in ds.features:
        check.skip(f"no {name} feature")
        return
    from datagen.sim import g1

    a = ds.column(name).astype(float)
    over = np.maximum(a - rng[:, 1] - tol, rng[:, 0] - tol - a)
    bad_rows = np.flatnonzero((over > 0).any(axis=1))
    for r in bad_rows[:MAX_REPORTED]:
        j = int(np.argmax(over[r]))
        ep, fr = _episode_frame(ds, int(r))
        check.fail(f"{g1.JOINT_NAMES[j]} {what} {a[r, j]:.4f} rad is outside "
                   f"[{rng[j, 0]:.4f}, {rng[j, 1]:.4f}]", episode=ep, frame=fr)
    check.count += max(0, len(bad_rows) - MAX_REPORTED)


def _check_joint_limits(ds: HaulDataset, check: Check) -> None:
    lim, _ = _rig_ranges()
    _check_range(ds, check, "observation.state", lim, JOINT_LIMIT_TOL, "position")


def _check_actions(ds: HaulDataset, check: Check) -> None:
    _, ctrl = _rig_ranges()
    _check_range(ds, check, "action", ctrl, ACTION_TOL, "target")


def _check_grasps(ds: HaulDataset, check: Check) -> None:
    from datagen.dataset.writer import is_heavy

    need = ("observation.hand_state", "observation.object_pose", "observation.hand_poses")
    if any(n not in ds.features for n in need):
        check.skip("no hand state / object / hand pose features")
        return
    closed = ds.column("observation.hand_state")[:, 0] > 0.5
    if not closed.any():
        check.note = "no frames with the hands closed"
        return
    angle_tol = GRASP_ANGLE_TOL_HEAVY if is_heavy(ds.features) else GRASP_ANGLE_TOL
    op = ds.column("observation.object_pose").astype(float)
    hp = ds.column("observation.hand_poses").astype(float)
    for ep, sl in ds.episode_slices().items():
        for label, start, dp, da in grasp_drifts(op[sl], hp[sl], closed[sl]):
            bad = np.flatnonzero((dp > GRASP_POS_TOL) | (da > angle_tol))
            if len(bad):
                k = int(bad[0])
                check.fail(f"object moved {dp[k]:.3f} m / {da[k]:.3f} rad relative to the "
                           f"{label} palm since the grasp at frame {start}",
                           episode=ep, frame=start + k)


def grasp_drifts(object_pose: np.ndarray, hand_poses: np.ndarray, closed: np.ndarray
                 ) -> list[tuple[str, int, np.ndarray, np.ndarray]]:
    """For each hand and each run of consecutive closed frames (a grasp) of one
    episode: (hand, the grasp's first frame, the object's drift relative to the
    palm since that frame in m and in rad, per frame of the grasp)."""
    from datagen.sim.rotations import quat_angle, quat_conj, quat_mul, quat_normalize, quat_rotate

    edges = np.diff(np.concatenate([[0], np.asarray(closed).astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    out = []
    for side, label in ((0, "left"), (1, "right")):
        p = hand_poses[:, 7 * side:7 * side + 3]
        q = quat_normalize(hand_poses[:, 7 * side + 3:7 * side + 7])
        rel_p = quat_rotate(quat_conj(q), object_pose[:, :3] - p)
        rel_q = quat_mul(quat_conj(q), quat_normalize(object_pose[:, 3:]))
        for s, e in zip(starts, ends, strict=True):
            dp = np.linalg.norm(rel_p[s:e] - rel_p[s], axis=1)
            da = quat_angle(quat_mul(quat_conj(rel_q[s]), rel_q[s:e]))
            out.append((label, int(s), dp, da))
    return out


def _check_episode_index(ds: HaulDataset, data_ok: bool, check: Check) -> None:
    meta_idx = [int(e["episode_index"]) for e in ds.episodes]
    n = len(meta_idx)
    if meta_idx != list(range(n)):
        check.fail(f"meta/episodes lists episode indices {meta_idx[:10]}..., expected 0..{n - 1}")
    if int(ds.info.get("total_episodes", -1)) != n:
        check.fail(f"meta/info.json total_episodes is {ds.info.get('total_episodes')}, "
                   f"meta/episodes lists {n}")
    total = sum(int(e["length"]) for e in ds.episodes)
    if int(ds.info.get("total_frames", -1)) != total:
        check.fail(f"meta/info.json total_frames is {ds.info.get('total_frames')}, the episode "
                   f"lengths sum to {total}")
    if ds.haul_episodes:
        he = [int(e.get("episode_index", -1)) for e in ds.haul_episodes]
        if he != list(range(n)):
            check.fail(f"meta/haul_episodes.jsonl lists episode indices {he[:10]}, "
                       f"LeRobot's metadata 0..{n - 1}", file="meta/haul_episodes.jsonl")
        for e in ds.haul_episodes:
            i = int(e.get("episode_index", -1))
            if 0 <= i < n and "frames" in e and int(e["frames"]) != int(ds.episodes[i]["length"]):
                check.fail(f"meta/haul_episodes.jsonl says {e['frames']} frames, "
                           f"meta/episodes says {ds.episodes[i]['length']}", episode=i,
                           file="meta/haul_episodes.jsonl")
    elif ds.haul:
        check.fail("meta/haul_episodes.jsonl is missing", file="meta/haul_episodes.jsonl")
    if not data_ok:
        check.skip("data files cannot be read")
        return
    slices = ds.episode_slices()
    data_eps = sorted(slices)
    if data_eps != meta_idx:
        extra = sorted(set(data_eps) - set(meta_idx))
        missing = sorted(set(meta_idx) - set(data_eps))
        check.fail(f"data holds episodes {data_eps[:10]}; metadata lists {meta_idx[:10]} "
                   f"(in data only: {extra[:5]}, in metadata only: {missing[:5]})")
    idx = ds.column("index")
    for e in ds.episodes:
        i = int(e["episode_index"])
        sl = slices.get(i)
        if sl is None:
            continue
        length = sl.stop - sl.start
        if length != int(e["length"]):
            check.fail(f"data holds {length} frames, meta/episodes says {e['length']}", episode=i)
        lo, hi = int(e["dataset_from_index"]), int(e["dataset_to_index"])
        if int(idx[sl.start]) != lo or int(idx[sl.stop - 1]) + 1 != hi:
            check.fail(f"data rows have index {int(idx[sl.start])}..{int(idx[sl.stop - 1])}, "
                       f"meta/episodes says {lo}..{hi - 1}", episode=i)


def _count_video_frames(path: Path, t0: float, t1: float, fps: float) -> int:
    import av

    n = 0
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        for frame in c.decode(stream):
            t = float(frame.pts * stream.time_base) if frame.pts is not None else frame.time
            if t0 - 0.5 / fps <= t < t1 - 0.5 / fps:
                n += 1
    return n


def _check_videos(ds: HaulDataset, files_check: Check, check: Check) -> None:
    keys = ds.video_keys
    if not keys:
        check.note = "the dataset has no videos"
        return
    counted: dict[Path, str | None] = {}
    for key in keys:
        for e in ds.episodes:
            i = int(e["episode_index"])
            try:
                p = ds.video_file(key, i)
            except KeyError as exc:
                check.fail(f"meta/episodes has no {exc} entry for {key}", episode=i)
                continue
            rel = _rel(ds, p)
            if not p.is_file():
                msg = f"video file for {key} is missing"
                check.fail(msg, episode=i, file=rel)
                if counted.get(p, "") == "":
                    files_check.fail(msg, file=rel)
                counted[p] = "missing"
                continue
            t0 = float(e[f"videos/{key}/from_timestamp"])
            t1 = float(e[f"videos/{key}/to_timestamp"])
            try:
                n = _count_video_frames(p, t0, t1, ds.fps)
            except Exception as exc:  # any decoder error means a bad file
                msg = f"video file for {key} cannot be decoded ({type(exc).__name__}: {exc})"
                check.fail(msg, episode=i, file=rel)
                if p not in counted:
                    files_check.fail(msg, file=rel)
                counted[p] = "bad"
                continue
            counted[p] = None
            if n != int(e["length"]):
                check.fail(f"{key} has {n} frames for this episode, the data has {e['length']}",
                           episode=i, file=rel)
