"""The learning stage's one exception base."""

from __future__ import annotations


class LearningError(ValueError):
    """A bad training or evaluation input (dataset, checkpoint, option, run
    folder); the message names the input and the valid choices."""
