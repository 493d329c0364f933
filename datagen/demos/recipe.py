"""Dataset recipes: TOML files that say what to carry, how, where, and how to vary it.

Every table maps onto a frozen dataclass; unknown keys are errors that name
the key and list the allowed ones, and every value is range-checked when the
recipe is built, not when an episode first uses it.

Two keys are required, because no default could be right for every recipe:
``object.kind`` (or ``object.mesh``), what is carried, and ``task.mode``, how
the episode starts. Every other key left out takes the value of the default
recipe (``datasets/scaffold_frame_carry.toml``), except ``object.mass_range``
(left out: the nominal mass is fixed) and the ``[video]`` table (left out: no
cameras, as rendering them costs time a recipe should ask for), so a short
recipe means "the default, changed here".
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from datagen.demos.errors import DemoError
from datagen.demos.path import PathError, RandomPathConfig, Segment

TASK_MODES = ("start-grasped", "pick-and-place")
PATH_MODES = ("segments", "random")
RECIPES_DIR = Path(__file__).resolve().parents[2] / "datasets"
DEFAULT_RECIPE = RECIPES_DIR / "scaffold_frame_carry.toml"
# The lowest grasp-midpoint height on a rack the G1 reaches without crouching:
# the locomotion policy has no height command, so the pelvis stays at ~0.76 m
# and only the arms reach down. Measured with the episode runner, hands 0.30-
# 0.32 m ahead of the pelvis: the scaffold frame closes its hands 2.5 cm off
# the grasps at 0.76 m and 4.9 cm off at 0.74 m (the 4-cm grasp check fails);
# the walk board reaches 0.74 m (5.5 cm off at 0.72). Picking from lower, or
# from the floor, needs a crouching lower-body policy.
MIN_RACK_HEIGHT = 0.76



class RecipeError(DemoError):
    """A recipe is malformed; the message names the key and what is allowed."""


def _range(name: str, v: tuple[float, float], lo: float = -float("inf"),
           hi: float = float("inf")) -> None:
    if len(v) != 2 or not (lo <= v[0] <= v[1] <= hi):
        raise RecipeError(f"{name} must be [min, max] with {lo} <= min <= max <= {hi}, got {list(v)}")


def _check_name(name: str) -> None:
    """A recipe's name names its datasets (``haul/<name>``): it must be a valid
    Hugging Face repository name, as Hugging Face's own check says."""
    from huggingface_hub.errors import HFValidationError
    from huggingface_hub.utils import validate_repo_id

    try:
        validate_repo_id(f"haul/{name}")
    except HFValidationError:
        raise RecipeError(
            f"recipe name {name!r} must be letters, digits, '-', '_' or '.', neither "
            "starting nor ending with '-' or '.', without '--' or '..', at most 96 "
            "characters (it names the datasets haul/<name>)") from None


@dataclass(frozen=True)
class ObjectSpec:
    kind: str = "scaffold_frame"  # a catalog name; or set `mesh`
    mesh: str | None = None
    units: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    # Randomized catalog parameters: {name: [min, max]}, sampled per episode.
    vary: dict[str, tuple[float, float]] = field(default_factory=dict)
    grasps: dict[str, Any] | None = None  # for meshes: {left = {pos, quat}, right = {...}}
    mass: float = 3.0  # nominal kg: recorded and used for stability; simulated as 0.01 g
    mass_range: tuple[float, float] | None = None  # nominal mass sampled per episode

    def __post_init__(self) -> None:
        if not self.mass > 0:
            raise RecipeError(f"object.mass must be > 0 kg, got {self.mass}")
        if self.mesh is None:
            from objects.catalog import get_kind
            from objects.errors import ObjectError

            try:
                get_kind(self.kind)
            except ObjectError as exc:
                raise RecipeError(f"object.kind: {exc}") from None
        if self.mass_range is not None:
            _range("object.mass_range", self.mass_range, 0.0)
        for k, v in self.vary.items():
            _range(f"object.vary.{k}", tuple(v))


@dataclass(frozen=True)
class CarrySpec:
    # Where the midpoint of the two grasp frames goes, in the robot's heading
    # frame (x forward, y left, z up from the floor), and the object's
    # orientation there (roll, pitch, yaw in degrees). Without ``hands`` the
    # object build's planned carry pose is used (objects.grasps.carry_hands).
    hands: tuple[float, float, float] | None = None
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    height_range: tuple[float, float] = (-0.03, 0.03)  # added to hands z per episode
    forward_range: tuple[float, float] = (-0.02, 0.02)  # added to hands x per episode

    def __post_init__(self) -> None:
        if self.hands is not None and not (0.15 <= self.hands[0] <= 0.6
                                           and 0.5 <= self.hands[2] <= 1.3):
            raise RecipeError(
                f"carry.hands must put the hands 0.15-0.6 m ahead and 0.5-1.3 m high, "
                f"got {list(self.hands)}"
            )
        _range("carry.height_range", self.height_range, -0.2, 0.2)
        _range("carry.forward_range", self.forward_range, -0.2, 0.2)


