"""haul objects: parametric construction objects and user meshes, built into MJCF and USD.

Public API::

    from objects import build_object, load_build, catalog_names, ObjectBuild, ObjectError
    from objects import add_to_spec
"""

from .build import ObjectBuild, build_object, load_build
from .catalog import catalog_names
from .decompose import CoacdParams, cache_root, make_coacd_params
from .errors import ObjectError
from .physics import ExtraMass, make_extra_mass
from .spec import add_to_spec

__all__ = [
    "CoacdParams",
    "ExtraMass",
    "ObjectBuild",
    "ObjectError",
    "add_to_spec",
    "build_object",
    "cache_root",
    "catalog_names",
    "load_build",
    "make_coacd_params",
    "make_extra_mass",
]
