"""The one check every ``haul`` command runs on the folder it is about to write.

A command writes into a folder the user names (``--out``, ``--rollouts``,
``--local-target``). Writing there must never cost the user a file that haul
did not write: a folder is written only when it does not exist yet, is empty,
or already holds what this kind of output leaves behind (its *marker* file);
``--resume`` continues only a folder holding that marker. Everything else is
refused with one sentence before anything on disk is touched.
"""

from __future__ import annotations

import errno
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from datagen.dataset.errors import DatasetError


class OutputError(DatasetError):
    """An output folder cannot be written as asked; nothing was changed."""


@dataclass(frozen=True)
class OutputKind:
    what: str  # how a sentence names this output ("a haul dataset")
    marker: str  # a file (a glob, relative to the folder) only this output writes
    # True: a folder holding the marker is rewritten in place by a rerun
    # (evaluation results, exports, object builds); False: it is only ever
    # continued with --resume (datasets and training runs).
    rewrite: bool = False


OUTPUT_KINDS: dict[str, OutputKind] = {
    "dataset": OutputKind("a haul dataset", "meta/haul.json"),
    "run": OutputKind("a haul training run", "haul_run.json"),
    "eval": OutputKind("a haul evaluation", "results.json", rewrite=True),
    "report": OutputKind("a haul report", "table.md", rewrite=True),
    "tracking": OutputKind("a haul tracker evaluation", "tracking.json", rewrite=True),
    "export": OutputKind("a haul motion export", "episode_000000.*", rewrite=True),
    "build": OutputKind("a haul object build", "meta.json", rewrite=True),
    "copy": OutputKind("a copy of a dataset's upload", "meta/info.json"),
}


def holds_marker(path: Path, kind: OutputKind) -> bool:
    return any(p.is_file() for p in path.glob(kind.marker))


def check_output(path: str | Path, *, kind: str, resume: bool | None = None,
                 flag: str = "--out") -> Path:
    """The resolved ``path`` if the command may write there; else :class:`OutputError`.

    ``resume``: None for a command without ``--resume``, else whether it was
    given. ``flag`` is how the user named the folder, for the message."""
    spec = OUTPUT_KINDS[kind]
    p = Path(path).expanduser().resolve()
    if p.exists() and not p.is_dir():
        raise OutputError(f"{flag} {p} is a file, not a folder; choose another {flag}")
    if resume and not (p.is_dir() and holds_marker(p, spec)):
        raise OutputError(
            f"--resume: {p} does not hold {spec.what} (no {spec.marker}); --resume continues "
            "only a folder haul wrote, so nothing was touched")
    if not resume and p.is_dir() and any(p.iterdir()):
        own = holds_marker(p, spec)
        if own and resume is False:
            raise OutputError(f"{p} already holds {spec.what}; pass --resume to continue it, "
                              f"or choose another {flag}")
        if not (own and spec.rewrite):
            raise OutputError(f"{flag} {p} already exists and is not empty; choose another "
                              f"{flag} (haul writes only into a new or empty folder"
                              + (f" or one holding {spec.what})" if spec.rewrite else ")"))
    check_writable(p, flag=flag)
    return p


def check_writable(p: Path, *, flag: str = "--out") -> None:
    """Refuse a folder that cannot be created or written (``/proc/x``, a read-only disk)."""
    anchor = p
    while not anchor.exists():
        if anchor.parent == anchor:
            break
        anchor = anchor.parent
    if not anchor.is_dir():
        raise OutputError(f"cannot write {flag} {p}: {anchor} is a file, not a folder")
    try:
        # A real write, not os.access: root passes access() on /proc and on
        # read-only mounts, and only the write says no.
        fd, probe = tempfile.mkstemp(prefix=".haul-probe-", dir=anchor)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or errno.errorcode.get(exc.errno or 0, str(exc))
        raise OutputError(f"cannot write {flag} {p}: {reason} in {anchor}") from None