@dataclass(frozen=True)
class TaskSpec:
    mode: str = "start-grasped"  # required in a recipe file (see the module docstring)
    settle: float = 1.0  # s standing at the start
    approach_distance: float = 0.5  # m walked up to the first stand
    approach_speed: float = 0.25
    reach: float = 2.0  # s from the hands' pose to the grasp
    pregrasp_offset: float = 0.08  # m, grasps approached from behind (towards the robot)
    close: float = 0.5  # s holding after the hands close
    lift: float = 1.5  # s
    lift_height: float = 0.25  # m the object is raised off the stand
    place: float = 2.0  # s
    release: float = 0.5  # s holding after the hands open
    retreat_distance: float = 0.3  # m stepped back after the release
    end_stand: float = 1.0  # s
    # Grasp-midpoint heights on the pick and place racks (m above the floor),
    # sampled per episode; left out, the rack holds the object lift_height
    # below its carry pose.
    pick_height: tuple[float, float] | None = None
    place_height: tuple[float, float] | None = None
    # The place rack's pose relative to where the planned path arrives: a
    # sideways shift (m, left +) and a turn (degrees, left +), sampled per episode.
    place_lateral: tuple[float, float] = (0.0, 0.0)
    place_yaw_deg: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        if self.mode not in TASK_MODES:
            raise RecipeError(f"task.mode {self.mode!r} is not one of {', '.join(TASK_MODES)}")
        ranges = ("pick_height", "place_height", "place_lateral", "place_yaw_deg")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name != "mode" and f.name not in ranges and not v >= 0:
                raise RecipeError(f"task.{f.name} must be >= 0, got {v}")
        for name in ("pick_height", "place_height"):
            v = getattr(self, name)
            if v is None:
                continue
            if v[0] < MIN_RACK_HEIGHT:
                raise RecipeError(
                    f"task.{name} {list(v)} goes below {MIN_RACK_HEIGHT} m, the lowest grasp "
                    "height the G1 reaches without crouching (its locomotion policy has no "
                    f"height command); raise it to >= {MIN_RACK_HEIGHT}")
            _range(f"task.{name}", v, MIN_RACK_HEIGHT, 1.2)
        _range("task.place_lateral", self.place_lateral, -0.5, 0.5)
        _range("task.place_yaw_deg", self.place_yaw_deg, -45.0, 45.0)
        if not 0.05 <= self.approach_speed <= 0.6:
            raise RecipeError(f"task.approach_speed must be in [0.05, 0.6], got {self.approach_speed}")


@dataclass(frozen=True)
class PathSpec:
    mode: str = "random"
    segments: tuple[Segment, ...] = ()
    random: RandomPathConfig = field(default_factory=RandomPathConfig)

    def __post_init__(self) -> None:
        if self.mode not in PATH_MODES:
            raise RecipeError(f"path.mode {self.mode!r} is not one of {', '.join(PATH_MODES)}")
        if self.mode == "segments" and not self.segments:
            raise RecipeError("path.mode = 'segments' needs at least one [[path.segments]] entry")


@dataclass(frozen=True)
class RandomizeSpec:
    floor_friction: tuple[float, float] = (0.8, 1.2)
    start_yaw_deg: tuple[float, float] = (-180.0, 180.0)
    speed_scale: tuple[float, float] = (0.9, 1.1)  # multiplies every path speed

    def __post_init__(self) -> None:
        _range("randomize.floor_friction", self.floor_friction, 0.05, 3.0)
        _range("randomize.start_yaw_deg", self.start_yaw_deg, -360.0, 360.0)
        _range("randomize.speed_scale", self.speed_scale, 0.1, 2.0)


