"""Mass properties: uniform density over a watertight mesh plus extra point/box masses."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh

from .errors import ObjectError
from .geometry import quat_from_matrix

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExtraMass:
    """A concentrated mass (a fitting, a coupler) added to the object.

    ``size`` is the full extent of a solid box centred at ``pos`` (axis aligned in the object
    frame); all zeros means a point mass. The extra mass is part of the object's *total*
    mass: the distributed (uniform density) part gets ``total - sum(extras)``.
    """

    mass: float
    pos: tuple[float, float, float]
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    name: str = "extra"

    def inertia(self) -> np.ndarray:
        a, b, c = self.size
        return self.mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "mass": self.mass,
            "pos": list(self.pos),
            "size": list(self.size),
        }


def make_extra_mass(
    mass: float, pos: Sequence[float], *, size: Sequence[float] | None = None, name: str = "extra"
) -> ExtraMass:
    """Validated :class:`ExtraMass` factory."""
    m = float(mass)
    if not np.isfinite(m) or m <= 0:
        raise ObjectError(f"invalid extra mass {name!r} mass={mass!r}: valid range is mass > 0 kg")
    p = np.asarray(pos, float)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise ObjectError(f"invalid extra mass {name!r} pos={pos!r}: must be three finite numbers")
    s = np.zeros(3) if size is None else np.asarray(size, float)
    if s.shape != (3,) or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ObjectError(
            f"invalid extra mass {name!r} size={size!r}: must be three numbers >= 0 (box extents)"
        )
    return ExtraMass(m, tuple(p.tolist()), tuple(s.tolist()), name)


def parse_extra_mass(text: str) -> ExtraMass:
    """Parse ``MASS@X,Y,Z`` or ``MASS@X,Y,Z:SX,SY,SZ`` (kg, metres, object frame)."""
    try:
        m, rest = text.split("@", 1)
        pos, _, size = rest.partition(":")
        pv = [float(v) for v in pos.split(",")]
        sv = [float(v) for v in size.split(",")] if size else None
        return make_extra_mass(float(m), pv, size=sv)
    except ObjectError:
        raise
    except ValueError:
        raise ObjectError(
            f"invalid --extra-mass {text!r}: expected MASS@X,Y,Z or MASS@X,Y,Z:SX,SY,SZ"
        ) from None


@dataclass
class MassProperties:
    mass: float
    com: np.ndarray
    inertia: np.ndarray  # 3x3 about the CoM, object frame
    principal_moments: np.ndarray = field(init=False)
    principal_axes: np.ndarray = field(init=False)  # columns are axes (rotation matrix)
    principal_quat: np.ndarray = field(init=False)  # wxyz, object frame -> principal frame

    def __post_init__(self) -> None:
        self.principal_moments, self.principal_axes = principal(self.inertia)
        self.principal_quat = quat_from_matrix(self.principal_axes)

    def to_dict(self) -> dict[str, Any]:
        return {
            "mass": self.mass,
            "com": self.com.tolist(),
            "inertia": self.inertia.tolist(),
            "principal_moments": self.principal_moments.tolist(),
            "principal_axes": self.principal_axes.tolist(),
            "principal_quat_wxyz": self.principal_quat.tolist(),
        }


def principal(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments (ascending) and a right-handed matrix of principal axes (columns)."""
    sym = (inertia + inertia.T) / 2.0
    w, v = np.linalg.eigh(sym)
    if np.linalg.det(v) < 0:
        v[:, 2] *= -1.0
    return w, v


def check_inertia(inertia: np.ndarray, *, what: str = "object") -> None:
    """Refuse an inertia that no rigid body can have (non-positive, triangle inequality)."""
    if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
        raise ObjectError(f"{what} inertia is not a finite 3x3 matrix")
    if not np.allclose(inertia, inertia.T, rtol=1e-6, atol=1e-12 * np.abs(inertia).max()):
        raise ObjectError(f"{what} inertia is not symmetric")
    w, _ = principal(inertia)
    if w[0] <= 0:
        raise ObjectError(f"{what} inertia is not positive definite (principal moments {w})")
    a, b, c = w
    tol = 1e-9 * c
    if a + b < c - tol:
        raise ObjectError(
            f"{what} inertia violates the triangle inequality: {a:.3g} + {b:.3g} < {c:.3g}"
        )


def mesh_mass_properties(
    mesh: trimesh.Trimesh, total_mass: float, extras: Iterable[ExtraMass] = ()
) -> MassProperties:
    """Mass, CoM and inertia (about the CoM) of ``mesh`` at uniform density plus ``extras``.

    The distributed mass is ``total_mass - sum(extra masses)``.
    """
    extras = list(extras)
    if not np.isfinite(total_mass) or total_mass <= 0:
        raise ObjectError(f"invalid mass {total_mass!r}: valid range is mass > 0 kg")
    m_extra = sum(e.mass for e in extras)
    m_body = total_mass - m_extra
    if m_body <= 0:
        raise ObjectError(
            f"invalid mass {total_mass:g} kg: it must exceed the extra masses' sum {m_extra:g} kg"
            f" (valid range: mass > {m_extra:g})"
        )
    vol = float(mesh.volume)
    if not np.isfinite(vol) or vol <= 0:
        raise ObjectError("mesh has no enclosed volume; cannot compute mass properties")
    # trimesh integrates at unit density; rescale to the body's mass
    c_body = np.asarray(mesh.center_mass, float)
    i_body = np.asarray(mesh.moment_inertia, float) * (m_body / vol)
    com = m_body * c_body + sum((e.mass * np.asarray(e.pos) for e in extras), np.zeros(3))
    com = com / total_mass
    inertia = _shift(i_body, m_body, c_body - com)
    for e in extras:
        inertia = inertia + _shift(e.inertia(), e.mass, np.asarray(e.pos) - com)
    inertia = (inertia + inertia.T) / 2.0
    check_inertia(inertia)
    return MassProperties(float(total_mass), com, inertia)


def _shift(i_c: np.ndarray, m: float, d: np.ndarray) -> np.ndarray:
    """Parallel-axis theorem: inertia about a point displaced by ``-d`` from the CoM."""
    return i_c + m * (np.dot(d, d) * np.eye(3) - np.outer(d, d))

