"""Per-episode quality gates: each a measured figure against a recipe bound."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.demos.episode import PHASE_ID, PHASES, EpisodeResult
from datagen.demos.recipe import GateSpec
from datagen.sim.rotations import tilt_of

CARRY_PHASES = tuple(PHASE_ID[p] for p in ("lift", "carry", "approach_place", "align_place",
                                            "place"))


@dataclass(frozen=True)
class GateResult:
    name: str
    value: float
    bound: float
    passed: bool
    phase: str = ""  # the phase where the figure was worst ("" for whole-episode figures)

    def reason(self) -> str:
        return f"{self.name} {self.value:.4g} exceeds {self.bound:.4g}"


def _check(name: str, value: float, bound: float, *, lower: bool = False,
           phase: str = "") -> GateResult:
    ok = bool(np.isfinite(value)) and (value >= bound if lower else value <= bound)
    return GateResult(name, float(value), float(bound), ok, phase)


def _worst(phase: np.ndarray, values: np.ndarray, *, lowest: bool = False,
           where: np.ndarray | None = None) -> tuple[float, str]:
    """The worst of per-frame ``values`` (over ``where``) and the phase it fell in."""
    idx = np.arange(len(values)) if where is None else np.flatnonzero(where)
    if not len(idx):
        return 0.0, ""
    v = values[idx]
    i = idx[int(np.argmin(v) if lowest else np.argmax(v))]
    return float(values[i]), PHASES[int(phase[i])]


def joint_divergence(frames: dict[str, np.ndarray], *, offset: np.ndarray | None = None
                     ) -> np.ndarray:
    """Per joint (haul's order), the mean |PD target − angle reached| (rad): each
    control step's target (``action``) against the joint angle at the next frame,
    the state that target was driving towards. ``offset`` (T, joints): a part of
    each step's target − angle to take out first (heavy demonstrations take out
    what the held object's load explains)."""
    a = np.asarray(frames["action"], float)
    q = np.asarray(frames["joint_pos"], float)
    if len(a) < 2:
        return np.zeros(a.shape[1])
    gap = a[:-1] - q[1:]
    if offset is not None:
        gap = gap - offset[:-1]
    return np.abs(gap).mean(axis=0)


def evaluate(result: EpisodeResult, bounds: GateSpec, *, effort_limit: np.ndarray,
             place_pose: np.ndarray | None = None) -> list[GateResult]:
    f = result.frames
    n = len(f["timestamp"])
    phase = f["phase"]
    carry = np.isin(phase, CARRY_PHASES)
    gates: list[GateResult] = []
    numeric = [v for k, v in f.items() if isinstance(v, np.ndarray) and v.dtype.kind == "f"]
    finite = all(np.isfinite(v).all() for v in numeric) and (
        result.completed or result.early_stop is not None)
    gates.append(GateResult("non_finite_state", 0.0 if finite else 1.0, 0.0, finite))
    v, ph = _worst(phase, f["root_pose"][:, 2], lowest=True)
    gates.append(_check("min_pelvis_height", v, bounds.min_pelvis_height, lower=True, phase=ph))
    v, ph = _worst(phase, tilt_of(f["anchor_pose"][:, 3:]))
    gates.append(_check("max_torso_tilt", v, bounds.max_torso_tilt, phase=ph))
    closed = f["hands_closed"].astype(bool)
    weld = f["weld"][closed] if closed.any() else np.zeros((1, 2))
    gates.append(_check("p95_weld_error", float(np.percentile(weld[:, 0], 95)),
                        bounds.max_weld_error))
    gates.append(_check("p95_weld_angle", float(np.percentile(weld[:, 1], 95)),
                        bounds.max_weld_angle))
    v, ph = _worst(phase, f["penetration"])
    gates.append(_check("max_object_robot_penetration", v,
                        bounds.max_object_robot_penetration, phase=ph))
    floor = f["object_floor"] & carry
    gates.append(_check("object_floor_frames", float(floor.sum()),
                        bounds.max_object_floor_frames,
                        phase=PHASES[int(phase[np.argmax(floor)])] if floor.any() else ""))
    sat = np.abs(f["torque"]) >= 0.99 * effort_limit
    gates.append(_check("max_torque_saturation", float(sat.mean(axis=0).max()),
                        bounds.max_torque_saturation))
    # Foot sliding: horizontal speed of each foot over frames it stays in contact.
    fp = f["foot_poses"].reshape(n, 2, 7)[..., :2]
    c = f["contacts"].astype(bool)
    slides = []
    for i in range(2):
        both = c[1:, i] & c[:-1, i]
        if both.any():
            v = np.linalg.norm(np.diff(fp[:, i], axis=0), axis=1)[both] / 0.02
            slides.append(v)
    slide = float(np.mean(np.concatenate(slides))) if slides else 0.0
    gates.append(_check("mean_foot_slide", slide, bounds.max_foot_slide))
    # Reaching for a grasp is not gated: an attempt stopped before the lift has none.
    v, ph = _worst(phase, f["ik_error"], where=carry)
    gates.append(_check("max_ik_error", v, bounds.max_ik_error, phase=ph))
    palm = np.linalg.norm(f["hand_poses"][:, [0, 1, 2, 7, 8, 9]].reshape(n, 2, 3)
                          - f["targets"][:, [0, 1, 2, 7, 8, 9]].reshape(n, 2, 3), axis=2)
    gates.append(_check("mean_palm_tracking_error", float(palm[carry].mean() if carry.any()
                                                          else palm.mean()),
                        bounds.max_palm_tracking_error))
    gates.append(_check("max_joint_divergence", float(joint_divergence(f).max()),
                        bounds.max_joint_divergence))
    if place_pose is not None and result.early_stop is None:
        err = float(np.linalg.norm(f["object_pose"][-1, :3] - place_pose))
        gates.append(_check("place_error", err, bounds.max_place_error, phase="release"))
    if result.early_stop is not None:
        s = result.early_stop
        gates.append(GateResult(s.name, s.value, s.bound, False, s.phase))
    return gates


def figures(gates: list[GateResult]) -> dict[str, float]:
    return {g.name: g.value for g in gates}


def failures(gates: list[GateResult]) -> list[str]:
    return [g.reason() for g in gates if not g.passed]


def failed_phases(gates: list[GateResult]) -> dict[str, str]:
    """Each failed gate's name and the phase it failed in ("" for a whole-episode figure)."""
    return {g.name: g.phase for g in gates if not g.passed}