@dataclass(frozen=True)
class GateSpec:
    # The pelvis stands at ~0.76 m and dips to ~0.72 m in normal gait; below
    # 0.55 m the knees have buckled.
    min_pelvis_height: float = 0.55
    # Upright walking keeps the torso within ~0.25 rad of vertical; 0.6 rad
    # (34°) is a stumble.
    max_torso_tilt: float = 0.6
    # 95th percentile of the object's deviation from its weld poses while held.
    # A 0.01 g object cannot resist the arms, so it settles between the two
    # hands' PD-tracked poses: their disagreement (measured 1-3 cm, 0.1-0.2 rad
    # while walking) shows up here. 4 cm / 0.3 rad means the grasp came apart.
    max_weld_error: float = 0.04
    max_weld_angle: float = 0.3
    # Contacts between the object and the robot (hands excluded) deeper than
    # 1 cm mean the carry pose puts the load through the body or legs.
    max_object_robot_penetration: float = 0.01
    # Object-floor contact during the carry means it was dragged or dropped.
    max_object_floor_frames: int = 0
    # Position actuators clip at the effort limit; a joint pinned at its limit
    # for over 5 % of the episode is outside the motor's usable envelope.
    max_torque_saturation: float = 0.05
    # Stance feet should stay put: mean horizontal speed of a foot in contact
    # above 5 cm/s is skating.
    max_foot_slide: float = 0.05
    # The IK's own solution must reach the grasp targets: an unreachable
    # target leaves centimetres of error.
    max_ik_error: float = 0.04
    # The PD-tracked palms lag the IK targets while walking (DESIGN.md measured
    # ~7 cm mean with gravity compensation); 12 cm mean is a broken arm.
    max_palm_tracking_error: float = 0.12
    # Mean |PD target − angle reached| of the worst joint. The policy's PD
    # gains are soft (kp = armature · (2π · 10 Hz)²), so a joint under a steady
    # load sits load/kp from its target: with the arms on the carry pose the
    # waist pitch holds 11-13 N·m at kp 28.5 N·m/rad, 0.4-0.5 rad off. Over 14
    # accepted episodes of the seven catalog kinds the worst joint measured
    # 0.24-0.49 rad (waist pitch or an ankle pitch; the same with either
    # integrator of datagen.sim.rig), pick-and-place attempts
    # 0.34-0.38; 0.7 rad leaves 40 % above that for a joint blocked or saturated.
    max_joint_divergence: float = 0.7
    # Pick-and-place: the object must end within 15 cm of where the second
    # stand holds it (a thin frame set on edge may lean in the rack, which
    # moves its origin a few centimetres; falling off moves it tens).
    max_place_error: float = 0.15
    # Pick-and-place, checked as the attempt runs (a failure ends it there):
    # each palm must close within 4 cm of its grasp frame, the lift must raise
    # the object by at least half the planned height, and after the alignment
    # the held object's grasp midpoint must be within 3 cm of the pre-place pose.
    max_grasp_offset: float = 0.04
    min_lift_fraction: float = 0.5
    max_preplace_error: float = 0.03

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            if not getattr(self, f.name) >= 0:
                raise RecipeError(f"gates.{f.name} must be >= 0, got {getattr(self, f.name)}")


VIDEO_CAMERAS = ("follow", "head")  # datagen.demos.render draws these


@dataclass(frozen=True)
class VideoSpec:
    """Rendered camera streams ([video] table); absent means a video-free dataset.

    Videos are stored at the dataset's 50 fps (LeRobot's rule): with a lower
    ``fps`` each rendered image is held until the next render."""

    cameras: tuple[str, ...] = VIDEO_CAMERAS
    width: int = 224
    height: int = 224
    fps: float = 10.0

    def __post_init__(self) -> None:
        if not self.cameras:
            raise RecipeError(f"video.cameras needs at least one of {', '.join(VIDEO_CAMERAS)}")
        for c in self.cameras:
            if c not in VIDEO_CAMERAS:
                raise RecipeError(f"video.cameras: unknown camera {c!r}; cameras: "
                                  f"{', '.join(VIDEO_CAMERAS)}")
        if len(set(self.cameras)) != len(self.cameras):
            raise RecipeError(f"video.cameras lists a camera twice: {list(self.cameras)}")
        for name in ("width", "height"):
            v = getattr(self, name)
            if not 16 <= v <= 640:
                raise RecipeError(f"video.{name} must be in [16, 640] pixels, got {v}")
            if v % 2:
                raise RecipeError(f"video.{name} must be even (yuv420p video), got {v}")
        if not 1.0 <= self.fps <= 50.0:
            raise RecipeError(f"video.fps must be in [1, 50] (the control rate), got {self.fps}")


