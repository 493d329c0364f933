"""Heavy-payload demonstrations (``haul generate --policy``) and ``haul carry``."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent

CHECKPOINT = ROOT / "learning/checkpoints/residual_loco_5000/model_5000.pt"



@pytest.fixture(scope="module")
def zero_residual(tmp_path_factory) -> Path:
    """The delivered checkpoint with its actor's last layer zeroed: the base alone."""
    import torch

    ck = torch.load(CHECKPOINT, weights_only=False, map_location="cpu")
    for k in ("mlp.4.weight", "mlp.4.bias"):
        ck["actor_state_dict"][k].zero_()
    out = tmp_path_factory.mktemp("zero") / "model_5000.pt"
    torch.save(ck, out)
    return out


# -- fast: refusals, the path, the physics check ------------------------------------
def test_refuses_what_is_not_a_carrying_policy(tmp_path):
    from learning.heavy_demos import HeavyDemoError, load_carrying_policy

    with pytest.raises(HeavyDemoError, match="ONNX export"):
        load_carrying_policy(ROOT / "learning/checkpoints/base/policy.onnx")
    with pytest.raises(HeavyDemoError, match="'base' run's checkpoint, not a carrying policy"):
        load_carrying_policy(ROOT / "learning/checkpoints/base/model_200.pt")
    junk = tmp_path / "model_1.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(HeavyDemoError, match="not a haul training checkpoint"):
        load_carrying_policy(junk)
    with pytest.raises(HeavyDemoError, match="is not a file"):
        load_carrying_policy(tmp_path / "missing.pt")


def test_refuses_an_untrained_object_and_mass():
    from learning.carry_goal import object_build
    from learning.heavy_demos import HeavyDemoError, load_carrying_policy

    pol = load_carrying_policy(CHECKPOINT)
    assert pol.kind == "residual" and pol.mass_range == (0.05, 5.0)
    assert len(pol.sha256) == 64
    pol.check_object(object_build("scaffold_frame", mass=3.0))
    with pytest.raises(HeavyDemoError, match="not cross_brace build .*does not observe the object"):
        pol.check_object(object_build("cross_brace", mass=1.2))
    with pytest.raises(HeavyDemoError, match="beyond what .* was trained for"):
        pol.check_mass(8.0)
    with pytest.raises(HeavyDemoError, match="positive number"):
        pol.check_mass(-1.0)
    pol.check_mass(6.0)  # outside the trained range: a warning only


