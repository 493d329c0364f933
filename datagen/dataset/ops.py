"""Split, merge and push haul datasets, keeping haul's metadata consistent.

Frames and videos are moved by lerobot's own tools (``split_dataset``,
``aggregate_datasets``); haul's files follow: ``meta/haul_episodes.jsonl``
re-indexed to the new episode order, ``meta/haul.json`` saying where the
episodes came from, the object builds the episodes use, and a fresh card.

``--where`` filter syntax: comma-separated terms, all of which must hold:

- ``object=NAME`` (or ``object=A|B`` for any of several objects),
- ``mass=LO..HI`` (nominal kg, inclusive; ``LO..`` or ``..HI`` open-ended),
  or ``mass=X`` for exactly X.

e.g. ``object=scaffold_frame,mass=2..4``.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import random
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

from datagen.dataset.output_dir import check_output
from datagen.dataset.provenance import HAUL_FORMAT
from datagen.dataset.reader import DatasetError, HaulDataset, open_dataset, write_jsonl

log = logging.getLogger(__name__)

WHERE_KEYS = ("object", "mass")


@dataclass(frozen=True)
class Where:
    objects: frozenset[str] | None = None
    mass_lo: float = -math.inf
    mass_hi: float = math.inf

    def matches(self, ep: dict) -> bool:
        if self.objects is not None and str(ep.get("object")) not in self.objects:
            return False
        m = ep.get("nominal_mass")
        if (self.mass_lo > -math.inf or self.mass_hi < math.inf):
            if m is None or not (self.mass_lo <= float(m) <= self.mass_hi):
                return False
        return True


def parse_where(expr: str) -> Where:
    """Parse ``object=NAME[|NAME...],mass=LO..HI`` (see the module docstring)."""
    objects: frozenset[str] | None = None
    lo, hi = -math.inf, math.inf
    terms = [t.strip() for t in expr.split(",") if t.strip()]
    if not terms:
        raise DatasetError(f"--where {expr!r} is empty; write e.g. object=scaffold_frame,"
                           "mass=2..4 (keys: object, mass)")
    for term in terms:
        key, sep, value = term.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or key not in WHERE_KEYS or not value:
            raise DatasetError(f"--where term {term!r} is not KEY=VALUE with a key among "
                               f"{', '.join(WHERE_KEYS)} (e.g. object=scaffold_frame,mass=2..4)")
        if key == "object":
            objects = frozenset(v.strip() for v in value.split("|") if v.strip())
            continue
        try:
            if ".." in value:
                a, b = value.split("..", 1)
                lo = float(a) if a.strip() else -math.inf
                hi = float(b) if b.strip() else math.inf
            else:
                lo = hi = float(value)
        except ValueError:
            raise DatasetError(f"--where mass={value!r} is not a number or LO..HI range "
                               "(e.g. mass=2..4, mass=3, mass=..5)") from None
        if lo > hi:
            raise DatasetError(f"--where mass={value!r}: the low end exceeds the high end")
    return Where(objects, lo, hi)


@contextlib.contextmanager
def quiet_tools():
    """Keep lerobot's dataset tools' progress bars and root-logger INFO lines off stderr."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(max(level, logging.WARNING))
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            yield
    finally:
        root.setLevel(level)


def _load(ds: HaulDataset):
    from datagen.dataset.writer import quiet_lerobot

    quiet_lerobot()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(ds.repo_id, root=ds.root, video_backend="pyav")


def _finish(src: list[HaulDataset], dst: Path, episodes: list[dict], *, source: str) -> None:
    """Write haul's metadata (re-indexed episodes, provenance, builds, card) into ``dst``."""
    from datagen.dataset.card import write_card
    from datagen.dataset.writer import write_json

    meta = dst / "meta"
    out_eps = []
    for i, e in enumerate(episodes):
        e = dict(e)
        e["episode_index"] = i
        out_eps.append(e)
    write_jsonl(meta / "haul_episodes.jsonl", out_eps)
    base = dict(src[0].haul) if src[0].haul else {"format": HAUL_FORMAT}
    if len(src) > 1:
        recipes = [d.haul.get("recipe") for d in src]
        if any(r != recipes[0] for r in recipes):
            base["recipe"] = None
            base["recipes"] = [r for r in recipes if r]
        base["seed"] = None if any(d.haul.get("seed") != base.get("seed") for d in src) \
            else base.get("seed")
    base["episodes_requested"] = len(out_eps)
    base["complete"] = all(d.haul.get("complete", True) for d in src)
    base["source"] = source
    base["parents"] = [str(d.root.resolve()) for d in src]
    write_json(meta / "haul.json", base)
    for d in src:
        objs = d.root / "meta" / "objects"
        wanted = {e.get("build_hash") for e in out_eps}
        if objs.is_dir():
            for b in objs.iterdir():
                if b.name in wanted and not (meta / "objects" / b.name).exists():
                    shutil.copytree(b, meta / "objects" / b.name)
        rt = d.root / "recipe.toml"
        if rt.is_file() and not (dst / "recipe.toml").exists() and len(src) == 1:
            shutil.copy2(rt, dst / "recipe.toml")
    write_card(dst)


