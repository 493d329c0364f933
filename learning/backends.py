"""Which simulation backend runs a batch of worlds."""

from __future__ import annotations

import mujoco
import numpy as np

from learning.sim_backend import BACKENDS, BackendError, NativeBackend


def make_backend(name: str, model: mujoco.MjModel, num_envs: int, *, bodies: np.ndarray,
                 contact_bodies: np.ndarray, threads: int = 2, root_body: int = 1,
                 bias_dofs: np.ndarray | None = None, refresh: bool = True):
    """The backend called ``name`` (one of BACKENDS). ``bias_dofs`` and
    ``refresh``: see ``SimBackend``."""
    if name == "cpu":
        return NativeBackend(model, num_envs, bodies=bodies, contact_bodies=contact_bodies,
                             threads=threads, root_body=root_body, bias_dofs=bias_dofs,
                             refresh=refresh)
    if name in ("cuda", "warp-cpu"):
        if bias_dofs is not None or not refresh:
            raise BackendError(f"the {name} backend has no bias feed-forward and always "
                               "refreshes kinematics; the carry scene runs on 'cpu'")
        from learning.warp_backend import WarpBackend

        return WarpBackend(model, num_envs, bodies=bodies, contact_bodies=contact_bodies,
                           device="cuda" if name == "cuda" else "cpu", root_body=root_body)
    raise BackendError(f"unknown simulation backend {name!r}; choose one of {', '.join(BACKENDS)}")
