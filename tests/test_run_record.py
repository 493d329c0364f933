"""The run record: delivered (unversioned) records load with their meaning, new ones round-trip."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from learning.carry_env import env_config, recorded_overrides
from learning.run_record import RECORD_VERSION, RunRecord, RunRecordError

ROOT = Path(__file__).resolve().parent.parent
CHECKPOINTS = ROOT / "learning" / "checkpoints"
# Delivered checkpoints: folder, checkpoint file, kind, iterations, env-steps,
# and the mass range (kg) the curriculum ended at.
DELIVERED = [
    ("residual_loco_5000", "model_5000.pt", "residual", 5000, 7_680_000, (4.0, 5.0)),
    ("residual_loco_3100", "model_3100.pt", "residual", 3100, 4_761_600, (4.0, 5.0)),
    ("residual_tracker_3100", "model_3100.pt", "residual", 3100, 4_761_600, (4.0, 5.0)),
    ("finetune_tracker_3100", "model_3100.pt", "finetune", 3100, 4_761_600, (4.0, 5.0)),
    ("scratch_3100", "model_3100.pt", "scratch", 3100, 4_761_600, (0.05, 1.0)),
]


@pytest.mark.parametrize("folder,name,kind,iterations,env_steps,mass_range", DELIVERED)
def test_every_delivered_record_loads_with_its_meaning(folder, name, kind, iterations,
                                                       env_steps, mass_range):
    raw = json.loads((CHECKPOINTS / folder / "haul_run.json").read_text())
    assert "version" not in raw  # written before records had a version
    for record in (RunRecord.load(CHECKPOINTS / folder),
                   RunRecord.of_checkpoint(CHECKPOINTS / folder / name)):
        assert record.version == RECORD_VERSION
        assert (record.kind, record.iterations, record.env_steps) == (kind, iterations,
                                                                      env_steps)
        assert record.held_out_episodes == [22, 23]
        assert record.curriculum is not None and record.curriculum.range == mass_range
        # The settings evaluation and --resume rebuild mean what they meant.
        assert recorded_overrides(record.env_config) == recorded_overrides(raw["env_config"])
        assert record.env_config["reward"]["grip_load"] == 1.0
    assert RunRecord.load(CHECKPOINTS / folder).to_dict()["version"] == RECORD_VERSION


def test_the_path_bound_and_its_absence_survive_loading():
    bound = RunRecord.load(CHECKPOINTS / "residual_loco_5000")
    assert bound.env_config["path_boost"] == 0.8 and bound.env_config["max_path_error"] == 1.0
    # Recorded before the bound was a setting: the locomotion prior ran at 0.3 m/s.
    old = RunRecord.load(CHECKPOINTS / "residual_loco_3100")
    assert old.env_config["path_boost"] == 0.3 and old.env_config["max_path_error"] is None
    assert old.env_config["base_gait"] == "continue"  # recorded, so kept


def test_the_base_trackers_record_keeps_its_own_fields():
    record = RunRecord.of_checkpoint(CHECKPOINTS / "base" / "model_200.pt")
    assert record.kind == "base" and record.iterations == 200 and record.env_steps == 768_000
    assert record.extra["warm_start"]["iterations"] == 300
    assert record.extra["delivered_checkpoint"] == "model_200.pt"
    assert record.schedule_changes[0]["iteration"] == 325
    assert record.curriculum is None


def test_a_version_0_record_gets_the_settings_it_ran_with():
    old = RunRecord.from_dict({
        "kind": "residual", "iterations": 400, "env_steps": 614_400,
        "env_config": {"leg_scale": 0.05, "arm_scale": 0.3, "base": "loco",
                       "curriculum": {"max_failure": 0.2}, "reward": {"object_weight": 2.0}},
        "curriculum_lo": 1.5, "curriculum_range": [1.5, 2.5],
        "curriculum_schedule": [[0, 0.0], [120, 1.5]], "record_note": "rebuilt"})
    cfg = old.env_config
    assert cfg["waist_scale"] == 0.05 and cfg["base_gait"] == "restart"
    assert cfg["path_boost"] == 0.3 and cfg["max_path_error"] is None
    assert cfg["reward"] == {"object_weight": 2.0, "grip_load": 0.0, "anchor_pos_weight": 0.0}
    assert "replay" not in cfg["curriculum"]  # not known, so not made up
    assert old.curriculum.schedule == [(0, 0.0), (120, 1.5)] and old.curriculum.lo == 1.5
    assert old.extra == {"record_note": "rebuilt"}
    # A current record is taken as written: the fill-in is keyed on the version.
    new = RunRecord.from_dict({"version": RECORD_VERSION, "kind": "residual",
                               "env_config": {"leg_scale": 0.05}})
    assert "waist_scale" not in new.env_config


def test_a_record_round_trips_through_its_file(tmp_path):
    record = RunRecord.load(CHECKPOINTS / "residual_tracker_3100")
    record.save(tmp_path)
    again = RunRecord.load(tmp_path / "haul_run.json")
    assert again == record
    assert json.loads((tmp_path / "haul_run.json").read_text())["curriculum_range"] == [4.0, 5.0]


def test_a_resume_keeps_settings_unless_asked_and_records_what_it_changed():
    record = RunRecord.load(CHECKPOINTS / "residual_loco_5000")
    assert record.kept("reward", "grip_load", None, 0.0) == 1.0
    assert record.kept("reward", "grip_load", 0.5, 0.0) == 0.5
    assert record.kept(None, "episode_s", None, 10.0) == 30.0
    assert RunRecord(kind="residual").kept(None, "episode_s", None, 10.0) == 10.0
    cfg = env_config(episode_s=10.0, max_path_error=None,
                     curriculum={"max_failure": 0.5, "replay": 0.5},
                     reward={"grip_load": 1.0, "anchor_pos_weight": 0.5})
    changes = record.resume_changes(cfg)
    assert [c["iteration"] for c in changes] == [5000] * 3
    assert [c["change"] for c in changes] == [
        "resumed with training episodes of 10.0 s (were 30.0 s)",
        "resumed with max_path_error 1.0 -> None m",
        "resumed with curriculum replay 0.25 -> 0.5"]
    assert RunRecord(kind="residual").resume_changes(cfg) == []


def test_a_resume_keeps_its_env_count_and_mass_target_unless_asked():
    from learning.carry_env import CurriculumConfig
    from learning.train import NEW_RUN_ENVS, NEW_RUN_MASS_TARGET, TrainConfig, carry_config

    cur = CurriculumConfig()
    record = RunRecord(kind="residual", iterations=5, env_config={
        "num_envs": 8, "curriculum": {"target_mass": 2.0, "max_failure": cur.max_failure,
                                      "replay": cur.replay}})
    run = dict(kind="residual", dataset=Path("d"), out=Path("o"), resume=True)
    kept = carry_config(TrainConfig(**run), record, "loco")
    assert (kept.num_envs, kept.curriculum.target_mass) == (8, 2.0)
    assert record.resume_changes(kept) == []
    asked = carry_config(TrainConfig(**run, envs=16, mass_target=3.0), record, "loco")
    assert (asked.num_envs, asked.curriculum.target_mass) == (16, 3.0)
    assert [c["change"] for c in record.resume_changes(asked)] == [
        "resumed with 16 envs (were 8)", "resumed with curriculum target_mass 2.0 -> 3.0"]
    new = carry_config(TrainConfig(kind="residual", dataset=Path("d"), out=Path("o")),
                       RunRecord(kind="residual"), "loco")
    assert (new.num_envs, new.curriculum.target_mass) == (NEW_RUN_ENVS, NEW_RUN_MASS_TARGET)


def test_a_record_without_a_backend_resumes_on_the_cpu_unchanged():
    """Records written before the backend was a setting ran on native MuJoCo: a
    resume on the CPU keeps it and records no change; one on the GPU says so."""
    from learning.train import TrainConfig, carry_config

    record = RunRecord.load(CHECKPOINTS / "residual_loco_5000")
    assert "backend" not in record.env_config
    resumed = carry_config(TrainConfig(kind="residual", dataset=Path("d"), out=Path("o"),
                                       resume=True), record, "loco")
    assert resumed.backend == "cpu"
    assert not [c for c in record.resume_changes(resumed) if "backend" in c["change"]]
    on_gpu = carry_config(TrainConfig(kind="residual", dataset=Path("d"), out=Path("o"),
                                      resume=True, device="cuda"), record, "loco")
    assert on_gpu.backend == "cuda"
    assert {"iteration": 5000, "change": "resumed on the cuda backend (was cpu)"} in (
        record.resume_changes(on_gpu))


def test_unreadable_records_name_the_file(tmp_path):
    with pytest.raises(RunRecordError, match=str(tmp_path / "haul_run.json")):
        RunRecord.load(tmp_path)
    (tmp_path / "haul_run.json").write_text(json.dumps({"version": RECORD_VERSION + 1,
                                                        "kind": "residual"}))
    with pytest.raises(RunRecordError, match="newer"):
        RunRecord.load(tmp_path)
    (tmp_path / "haul_run.json").write_text("{}")
    with pytest.raises(RunRecordError, match="no 'kind'"):
        RunRecord.load(tmp_path)


def test_the_train_command_line_becomes_a_train_config():
    from datagen.cli.learn import train_config
    from datagen.cli.main import build_parser

    args = build_parser().parse_args(
        ["train", "residual", "--dataset", "datasets/carry24", "--iterations", "250",
         "--init-from", "runs/a/model_2850.pt", "--waist-scale", "0.25", "--episode-s", "30",
         "--grip-penalty", "1", "--max-path-error", "1.0", "--threads", "1"])
    cfg = train_config(args, Path("runs/b"))
    assert (cfg.kind, cfg.iterations, cfg.envs, cfg.threads) == ("residual", 250, None, 1)
    assert cfg.mass_target is None
    assert cfg.init_from == Path("runs/a/model_2850.pt") and cfg.base is None
    assert cfg.fixed.asked() == {"waist_scale": 0.25}
    assert (cfg.kept.episode_s, cfg.kept.grip_penalty, cfg.kept.max_path_error) == (30, 1, 1)
    assert cfg.kept.mass_replay is None and cfg.kept.curriculum_failure is None
    assert cfg.device == "cpu"
    gpu = build_parser().parse_args(["train", "residual", "--dataset", "d", "--device", "cuda"])
    assert train_config(gpu, Path("runs/b")).device == "cuda"


@pytest.mark.parametrize("iterations, env_steps", [(3880, 7_822_080), (5510, 11_108_160),
                                                   (8610, 17_357_760), (10340, 20_845_440),
                                                   (13000, 26_208_000)])
def test_the_catalog_record_names_its_objects_and_its_schedule(iterations, env_steps):
    folder = CHECKPOINTS / f"residual_catalog_{iterations}"
    for record in (RunRecord.load(folder),
                   RunRecord.of_checkpoint(folder / f"model_{iterations}.pt")):
        assert (record.kind, record.iterations, record.env_steps) == ("residual", iterations,
                                                                      env_steps)
        assert [o["name"] for o in record.extra["objects"]] == [
            "scaffold_frame", "cross_brace", "walk_board", "scaffold_tube", "ladder",
            "pipe_with_fitting", "plywood_sheet"]
        assert record.env_config["object_obs"] and record.env_config["command_residual"]
        # The torso-path reward changed on a resume, and the schedule says when.
        assert record.env_config["reward"]["anchor_pos_weight"] == 2.0
        assert {"iteration": 2890, "change": "resumed with reward anchor_pos_weight 0.5 -> 2.0"} \
            in record.schedule_changes
        assert record.curriculum.range == (4.0, 5.0)
        if iterations > 6030:
            # The frame's references were made again in its planned carry pose.
            change = next(c for c in record.schedule_changes if c["iteration"] == 6030)
            assert "refs_scaffold_frame ca3f7b117daa643f" in change["change"]
        if iterations > 9370:
            # The worlds leant to the frame and the tube, the pipe capped under its limit.
            assert record.env_config["object_weights"] == [["scaffold_frame", 1.5],
                                                           ["scaffold_tube", 2.0]]
            assert record.env_config["arm_limit_cap"] == 0.9
            assert {"iteration": 9370, "change": "resumed with arm_limit_cap None -> 0.9"} \
                in record.schedule_changes
        if iterations > 10690:
            # Training episodes of up to 90 s, long enough to drift off the path.
            assert record.env_config["episode_s"] == 90.0
            assert {"iteration": 10690,
                    "change": "resumed with training episodes of 90.0 s (were 30.0 s)"} \
                in record.schedule_changes
        else:
            assert record.env_config["episode_s"] == 30.0


def test_a_resume_on_regenerated_references_records_their_new_fingerprints(tmp_path):
    """A dataset made again under its old path is a change of the training data:
    its fingerprint (of its episode records) moves, and the resume says so."""
    from learning.run_record import references_fingerprint

    ds = tmp_path / "refs_frame"
    (ds / "meta").mkdir(parents=True)
    (ds / "meta" / "haul_episodes.jsonl").write_text('{"episode_index": 0}\n')
    old = references_fingerprint(ds)
    assert len(old) == 16 and old == references_fingerprint(ds)
    now = {str(ds): old}
    record = RunRecord(kind="residual", iterations=600, extra={"references": now})
    assert record.reference_changes(now) == []
    # Records that kept them with each object's datasets read the same.
    per_object = RunRecord(kind="residual", iterations=600,
                           extra={"objects": [{"name": "frame", "references": now}]})
    assert per_object.reference_changes(now) == []
    unrecorded = RunRecord(kind="residual", iterations=600, extra={"objects": [{"name": "frame"}]})
    assert unrecorded.reference_changes(now) == [
        {"iteration": 600, "change": f"resumed on references fingerprinted from here: "
                                     f"refs_frame {old}"}]
    (ds / "meta" / "haul_episodes.jsonl").write_text('{"episode_index": 0, "seed": 1}\n')
    new = references_fingerprint(ds)
    assert new != old
    assert record.reference_changes({str(ds): new}) == [
        {"iteration": 600, "change": f"resumed on changed references: refs_frame {old} -> {new}"}]
    # A new run has nothing to compare with.
    assert RunRecord(kind="residual").reference_changes(now) == []


def test_the_catalog_baselines_share_one_budget_and_differ_only_in_what_they_are():
    """The three runs behind the equal-budget table: same env-steps, references,
    rewards, curriculum and randomization; they differ in the policy's kind, its
    observation of the object, and the command residual only a residual has."""
    records = {k: RunRecord.load(CHECKPOINTS / "catalog_baselines_500" / k / "haul_run.json")
               for k in ("residual", "scratch", "finetune")}
    assert {r.env_steps for r in records.values()} == {1_008_000}
    assert {k: r.kind for k, r in records.items()} == {"residual": "residual",
                                                       "scratch": "scratch",
                                                       "finetune": "finetune"}
    own = {"residual", "object_obs", "observe_object", "command_residual"}
    shared = [{k: v for k, v in r.env_config.items() if k not in own} for r in records.values()]
    assert shared[0] == shared[1] == shared[2]
    assert shared[0]["object_weights"] == [["scaffold_frame", 1.5], ["scaffold_tube", 2.0]]
    res, scr, blind = records.values()
    assert res.env_config["object_obs"] and res.env_config["residual"]
    assert scr.env_config["object_obs"] and not scr.env_config["residual"]
    assert not blind.env_config["object_obs"] and not blind.env_config["observe_object"]
    assert res.extra["references"] == scr.extra["references"] == blind.extra["references"]