def split(path: str | Path, out: str | Path, *, val_fraction: float | None = None,
          where: str | None = None, seed: int = 0) -> dict:
    """Split by episode: seeded train/validation, or a ``--where`` filter (selected/rest).

    The parts are written as ``out/train`` and ``out/validation`` (or
    ``out/selected`` and ``out/rest``); a part with no episodes is not written."""
    if (val_fraction is None) == (where is None):
        raise DatasetError("give exactly one of --val-fraction F or --where EXPR")
    out = check_output(out, kind="dataset")
    ds = open_dataset(path, need_haul=True)
    n = ds.num_episodes
    if val_fraction is not None:
        if not 0.0 < val_fraction < 1.0:
            raise DatasetError(f"--val-fraction must be between 0 and 1 (exclusive), got "
                               f"{val_fraction}")
        if n < 2:
            raise DatasetError(f"{ds.root} has {n} episode(s); a train/validation split needs "
                               "at least 2")
        k = min(max(1, round(n * val_fraction)), n - 1)
        idx = list(range(n))
        random.Random(seed).shuffle(idx)
        parts = {"train": sorted(idx[k:]), "validation": sorted(idx[:k])}
    else:
        w = parse_where(where or "")
        sel = [i for i in range(n) if w.matches(ds.haul_episode(i))]
        if not sel:
            objs = sorted({str(e.get("object")) for e in ds.haul_episodes})
            masses = sorted({e.get("nominal_mass") for e in ds.haul_episodes
                             if e.get("nominal_mass") is not None})
            raise DatasetError(f"--where {where!r} matches no episode of {ds.root}; objects "
                               f"there: {', '.join(objs)}; masses: "
                               f"{', '.join(f'{m:g}' for m in masses)}")
        parts = {"selected": sel, "rest": [i for i in range(n) if i not in set(sel)]}
    parts = {k: v for k, v in parts.items() if v}
    from lerobot.datasets.dataset_tools import split_dataset

    lds = _load(ds)
    staging = out.with_name(out.name + ".staging")
    if staging.exists():
        shutil.rmtree(staging)
    with quiet_tools():
        split_dataset(lds, splits=parts, output_dir=staging)
    how = (f"val-fraction {val_fraction} (seed {seed})" if val_fraction is not None
           else f"where {where}")
    for name, eps in parts.items():
        _finish([ds], staging / name, [ds.haul_episode(i) for i in eps],
                source=f"split '{name}' of {ds.root.resolve()} by {how}: source episodes "
                       f"{eps}")
    staging.rename(out)
    return {"out": str(out), "parts": {k: {"path": str(out / k), "episodes": len(v),
                                           "source_episodes": v} for k, v in parts.items()}}


def merge(paths: list[str | Path], out: str | Path) -> dict:
    """Merge datasets of the same schema (lerobot's aggregate), in the given order."""
    if len(paths) < 2:
        raise DatasetError(f"merge needs at least 2 datasets, got {len(paths)}")
    out = check_output(out, kind="dataset")
    dss = [open_dataset(p, need_haul=True) for p in paths]
    ref = dss[0]
    for d in dss[1:]:
        if d.fps != ref.fps:
            raise DatasetError(f"{d.root} runs at {d.fps:g} fps, {ref.root} at {ref.fps:g}; "
                               "merge needs one fps")
        fa = {k: (f.get("dtype"), list(f.get("shape", [])), f.get("names"))
              for k, f in d.features.items()}
        fb = {k: (f.get("dtype"), list(f.get("shape", [])), f.get("names"))
              for k, f in ref.features.items()}
        if fa != fb:
            diff = sorted(set(fa) ^ set(fb)) or sorted(k for k in fa if fa[k] != fb[k])
            raise DatasetError(f"{d.root} and {ref.root} have different schemas (features "
                               f"differing: {', '.join(diff[:8])}); merge needs one schema")
    from datagen.dataset.writer import aggregate

    with quiet_tools():
        staging = aggregate([d.root for d in dss], out, repo_id=f"haul/{out.name}")
    episodes = [e for d in dss for e in sorted(d.haul_episodes,
                                               key=lambda x: int(x["episode_index"]))]
    _finish(dss, staging, episodes,
            source="merge of " + ", ".join(str(d.root.resolve()) for d in dss))
    staging.rename(out)
    return {"out": str(out), "episodes": len(episodes),
            "frames": sum(d.num_frames for d in dss)}


# -- push -------------------------------------------------------------------------
PUSH_IGNORE = ("images/*", "*.tmp", ".*", "**/.*")


