"""The viewer's one exception type."""

from __future__ import annotations


class ViewerError(ValueError):
    """A bad viewer input (dataset folder, episode index, option); the message
    names the input and the valid choices. ``haul view`` prints it as one line."""
