"""Stage-3 rewards and terminations: named pure terms of batched state.

``carry_inputs`` turns the gathered state, its reference frame and the actions
into the errors every term reads (``CarryInputs``, one row per env); each
reward term is a function of those inputs and the reward config, and each
termination a comparison against one limit. ``reward_terms`` and
``termination_terms`` assemble them by name, so a log, a test or another
backend sees the same terms the environment sums.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from datagen.sim.rotations import quat_geodesic
from learning import terms


@dataclass(frozen=True)
class RewardConfig:
    object_weight: float = 2.0  # on r_o
    lam_p: float = 10.0  # 1/m   (exp(-e_p / 0.1 m))
    lam_w: float = 0.5
    lam_theta: float = 3.33  # 1/rad (exp(-e_θ / 0.3 rad))
    joint_weight: float = 0.5
    joint_sigma: float = 1.0  # rad, L2 over 29 joints
    anchor_rot_weight: float = 0.5
    anchor_rot_sigma: float = 0.4  # rad
    lin_vel_weight: float = 0.5
    lin_vel_sigma: float = 0.5  # m/s
    action_rate: float = 0.05
    joint_limit: float = 1.0
    # Off by default: a penalty on each hand's grip load above ``grip_onset`` of
    # its strength. Drops cause most 5-kg failures.
    grip_load: float = 0.0
    grip_onset: float = 0.5
    # Off by default: BeyondMimic's global anchor (torso) position term, weight
    # 0.5 there. The object errors are taken in the robot's heading frame, so
    # nothing else rewards staying on the path: a locomotion-prior residual
    # trained without it kept its torso 3.7-4.9 m from the path on average at
    # 4-5 kg. σ is wider than BeyondMimic's 0.3 m so that a torso a metre off
    # still feels a pull back (exp(-1/0.25) = 0.02, against 1e-5).
    anchor_pos_weight: float = 0.0
    anchor_pos_sigma: float = 0.5  # m

    def __post_init__(self) -> None:
        if not (self.grip_load >= 0 and 0 <= self.grip_onset < 1):
            raise ValueError(f"reward grip_load must be >= 0 and grip_onset in [0, 1), got "
                             f"{self.grip_load} and {self.grip_onset}")
        if not (self.anchor_pos_weight >= 0 and self.anchor_pos_sigma > 0):
            raise ValueError(f"reward anchor_pos_weight must be >= 0 and anchor_pos_sigma > 0, "
                             f"got {self.anchor_pos_weight} and {self.anchor_pos_sigma}")


@dataclass(frozen=True)
class TerminationLimits:
    max_object_error: float = 0.25  # m, heading frame
    max_object_rot_error: float = 1.0  # rad
    min_pelvis_height: float = 0.55  # m
    max_path_error: float | None = None  # m, torso from the reference's; None: no bound


@dataclass(frozen=True)
class CarryInputs:
    """What the terms read after a control step, one row per env."""

    object_pos_error: np.ndarray  # m, each robot's heading frame
    object_rot_error: np.ndarray  # rad
    joint_error: np.ndarray  # rad, L2 over the joints
    anchor_rot_error: np.ndarray  # rad, torso orientation
    lin_vel_error: np.ndarray  # m/s, pelvis horizontal velocity
    anchor_pos_error: np.ndarray  # m, torso position (world)
    pelvis_height: np.ndarray  # m
    action: np.ndarray  # (n, 29) this step's action
    prev_action: np.ndarray  # (n, 29) the last step's
    joint_pos: np.ndarray  # (n, 29)
    joint_lo: np.ndarray  # (29,) soft limits
    joint_hi: np.ndarray
    grip_load: np.ndarray  # (n, hands) wrench over strength, the step's largest
    dropped: np.ndarray  # bool: a hand let go this episode


def carry_inputs(state: dict[str, np.ndarray], ref: dict[str, np.ndarray], *,
                 action: np.ndarray, prev_action: np.ndarray, joint_lo: np.ndarray,
                 joint_hi: np.ndarray, grip_load: np.ndarray, dropped: np.ndarray,
                 object_point: np.ndarray | None = None) -> CarryInputs:
    """The errors of ``state`` against its reference frame ``ref`` (both dicts
    of root_pose, root_vel, joint_pos, object_pose, anchor_pose); the object's
    position error at ``object_point`` (its frame; ``relative_object_errors``)."""
    e_p, e_r = terms.relative_object_errors(state["root_pose"], state["object_pose"],
                                            ref["root_pose"], ref["object_pose"],
                                            about=object_point)
    anchor, ref_anchor = state["anchor_pose"], ref["anchor_pose"]
    return CarryInputs(
        object_pos_error=e_p, object_rot_error=e_r,
        joint_error=np.linalg.norm(state["joint_pos"] - ref["joint_pos"], axis=1),
        anchor_rot_error=quat_geodesic(anchor[:, 3:], ref_anchor[:, 3:]),
        lin_vel_error=np.linalg.norm(state["root_vel"][:, :2] - ref["root_vel"][:, :2], axis=1),
        anchor_pos_error=np.linalg.norm(anchor[:, :3] - ref_anchor[:, :3], axis=1),
        pelvis_height=state["root_pose"][:, 2], action=action, prev_action=prev_action,
        joint_pos=state["joint_pos"], joint_lo=joint_lo, joint_hi=joint_hi,
        grip_load=grip_load, dropped=dropped)


# -- reward terms (unweighted) -------------------------------------------------------
def object_tracking(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    """r_o = exp(−λp e_p) + λw exp(−λθ e_θ): the object in the heading frame."""
    return terms.object_tracking(x.object_pos_error, x.object_rot_error, lam_p=rc.lam_p,
                                 lam_w=rc.lam_w, lam_theta=rc.lam_theta)


def joint_tracking(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    return terms.gaussian(x.joint_error, rc.joint_sigma)


def anchor_rotation(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    return terms.gaussian(x.anchor_rot_error, rc.anchor_rot_sigma)


def linear_velocity(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    return terms.gaussian(x.lin_vel_error, rc.lin_vel_sigma)


def anchor_position(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    return terms.gaussian(x.anchor_pos_error, rc.anchor_pos_sigma)


def action_rate(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    return terms.action_rate(x.action, x.prev_action)


def joint_limit(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    return terms.joint_limit_violation(x.joint_pos, x.joint_lo, x.joint_hi)


def grip_load(x: CarryInputs, rc: RewardConfig) -> np.ndarray:
    return terms.grip_overload(x.grip_load, onset=rc.grip_onset)


Term = Callable[[CarryInputs, RewardConfig], np.ndarray]
# Name → (term, the RewardConfig field with its weight, sign). The reward is
# the sum in this order.
REWARD_TERMS: dict[str, tuple[Term, str, float]] = {
    "object": (object_tracking, "object_weight", 1.0),
    "joint": (joint_tracking, "joint_weight", 1.0),
    "anchor_rot": (anchor_rotation, "anchor_rot_weight", 1.0),
    "lin_vel": (linear_velocity, "lin_vel_weight", 1.0),
    "anchor_pos": (anchor_position, "anchor_pos_weight", 1.0),
    "action_rate": (action_rate, "action_rate", -1.0),
    "joint_limit": (joint_limit, "joint_limit", -1.0),
    "grip_load": (grip_load, "grip_load", -1.0),
}


def reward_terms(x: CarryInputs, rc: RewardConfig) -> dict[str, np.ndarray]:
    """Each weighted reward term per env; their sum is the reward."""
    return {name: sign * getattr(rc, weight) * term(x, rc)
            for name, (term, weight, sign) in REWARD_TERMS.items()}


def total_reward(parts: dict[str, np.ndarray]) -> np.ndarray:
    return sum(parts.values())


# -- terminations ---------------------------------------------------------------------
def termination_terms(x: CarryInputs, lim: TerminationLimits) -> dict[str, np.ndarray]:
    """Each reason an episode ends as a failure, per env: the robot fell, the
    object left its reference (position or orientation), a hand let go, the
    torso left the path (only with a bound)."""
    bound = np.inf if lim.max_path_error is None else lim.max_path_error
    return {
        "fell": x.pelvis_height < lim.min_pelvis_height,
        "object_position": x.object_pos_error > lim.max_object_error,
        "object_rotation": x.object_rot_error > lim.max_object_rot_error,
        "dropped": np.asarray(x.dropped, dtype=bool).copy(),
        "off_path": x.anchor_pos_error > bound,
    }
