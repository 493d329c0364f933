"""WarpBackend (MuJoCo Warp, CPU device) against NativeBackend on the G1 scene.

Both backends run the same short rollout: four standing G1s with different
initial joint offsets and sinusoidal PD targets, a push (``set_qvel``), a
low-friction world, a heavier-torso world and a mid-rollout reset of one world.
The states must agree within tolerances (below) that cover float32 vs float64,
including contacts that float32 distances switch on for a substep, while each randomization must change its
world by much more than that, so a field that silently failed to reach the
Warp model would be caught.

The tracking env and the carry env (its grip welds, a release in one world,
per-world masses and a reset of one world) run the same code on both backends
at the end.

Cold, Warp compiles its CPU kernels on first use (~30 s on two busy cores; cached
under ``WARP_CACHE_PATH`` or ~/.cache/warp; the rollout takes ~4 s warm), so the test
is not marked slow; the carry env's comparison takes about 22 s warm.
"""

from __future__ import annotations

import logging

import mujoco
import numpy as np
import pytest

pytest.importorskip("mujoco_warp")

from datagen.sim import g1  # noqa: E402
from datagen.sim.rig import RigBuilder  # noqa: E402
from learning.sim_backend import BackendError, NativeBackend, SimState  # noqa: E402
from learning.warp_backend import WarpBackend  # noqa: E402

log = logging.getLogger(__name__)

N = 4
STEPS = 25  # control steps of SUBSTEPS physics steps: 25 × 4 × 5 ms = 0.5 s
SUBSTEPS = 4
PUSH_STEP = 10
RESET_STEP = 15

# Max |warp − native| over the rollout, measured on a 2-core x86 CPU (mujoco 3.11,
# mujoco-warp 3.11.0, warp 1.19): qpos 1.9e-3, qvel 5.9e-2, xpos 1.2e-4, xquat
# 9.6e-4, body_lin_vel 2.2e-3, body_ang_vel 5.2e-2, actuator_force 0.14 N·m, no
# contact-flag mismatch. Smooth dynamics agree to ~1e-6 (float32 round-off; a
# 1e-6 nudge of native's own start state moves it by only ~1e-5 over the rollout),
# but the G1's foot capsules lie flat on the floor with an end at distance ~0,
# and float32 distances (−3e-8 where native has +2e-5 at the capsule centre)
# add a contact in Warp that native does not have, for a substep here and
# there; that kicks velocities by a few cm/s and leaves mm-level position
# offsets. The tolerances are ~4× those measurements (positions: a few mm/mrad
# over the 0.5 s); a platform with other float32 rounding may toggle contacts at
# other instants.
TOL = {
    "qpos": 8e-3,  # m / rad (quaternion components for the root)
    "qvel": 0.25,  # m/s, rad/s
    "xpos": 5e-4,  # m
    "xquat": 4e-3,
    "body_lin_vel": 1e-2,  # m/s
    "body_ang_vel": 0.2,  # rad/s
    "actuator_force": 0.6,  # N·m, of limits of 5–139 N·m
}
FIELDS = (*TOL, "contact")
# Each randomization must move its world's qpos by at least this much vs. the
# unrandomized native run (measured: 0.13 for the slippery feet, 0.086 for the
# heavy torso), well above TOL["qpos"], so a field lost on the way to the Warp
# model would show.
MIN_EFFECT = 0.03
# Contact flags may disagree at a make/break instant; allow one flip per state.
MAX_CONTACT_MISMATCH = 1


@pytest.fixture(scope="module")
def rig():
    return RigBuilder().compile()


def _setup(rig):
    m = rig.model
    rng = np.random.default_rng(0)
    offsets = rng.uniform(-0.05, 0.05, (N, g1.NUM_JOINTS))
    amp = rng.uniform(0.0, 0.15, (N, g1.NUM_JOINTS))
    phase = rng.uniform(0.0, 2 * np.pi, (N, g1.NUM_JOINTS))
    qpos, qvel, ctrl = np.zeros((N, m.nq)), np.zeros((N, m.nv)), np.zeros((N, m.nu))
    for e in range(N):
        d = mujoco.MjData(m)
        rig.reset(d, joint_pos=g1.DEFAULT_JOINT_POS + offsets[e])
        qpos[e], qvel[e], ctrl[e] = d.qpos, d.qvel, d.ctrl
    return offsets, amp, phase, qpos, qvel, ctrl


