"""Plain-data description of an ONNX locomotion policy: how to observe and act.

A policy config names the ONNX file, the order, size and scale of each
observation term, the action scaling and the default pose. The two policies
shipped in ``holosoma-inference`` are built in (``ppo``, ``fastsac``); another
policy with a different layout is plugged in by writing a small TOML file::

    onnx = "my_policy.onnx"          # relative to the TOML file, or absolute
    input_name = "obs"
    output_name = "actions"
    action_scale = 0.25
    action_clip = 100.0
    gait_period = 1.0                # seconds; only used by the phase terms
    stand_threshold = 0.01           # |command| below which the gait phase is held
    [[obs]]
    name = "base_ang_vel"
    scale = 0.25
    [[obs]]
    name = "projected_gravity"
    ...
    [default_pose]                   # optional, per joint; else the G1 default
    left_knee_joint = 0.669

Term sizes are fixed by the term (see ``OBS_TERM_SIZES``). Gains (kp, kd),
joint order and command ranges are read from the ONNX metadata when present.
"""

from __future__ import annotations

import copy
import functools
import json
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from datagen.sim import g1
from datagen.sim.errors import SimError

OBS_TERM_SIZES: dict[str, int] = {
    "actions": g1.NUM_JOINTS,
    "base_ang_vel": 3,
    "base_lin_vel": 3,
    "command_ang_vel": 1,
    "command_lin_vel": 2,
    "cos_phase": 2,
    "dof_pos": g1.NUM_JOINTS,
    "dof_vel": g1.NUM_JOINTS,
    "projected_gravity": 3,
    "sin_phase": 2,
}

BUILTIN_POLICIES = ("ppo", "fastsac")



class PolicyConfigError(SimError):
    """A locomotion policy or its config cannot be used."""


@dataclass(frozen=True)
class ObsTerm:
    name: str
    scale: float = 1.0

    @property
    def size(self) -> int:
        return OBS_TERM_SIZES[self.name]


@dataclass(frozen=True)
class LocoPolicyConfig:
    onnx_path: Path
    obs: tuple[ObsTerm, ...]
    input_name: str = "actor_obs"
    output_name: str = "action"
    action_scale: float = 0.25
    action_clip: float = 100.0
    gait_period: float = 1.0
    stand_threshold: float = 0.01
    default_pose: np.ndarray = field(default_factory=lambda: g1.DEFAULT_JOINT_POS.copy())
    kp: np.ndarray | None = None
    kd: np.ndarray | None = None
    command_ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    name: str = "custom"

    @property
    def obs_dim(self) -> int:
        return sum(t.size for t in self.obs)

    def obs_slices(self) -> dict[str, slice]:
        out, i = {}, 0
        for t in self.obs:
            out[t.name] = slice(i, i + t.size)
            i += t.size
        return out


def _holosoma_onnx(name: str) -> Path:
    fname = {"ppo": "ppo_g1_29dof.onnx", "fastsac": "fastsac_g1_29dof.onnx"}[name]
    ref = resources.files("holosoma_inference") / "models" / "loco" / "g1_29dof" / fname
    path = Path(str(ref))
    if not path.is_file():
        raise PolicyConfigError(f"holosoma-inference does not ship {fname} at {path}")
    return path


def _holosoma_obs_terms() -> tuple[ObsTerm, ...]:
    # holosoma concatenates its actor terms in sorted name order (DESIGN.md).
    scales = {"base_ang_vel": 0.25, "dof_vel": 0.05}
    names = sorted(
        [
            "actions",
            "base_ang_vel",
            "command_ang_vel",
            "command_lin_vel",
            "cos_phase",
            "dof_pos",
            "dof_vel",
            "projected_gravity",
            "sin_phase",
        ]
    )
    return tuple(ObsTerm(n, scales.get(n, 1.0)) for n in names)


def read_onnx_metadata(path: Path) -> dict[str, object]:
    """The custom metadata of the ONNX file at ``path``, JSON values decoded.
    Kept per file version: reading it loads a whole onnxruntime session (about
    a second), and every env, runner and dataset card asks for the built-in
    policy's."""
    st = Path(path).stat()
    return copy.deepcopy(_onnx_metadata(str(Path(path).resolve()), st.st_mtime_ns, st.st_size))


@functools.lru_cache(maxsize=16)
def _onnx_metadata(path: str, mtime_ns: int, size: int) -> dict[str, object]:
    import onnxruntime as ort

    try:
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise PolicyConfigError(f"cannot load ONNX policy {path}: {exc}") from exc
    meta: dict[str, object] = {}
    for k, v in sess.get_modelmeta().custom_metadata_map.items():
        try:
            meta[k] = json.loads(v)
        except json.JSONDecodeError:
            meta[k] = v
    meta["_inputs"] = [(i.name, list(i.shape)) for i in sess.get_inputs()]
    meta["_outputs"] = [(o.name, list(o.shape)) for o in sess.get_outputs()]
    return meta


def _apply_metadata(cfg_kwargs: dict, meta: dict[str, object]) -> None:
    names = meta.get("dof_names")
    if names is not None:
        if list(names) != list(g1.JOINT_NAMES):
            bad = next(
                (f"{a!r} vs {b!r}" for a, b in zip(names, g1.JOINT_NAMES, strict=False) if a != b),
                f"{len(names)} joints vs {g1.NUM_JOINTS}",
            )
            raise PolicyConfigError(f"policy joint order differs from the G1's: {bad}")
    for key in ("kp", "kd"):
        if key in meta:
            arr = np.asarray(meta[key], dtype=float)
            if arr.shape != (g1.NUM_JOINTS,):
                raise PolicyConfigError(f"ONNX metadata {key} has shape {arr.shape}, need (29,)")
            cfg_kwargs[key] = arr
    ranges = meta.get("command_ranges")
    if isinstance(ranges, dict):
        cfg_kwargs["command_ranges"] = {k: (float(v[0]), float(v[1])) for k, v in ranges.items()}