def test_cli_refusals_are_one_line(capsys):
    from datagen.cli.main import main

    onnx = str(ROOT / "learning/checkpoints/base/policy.onnx")
    assert main(["carry", onnx, "--object", "scaffold_frame", "--mass", "2",
                 "--to", "1,0"]) == 2
    assert "not a carrying policy" in capsys.readouterr().err
    assert main(["carry", str(CHECKPOINT), "--object", "walk_board", "--mass", "2",
                 "--to", "1,0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not walk_board build" in err
    assert main(["carry", str(CHECKPOINT), "--object", "scaffold_frame", "--mass", "2",
                 "--to", "1;0"]) == 2
    assert "give X,Y or X,Y,YAW_DEG" in capsys.readouterr().err
    recipe = ROOT / "datasets/scaffold_frame_pick_place.toml"
    assert main(["generate", str(recipe), "--policy", str(CHECKPOINT), "--episodes", "1"]) == 2
    assert "start-grasped" in capsys.readouterr().err


def test_waypoints_become_turns_walks_and_side_steps():
    from learning.carry_goal import Speeds, Waypoint, parse_waypoint, waypoint_segments

    sp = Speeds(walk=0.4, side=0.2, turn=0.5)
    segs, dwell = waypoint_segments([Waypoint(0.0, 2.0), parse_waypoint("0,2.3"),
                                     parse_waypoint("0,2.3,-90")], sp)
    kinds = [s.type for s in segs]
    assert kinds == ["turn", "walk", "stand", "walk", "stand", "turn", "stand"]
    assert segs[0].angle == pytest.approx(math.pi / 2)
    assert segs[1].distance == pytest.approx(2.0) and segs[3].distance == pytest.approx(0.3)
    assert segs[5].angle == pytest.approx(-math.pi)
    assert dwell == [2, 4, 6]
    side, _ = waypoint_segments([Waypoint(0.0, -0.4)], sp)
    assert [s.type for s in side] == ["side", "stand"] and side[0].distance == pytest.approx(-0.4)


def test_wrench_residual_is_newton_euler():
    """A spinning, falling-and-held body: the residual is zero for the wrench
    that moves it as recorded, and shows a missing force."""
    from types import SimpleNamespace

    from datagen.sim.rotations import quat_rotate
    from learning.heavy_demos import wrench_residual

    dt, T, mass = 0.02, 60, 2.0
    inertia = np.diag([0.1, 0.2, 0.3])
    build = SimpleNamespace(com=np.array([0.0, 0.0, 0.05]), inertia=inertia, mass=mass,
                            grasp_frames={"left": (np.array([0.0, 0.2, 0.0]), None),
                                          "right": (np.array([0.0, -0.2, 0.0]), None)})
    w = np.array([0.0, 0.0, 1.0])  # about z, a principal axis: constant ω, no torque
    t = np.arange(T) * dt
    q = np.stack([np.cos(t / 2), 0 * t, 0 * t, np.sin(t / 2)], axis=1)
    accel = np.array([0.5, 0.0, 0.0])
    com = 0.5 * accel * t[:, None] ** 2
    r = quat_rotate(q, np.broadcast_to(build.com, (T, 3)))
    v_com = accel * t[:, None]
    frames = {"object_pose": np.c_[com - r, q],
              "object_vel": np.c_[v_com - np.cross(w, r), np.tile(w, (T, 1))],
              "hands_closed": np.ones(T, bool)}
    # Both hands share the force m(a - g); equal and opposite forces squeeze
    # along the grip line without a net torque.
    f = mass * (accel - np.array([0.0, 0.0, -9.81])) / 2
    squeeze = quat_rotate(q, np.tile([0.0, 30.0, 0.0], (T, 1)))
    grip = np.stack([com - r + quat_rotate(q, np.tile(build.grasp_frames[s][0], (T, 1)))
                     for s in ("left", "right")], axis=1)
    fl, fr = f + squeeze, f - squeeze
    # Torques about each grasp point that cancel the forces' moments about the CoM.
    tl = -np.cross(grip[:, 0] - com, fl)
    tr = -np.cross(grip[:, 1] - com, fr)
    frames["wrist_wrench"] = np.concatenate([fl, tl, fr, tr], axis=1)
    force, torque = wrench_residual(frames, build, mass=mass)
    assert np.abs(force).max() < 1e-6
    # The lever arms turn within each step: a finite-difference error only.
    assert np.abs(torque).max() < 0.2
    frames["wrist_wrench"][:, 2] -= 3.0  # 3 N the hands did not carry
    force, _ = wrench_residual(frames, build, mass=mass)
    assert np.linalg.norm(force, axis=1) == pytest.approx(np.full(T - 1, 3.0))


def test_grip_jacobians_are_the_finite_differences_of_the_grasp_points():
    """Each palm's Jacobian at a point off its origin, over the robot's joints,
    against moving every joint by ±1e-6 rad: the point's velocity and the palm's
    angular velocity per unit joint speed."""
    import mujoco

    from datagen.sim.rig import RigBuilder
    from datagen.sim.rotations import quat_mul
    from learning.heavy_demos import grip_jacobians

    rig = RigBuilder().compile()
    m, d = rig.model, rig.make_data()
    rig.reset(d)
    rng = np.random.default_rng(3)
    d.qpos[rig.qpos_adr] += rng.uniform(-0.3, 0.3, len(rig.qpos_adr))
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    palms = rig.hand_ids
    local = np.array([[0.05, 0.02, -0.01], [0.04, -0.03, 0.02]])

    def points(data):
        return np.stack([data.xpos[b] + data.xmat[b].reshape(3, 3) @ p
                         for b, p in zip(palms, local, strict=True)])

    jac = grip_jacobians(m, d, palms, points(d), rig.qvel_adr)
    eps = 1e-6
    for j, adr in enumerate(rig.qpos_adr):
        moved = []
        for sign in (1, -1):
            e = mujoco.MjData(m)
            e.qpos[:] = d.qpos
            e.qpos[adr] += sign * eps
            mujoco.mj_kinematics(m, e)
            moved.append((points(e), e.xquat[palms].copy()))
        np.testing.assert_allclose(jac[:, :3, j], (moved[0][0] - moved[1][0]) / (2 * eps),
                                   atol=1e-6)
        for h in range(2):
            back = moved[1][1][h] * np.array([1, -1, -1, -1])
            dq = quat_mul(moved[0][1][h], back)  # world-frame rotation over 2 eps
            np.testing.assert_allclose(jac[h, 3:, j], 2 * dq[1:] / (2 * eps), atol=1e-5)


def test_divergence_beyond_load_takes_out_only_what_the_load_explains():
    from datagen.demos.gates import joint_divergence

    rng = np.random.default_rng(0)
    T, J = 200, 29
    q = rng.normal(size=(T, J))
    own = np.full(J, 0.1)  # the robot's own load, as in a massless carry
    load = np.zeros((T, J))
    load[:, 12] = 0.6 + 0.1 * np.sin(np.arange(T) / 10)  # the waist under a payload
    action = np.r_[q[1:] + own + load[:-1], q[-1:]]
    frames = {"action": action, "joint_pos": q}
    np.testing.assert_allclose(joint_divergence(frames, offset=load), own, atol=1e-12)
    raw = joint_divergence(frames)
    assert raw[12] == pytest.approx(0.1 + load[:-1, 12].mean())


# -- slow: simulated carries --------------------------------------------------------
@pytest.mark.slow
def test_zero_residual_generates_a_consistent_heavy_episode(tmp_path, zero_residual,
                                                            short_recipe_text):
    from datagen.dataset.reader import open_dataset
    from datagen.dataset.validate import validate
    from datagen.dataset.writer import HEAVY_FEATURES
    from datagen.demos.generate import generate
    from datagen.demos.recipe import parse_recipe
    from datagen.sim import g1
    from learning.heavy_demos import load_carrying_policy

    pol = load_carrying_policy(zero_residual)
    out = tmp_path / "heavy"
    # The shared short carry, one episode of it, the frame at 0.5 kg: the base
    # alone passes the gates there (at 1 kg the sagging frame knocks the legs,
    # and the Newton-Euler gate sees the force).
    # With a camera: heavy episodes render from their recorded states as Stage 1's do.
    text = short_recipe_text.replace("episodes = 2", "episodes = 1").replace(
        "mass = 3.0", "mass = 0.5") + '\n[video]\ncameras = ["head"]\nwidth = 64\nheight = 64\nfps = 2\n'
    summary = generate(parse_recipe(text, name="heavy"), out=out, workers=1,
                       progress=False, policy=pol)
    assert summary.accepted == 1
    ds = open_dataset(out)
    ep = ds.haul_episode(0)
    assert ep["simulated_mass"] == pytest.approx(0.5) and ep["nominal_mass"] == 0.5
    assert ep["policy"]["sha256"] == pol.sha256 and ep["heavy"]["end"] == "completed"
    assert ds.haul["policy"]["checkpoint"] == str(zero_residual.resolve())
    for name, (_, names, _) in HEAVY_FEATURES.items():
        assert ds.features[name]["names"] == names
    assert ds.features["observation.images.head"]["shape"][:2] == [64, 64]
    cols = ds.episode_frames(0, ["observation.wrist_wrench", "action",
                                 "observation.reference_action", "observation.hand_state"])
    w = np.asarray(cols["observation.wrist_wrench"], float).reshape(-1, 2, 6)
    # Held and carried: the hands' vertical forces average the object's weight.
    assert w[:, :, 2].sum(axis=1).mean() == pytest.approx(0.5 * 9.81, rel=0.05)
    assert ep["gates"]["max_wrench_residual"] < 0.5
    assert ep["gates"]["max_torque_residual"] < 0.5
    # Held ahead, the frame's weight loads the waist pitch: what it explains
    # comes out of the gated divergence, the raw figure is kept as waived.
    waist = "waist_pitch_joint"
    beyond = ep["heavy"]["joint_divergence_beyond_load"]
    assert beyond[waist] < ep["joint_divergence"][waist]
    assert ep["gates"]["max_joint_divergence_beyond_load"] == pytest.approx(
        max(beyond.values()), abs=1e-4)
    assert "max_joint_divergence" not in ep["gates"]
    assert ep["heavy"]["waived_gates"]["max_joint_divergence"] == pytest.approx(
        max(ep["joint_divergence"].values()), abs=1e-4)
    # The zero residual: the arms get exactly the reference's joint targets.
    arms = list(g1.ARM_JOINTS)
    np.testing.assert_allclose(np.asarray(cols["action"])[:, arms],
                               np.asarray(cols["observation.reference_action"])[:, arms],
                               atol=1e-6)
    assert validate(out)["ok"]
    info = json.loads((out / "meta" / "haul.json").read_text())
    assert info["kind"] == "heavy-demonstrations"


@pytest.mark.slow
def test_carry_reaches_a_1m_goal_at_1kg(tmp_path, capsys):
    from datagen.cli.main import main
    from datagen.dataset.reader import open_dataset

    out = tmp_path / "carry"
    code = main(["carry", str(CHECKPOINT), "--object", "scaffold_frame", "--mass", "1",
                 "--to", "1,0", "--out", str(out), "--json"])
    doc = json.loads(capsys.readouterr().out)
    assert code == 0 and doc["all_reached"], doc["shots"]
    assert doc["final_position_error_m"] <= 0.3 and doc["end"] == "completed"
    assert not doc["dropped"] and not doc["fell"]
    ds = open_dataset(out)
    assert ds.num_episodes == 1 and "observation.wrist_wrench" in ds.features
    assert ds.haul_episode(0)["carry_report"]["all_reached"]


def _shoot(corrector_step, end_of, goal, shots: int) -> list[float]:
    """The final miss after each of ``shots`` shots aimed by ``corrector_step``."""
    from learning.carry_goal import Waypoint

    aim, misses = Waypoint(*goal, 0.0), []
    for _ in range(shots):
        end_xy, end_yaw = end_of(np.array([aim.x, aim.y]), aim.yaw)
        misses.append(float(np.hypot(*(end_xy - goal))))
        aim = corrector_step(aim, end_xy, end_yaw)
    return misses


@pytest.mark.parametrize("overshoot", [0.3, 0.6, 0.9])
@pytest.mark.parametrize("goal", [(3.0, -4.0), (-2.5, -1.0), (0.5, 2.3), (-1.8, -4.1)])
def test_aim_corrector_converges_where_moving_by_the_miss_does_not(overshoot, goal):
    """An overshoot that grows with the walk plus a constant run-on past the stop
    (the robot under load walking on past its reference), with a sideways drift
    and a bend: Broyden's aim is within 5 cm in four corrections for goals 2-5 m
    away in any direction, a goal behind the robot included; moving the aim
    back by the miss (the old rule) is not. The heading is aimed by its miss."""
    from learning.carry_goal import AimCorrector, Waypoint

    goal = np.array(goal)

    def end_of(aim, yaw):
        r, bearing = float(np.hypot(*aim)), float(np.arctan2(aim[1], aim[0]))
        run = (1 + overshoot + 0.02 * r) * r + 0.8
        bearing += 0.1
        return run * np.array([np.cos(bearing), np.sin(bearing)]), yaw + 0.2

    corrector = AimCorrector(Waypoint(*goal, 0.0))
    broyden = _shoot(corrector.next_aim, end_of, goal, 5)

    def by_the_miss(aim, end_xy, end_yaw):
        return Waypoint(aim.x - (end_xy[0] - goal[0]), aim.y - (end_xy[1] - goal[1]),
                        aim.yaw - end_yaw)

    old = _shoot(by_the_miss, end_of, goal, 5)
    assert broyden[0] == old[0] > 1.0
    assert broyden[-1] < 0.05 < old[-1], (broyden, old)
    # The heading: aimed by its miss, exact for a constant heading bias.
    facing = AimCorrector(Waypoint(0.0, 0.0, 0.2))
    aim = facing.next_aim(Waypoint(1.0, 1.0, 0.5), np.array([1.0, 1.0]), 0.7)
    assert aim.yaw == pytest.approx(0.0)


def test_aim_corrector_keeps_its_estimate_when_shots_barely_move_the_end():
    """A map that ignores the aim (the robot stops at the same place whatever
    the goal) must not make the estimate singular: steps stay bounded."""
    from learning.carry_goal import AimCorrector, Waypoint

    c = AimCorrector(Waypoint(2.0, 0.0))
    aim = Waypoint(2.0, 0.0)
    for _ in range(4):
        new = c.next_aim(aim, np.array([3.0, 0.0]), 0.0)
        assert np.hypot(new.x - aim.x, new.y - aim.y) <= 2.0 + 1e-9
        assert np.isfinite(c.jac).all() and np.linalg.cond(c.jac) < 1e3
        aim = new


def test_aim_corrector_never_aims_across_the_robots_back():
    """A goal almost straight behind (the path turns right to face it): however
    the misses push, the aim stays on the right, so every shot turns the same
    way round; from a later goal the bearing is taken from the heading there."""
    from learning.carry_goal import AimCorrector, Speeds, Waypoint, last_walk_start

    goal = Waypoint(-2.03, -0.11)
    c = AimCorrector(goal)
    aim = goal
    for end in ([-3.4, -1.42], [-1.5, -1.99], [-2.5, 1.5], [-1.0, 0.3]):
        aim = c.next_aim(aim, np.array(end), 0.0)
        assert math.atan2(aim.y, aim.x) < 0
        assert math.hypot(aim.x, aim.y) >= AimCorrector.MIN_DISTANCE_FRACTION * 2.03 - 1e-9
    sp = Speeds(walk=0.4, side=0.2, turn=0.45)
    start = last_walk_start([Waypoint(0.0, 2.0), Waypoint(0.0, 4.0)], sp)
    assert start == pytest.approx((0.0, 2.0, math.pi / 2))
    assert last_walk_start([Waypoint(1.0, 1.0, math.radians(-90)), goal], sp) == \
        pytest.approx((1.0, 1.0, -math.pi / 2))


def test_carry_takes_each_objects_own_recipe_and_planned_pose(tmp_path, monkeypatch):
    """Without --recipe, a catalog kind carries with its own recipe (the one its
    training references used) and every object in the pose planned from its
    extents: a recipe's explicit pose is dropped, and the recorded recipe text
    is the one that ran."""
    import learning.carry_goal as carry_goal
    from datagen.demos.recipe import load_recipe
    from learning.carry_goal import object_build, object_recipe

    frame = object_recipe(object_build("scaffold_frame", mass=3.0))
    assert frame.carry.hands is None and frame.path == load_recipe(None).path
    explicit = tmp_path / "scaffold_frame_carry.toml"
    explicit.write_text(load_recipe(None).source.replace(
        "[carry]\n", "[carry]\nhands = [0.40, 0.0, 0.92]\n", 1))
    assert load_recipe(explicit).carry.hands == (0.40, 0.0, 0.92)
    monkeypatch.setattr(carry_goal, "RECIPES_DIR", tmp_path)
    frame = object_recipe(object_build("scaffold_frame", mass=3.0))
    assert frame.carry.hands is None and "\nhands =" not in frame.source
    assert frame.name == "scaffold_frame_carry_planned_pose"
    monkeypatch.undo()
    pipe = object_recipe(object_build("pipe_with_fitting", mass=3.0))
    assert pipe.carry.hands is None and pipe.object.kind == "pipe_with_fitting"
    assert pipe.name == "pipe_with_fitting_carry"

    class Mesh:
        name = "bracket_from_a_user"

    planned = object_recipe(Mesh())
    assert planned.carry.hands is None and planned.name == "scaffold_frame_carry"