def _make(rig, *, warp: bool, randomize: bool):
    """A 4-world backend; ``randomize``: world 2 gets slippery feet, world 3 a heavier torso."""
    m = rig.model
    kw = dict(bodies=rig.robot_body_ids,
              contact_bodies=np.concatenate([rig.foot_ids, rig.hand_ids, [rig.pelvis_id]]),
              root_body=rig.pelvis_id)
    b = WarpBackend(m, N, device="cpu", **kw) if warp else NativeBackend(m, N, threads=1, **kw)
    if randomize:
        foot_geoms = np.flatnonzero(np.isin(m.geom_bodyid, rig.foot_ids) & (m.geom_contype > 0))
        b.set_model_field([2], "geom_friction", foot_geoms,
                          np.full((1, len(foot_geoms), 3), [0.1, 0.005, 1e-4]))
        b.set_model_field([3], "body_mass", rig.torso_id, [m.body_mass[rig.torso_id] + 3.0])
    return b


def _rollout(rig, backends) -> list[list[SimState]]:
    """Run every backend through the same scripted rollout; states after each step."""
    m = rig.model
    offsets, amp, phase, qpos, qvel, ctrl = _setup(rig)
    for b in backends:
        b.reset(np.arange(N), qpos, qvel, ctrl)
    states: list[list[SimState]] = [[] for _ in backends]
    for k in range(STEPS):
        c = np.zeros((N, m.nu))
        c[:, rig.ctrl_idx] = (g1.DEFAULT_JOINT_POS + offsets
                              + amp * np.sin(2 * np.pi * 1.5 * k * 0.02 + phase))
        for i, b in enumerate(backends):
            if k == PUSH_STEP:  # push worlds 1 and 2 sideways/forwards
                v = b.state().qvel[[1, 2]].copy()
                v[:, 0:2] += [[0.4, -0.3], [0.6, 0.4]]
                b.set_qvel([1, 2], v)
            if k == RESET_STEP:  # world 0 back to its start; the others must not notice
                b.reset([0], qpos[[0]], qvel[[0]], ctrl[[0]])
            b.step(c, SUBSTEPS)
            s = b.state()
            states[i].append(SimState(**{f: np.array(getattr(s, f)) for f in FIELDS}))
    return states


def test_warp_matches_native(rig) -> None:
    native = _make(rig, warp=False, randomize=True)
    warp = _make(rig, warp=True, randomize=True)
    plain = _make(rig, warp=False, randomize=False)
    try:
        ref, got, unrand = _rollout(rig, [native, warp, plain])
    finally:
        for b in (native, warp, plain):
            b.close()
    dev = {f: max(float(np.abs(getattr(a, f) - getattr(b, f)).max()) for a, b in zip(ref, got, strict=True))
           for f in TOL}
    mismatch = max(int((a.contact != b.contact).sum()) for a, b in zip(ref, got, strict=True))
    log.info("max |warp - native| over %d steps: %s; contact mismatches %d", STEPS,
             {f: f"{v:.2e}" for f, v in dev.items()}, mismatch)
    for f, tol in TOL.items():
        assert dev[f] <= tol, f"{f}: max deviation {dev[f]:.3g} > {tol}"
    assert mismatch <= MAX_CONTACT_MISMATCH
    # The randomized worlds really differ from the unrandomized ones, in both backends.
    for e in (2, 3):
        for run in (ref, got):
            effect = max(float(np.abs(a.qpos[e] - u.qpos[e]).max()) for a, u in zip(run, unrand, strict=True))
            assert effect >= MIN_EFFECT, f"world {e}: randomization moved qpos by {effect:.2g}"
    # The watched feet touch the floor in every world at the end.
    assert got[-1].contact[:, :2].all()


def test_warp_steps_once(rig) -> None:
    """Cheap smoke test: a one-world WarpBackend builds on the CPU and steps."""
    m = rig.model
    b = WarpBackend(m, 1, bodies=[rig.pelvis_id], contact_bodies=rig.foot_ids, device="cpu",
                    root_body=rig.pelvis_id)
    try:
        _, _, _, qpos, qvel, ctrl = _setup(rig)
        b.reset([0], qpos[[0]], qvel[[0]], ctrl[[0]])
        b.step(ctrl[[0]], 1)
        s = b.state()
        assert s.qpos.shape == (1, m.nq) and s.contact.shape == (1, len(rig.foot_ids))
        assert np.isfinite(s.qpos).all() and abs(s.qpos[0, 2] - qpos[0, 2]) < 0.01
    finally:
        b.close()


