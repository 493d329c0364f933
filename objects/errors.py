"""The single exception type raised by the objects stage."""

from __future__ import annotations


class ObjectError(ValueError):
    """A bad input to the objects stage: bad parameter, unusable mesh, broken build folder.

    Messages are one sentence that names the bad input and, where possible, lists the
    valid choices or the valid range.
    """
