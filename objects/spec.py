"""Adding a built object to a ``mujoco.MjSpec`` (e.g. the G1 scene)."""

from __future__ import annotations

from collections.abc import Sequence

import mujoco
import numpy as np

from .build import ObjectBuild
from .errors import ObjectError
from .physics import principal


def add_to_spec(
    spec: mujoco.MjSpec,
    build: ObjectBuild,
    *,
    name: str = "object",
    pos: Sequence[float] = (0.0, 0.0, 0.0),
    quat: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    mass: float | None = None,
    freejoint: bool = True,
    contype: int = 1,
    conaffinity: int = 1,
    group_visual: int = 2,
    group_collision: int = 3,
) -> mujoco.MjsBody:
    """Add ``build`` as a child of the worldbody and return that body (named ``name``).

    The visual mesh is a non-colliding geom (contype = conaffinity = 0) in ``group_visual``;
    each convex hull is a colliding geom in ``group_collision``. The inertial is explicit; a
    ``mass`` override rescales the inertia proportionally and keeps the CoM. Sites
    ``<name>/grasp_left`` and ``<name>/grasp_right`` mark the grasp frames. Mesh assets are
    named ``<name>/visual`` and ``<name>/hull_NNN`` and use absolute file paths, so the host
    spec's meshdir does not matter.
    """
    if spec.body(name) is not None:
        raise ObjectError(f"the spec already has a body named {name!r}; choose another name")
    m = build.mass if mass is None else float(mass)
    if not (np.isfinite(m) and m > 0):
        raise ObjectError(f"invalid mass {mass!r}: valid range is mass > 0 kg")
    inertia = build.inertia * (m / build.mass)
    moments, axes = principal(inertia)
    from .geometry import quat_from_matrix

    iquat = quat_from_matrix(axes)

    spec.add_mesh(name=f"{name}/visual", file=str(build.visual_path.resolve()))
    hull_names = []
    for i, p in enumerate(build.hull_paths):
        hn = f"{name}/hull_{i:03d}"
        spec.add_mesh(name=hn, file=str(p.resolve()))
        hull_names.append(hn)

    body = spec.worldbody.add_body(
        name=name, pos=list(map(float, pos)), quat=list(map(float, quat))
    )
    if freejoint:
        body.add_freejoint(name=f"{name}/freejoint")
    body.explicitinertial = True
    body.mass = m
    body.ipos = build.com.tolist()
    body.iquat = iquat.tolist()
    body.inertia = moments.tolist()
    body.add_geom(
        name=f"{name}/visual",
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=f"{name}/visual",
        contype=0,
        conaffinity=0,
        group=group_visual,
        rgba=[0.85, 0.55, 0.15, 1.0],
    )
    for hn in hull_names:
        body.add_geom(
            name=hn,
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=hn,
            contype=contype,
            conaffinity=conaffinity,
            group=group_collision,
            rgba=[0.2, 0.6, 0.9, 0.4],
        )
    for side, (p, q) in build.grasp_frames.items():
        body.add_site(
            name=f"{name}/grasp_{side}", pos=p.tolist(), quat=q.tolist(), size=[0.01, 0.01, 0.01]
        )
    return body
