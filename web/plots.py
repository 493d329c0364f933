"""Time-series plots (viser's uPlot) with a cursor synced to the timeline.

Series are computed once per episode and decimated to at most ``MAX_POINTS``
samples; the cursor is one extra series on its own 0..1 scale, zero except a
spike at the shown frame, so moving it resends one small chart.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from datagen.sim import g1
from datagen.sim.figure2 import FRAME, TITLE, object_angles
from datagen.sim.rotations import quat_conj, quat_mul, quat_normalize, quat_to_rotvec, tilt_of
from web.episode_store import Episode

log = logging.getLogger(__name__)

MAX_POINTS = 1000
COLORS = ("#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4")
JOINT_GROUPS = {
    "legs": g1.LEG_JOINTS,
    "waist": g1.WAIST_JOINTS,
    "arms": tuple(j for j in g1.ARM_JOINTS if "wrist" not in g1.JOINT_NAMES[j]),
    "wrists": tuple(j for j in g1.ARM_JOINTS if "wrist" in g1.JOINT_NAMES[j]),
}


@dataclass
class Series:
    label: str
    values: np.ndarray  # (T,)


@dataclass
class PlotSpec:
    key: str
    title: str
    unit: str
    series: list[Series]
    axis_label: str = ""  # the y axis's


def _quats(pose: np.ndarray) -> np.ndarray:
    # Stored as float32: normalize in float64 before taking angles.
    return quat_normalize(np.asarray(pose[:, 3:7], float))


def object_rpy_in_heading(ep: Episode) -> np.ndarray | None:
    """The Figure-2 object roll, pitch, yaw (deg, ``datagen.sim.figure2``)
    relative to the robot's heading frame, unwrapped over time."""
    obj = ep.get("observation.object_pose")
    if obj is None:
        return None
    rpy = object_angles(_quats(ep.root_pose), _quats(obj))
    return np.degrees(np.unwrap(rpy, axis=0))


def palm_errors(ep: Episode) -> np.ndarray | None:
    """Palm position tracking error (cm), left and right: (T, 2)."""
    h, t = ep.get("observation.hand_poses"), ep.get("observation.grasp_targets")
    if h is None or t is None:
        return None
    h, t = h.reshape(-1, 2, 7), t.reshape(-1, 2, 7)
    return 100 * np.linalg.norm(h[..., :3] - t[..., :3], axis=-1)


def torque_ratios(ep: Episode) -> np.ndarray | None:
    tau = ep.get("observation.effort")
    if tau is None:
        return None
    return np.abs(tau) / g1.actuator_constants().effort_limit


def torso_tilt_deg(ep: Episode) -> np.ndarray | None:
    a = ep.get("observation.anchor_pose")
    if a is None:
        return None
    return np.degrees(tilt_of(_quats(a)))


def episode_plots(ep: Episode, *, joint: int = 0) -> list[PlotSpec]:
    out = []
    rpy = object_rpy_in_heading(ep)
    if rpy is not None:
        out.append(PlotSpec("object_rpy", TITLE, "deg",
                            [Series(n, rpy[:, i]) for i, n in enumerate(("roll", "pitch", "yaw"))],
                            axis_label=f"deg, {FRAME}"))
    pe = palm_errors(ep)
    if pe is not None:
        out.append(PlotSpec("palm_error", "palm tracking error (hand vs IK target)", "cm",
                            [Series("left", pe[:, 0]), Series("right", pe[:, 1])]))
    m = ep.get("observation.support_margin")
    if m is not None:
        out.append(PlotSpec("support_margin", "capture-point support-polygon margin", "cm",
                            [Series("margin", 100 * m[:, 0]),
                             Series("zero", np.zeros(len(m)))]))
    r = torque_ratios(ep)
    if r is not None:
        out.append(PlotSpec("torque_ratio", "max |torque| / effort limit by group", "ratio",
                            [Series(g, r[:, list(js)].max(axis=1))
                             for g, js in JOINT_GROUPS.items()]
                            + [Series("limit", np.ones(len(r)))]))
        tau = ep.get("observation.effort")[:, joint]
        lim = float(g1.actuator_constants().effort_limit[joint])
        name = g1.JOINT_NAMES[joint].removesuffix("_joint")
        out.append(PlotSpec("joint_torque", f"torque of {name} against its limit", "N·m",
                            [Series("torque", tau), Series("+limit", np.full(len(tau), lim)),
                             Series("-limit", np.full(len(tau), -lim))]))
    w = ep.get("observation.wrist_wrench")
    if w is not None:
        out.append(wrench_plot(ep, w))
    tilt = torso_tilt_deg(ep)
    gate_series = [Series("pelvis height (cm)", 100 * ep.root_pose[:, 2])]
    if tilt is not None:
        gate_series.append(Series("torso tilt (deg)", tilt))
    if pe is not None:
        gate_series.append(Series("mean palm error (cm)", pe.mean(axis=1)))
    out.append(PlotSpec("gates", "signals behind the quality gates", "", gate_series))
    return out


