"""The Unitree G1 (29 DoF) as data: joint order, default pose, actuator constants.

Everything else in haul reads the robot from here. The MJCF and the motor
constants (reflected armature, effort limits, natural-frequency PD gains) come
from mjlab's asset zoo; the joint order and default pose are those the
pretrained locomotion policy was trained with (its ONNX metadata), which agree
with mjlab's model joint for joint (tests check both).
"""

from __future__ import annotations

import importlib.util
import re
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "left_wrist_roll_joint",
    "left_wrist_pitch_joint",
    "left_wrist_yaw_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
    "right_wrist_roll_joint",
    "right_wrist_pitch_joint",
    "right_wrist_yaw_joint",
)
NUM_JOINTS = len(JOINT_NAMES)

LEG_JOINTS = tuple(range(0, 12))
WAIST_JOINTS = tuple(range(12, 15))
LEFT_ARM_JOINTS = tuple(range(15, 22))
RIGHT_ARM_JOINTS = tuple(range(22, 29))
ARM_JOINTS = LEFT_ARM_JOINTS + RIGHT_ARM_JOINTS

ROOT_BODY = "pelvis"
ANCHOR_BODY = "torso_link"
FOOT_BODIES = ("left_ankle_roll_link", "right_ankle_roll_link")
HAND_BODIES = ("left_wrist_yaw_link", "right_wrist_yaw_link")
PALM_SITES = ("left_palm", "right_palm")
# Links whose contact with the ground or the load is expected (the reward's
# "undesired contact" penalty and the penetration gate skip these).
ANKLE_AND_HAND_BODIES = (
    "left_ankle_pitch_link",
    "left_ankle_roll_link",
    "right_ankle_pitch_link",
    "right_ankle_roll_link",
    "left_wrist_roll_link",
    "left_wrist_pitch_link",
    "left_wrist_yaw_link",
    "right_wrist_roll_link",
    "right_wrist_pitch_link",
    "right_wrist_yaw_link",
)

# Default pose of the locomotion policy (DESIGN.md, verified against the policy).
_LEG_DEFAULT = (-0.312, 0.0, 0.0, 0.669, -0.363, 0.0)
_ARM_DEFAULT_LEFT = (0.2, 0.2, 0.0, 0.6, 0.0, 0.0, 0.0)
_ARM_DEFAULT_RIGHT = (0.2, -0.2, 0.0, 0.6, 0.0, 0.0, 0.0)
DEFAULT_JOINT_POS = np.array(
    _LEG_DEFAULT + _LEG_DEFAULT + (0.0, 0.0, 0.0) + _ARM_DEFAULT_LEFT + _ARM_DEFAULT_RIGHT
)
# Pelvis height that puts the feet on the floor in the default pose (mjlab's
# knees-bent keyframe).
DEFAULT_ROOT_HEIGHT = 0.76

# Which mjlab motor drives each joint (regexes as in mjlab's G1 constants).
_MOTOR_OF_JOINT: tuple[tuple[str, str], ...] = (
    (r".*_elbow_joint|.*_shoulder_(pitch|roll|yaw)_joint|.*_wrist_roll_joint", "5020"),
    (r".*_hip_pitch_joint|.*_hip_yaw_joint|waist_yaw_joint", "7520_14"),
    (r".*_hip_roll_joint|.*_knee_joint", "7520_22"),
    (r".*_wrist_pitch_joint|.*_wrist_yaw_joint", "4010"),
    (r"waist_pitch_joint|waist_roll_joint", "waist"),
    (r".*_ankle_pitch_joint|.*_ankle_roll_joint", "ankle"),
)


# mjlab's G1 motor constants (mjlab 1.6.0, asset_zoo/robots/unitree_g1/g1_constants.py):
# reflected armature (kg·m², from Unitree's rotor inertias and gear stages),
# effort limit (N·m) and velocity limit (rad/s) per motor type. The 2-motor
# linkages (waist pitch/roll, ankles) count as two 5020 motors. Copied as data
# so that haul does not import mjlab (≈ 12 s) at run time; tests/test_rig.py
# checks every number against mjlab itself.
MOTORS: dict[str, tuple[float, float, float]] = {
    "5020": (0.003609725, 25.0, 37.0),
    "7520_14": (0.01017752004132231, 88.0, 32.0),
    "7520_22": (0.025101924999999997, 139.0, 20.0),
    "4010": (0.00425, 5.0, 22.0),
    "waist": (0.00721945, 50.0, 37.0),
    "ankle": (0.00721945, 50.0, 37.0),
}
# mjlab's PD design: natural frequency 10 Hz, damping ratio 2.
NATURAL_FREQ = 10 * 2.0 * 3.1415926535
DAMPING_RATIO = 2.0


@dataclass(frozen=True)
class ActuatorConstants:
    """Per-joint actuator constants, in JOINT_NAMES order."""

    motor: tuple[str, ...]
    armature: np.ndarray
    effort_limit: np.ndarray
    velocity_limit: np.ndarray
    stiffness: np.ndarray
    damping: np.ndarray


def g1_xml_path() -> Path:
    """mjlab's G1 MJCF, located without importing mjlab."""
    spec = importlib.util.find_spec("mjlab")
    if spec is None or not spec.submodule_search_locations:
        raise FileNotFoundError("mjlab is not installed; haul needs its G1 model")
    root = Path(next(iter(spec.submodule_search_locations)))
    path = root / "asset_zoo" / "robots" / "unitree_g1" / "xmls" / "g1.xml"
    if not path.is_file():
        raise FileNotFoundError(f"mjlab's G1 MJCF is missing at {path}")
    return path


def motor_of(joint: str) -> str:
    for pattern, motor in _MOTOR_OF_JOINT:
        if re.fullmatch(pattern, joint):
            return motor
    raise KeyError(f"no G1 motor type is known for joint {joint!r}")


@cache
def actuator_constants() -> ActuatorConstants:
    """The motor constants expanded per joint, with mjlab's natural-frequency gains."""
    motors = tuple(motor_of(j) for j in JOINT_NAMES)
    arm = np.array([MOTORS[m][0] for m in motors])
    eff = np.array([MOTORS[m][1] for m in motors])
    vel = np.array([MOTORS[m][2] for m in motors])
    stiffness = arm * NATURAL_FREQ**2
    damping = 2.0 * DAMPING_RATIO * arm * NATURAL_FREQ
    return ActuatorConstants(motors, arm, eff, vel, stiffness, damping)


def joint_index(names: list[str] | tuple[str, ...]) -> np.ndarray:
    """Indices into JOINT_NAMES, with an error listing the valid names."""
    out = []
    for n in names:
        if n not in JOINT_NAMES:
            raise KeyError(f"unknown G1 joint {n!r}; valid joints: {', '.join(JOINT_NAMES)}")
        out.append(JOINT_NAMES.index(n))
    return np.asarray(out, dtype=int)
