"""Stage 1's one exception base: recipes, paths, rendering, generation."""

from __future__ import annotations


class DemoError(ValueError):
    """A bad Stage-1 input (recipe, path, camera, output folder) or a run that
    cannot go on; the message names the input and, where it can, the valid
    choices."""
