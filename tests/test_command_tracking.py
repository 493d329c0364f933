"""The command tracker's path correction and its bound."""

from __future__ import annotations

import numpy as np
import pytest

from datagen.sim.command_tracking import CommandTracker, TrackerGains

IDENTITY = np.array([[1.0, 0.0, 0.0, 0.0]])


def _first_command(max_pos_boost: float, ahead_m: float, desired=(0.3, 0.0, 0.0)) -> np.ndarray:
    tr = CommandTracker(1, dt=0.02, gains=TrackerGains(max_pos_boost=max_pos_boost))
    return tr.command(np.array([desired]), IDENTITY, np.zeros((1, 3)),
                      root_pos=np.array([[ahead_m, 0.0, 0.8]]),
                      ref_pose=np.array([[0.0, 0.0, 0.0]]))[0]


@pytest.mark.parametrize("bound", [0.3, 0.8])
def test_path_correction_is_proportional_then_bounded(bound):
    # 0.1 m ahead of the path, at rest: kp 1/s takes 0.1 m/s off; the integral holds
    # one step of the speed error (ki_lin 1.5/s on 0.3 m/s) and of the position
    # error (ki_pos 0.2/s² on 0.1 m).
    small = _first_command(bound, 0.1)
    assert small[0] == pytest.approx(0.3 - 0.1 + 1.5 * 0.3 * 0.02 - 0.2 * 0.1 * 0.02)
    # 2 m ahead: the correction stops at the bound, so the command can go below zero
    # only when the bound exceeds the desired speed.
    far = _first_command(bound, 2.0)
    assert far[0] == pytest.approx(0.3 - bound)
    assert far[1] == pytest.approx(0.0) and far[2] == pytest.approx(0.0)
    behind = _first_command(bound, -2.0)
    assert behind[0] == pytest.approx(0.3 + bound)


def test_locomotion_prior_and_carry_config_take_the_path_bound():
    from learning.carry_env import CarryEnvConfig
    from learning.loco_prior import LocoPrior

    assert LocoPrior(1).tracker.gains.max_pos_boost == TrackerGains().max_pos_boost
    assert LocoPrior(2, path_boost=0.8).tracker.gains.max_pos_boost == 0.8
    assert CarryEnvConfig().path_boost == TrackerGains().max_pos_boost
    with pytest.raises(ValueError, match="path_boost"):
        CarryEnvConfig(path_boost=3.0)


@pytest.mark.parametrize("path", ["velocity", "path", "path_without_root"])
def test_one_env_path_follows_the_batched_law(path):
    # One env runs in Python floats, several in arrays: over a random sequence
    # that starts, stops, turns and strays from its path, the two agree.
    rng = np.random.default_rng(5)
    one, many = CommandTracker(1, dt=0.02), CommandTracker(3, dt=0.02)
    for k in range(400):
        desired = rng.normal(0, 0.3, 3) * (k % 100 > 30)
        q = rng.normal(0, 1, 4)
        q /= np.linalg.norm(q)
        vel = rng.normal(0, 0.3, 3)
        kw = {}
        if path != "velocity":
            kw["ref_pose"] = rng.normal(0, 1, 3) * (0.01 if k % 50 > 40 else 1.0)
            if path == "path":
                kw["root_pos"] = np.append(rng.normal(0, 0.02, 2), 0.8)
        batch = {key: np.tile(v, (3, 1)) for key, v in kw.items()}
        a = one.command(desired[None], q[None], vel[None], **{k_: v[None] for k_, v in kw.items()})
        b = many.command(np.tile(desired, (3, 1)), np.tile(q, (3, 1)), np.tile(vel, (3, 1)),
                         **batch)
        np.testing.assert_allclose(a[0], b[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(one.boost[0], many.boost[0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(one.v_filt[0], many.v_filt[0], rtol=0, atol=1e-12)
