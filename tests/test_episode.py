"""The episode runner's phase bookkeeping."""

from __future__ import annotations

import numpy as np

from datagen.demos.episode import PHASE_ID, Schedule


def test_phase_progress_reaches_one_at_the_last_step_of_each_phase():
    settle, carry, end = PHASE_ID["settle"], PHASE_ID["carry"], PHASE_ID["end"]
    phase = np.array([settle] * 2 + [carry] * 4 + [end], dtype=np.int16)
    sched = Schedule(np.zeros((len(phase), 3)), np.zeros((len(phase), 3)), phase)
    progress = [sched.progress(k) for k in range(len(phase))]
    assert progress == [0.5, 1.0, 0.25, 0.5, 0.75, 1.0, 1.0]
