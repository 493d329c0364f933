"""The dataset stage's one exception base."""

from __future__ import annotations


class DatasetError(ValueError):
    """A dataset, a file in it, or an argument to a dataset tool is not usable."""