def wrench_plot(ep: Episode, wrench: np.ndarray) -> PlotSpec:
    """Each hand's force and torque magnitude, with the object's weight."""
    w = wrench.reshape(-1, 2, 6)
    series = [Series(f"{s} force (N)", np.linalg.norm(w[:, i, :3], axis=1))
              for i, s in enumerate(("left", "right"))]
    series += [Series(f"{s} torque (N·m)", np.linalg.norm(w[:, i, 3:], axis=1))
               for i, s in enumerate(("left", "right"))]
    series.append(Series("both hands' vertical force (N)", w[:, :, 2].sum(axis=1)))
    mass = (ep.meta or {}).get("simulated_mass")
    if mass:
        series.append(Series("object weight (N)", np.full(len(w), 9.81 * float(mass))))
    return PlotSpec("wrist_wrench", "wrist loads: each hand's force and torque on the object",
                    "", series)


def compare_plots(ep: Episode, other: Episode) -> list[PlotSpec]:
    """Differences between an episode and the compared dataset's same episode,
    over their common frames."""
    n = min(ep.n_frames, other.n_frames)
    a, b = ep.root_pose[:n], other.root_pose[:n]
    series = [Series("root position (cm)", 100 * np.linalg.norm(a[:, :3] - b[:, :3], axis=1)),
              Series("joint RMS (deg)", np.degrees(np.sqrt(np.mean(
                  (ep.joint_pos[:n] - other.joint_pos[:n]) ** 2, axis=1))))]
    oa, ob = ep.get("observation.object_pose"), other.get("observation.object_pose")
    if oa is not None and ob is not None:
        series.append(Series("object position (cm)",
                             100 * np.linalg.norm(oa[:n, :3] - ob[:n, :3], axis=1)))
        ang = np.linalg.norm(quat_to_rotvec(quat_mul(quat_conj(_quats(oa[:n])), _quats(ob[:n]))),
                             axis=-1)
        series.append(Series("object angle (deg)", np.degrees(ang)))
    # Pad to the shown episode's length so the cursor shares its frame axis.
    for s in series:
        s.values = np.concatenate([s.values, np.full(ep.n_frames - n, s.values[-1])])
    return [PlotSpec("compare", "difference to the compared dataset", "", series)]


class Plot:
    """One uPlot chart and its timeline cursor."""

    def __init__(self, gui, spec: PlotSpec, fps: float, *, height: int = 170) -> None:
        self.spec = spec
        n = len(spec.series[0].values)
        self.step = max(1, int(np.ceil(n / MAX_POINTS)))
        idx = np.arange(0, n, self.step)
        self.x = idx / fps
        self.ys = [np.nan_to_num(s.values[idx].astype(np.float64)) for s in spec.series]
        self.cursor = -1
        series = [{"label": "t (s)"}]
        for i, s in enumerate(spec.series):
            series.append({"label": s.label, "stroke": COLORS[i % len(COLORS)], "width": 1.5})
        series.append({"label": "now", "stroke": "#777777", "width": 1.0, "scale": "cursor",
                       "points": {"show": False}})
        title = spec.title + (f" ({spec.unit})" if spec.unit else "")
        self.handle = gui.add_uplot(
            data=self._data(0), series=tuple(series), title=title,
            scales={"x": {"time": False}, "cursor": {"range": (0.0, 1.0)}},
            axes=({"label": "t (s)"}, {"label": spec.axis_label} if spec.axis_label else {}),
            height=height, aspect=2.0)

    def _data(self, ci: int) -> tuple[np.ndarray, ...]:
        cur = np.zeros(len(self.x))
        cur[min(ci, len(cur) - 1)] = 1.0
        return (self.x, *self.ys, cur)

    def frame_to_index(self, k: int) -> int:
        return min(k // self.step, len(self.x) - 1)

    def set_cursor(self, k: int) -> None:
        ci = self.frame_to_index(k)
        if ci == self.cursor:
            return
        self.cursor = ci
        self.handle.data = self._data(ci)

    def remove(self) -> None:
        self.handle.remove()
