"""The dataset card's Figure-2 image: the carried object's roll, pitch and yaw
relative to the robot (``datagen.sim.figure2``) over the first episodes that
have an object, as the reference paper's Figure 2 plots them."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datagen.dataset.reader import NO_OBJECT, HaulDataset
from datagen.sim.figure2 import FRAME, object_angles
from datagen.sim.rotations import quat_normalize

FIGURE_PATH = "meta/figure2.png"
PANELS = 3


def _object_episodes(ds: HaulDataset, most: int) -> list[int]:
    if "observation.object_pose" not in ds.features or "observation.root_pose" not in ds.features:
        return []
    out = []
    for e in ds.episodes:
        i = int(e["episode_index"])
        if str(ds.haul_episode(i).get("object", NO_OBJECT)) != NO_OBJECT:
            out.append(i)
        if len(out) == most:
            break
    return out


def write_figure2(ds: HaulDataset, *, panels: int = PANELS) -> Path | None:
    """Write ``meta/figure2.png`` into the dataset; None (and no file) when no
    episode carries an object."""
    episodes = _object_episodes(ds, panels)
    path = ds.root / FIGURE_PATH
    if not episodes:
        path.unlink(missing_ok=True)
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(episodes), 1, figsize=(8, 2.4 * len(episodes)), squeeze=False)
    for ax, i in zip(axes[:, 0], episodes, strict=True):
        f = ds.episode_frames(i, ["observation.root_pose", "observation.object_pose"])
        root = quat_normalize(f["observation.root_pose"][:, 3:7].astype(float))
        obj = quat_normalize(f["observation.object_pose"][:, 3:7].astype(float))
        rpy = np.degrees(np.unwrap(object_angles(root, obj), axis=0))
        t = np.arange(len(rpy)) / ds.fps
        for k, (name, colour) in enumerate((("roll", "tab:red"), ("pitch", "tab:green"),
                                            ("yaw", "tab:blue"))):
            ax.plot(t, rpy[:, k], color=colour, label=name, lw=1)
        he = ds.haul_episode(i)
        mass = he.get("nominal_mass")
        ax.set_title(f"episode {i}: {he.get('object')}"
                     + (f", {float(mass):.2f} kg nominal" if mass else ""), fontsize=9)
        ax.set_ylabel(f"object angle (deg)\n{FRAME}", fontsize=7)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel("time (s)")
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)
    return path
