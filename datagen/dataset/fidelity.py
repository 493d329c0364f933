"""How closely the robot followed its recorded ``action``: per-joint figures of a dataset.

Each frame's ``action`` is the PD target held for the control step after the
frame, so it is compared with ``observation.state`` one frame later, inside
each episode. The dataset card reports these figures beside the PD gains that
explain them (``datagen.demos.gates.joint_divergence`` is the same figure per
episode, gated at generation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datagen.dataset.reader import HaulDataset


@dataclass(frozen=True)
class JointFollowing:
    """Per joint, over every control step of a dataset (rad)."""

    names: list[str]
    mean_offset: np.ndarray  # mean of target − angle reached (signed)
    mean_abs: np.ndarray  # mean |target − angle reached|
    mean_target: np.ndarray
    mean_state: np.ndarray


def joint_following(ds: HaulDataset) -> JointFollowing | None:
    """The figures, or None when the dataset lacks ``action`` or ``observation.state``."""
    if "action" not in ds.features or "observation.state" not in ds.features:
        return None
    a = ds.column("action").astype(float)
    q = ds.column("observation.state").astype(float)
    diffs = [a[s][:-1] - q[s][1:] for s in ds.episode_slices().values()
             if s.stop - s.start > 1]
    if not diffs:
        return None
    d = np.concatenate(diffs)
    names = list(ds.features["action"].get("names") or [f"joint_{i}" for i in range(a.shape[1])])
    return JointFollowing(names=names, mean_offset=d.mean(axis=0),
                          mean_abs=np.abs(d).mean(axis=0), mean_target=a.mean(axis=0),
                          mean_state=q.mean(axis=0))
