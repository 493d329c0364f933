"""What a haul dataset says about itself: its format tag, repo-id prefix and
the package versions that made it (``meta/haul.json``)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

HAUL_FORMAT = "haul-dataset/1"
REPO_PREFIX = "haul"

# The packages whose versions decide what a dataset holds.
RECORDED_PACKAGES = ("haul", "lerobot", "mujoco", "mink", "holosoma-inference", "onnxruntime",
                     "numpy", "coacd", "trimesh")


def package_versions() -> dict[str, str]:
    """Installed version of each recorded package, ``"unknown"`` where missing."""
    out = {}
    for pkg in RECORDED_PACKAGES:
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = "unknown"
    return out
