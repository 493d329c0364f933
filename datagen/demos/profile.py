"""Where Stage-1 time goes: one episode under cProfile, its own time grouped by job."""

from __future__ import annotations

import cProfile
import pstats
from collections.abc import Callable

#: (job, test on a profiled function's (file, name)); the first match wins.
JOBS: tuple[tuple[str, Callable[[str, str], bool]], ...] = (
    ("physics (mj_step, mj_forward)", lambda f, n: "mj_step" in n or "mj_forward" in n),
    ("locomotion policy (onnxruntime)", lambda f, n: "onnxruntime" in f or "InferenceSession" in n),
    ("bimanual IK (mink, daqp)", lambda f, n: any(k in f for k in ("mink", "daqp", "qpsolvers",
                                                                  "datagen/sim/ik.py"))),
    ("command tracking", lambda f, n: "command_tracking" in f),
    ("locomotion observation", lambda f, n: "datagen/sim/locomotion" in f),
    ("stability (CoM, support polygon)", lambda f, n: "stability" in f or "scipy/spatial" in f),
    ("recording", lambda f, n: "recorder" in f or "Recorder" in n or "_Recorder" in n),
    ("rotations", lambda f, n: "rotations" in f or "scipy/spatial/transform" in f),
    ("gates", lambda f, n: "gates" in f),
    ("episode script (phases, targets)", lambda f, n: "datagen/demos/episode" in f),
)


def _is_helper(filename: str, name: str) -> bool:
    """numpy and C built-ins: their time belongs to whoever called them."""
    return filename == "~" or "/numpy/" in filename


def job_of(filename: str, name: str) -> str:
    for job, test in JOBS:
        if test(filename, name):
            return job
    return "other"


def profile_call(fn: Callable[[], object]) -> dict[str, float]:
    """Share of ``fn``'s own (not cumulative) time spent in each job, plus its total."""
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    stats = pstats.Stats(prof).stats  # {(file, line, name): (cc, nc, tottime, cumtime, callers)}
    by_job: dict[str, float] = {}

    def charge(key: tuple, seconds: float, depth: int) -> None:
        filename, _, name = key
        filename = filename.replace("\\", "/")
        job = job_of(filename, name)
        callers = stats[key][4] if key in stats else {}
        if job == "other" and _is_helper(filename, name) and callers and depth < 8:
            weights = {c: v[3] for c, v in callers.items()}
            total = sum(weights.values()) or 1.0
            for c, w in weights.items():
                charge(c, seconds * w / total, depth + 1)
            return
        by_job[job] = by_job.get(job, 0.0) + seconds

    for key, (_, _, tottime, _, _) in stats.items():
        charge(key, tottime, 0)
    total = sum(by_job.values()) or 1.0
    out = {job: t / total for job, t in sorted(by_job.items(), key=lambda kv: -kv[1])}
    out["total_s"] = total
    return out