def test_unknown_field_raises(rig) -> None:
    b = WarpBackend(rig.model, 1, bodies=[rig.pelvis_id], contact_bodies=rig.foot_ids,
                    device="cpu", root_body=rig.pelvis_id)
    try:
        with pytest.raises(BackendError, match="geom_friction"):
            b.set_model_field([0], "geom_rgba", 0, [[1.0, 0.0, 0.0, 1.0]])
    finally:
        b.close()


def test_tracking_env_runs_the_same_code_on_warp(short_dataset):
    """The tracking env on MuJoCo Warp (CPU device) feeds the same observation,
    reward and termination code as on native MuJoCo, and agrees with it."""
    import torch

    from learning.motion import load_motions
    from learning.track_env import TrackEnv, track_config

    motions = load_motions(short_dataset)
    envs = {b: TrackEnv(motions, track_config(num_envs=2, threads=1, backend=b), evaluate=True)
            for b in ("cpu", "warp-cpu")}
    try:
        for e in envs.values():
            e.reset(np.arange(2), motion_ids=np.array([0, 1]), starts=np.array([10, 30]))
            e.obs = e._observe()
        rewards = {b: [] for b in envs}
        for _ in range(10):
            for b, e in envs.items():
                a = torch.as_tensor((e.ref()["joint_pos"] - g1.DEFAULT_JOINT_POS) / e.scale)
                _, r, done, _ = e.step(a)
                rewards[b].append(r.numpy())
                assert not done.any()
        obs = {b: e.get_observations()["actor"].numpy() for b, e in envs.items()}
        # Joint positions (the obs's joint_pos slice) within a few mrad after 0.2 s.
        np.testing.assert_allclose(obs["warp-cpu"][:, 76:105], obs["cpu"][:, 76:105], atol=5e-3)
        np.testing.assert_allclose(np.array(rewards["warp-cpu"]), np.array(rewards["cpu"]),
                                   rtol=0.02, atol=1e-3)
    finally:
        for e in envs.values():
            e.close()


# -- the carry env ----------------------------------------------------------------------
# Max |warp − native| measured on the scenario below (2-core x86 CPU, mujoco 3.11,
# mujoco-warp 3.11.0, warp 1.19): qpos 5.0e-4, qvel 0.13 (one foot-contact
# toggle late in the run; 1.5e-2 before it), body xpos 2.3e-4, grip load 1.9e-3,
# actor and critic observations 2.4e-2, reward 7.4e-4; the grip let go at the
# same check in both. A run from other reference frames saw such toggles (see
# TOL above) kick qvel by up to 1.1 and the observations (which hold angular
# velocities unscaled) by 0.11, hence the looser velocity terms. What the tolerances must catch, measured: Warp without
# the arms' bias feed-forward is off by 1.4 in qpos within 10 steps; refreshed
# kinematics (instead of the native one-step-stale poses) move a falling
# object's xpos by its velocity × 5 ms (≥ 4 mm here); world 2's 3 kg loads
# its grip 2-3× as much as world 0's 1 kg (0.12-0.20 against 0.05-0.06). The
# physics phase stops before the released object hits the robot: that
# impact, a substep earlier or later in float32, differed by 0.34 m/s.
CARRY_TOL = {
    "qpos": 8e-3,
    "qvel": 0.25,
    "xpos": 1.5e-3,  # m, below one physics step of a falling object's motion
    "grip_load": 0.02,  # of a strength of 1
    "actor": 0.25,
    "critic": 0.25,
    "reward": 5e-3,
}
# The short recipe's scene is built at 3 kg (world 2); worlds 0 and 1 change
# the object's mass (and inertia), and world 1's grip lets go.
CARRY_MASSES = (1.0, 40.0, 3.0)
PHYSICS_STEPS = 14  # control steps past the grace period: the grip lets go in the 11th


def _carry_record(env, obs=None, reward=None) -> dict[str, np.ndarray]:
    s = env.sim.state()
    out = {"qpos": s.qpos.copy(), "qvel": s.qvel.copy(), "xpos": s.xpos.copy(),
           "xquat": s.xquat.copy(),
           "grip_load": env.grip_load.copy(), "holding": env.sim.eq_active(env.scene.weld_ids)}
    if obs is not None:
        out |= {"actor": obs["actor"].numpy().copy(), "critic": obs["critic"].numpy().copy(),
                "reward": reward.numpy().copy()}
    return out


