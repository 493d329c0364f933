"""Which simulation backend runs a batch of worlds."""

from __future__ import annotations

import mujoco
import numpy as np

from learning.sim_backend import BACKENDS, BackendError, NativeBackend

# Where training runs: "cpu" steps native MuJoCo on threads and trains on the
# CPU; "cuda" steps MuJoCo Warp worlds and trains on the GPU. Each names its backend.
TRAIN_DEVICES = ("cpu", "cuda")


def check_device(device: str) -> str:
    """``device`` (one of TRAIN_DEVICES), the name of its simulation backend too;
    BackendError if it is unknown or, for "cuda", no GPU is visible."""
    if device not in TRAIN_DEVICES:
        raise BackendError(f"unknown device {device!r}; choose one of {', '.join(TRAIN_DEVICES)}")
    if device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise BackendError("--device cuda: no CUDA device is visible to torch here; "
                               "use --device cpu")
    return device


def make_backend(name: str, model: mujoco.MjModel, num_envs: int, *, bodies: np.ndarray,
                 contact_bodies: np.ndarray, threads: int = 2, root_body: int = 1,
                 bias_dofs: np.ndarray | None = None, refresh: bool = True,
                 scenes: list[mujoco.MjModel] | None = None,
                 world_scene: np.ndarray | None = None):
    """The backend called ``name`` (one of BACKENDS): "cpu" native MuJoCo on
    ``threads`` threads, "cuda" MuJoCo Warp on the GPU, "warp-cpu" MuJoCo Warp on
    its CPU device (for parity tests). ``bias_dofs`` and ``refresh``: see
    ``SimBackend``; ``scenes`` and ``world_scene`` (worlds of several scenes of
    one structure): see ``NativeBackend``."""
    if name == "cpu":
        return NativeBackend(model, num_envs, bodies=bodies, contact_bodies=contact_bodies,
                             threads=threads, root_body=root_body, bias_dofs=bias_dofs,
                             refresh=refresh, scenes=scenes, world_scene=world_scene)
    if scenes is not None and len(scenes) > 1:
        raise BackendError(f"the {name} backend simulates one scene in all its worlds; worlds "
                           "of several scenes run on the cpu backend (or one backend a scene)")
    if name in ("cuda", "warp-cpu"):
        from learning.warp_backend import WarpBackend

        return WarpBackend(model, num_envs, bodies=bodies, contact_bodies=contact_bodies,
                           device="cuda" if name == "cuda" else "cpu", root_body=root_body,
                           bias_dofs=bias_dofs, refresh=refresh)
    raise BackendError(f"unknown simulation backend {name!r}; choose one of {', '.join(BACKENDS)}")
