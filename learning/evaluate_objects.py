"""``haul eval`` over the references of several objects: one table per object and a
summary, for an object-conditioned carrying policy.

Each object's datasets are evaluated as ``learning.evaluate.evaluate`` does for one
object (same trials, same table); the summary averages the objects' rates per
mass, and its breaking mass is the lightest of theirs. Where holding an object
still at a mass already takes more than the grip's strength
(``learning.descriptor.static_grip_load``) or an arm motor's effort limit in the
references' carry pose (``learning.arm_load``), that mass's row says so with the
figure: no policy can carry it, however it walks.
"""

from __future__ import annotations

import json
from pathlib import Path

from learning.arm_load import reference_arm_load
from learning.descriptor import build_descriptor, static_grip_load
from learning.evaluate import as_json, ends_table, evaluate, figure, strip, table
from learning.grasp import GripStrength

SUMMARY_RATES = ("success_rate", "on_path_rate", "completion_rate", "avg_length_s",
                 "anchor_pos_error_m", "joint_pos_error_rad", "object_rot_error_rad")


def grip_limits(build, masses: list[float], grip: GripStrength) -> dict[str, str]:
    """Per mass beyond what the grip can hold still, the sentence that says why."""
    load = static_grip_load(build_descriptor(build), force=grip.force, torque=grip.torque)
    return {str(m): load.explain(m, force=grip.force, torque=grip.torque)
            for m in masses if m > load.max_mass}


def arm_limits(build, datasets: list[Path], masses: list[float]) -> tuple[dict[str, str], float]:
    """Per mass beyond what the arm motors hold still in the references' carry pose
    (``learning.arm_load``, over 12 frames of the last reference), the sentence that
    says why; and that heaviest mass."""
    from learning.motion import load_motions

    load = reference_arm_load(build, load_motions(datasets[0])[-1])
    return {str(m): load.explain(m) for m in masses if m > load.max_mass}, load.max_mass


def evaluate_objects(checkpoint: Path | None, *,
                     groups: dict[str, tuple[object, list[Path]]], masses: list[float],
                     **kw) -> dict:
    """``evaluate`` per object of ``groups`` (``learning.train.group_by_object``);
    ``{"objects": {name: results}, "summary": {...}}``."""
    per: dict[str, dict] = {}
    for name, (build, group) in groups.items():
        res = evaluate(checkpoint, dataset=group, masses=masses, **kw)
        res["object"] = name
        beyond_arms, res["arm_max_mass"] = arm_limits(build, group, masses)
        beyond = grip_limits(build, masses, GripStrength())
        for m, why in beyond_arms.items():
            beyond[m] = f"{beyond[m]}; {why}" if m in beyond else why
        for m, why in beyond.items():
            res["masses"][m]["beyond_grip"] = why
        per[name] = res
    return {"objects": per, "summary": summary(per)}


def summary(per: dict[str, dict]) -> dict:
    """Per mass, each rate averaged over the objects; the lightest breaking mass."""
    first = next(iter(per.values()))
    out: dict = {"masses": {}, "objects": list(per)}
    for m in first["masses"]:
        rows = [r["masses"][m] for r in per.values()]
        out["masses"][m] = {k: sum(v[k] for v in rows) / len(rows) for k in SUMMARY_RATES}
        out["masses"][m]["trials"] = sum(v["trials"] for v in rows)
    bms = [r["breaking_mass"] for r in per.values()]
    out["breaking_mass"] = None if any(b is None for b in bms) else min(bms)
    for k in ("checkpoint", "kind", "base", "iterations", "env_steps"):
        out[k] = first.get(k)
    return out


def summary_table(doc: dict) -> str:
    """The summary row per mass, in ``learning.evaluate.table``'s columns."""
    text = table([doc["summary"]]).splitlines()
    label = f"all {len(doc['objects'])} objects"
    return "\n".join([text[0], text[1]] + [
        line.replace(line.split("|")[1], f" {label} ", 1) for line in text[2:]])


def object_tables(doc: dict) -> str:
    """One section per object (its table, how trials ended, grip limits), then the
    summary."""
    parts = []
    for name, res in doc["objects"].items():
        notes = [f"- {m} kg: {v['beyond_grip']}" for m, v in res["masses"].items()
                 if v.get("beyond_grip")]
        parts.append("\n\n".join([f"### {name}", table([res]), ends_table([res])]
                                 + (["\n".join(notes)] if notes else [])))
    parts.append("### summary\n\n" + summary_table(doc))
    return "\n\n".join(parts)


def save_objects(doc: dict, out: Path) -> Path:
    """results.json (every object's results and the summary), table.md, and a Figure-2
    image per object (figure_<object>.png)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(
        {"objects": {k: json.loads(as_json(v)) for k, v in doc["objects"].items()},
         "summary": doc["summary"]}, indent=1))
    (out / "table.md").write_text(object_tables(doc) + "\n")
    for name, res in doc["objects"].items():
        figure([res], out / f"figure_{name}.png")
    return out


def strip_objects(doc: dict) -> dict:
    return {"objects": {k: strip(v) for k, v in doc["objects"].items()},
            "summary": doc["summary"]}