def test_carry_env_runs_the_same_on_warp_and_native(short_dataset):
    """The carry env on MuJoCo Warp (CPU device) against native MuJoCo, from the same
    start: three worlds at 1, 40 and 3 kg. Physics alone past the grip's grace
    period releases world 1's welds (only there) and its object falls; then
    env steps with the same random residuals end world 1's episode by the drop
    and reset it alone, and the others carry on. States, grip loads,
    observations, rewards and episode ends must agree."""
    import torch

    from learning.carry_env import GRIP_GRACE_STEPS, CarryEnv, env_config
    from learning.motion import load_motions
    from learning.train import dataset_build

    motions, build = load_motions(short_dataset), dataset_build(short_dataset)
    envs: dict[str, CarryEnv] = {}
    for b in ("cpu", "warp-cpu"):
        envs[b] = CarryEnv(motions, build, env_config(num_envs=3, randomize=False, threads=1,
                                                      backend=b),
                           eval_mass=1.0, gait_tracks=envs["cpu"].gait_tracks if envs else None)
    rng = np.random.default_rng(0)
    actions = torch.as_tensor(rng.normal(0.0, 0.3, (10, 3, g1.NUM_JOINTS)), dtype=torch.float32)
    runs: dict[str, list[dict]] = {b: [] for b in envs}
    ends: dict[str, list[np.ndarray]] = {b: [] for b in envs}
    try:
        for b, env in envs.items():
            env.reset_to(np.zeros(3, int), np.zeros(3, int), masses=np.array(CARRY_MASSES))
            env.episode_length_buf[:] = GRIP_GRACE_STEPS
            for _ in range(PHYSICS_STEPS):  # no episode ends: the drop stays visible
                env.physics(env.base_targets)
                env.update_base()
                runs[b].append(_carry_record(env))
            for a in actions:
                obs, reward, done, _ = env.step(a)
                runs[b].append(_carry_record(env, obs, reward))
                ends[b].append(done.numpy().copy())
        native, warp = runs["cpu"], runs["warp-cpu"]
        dev = {f: max(float(np.abs(n[f] - w[f]).max()) for n, w in zip(native, warp, strict=True)
                      if f in n) for f in CARRY_TOL}
        log.info("carry env, max |warp - native|: %s", {f: f"{v:.2e}" for f, v in dev.items()})
        for f, tol in CARRY_TOL.items():
            assert dev[f] <= tol, f"{f}: max deviation {dev[f]:.3g} > {tol}"
        for n, w in zip(native, warp, strict=True):
            np.testing.assert_array_equal(n["holding"], w["holding"])
        np.testing.assert_array_equal(np.array(ends["cpu"]), np.array(ends["warp-cpu"]))
        # The physics phase: world 1 let go (both hands), the others hold.
        last = warp[PHYSICS_STEPS - 1]
        assert last["holding"].tolist() == [[True, True], [False, False], [True, True]]
        # The object in the left hand's frame (watched bodies: torso, object, hands).
        from datagen.sim.rotations import quat_rotate_inverse

        def in_hand(r: dict) -> np.ndarray:
            return quat_rotate_inverse(r["xquat"][:, 2], r["xpos"][:, 1] - r["xpos"][:, 2])

        moved = np.linalg.norm(in_hand(last) - in_hand(warp[0]), axis=1)
        assert moved[1] > 0.1 > 10 * max(moved[0], moved[2]), moved
        # World 0's mass change reached Warp's model: its 1 kg loads the grip
        # well under half what the scene's own 3 kg (world 2) does.
        load = np.array([r["grip_load"].max(axis=1) for r in warp[2:PHYSICS_STEPS]])
        assert load[:, 0].mean() < 0.5 * load[:, 2].mean(), load
        # The first env step ends world 1 alone (the drop) and resets it at the env's mass.
        assert ends["warp-cpu"][0].tolist() == [False, True, False]
        for env in envs.values():
            first = env.ended_episodes[0]
            assert first["dropped"] and first["mass"] == 40.0
            assert env.mass[1] == 1.0
        assert warp[PHYSICS_STEPS]["holding"][1].all()
    finally:
        for env in envs.values():
            env.close()