def _check_io(cfg: LocoPolicyConfig, meta: dict[str, object]) -> None:
    inputs = dict((n, s) for n, s in meta["_inputs"])  # type: ignore[misc]
    outputs = dict((n, s) for n, s in meta["_outputs"])  # type: ignore[misc]
    if cfg.input_name not in inputs:
        raise PolicyConfigError(
            f"ONNX {cfg.onnx_path} has no input {cfg.input_name!r}; inputs: {', '.join(inputs)}"
        )
    if cfg.output_name not in outputs:
        raise PolicyConfigError(
            f"ONNX {cfg.onnx_path} has no output {cfg.output_name!r}; "
            f"outputs: {', '.join(outputs)}"
        )
    width = inputs[cfg.input_name][-1]
    if isinstance(width, int) and width != cfg.obs_dim:
        raise PolicyConfigError(
            f"ONNX {cfg.onnx_path} takes {width} observation values but its config describes "
            f"{cfg.obs_dim} ({' + '.join(f'{t.name}:{t.size}' for t in cfg.obs)})"
        )
    out_w = outputs[cfg.output_name][-1]
    if isinstance(out_w, int) and out_w != g1.NUM_JOINTS:
        raise PolicyConfigError(f"ONNX {cfg.onnx_path} outputs {out_w} actions, need 29")


def builtin_policy(name: str = "ppo") -> LocoPolicyConfig:
    if name not in BUILTIN_POLICIES:
        raise PolicyConfigError(
            f"unknown built-in policy {name!r}; choose one of {', '.join(BUILTIN_POLICIES)} "
            "or give a path to an .onnx or .toml file"
        )
    path = _holosoma_onnx(name)
    meta = read_onnx_metadata(path)
    kwargs: dict = {"onnx_path": path, "obs": _holosoma_obs_terms(), "name": name}
    _apply_metadata(kwargs, meta)
    cfg = LocoPolicyConfig(**kwargs)
    _check_io(cfg, meta)
    return cfg


_TOML_KEYS = {
    "onnx",
    "input_name",
    "output_name",
    "action_scale",
    "action_clip",
    "gait_period",
    "stand_threshold",
    "obs",
    "default_pose",
}


def policy_from_toml(path: Path) -> LocoPolicyConfig:
    try:
        raw = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise PolicyConfigError(f"cannot read policy config {path}: {exc}") from exc
    unknown = set(raw) - _TOML_KEYS
    if unknown:
        raise PolicyConfigError(
            f"policy config {path} has unknown keys {sorted(unknown)}; "
            f"allowed: {', '.join(sorted(_TOML_KEYS))}"
        )
    if "onnx" not in raw or "obs" not in raw:
        raise PolicyConfigError(f"policy config {path} needs 'onnx' and 'obs'")
    onnx = Path(raw["onnx"])
    if not onnx.is_absolute():
        onnx = path.parent / onnx
    terms = []
    for item in raw["obs"]:
        name = item.get("name")
        if name not in OBS_TERM_SIZES:
            raise PolicyConfigError(
                f"policy config {path}: unknown observation term {name!r}; "
                f"known terms: {', '.join(OBS_TERM_SIZES)}"
            )
        terms.append(ObsTerm(name, float(item.get("scale", 1.0))))
    pose = g1.DEFAULT_JOINT_POS.copy()
    for jn, val in raw.get("default_pose", {}).items():
        try:
            pose[g1.joint_index([jn])[0]] = float(val)
        except KeyError as exc:
            raise PolicyConfigError(f"policy config {path}: {exc.args[0]}") from exc
    kwargs: dict = {
        "onnx_path": onnx,
        "obs": tuple(terms),
        "default_pose": pose,
        "name": path.stem,
    }
    for k in ("input_name", "output_name"):
        if k in raw:
            kwargs[k] = str(raw[k])
    for k in ("action_scale", "action_clip", "gait_period", "stand_threshold"):
        if k in raw:
            kwargs[k] = float(raw[k])
    if not onnx.is_file():
        raise PolicyConfigError(f"policy config {path}: ONNX file {onnx} does not exist")
    meta = read_onnx_metadata(onnx)
    _apply_metadata(kwargs, meta)
    cfg = LocoPolicyConfig(**kwargs)
    _check_io(cfg, meta)
    return cfg


def resolve_policy(spec: str) -> LocoPolicyConfig:
    """``ppo``, ``fastsac``, a path to a policy TOML, or a path to an ONNX file
    with holosoma's G1 layout."""
    if spec in BUILTIN_POLICIES:
        return builtin_policy(spec)
    path = Path(spec)
    if not path.exists():
        raise PolicyConfigError(
            f"policy {spec!r} is neither a built-in ({', '.join(BUILTIN_POLICIES)}) "
            "nor an existing file"
        )
    if path.suffix == ".toml":
        return policy_from_toml(path)
    if path.suffix == ".onnx":
        meta = read_onnx_metadata(path)
        kwargs: dict = {"onnx_path": path, "obs": _holosoma_obs_terms(), "name": path.stem}
        _apply_metadata(kwargs, meta)
        cfg = LocoPolicyConfig(**kwargs)
        _check_io(cfg, meta)
        return cfg
    raise PolicyConfigError(f"policy file {path} must end in .onnx or .toml")
