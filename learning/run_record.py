"""A training run's record (``haul_run.json``): what was trained, on what, how far.

Every run folder holds the latest record, and every checkpoint carries the
record as of itself (``infos["haul_run"]``), so an earlier checkpoint can be
evaluated or continued with the settings it was trained under. Records carry
a ``version``; records without one (version 0) predate some settings, and
loading fills those in with the values such runs actually ran with.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from learning.errors import LearningError

RECORD_VERSION = 1
RECORD_FILE = "haul_run.json"
CARRY_KINDS = ("residual", "scratch", "finetune")
# The locomotion prior's path-correction bound before it was a setting (Stage 1's).
UNRECORDED_PATH_BOOST = 0.3
# Settings a carry run's env_config has had since version 1, with what a
# version-0 record that lacks one ran with. The waist's scale is missing from
# records made when the waist shared the legs' scale; the others from records
# made before the setting existed.
_V0_REWARD_DEFAULTS = {"grip_load": 0.0, "anchor_pos_weight": 0.0}


class RunRecordError(LearningError):
    """A run record is missing or unreadable."""


@dataclass
class CurriculumState:
    """The mass curriculum as a run left it: the range's low end, the episodes
    judged so far, and when each raise happened (episodes, new low end)."""

    lo: float = 0.0
    episodes: int = 0
    range: tuple[float, float] | None = None
    schedule: list[tuple[int, float]] = field(default_factory=list)


@dataclass
class RunRecord:
    """One training run's record. ``env_config`` and ``ppo`` are the run's
    CarryEnvConfig/TrackEnv config and PPOConfig as plain dicts (what
    ``dataclasses.asdict`` gives); ``extra`` keeps whatever else a record
    holds (the base tracker's learning curve and warm start, notes)."""

    kind: str
    iterations: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    base: str | None = None
    dataset: str | None = None
    train_episodes: list[int] = field(default_factory=list)
    held_out_episodes: Any = field(default_factory=list)
    object_build: str | None = None
    env_config: dict = field(default_factory=dict)
    ppo: dict = field(default_factory=dict)
    critic_warmup_iterations: int = 0
    curriculum: CurriculumState | None = None
    # Settings changed between resumes, each {"iteration": N, "change": text}
    # (a base run's also say why).
    schedule_changes: list[dict] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    version: int = RECORD_VERSION

    # -- reading and writing ------------------------------------------------

    @classmethod
    def from_dict(cls, doc: dict) -> RunRecord:
        """A record from its JSON form, any version; version-0 records are
        brought to the current meaning (see ``migrated``)."""
        doc = copy.deepcopy(doc)
        version = int(doc.pop("version", 0))
        if version > RECORD_VERSION:
            raise RunRecordError(f"run record version {version} is newer than this haul "
                                 f"reads ({RECORD_VERSION}); update haul")
        if "kind" not in doc:
            raise RunRecordError("run record has no 'kind'; is this a haul_run.json?")
        cur = None
        if "curriculum_lo" in doc or "curriculum_schedule" in doc:
            rng = doc.pop("curriculum_range", None)
            cur = CurriculumState(
                lo=float(doc.pop("curriculum_lo", 0.0)),
                episodes=int(doc.pop("curriculum_episodes", 0)),
                range=tuple(rng) if rng is not None else None,
                schedule=[tuple(x) for x in doc.pop("curriculum_schedule", [])])
        names = {f.name for f in dataclasses.fields(cls)} - {"curriculum", "extra", "version"}
        known = {k: doc.pop(k) for k in list(doc) if k in names}
        record = cls(**known, curriculum=cur, extra=doc, version=version)
        return record.migrated() if version == 0 else record

    def to_dict(self) -> dict:
        """The JSON form: the fields at top level, the curriculum as
        ``curriculum_lo/_episodes/_range/_schedule``, ``extra`` merged in."""
        doc: dict = {"version": self.version, "kind": self.kind}
        for f in dataclasses.fields(self):
            if f.name in ("version", "kind", "curriculum", "extra"):
                continue
            doc[f.name] = getattr(self, f.name)
        if self.curriculum is not None:
            doc.update(curriculum_lo=self.curriculum.lo,
                       curriculum_episodes=self.curriculum.episodes,
                       curriculum_range=self.curriculum.range,
                       curriculum_schedule=self.curriculum.schedule)
        doc.update(self.extra)
        # Through JSON once, so a record saved inside a checkpoint is the same
        # plain data as the one read back from haul_run.json.
        return json.loads(json.dumps(doc, default=str))

    @classmethod
    def load(cls, path: Path) -> RunRecord:
        """A run folder's record, or the record file itself."""
        path = Path(path)
        if path.is_dir():
            path = path / RECORD_FILE
        try:
            doc = json.loads(path.read_text())
        except FileNotFoundError:
            raise RunRecordError(f"{path} does not exist; a haul run folder holds one") from None
        except json.JSONDecodeError as exc:
            raise RunRecordError(f"{path} is not valid JSON: {exc}") from None
        return cls.from_dict(doc)

    @classmethod
    def of_checkpoint(cls, checkpoint: Path) -> RunRecord:
        """The record as of ``checkpoint``: the copy saved inside it, else the
        run folder's (the latest, for checkpoints that carry none)."""
        from learning.ppo import read_checkpoint

        checkpoint = Path(checkpoint)
        infos = read_checkpoint(checkpoint).get("infos") or {}
        if "haul_run" in infos:
            return cls.from_dict(infos["haul_run"])
        path = checkpoint.parent / RECORD_FILE
        if not path.is_file():
            raise RunRecordError(f"{checkpoint} holds no run record and {path} does not exist")
        return cls.load(path)

    def save(self, run_dir: Path) -> Path:
        path = Path(run_dir) / RECORD_FILE
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path

    def migrated(self) -> RunRecord:
        """This record at the current version, meaning unchanged. A version-0
        carry record may lack settings that did not exist yet when it was
        written; it ran with: the waist at the legs' scale, the locomotion
        prior's gait restarted at every episode start, the path-correction
        bound 0.3 m/s, no grip or torso-position reward, no path bound."""
        out = copy.deepcopy(self)
        out.version = RECORD_VERSION
        cfg = out.env_config
        if self.kind not in CARRY_KINDS or not cfg:
            return out
        if "leg_scale" in cfg:
            cfg.setdefault("waist_scale", cfg["leg_scale"])
        cfg.setdefault("base_gait", "restart")
        cfg.setdefault("path_boost", UNRECORDED_PATH_BOOST)
        cfg.setdefault("max_path_error", None)
        if isinstance(cfg.get("reward"), dict):
            for key, value in _V0_REWARD_DEFAULTS.items():
                cfg["reward"].setdefault(key, value)
        return out

    # -- what a resume keeps and what it records -----------------------------

    def setting(self, section: str | None, key: str) -> Any:
        """A recorded env_config setting (in ``section``, e.g. "reward"), or
        None when the record has none."""
        where = self.env_config.get(section, {}) if section else self.env_config
        return where.get(key) if isinstance(where, dict) else None

    def kept(self, section: str | None, key: str, asked: float | None,
             default: float) -> float:
        """A resume keeps the run's setting unless asked for another; a new
        run (or a record without it) takes ``default``."""
        if asked is not None:
            return float(asked)
        recorded = self.setting(section, key)
        return float(recorded if recorded is not None else default)

    def reference_changes(self, now: dict[str, str]) -> list[dict]:
        """What a resume at this record's iterations changes in the training
        references, as schedule entries: ``now`` maps each dataset the resumed
        run trains on to its ``references_fingerprint``. A dataset made again
        under its old path shows as a new fingerprint."""
        was = dict(self.extra.get("references") or {})
        # Records that kept the fingerprints with each object's datasets.
        for o in self.extra.get("objects") or []:
            was.update(o.get("references") or {})
        if not self.iterations or not now or was == now:
            return []
        if not was:
            shown = ", ".join(f"{Path(p).name} {fp}" for p, fp in now.items())
            return [{"iteration": self.iterations,
                     "change": f"resumed on references fingerprinted from here: {shown}"}]
        changed = [f"{Path(p).name} {was.get(p, 'none')} -> {fp}" for p, fp in now.items()
                   if was.get(p) != fp]
        changed += [f"{Path(p).name} {fp} -> none" for p, fp in was.items() if p not in now]
        return [{"iteration": self.iterations,
                 "change": f"resumed on changed references: {', '.join(changed)}"}]

    def resume_changes(self, cfg) -> list[dict]:
        """What a resume at this record's iterations changes, as schedule
        entries: ``cfg`` is the resumed run's CarryEnvConfig."""
        if not self.env_config:
            return []
        at = self.iterations
        changes = []
        was_ep = self.setting(None, "episode_s")
        if was_ep is not None and was_ep != cfg.episode_s:
            changes.append({"iteration": at, "change": f"resumed with training episodes of "
                                                        f"{cfg.episode_s} s (were {was_ep} s)"})
        was_backend = self.env_config.get("backend", "cpu")  # records without it ran on cpu
        if was_backend != cfg.backend:
            changes.append({"iteration": at, "change": f"resumed on the {cfg.backend} backend "
                                                        f"(was {was_backend})"})
        was_bound = self.setting(None, "max_path_error")
        if was_bound != cfg.max_path_error:
            changes.append({"iteration": at, "change": f"resumed with max_path_error "
                                                        f"{was_bound} -> {cfg.max_path_error} m"})
        was_weights = [tuple(p) for p in self.setting(None, "object_weights") or ()]
        if was_weights != [tuple(p) for p in cfg.object_weights]:
            changes.append({"iteration": at, "change": "resumed with object weights "
                            f"{dict(was_weights) or 'even'} -> {dict(cfg.object_weights) or 'even'}"})
        was_cap = self.setting(None, "arm_limit_cap")
        if was_cap != cfg.arm_limit_cap:
            changes.append({"iteration": at, "change": f"resumed with arm_limit_cap {was_cap} "
                                                        f"-> {cfg.arm_limit_cap}"})
        was_envs = self.setting(None, "num_envs")
        if was_envs is not None and was_envs != cfg.num_envs:
            changes.append({"iteration": at, "change": f"resumed with {cfg.num_envs} envs "
                                                        f"(were {was_envs})"})
        for section, key in (("reward", "grip_load"), ("reward", "anchor_pos_weight"),
                             ("curriculum", "max_failure"), ("curriculum", "replay"),
                             ("curriculum", "target_mass")):
            was = self.setting(section, key)
            now = getattr(getattr(cfg, section), key)
            if self.env_config.get(section) and was != now:
                changes.append({"iteration": at,
                                "change": f"resumed with {section} {key} {was} -> {now}"})
        return changes

    def started_from_change(self, checkpoint: Path, cfg, recorded: dict,
                            parent_recorded: dict) -> dict:
        """The schedule entry of a run started at this (the parent's)
        checkpoint: what the child changed. ``recorded``/``parent_recorded``:
        the child's and the parent's action scales and limits."""
        pairs = [("curriculum max_failure", self.setting("curriculum", "max_failure"),
                  cfg.curriculum.max_failure),
                 ("replay", self.setting("curriculum", "replay"), cfg.curriculum.replay),
                 ("reward grip_load", self.setting("reward", "grip_load"), cfg.reward.grip_load),
                 ("reward anchor_pos_weight", self.setting("reward", "anchor_pos_weight"),
                  cfg.reward.anchor_pos_weight),
                 ("max_path_error", self.setting(None, "max_path_error"), cfg.max_path_error)]
        diffs = ", ".join(f"{name} {was} -> {now}" for name, was, now in pairs)
        return {"iteration": self.iterations,
                "change": f"started from {checkpoint} (its {self.iterations} iterations counted "
                          f"here) with residual scales {parent_recorded} -> {recorded}, {diffs}"}


def references_fingerprint(dataset: Path) -> str:
    """A dataset's identity as training references: the first 16 hex digits of
    the SHA-256 of its episode records (``meta/haul_episodes.jsonl``), which
    change whenever the dataset is made again."""
    return hashlib.sha256((Path(dataset) / "meta" / "haul_episodes.jsonl").read_bytes()
                          ).hexdigest()[:16]
