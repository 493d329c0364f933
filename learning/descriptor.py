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


@dataclass(frozen=True)
class StaticGripLoad:
    """What holding an object still, level, takes of each hand, per kilogram, and the
    heaviest mass a grip of given strength can hold that way."""

    force_per_kg: float  # N/kg, the more loaded hand
    torque_per_kg: float  # N m/kg, each hand
    max_mass: float  # kg (inf when nothing limits it)
    limited_by: str  # "force", "torque" or "none"

    def explain(self, mass: float, *, force: float, torque: float) -> str:
        """One sentence on why ``mass`` is beyond a grip of ``force`` N / ``torque`` N m."""
        if mass <= self.max_mass:
            return ""
        if self.limited_by == "torque":
            return (f"holding {mass:g} kg still needs {self.torque_per_kg * mass:.1f} N m at "
                    f"each wrist, more than the grip's {torque:g} N m (at most "
                    f"{self.max_mass:.1f} kg for this object)")
        return (f"holding {mass:g} kg still needs {self.force_per_kg * mass:.0f} N in one "
                f"hand, more than the grip's {force:g} N (at most {self.max_mass:.1f} kg "
                "for this object)")


GRAVITY = 9.81


def static_grip_load(d: ObjectDescriptor, *, force: float, torque: float) -> StaticGripLoad:
    """The static load of ``d`` carried level with the hands on the carry frame's y axis.

    The hands stand on one lateral line, so a forward centre-of-mass offset ``com_x``
    twists both wrists (each takes half of ``m g com_x``), while a lateral offset
    ``com_y`` is held by an uneven share of the weight between the hands
    (``m g (1/2 + |com_y| / separation)`` in the nearer one). A height offset makes no
    static moment."""
    rx, ry = abs(float(d.com[0])), abs(float(d.com[1]))
    f_kg = GRAVITY * (0.5 + ry / max(d.hand_separation, 1e-6))
    t_kg = GRAVITY * rx / 2
    by_force = force / f_kg
    by_torque = torque / t_kg if t_kg > 0 else float("inf")
    if by_torque < by_force:
        return StaticGripLoad(f_kg, t_kg, by_torque, "torque")
    return StaticGripLoad(f_kg, t_kg, by_force, "force")
