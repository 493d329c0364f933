"""The object descriptor a carrying policy's actor sees: what a robot could know of an
object from its CAD and its grasp, in the grasp-midpoint frame.

The frame's origin is the midpoint of the two palm grasp frames; its axes are the
object's carry frame (x forward, y left, z up when carried). The descriptor holds
the object's bounding-box extents, its nominal mass, its centre of mass, its
inertia about the grasp midpoint (the wrists feel that one), and the hand
separation. True mass, friction and centre-of-mass offsets are the simulation's
business: they are randomised around these nominal values for the critic only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from learning.errors import LearningError

DESCRIPTOR_NAMES = (
    "extent_x", "extent_y", "extent_z", "mass",
    "com_x", "com_y", "com_z",
    "inertia_xx", "inertia_yy", "inertia_zz", "inertia_xy", "inertia_xz", "inertia_yz",
    "hand_separation",
)


@dataclass(frozen=True)
class ObjectDescriptor:
    """One object's nominal figures in its grasp-midpoint frame (m, kg, kg m^2)."""

    extents: np.ndarray  # (3,) bounding-box size along the carry axes
    mass: float
    com: np.ndarray  # (3,) centre of mass
    inertia: np.ndarray  # (3, 3) about the grasp midpoint
    hand_separation: float

    def vector(self) -> np.ndarray:
        """The figures in ``DESCRIPTOR_NAMES`` order, float32."""
        i = self.inertia
        return np.array([*self.extents, self.mass, *self.com,
                         i[0, 0], i[1, 1], i[2, 2], i[0, 1], i[0, 2], i[1, 2],
                         self.hand_separation], dtype=np.float32)


def describe_object(*, extents, mass: float, com, inertia_com, grasp_left,
                    grasp_right) -> ObjectDescriptor:
    """The descriptor from an object's figures in its own frame: ``inertia_com`` about
    its centre of mass, the palm grasp positions ``grasp_left`` / ``grasp_right``.
    The inertia is scaled to ``mass`` with the shape's (mass-normalised) distribution
    kept, as for a uniform material."""
    com = np.asarray(com, float)
    mid = (np.asarray(grasp_left, float) + np.asarray(grasp_right, float)) / 2
    inertia_com = np.asarray(inertia_com, float)
    if inertia_com.shape != (3, 3) or not np.all(np.isfinite(inertia_com)):
        raise LearningError(f"an object's inertia must be a finite 3x3 matrix, got "
                            f"shape {inertia_com.shape}")
    if not (np.isfinite(mass) and mass > 0):
        raise LearningError(f"an object's mass must be positive, got {mass!r}")
    r = com - mid
    # Parallel-axis theorem: about the grasp midpoint.
    inertia = inertia_com + mass * (float(r @ r) * np.eye(3) - np.outer(r, r))
    sep = float(np.linalg.norm(np.asarray(grasp_left, float) - np.asarray(grasp_right, float)))
    return ObjectDescriptor(extents=np.asarray(extents, float), mass=float(mass), com=r,
                            inertia=inertia, hand_separation=sep)


def build_descriptor(build, *, mass: float | None = None) -> ObjectDescriptor:
    """The descriptor of an object build (``objects.ObjectBuild``) at its own mass, or at
    ``mass`` (kg) with its inertia scaled to it."""
    m0 = float(build.mass)
    m = m0 if mass is None else float(mass)
    return describe_object(
        extents=build.extents, mass=m, com=build.com,
        inertia_com=np.asarray(build.inertia, float) * (m / m0),
        grasp_left=build.grasp_frames["left"][0], grasp_right=build.grasp_frames["right"][0])
