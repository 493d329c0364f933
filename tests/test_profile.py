"""The Stage-1 profile's grouping: shares sum to one, helpers are charged to callers."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from datagen.demos.profile import job_of, profile_call


def test_job_of_known_places():
    assert job_of("~", "<built-in method mujoco._functions.mj_step>") == "physics (mj_step, mj_forward)"
    assert job_of("/x/site-packages/mink/solve_ik.py", "solve_ik") == "bimanual IK (mink, daqp)"
    assert job_of("/w/datagen/sim/command_tracking.py", "command") == "command tracking"
    assert job_of("/w/somewhere/else.py", "f") == "other"


def test_shares_sum_to_one_and_physics_dominates_a_physics_loop():
    m = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><freejoint/><geom size='0.1'/></body></worldbody></mujoco>")
    d = mujoco.MjData(m)

    def work() -> None:
        for _ in range(3000):
            mujoco.mj_step(m, d)
        np.linalg.norm(np.ones((50, 50)) @ np.ones((50, 50)))

    shares = profile_call(work)
    total = shares.pop("total_s")
    assert total > 0
    assert sum(shares.values()) == pytest.approx(1.0)
    assert max(shares, key=shares.get) == "physics (mj_step, mj_forward)"
