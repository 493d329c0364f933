"""Per-episode quality gates: each a measured figure against a recipe bound."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.demos.episode import PHASE_ID, EpisodeResult
from datagen.demos.recipe import GateSpec
from datagen.sim.rotations import tilt_of

CARRY_PHASES = (PHASE_ID["lift"], PHASE_ID["carry"], PHASE_ID["place"])


@dataclass(frozen=True)
class GateResult:
    name: str
    value: float
    bound: float
    passed: bool

    def reason(self) -> str:
        return f"{self.name} {self.value:.4g} exceeds {self.bound:.4g}"


def _check(name: str, value: float, bound: float, *, lower: bool = False) -> GateResult:
    ok = bool(np.isfinite(value)) and (value >= bound if lower else value <= bound)
    return GateResult(name, float(value), float(bound), ok)


def joint_divergence(frames: dict[str, np.ndarray]) -> np.ndarray:
    """Per joint (haul's order), the mean |PD target − angle reached| (rad): each
    control step's target (``action``) against the joint angle at the next frame,
    the state that target was driving towards."""
    a = np.asarray(frames["action"], float)
    q = np.asarray(frames["joint_pos"], float)
    if len(a) < 2:
        return np.zeros(a.shape[1])
    return np.abs(a[:-1] - q[1:]).mean(axis=0)


def evaluate(result: EpisodeResult, bounds: GateSpec, *, effort_limit: np.ndarray,
             place_pose: np.ndarray | None = None) -> list[GateResult]:
    f = result.frames
    n = len(f["timestamp"])
    planned = result.plan.steps
    phase = f["phase"]
    carry = np.isin(phase, CARRY_PHASES)
    gates: list[GateResult] = []
    numeric = [v for k, v in f.items() if isinstance(v, np.ndarray) and v.dtype.kind == "f"]
    finite = all(np.isfinite(v).all() for v in numeric) and n == planned
    gates.append(GateResult("non_finite_state", 0.0 if finite else 1.0, 0.0, finite))
    gates.append(_check("min_pelvis_height", float(f["root_pose"][:, 2].min()),
                        bounds.min_pelvis_height, lower=True))
    tilt = tilt_of(f["anchor_pose"][:, 3:])
    gates.append(_check("max_torso_tilt", float(tilt.max()), bounds.max_torso_tilt))
    closed = f["hands_closed"].astype(bool)
    weld = f["weld"][closed] if closed.any() else np.zeros((1, 2))
    gates.append(_check("p95_weld_error", float(np.percentile(weld[:, 0], 95)),
                        bounds.max_weld_error))
    gates.append(_check("p95_weld_angle", float(np.percentile(weld[:, 1], 95)),
                        bounds.max_weld_angle))
    gates.append(_check("max_object_robot_penetration", float(f["penetration"].max()),
                        bounds.max_object_robot_penetration))
    gates.append(_check("object_floor_frames", float(f["object_floor"][carry].sum()),
                        bounds.max_object_floor_frames))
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
    ik = f["ik_error"][carry] if carry.any() else f["ik_error"]
    gates.append(_check("max_ik_error", float(ik.max()) if len(ik) else 0.0, bounds.max_ik_error))
    palm = np.linalg.norm(f["hand_poses"][:, [0, 1, 2, 7, 8, 9]].reshape(n, 2, 3)
                          - f["targets"][:, [0, 1, 2, 7, 8, 9]].reshape(n, 2, 3), axis=2)
    gates.append(_check("mean_palm_tracking_error", float(palm[carry].mean() if carry.any()
                                                          else palm.mean()),
                        bounds.max_palm_tracking_error))
    gates.append(_check("max_joint_divergence", float(joint_divergence(f).max()),
                        bounds.max_joint_divergence))
    if place_pose is not None:
        err = float(np.linalg.norm(f["object_pose"][-1, :3] - place_pose))
        gates.append(_check("place_error", err, bounds.max_place_error))
    return gates


def figures(gates: list[GateResult]) -> dict[str, float]:
    return {g.name: g.value for g in gates}


def failures(gates: list[GateResult]) -> list[str]:
    return [g.reason() for g in gates if not g.passed]
