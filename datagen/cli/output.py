"""What every ``haul`` command shares: the bad-input error and JSON output.

A command handler takes the parsed arguments and returns an exit code; it
raises :class:`CliError` (or a stage's own error, see :func:`stage_errors`)
for a bad input, which :func:`datagen.cli.main.main` prints as one line.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path


class CliError(Exception):
    """A bad command-line input; printed as one sentence, exit code 2."""


def jsonable(o: object) -> object:
    """``o`` as strict JSON values: numpy arrays and scalars as lists and numbers,
    paths and unknown objects as strings, non-finite floats as null."""
    import numpy as np

    if isinstance(o, dict):
        return {str(k): jsonable(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return jsonable(o.tolist())
    if isinstance(o, np.generic):
        return jsonable(o.item())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if o is None or isinstance(o, str | int | float | bool):
        return o
    if dataclasses.is_dataclass(o) and not isinstance(o, type):
        return jsonable(dataclasses.asdict(o))
    if isinstance(o, Path):
        return str(o)
    return str(o)


def emit_json(doc: object) -> None:
    """Print ``doc`` as the command's one JSON document on stdout."""
    sys.stdout.write(json.dumps(jsonable(doc), indent=2) + "\n")
    sys.stdout.flush()


def stage_errors() -> tuple[type[BaseException], ...]:
    """Each stage's error base: an input a user can fix, printed as one line.

    The modules holding them import nothing heavy, so catching them costs a
    command nothing it did not already load.
    """
    from datagen.dataset.errors import DatasetError
    from datagen.demos.errors import DemoError
    from datagen.sim.errors import SimError
    from learning.errors import LearningError
    from objects.errors import ObjectError
    from web.errors import ViewerError

    return (CliError, ObjectError, SimError, DemoError, DatasetError, LearningError, ViewerError)