def push_files(path: str | Path) -> list[str]:
    """The dataset's files ``push`` uploads (relative paths, sorted); the card
    (``README.md``) is written fresh for the push and sent in place of the
    folder's own."""
    from fnmatch import fnmatch

    root = Path(path)
    files = []
    for p in sorted(root.rglob("*")):
        if not p.is_file():
            continue
        rel = p.relative_to(root).as_posix()
        if any(part.startswith(".") for part in rel.split("/")):
            continue
        if any(fnmatch(rel, pat) for pat in PUSH_IGNORE):
            continue
        files.append(rel)
    return files


def _validate_repo_id(repo_id: str) -> None:
    parts = repo_id.split("/")
    ok = len(parts) == 2 and all(p and all(c.isalnum() or c in "-_." for c in p) for p in parts)
    if not ok:
        raise DatasetError(f"--repo-id {repo_id!r} must be OWNER/NAME (letters, digits, '-', "
                           "'_', '.')")


def push(path: str | Path, *, repo_id: str, private: bool = False,
         local_target: str | Path | None = None, token: str | None = None) -> dict:
    """Upload a dataset (card included) to the Hugging Face Hub as a dataset repo.

    ``local_target`` copies the exact upload set into a folder instead (no
    network): what would be sent, card included."""
    from datagen.dataset.card import card_text
    from datagen.dataset.validate import validate

    _validate_repo_id(repo_id)
    dst = _local_target(Path(path), local_target) if local_target is not None else None
    ds = open_dataset(path, need_haul=True)
    rep = validate(ds.root)
    if not rep["ok"]:
        bad = [c["name"] for c in rep["checks"] if c["status"] == "fail"]
        raise DatasetError(f"{ds.root} fails validation ({', '.join(bad)}); run haul dataset "
                           "validate for details before pushing")
    # The card names the target repository; it is written beside the upload,
    # never into the source dataset, so a failed push leaves that unchanged.
    card = card_text(ds.root, repo_id=repo_id)
    files = sorted(set(push_files(ds.root)) | {"README.md"})
    version = str(ds.info.get("codebase_version", "v3.0"))
    if dst is not None:
        for rel in files:
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            if rel == "README.md":
                (dst / rel).write_text(card)
            else:
                shutil.copy2(ds.root / rel, dst / rel)
        return {"repo_id": repo_id, "target": str(dst), "files": files, "private": private,
                "tag": version}
    from huggingface_hub import CommitOperationAdd, HfApi, get_token

    tok = token or get_token()
    if not tok:
        raise DatasetError("no Hugging Face token: log in with `hf auth login` or set HF_TOKEN, "
                           f"then push {ds.root} again")
    api = HfApi(token=tok)
    try:
        with tempfile.TemporaryDirectory(prefix="haul-card-") as tmp:
            card_path = Path(tmp) / "README.md"
            card_path.write_text(card)
            ops = [CommitOperationAdd(path_in_repo=rel, path_or_fileobj=str(
                card_path if rel == "README.md" else ds.root / rel)) for rel in files]
            api.create_repo(repo_id=repo_id, repo_type="dataset", private=private,
                            exist_ok=True)
            api.create_commit(repo_id=repo_id, repo_type="dataset", operations=ops,
                              commit_message=f"haul dataset {ds.root.name}")
        try:
            api.delete_tag(repo_id, tag=version, repo_type="dataset")
        except Exception:  # the tag does not exist yet
            pass
        api.create_tag(repo_id, tag=version, repo_type="dataset")
    except Exception as exc:
        raise DatasetError(_hub_error(repo_id, exc)) from None
    return {"repo_id": repo_id, "url": f"https://huggingface.co/datasets/{repo_id}",
            "files": files, "private": private, "tag": version}


def _local_target(root: Path, target: str | Path) -> Path:
    """``--local-target``: a new or empty folder outside the dataset being pushed."""
    dst = Path(target).expanduser().resolve()
    src = root.resolve()
    if dst == src or src in dst.parents:
        raise DatasetError(f"--local-target {dst} is inside the dataset {src} being pushed; "
                           "choose a folder outside it")
    if dst in src.parents:
        raise DatasetError(f"--local-target {dst} holds the dataset {src} being pushed; choose "
                           "a new or empty folder")
    return check_output(dst, kind="copy", flag="--local-target")


def _hub_error(repo_id: str, exc: Exception) -> str:
    text = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
    low = text.lower()
    if any(s in low for s in ("connect", "resolve", "timed out", "network", "offline",
                              "name or service")):
        return f"cannot reach the Hugging Face Hub to push {repo_id} (no network?): {text}"
    if any(s in low for s in ("401", "403", "unauthorized", "forbidden", "token")):
        return f"the Hugging Face Hub refused the push to {repo_id} (token without write " \
               f"access?): {text}"
    return f"pushing {repo_id} to the Hugging Face Hub failed: {text}"
