"""The simulation core's one exception base."""

from __future__ import annotations


class SimError(ValueError):
    """A bad input to the rig, its controllers or a policy file; the message
    names the input and the valid choices."""