@dataclass(frozen=True)
class Recipe:
    name: str
    object: ObjectSpec = field(default_factory=ObjectSpec)
    carry: CarrySpec = field(default_factory=CarrySpec)
    task: TaskSpec = field(default_factory=TaskSpec)
    path: PathSpec = field(default_factory=PathSpec)
    randomize: RandomizeSpec = field(default_factory=RandomizeSpec)
    gates: GateSpec = field(default_factory=GateSpec)
    video: VideoSpec | None = None  # [video]: rendered camera streams
    episodes: int = 10
    seed: int = 0
    max_seconds: float = 150.0  # episodes longer than this are cut at planning time
    ik_every: int = 1  # control steps per IK solve
    max_attempts_factor: float = 3.0  # give up after this many attempts per wanted episode
    source: str = ""  # the TOML text, recorded in every dataset

    def __post_init__(self) -> None:
        _check_name(self.name)
        if self.episodes < 1:
            raise RecipeError(f"episodes (--episodes) must be >= 1, got {self.episodes}")
        if not 0 <= self.seed < 2**32:
            raise RecipeError(f"seed (--seed) must be in [0, 2^32), got {self.seed}")
        if not 5.0 <= self.max_seconds <= 1200.0:
            raise RecipeError(f"max_seconds must be in [5, 1200], got {self.max_seconds}")
        if self.ik_every < 1:
            raise RecipeError(f"ik_every must be >= 1, got {self.ik_every}")

    @property
    def digest(self) -> str:
        return hashlib.sha256(self.source.encode()).hexdigest()[:16]


def _convert(tp, value, where: str):
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise RecipeError(f"{where} must be a table, got {type(value).__name__}")
        return _build(tp, value, where)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return None if value is None else _convert(args[0], value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise RecipeError(f"{where} must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise RecipeError(f"{where} needs {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value,
                                                                                   strict=True)))
    if origin is dict:
        if not isinstance(value, dict):
            raise RecipeError(f"{where} must be a table, got {value!r}")
        vt = typing.get_args(tp)[1]
        return {k: _convert(vt, v, f"{where}.{k}") for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise RecipeError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise RecipeError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise RecipeError(f"{where} must be a string, got {value!r}")
        return value
    return value


def _build(cls, raw: dict, where: str):
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.name != "source"]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        prefix = f"{where}." if where else ""
        raise RecipeError(
            f"unknown recipe key {prefix}{unknown[0]}; allowed in "
            f"{where or 'the top level'}: {', '.join(names)}"
        )
    kwargs = {}
    for k, v in raw.items():
        kwargs[k] = _convert(hints[k], v, f"{where}.{k}" if where else k)
    try:
        return cls(**kwargs)
    except PathError as exc:
        raise RecipeError(f"{where}: {exc}") from exc
    except TypeError as exc:
        raise RecipeError(f"{where or 'recipe'}: {exc}") from exc


def parse_recipe(text: str, *, name: str, origin: str = "<string>") -> Recipe:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"recipe {origin} is not valid TOML: {exc}") from exc
    raw.setdefault("name", name)
    segs = raw.get("path", {}).get("segments") if isinstance(raw.get("path"), dict) else None
    if isinstance(segs, list):
        for item in segs:
            # Turns are written in degrees in recipes, radians inside.
            if isinstance(item, dict) and "angle_deg" in item:
                item["angle"] = math.radians(item.pop("angle_deg"))
    recipe = _build(Recipe, raw, "")
    _require(raw, origin)
    return dataclasses.replace(recipe, source=text)


REQUIRED_KEYS = ("object.kind", "task.mode")


def _require(raw: dict, origin: str) -> None:
    """Refuse a recipe that leaves out a key with no safe default (module docstring)."""
    obj = raw.get("object") or {}
    task = raw.get("task") or {}
    missing = []
    if "kind" not in obj and "mesh" not in obj:
        missing.append("object.kind (or object.mesh)")
    if "mode" not in task:
        missing.append(f"task.mode ({' or '.join(repr(m) for m in TASK_MODES)})")
    if missing:
        raise RecipeError(f"recipe {origin} lacks {' and '.join(missing)}; these keys are "
                          "required, every other one defaults to the default recipe's value")


def load_recipe(path: str | Path | None = None) -> Recipe:
    p = Path(path) if path is not None else DEFAULT_RECIPE
    if not p.is_file():
        choices = sorted(x.name for x in RECIPES_DIR.glob("*.toml"))
        raise RecipeError(f"recipe {str(p)!r} does not exist; recipes in datasets/: "
                          f"{', '.join(choices) or 'none'}")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise RecipeError(f"recipe {p} is not UTF-8 text (byte {exc.object[exc.start]:#04x} at "
                          f"offset {exc.start}); save it as UTF-8") from None
    recipe = parse_recipe(text, name=p.stem, origin=str(p))
    mesh = recipe.object.mesh
    if mesh is not None and not Path(mesh).expanduser().is_absolute():
        # A mesh named relative to its recipe, as a recipe beside its mesh reads.
        obj = dataclasses.replace(recipe.object, mesh=str((p.parent / mesh).resolve()))
        recipe = dataclasses.replace(recipe, object=obj)
    return recipe


def recipe_summary(r: Recipe) -> dict:
    return json.loads(json.dumps(dataclasses.asdict(r), default=str))
