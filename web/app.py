"""The viewer: a viser server showing one episode at a time.

``Viewer`` is usable without a browser: ``load_episode(i)`` and
``set_frame(k)`` drive the same scene nodes and GUI a browser would see.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from datagen.sim import g1
from web.episode_store import Episode, EpisodeStore
from web.errors import ViewerError
from web.overlays import OVERLAYS, GraspOverlay, Overlay
from web.plots import Plot, compare_plots, episode_plots
from web.robot_mesh import RobotTrajectory, robot_trajectory
from web.scene import ObjectNodes, RobotNodes, StaticScene
from web.server import Served

log = logging.getLogger(__name__)

SPEEDS = ("0.25x", "0.5x", "1x", "2x", "4x")
PLOT_PERIOD_S = 0.25  # plot cursors during playback refresh at most this often
CAMERA_PERIOD_S = 0.05
CAMERA_OFFSET = np.array([2.2, -2.6, 1.3])


@dataclass
class PlaybackStats:
    """How playback keeps up: frames shown and skipped over the last second."""

    shown: int = 0
    skipped: int = 0
    fps: float = 0.0  # frames shown per wall second, last window
    target_fps: float = 0.0
    skipping: bool = False

    def text(self) -> str:
        if self.target_fps <= 0:
            return "paused"
        msg = f"{self.fps:.0f} of {self.target_fps:.0f} frames/s"
        if self.skipping:
            msg += " — **skipping frames** to keep real time"
        return msg


@dataclass
class _Shown:
    ep: Episode
    traj: RobotTrajectory
    other: Episode | None = None
    other_traj: RobotTrajectory | None = None


class Viewer(Served):
    """A viser server for one dataset (and optionally a second to compare)."""

    def __init__(self, store: EpisodeStore, *, compare: EpisodeStore | None = None,
                 host: str = "127.0.0.1", port: int = 8080, episode: int = 0,
                 server=None, allow_origins: Sequence[str] = ()) -> None:
        """``allow_origins``: browser origins let in besides this viewer's own
        page (``"*"``: any); see :mod:`web.origin`. A ``server`` passed in is
        used as it is."""
        from web.server import open_server

        store.check_index(episode)
        self.store = store
        self.compare = compare
        if server is None:
            server = open_server(host=host, port=port, allow_origins=allow_origins)
        self.server = server
        self.requested_port = port
        self._lock = threading.RLock()
        self._syncing = False
        self._stop = threading.Event()
        self.frame = 0
        self.episode_index = -1
        self.playing = False
        self.speed = 1.0
        self.loop = True
        self.follow = False
        self.stats = PlaybackStats()
        self._last_plot_t = 0.0
        self._last_cam_t = 0.0
        self._cam_anchor: np.ndarray | None = None
        self.shown: _Shown | None = None
        self.phases: list[tuple[str, int, int]] = []
        self.plots: list[Plot] = []
        self._restart_clock()

        try:
            self._setup(episode)
        except BaseException:
            self.server.stop()
            raise

    def _setup(self, episode: int) -> None:
        compare = self.compare
        scene = self.server.scene
        self.static = StaticScene(scene)
        self.robot = RobotNodes(scene, prefix="/robot")
        self.object = ObjectNodes(scene, prefix="/object")
        self.ghost_robot = (RobotNodes(scene, prefix="/ghost/robot", ghost=True)
                            if compare else None)
        self.ghost_object = (ObjectNodes(scene, prefix="/ghost/object", ghost=True)
                             if compare else None)
        self.overlays: dict[str, Overlay] = {cls.name: cls(scene) for cls in OVERLAYS}
        self._build_gui()
        self.load_episode(episode)
        self._thread = threading.Thread(target=self._play_loop, name="haul-view-play",
                                        daemon=True)
        self._thread.start()

    # -- GUI -----------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        self.server.gui.configure_theme(control_width="large")
        self.gui: dict = {}
        with gui.add_folder("Episode"):
            labels = [s.label(self.store.fps) for s in self.store.summaries]
            self.gui["episode"] = gui.add_dropdown("episode", options=labels,
                                                   initial_value=labels[0])
            self.gui["info"] = gui.add_markdown("")
            with gui.add_folder("all episodes", expand_by_default=False):
                self.gui["table"] = gui.add_markdown(self._episodes_table())
        with gui.add_folder("Playback"):
            self.gui["frame"] = gui.add_slider("frame", min=0, max=1, step=1, initial_value=0)
            self.gui["time"] = gui.add_markdown("")
            # The task script's phases along the timeline, the current one in bold;
            # picking one jumps to its start.
            self.gui["phases"] = gui.add_markdown("")
            self.gui["phase_jump"] = gui.add_dropdown("jump to phase", options=["-"],
                                                      initial_value="-")
            self.gui["play"] = gui.add_button("play", icon=None)
            with gui.add_folder("step", expand_by_default=True):
                self.gui["back"] = gui.add_button("◀ frame")
                self.gui["fwd"] = gui.add_button("frame ▶")
            self.gui["speed"] = gui.add_dropdown("speed", options=SPEEDS, initial_value="1x")
            self.gui["loop"] = gui.add_checkbox("loop", initial_value=True)
            self.gui["follow"] = gui.add_checkbox("follow camera", initial_value=False)
            self.gui["status"] = gui.add_markdown("paused")
        with gui.add_folder("Scene"):
            self.gui["hulls"] = gui.add_checkbox("object convex hulls", initial_value=False)
            self.gui["shadows"] = gui.add_checkbox("shadows", initial_value=True)
            for name, ov in self.overlays.items():
                self.gui[f"overlay:{name}"] = gui.add_checkbox(ov.label, initial_value=ov.visible)
            if self.compare is not None:
                self.gui["ghost"] = gui.add_checkbox(f"ghost: {self.compare.name}",
                                                     initial_value=True)
        with gui.add_folder("Plots"):
            self.gui["joint"] = gui.add_dropdown(
                "torque joint", options=[j.removesuffix("_joint") for j in g1.JOINT_NAMES],
                initial_value=g1.JOINT_NAMES[20].removesuffix("_joint"))
            self._plot_folder = gui.add_folder("charts", expand_by_default=True)

        self.gui["episode"].on_update(lambda _: self._on_episode())
        self.gui["frame"].on_update(lambda _: self._on_slider())
        self.gui["phase_jump"].on_update(lambda _: self._on_phase_jump())
        self.gui["play"].on_click(lambda _: self.toggle_play())
        self.gui["back"].on_click(lambda _: self.step(-1))
        self.gui["fwd"].on_click(lambda _: self.step(1))
        self.gui["speed"].on_update(lambda _: self.set_speed(float(self.gui["speed"].value[:-1])))
        self.gui["loop"].on_update(lambda _: setattr(self, "loop", bool(self.gui["loop"].value)))
        self.gui["follow"].on_update(lambda _: self._on_follow())
        self.gui["hulls"].on_update(lambda _: self._on_hulls())
        self.gui["shadows"].on_update(lambda _: self.server.scene.configure_default_lights(
            cast_shadow=bool(self.gui["shadows"].value)))
        self.gui["joint"].on_update(lambda _: self._rebuild_plots())
        for name in self.overlays:
            self.gui[f"overlay:{name}"].on_update(lambda _, n=name: self._on_overlay(n))
        if self.compare is not None:
            self.gui["ghost"].on_update(lambda _: self._on_ghost())

    def _episodes_table(self, *, max_rows: int = 500) -> str:
        """Every episode's object, mass, length, task and gate figures (metadata only)."""
        sums = self.store.summaries
        gates = list(dict.fromkeys(k for s in sums[:max_rows] for k in s.gates))
        head = ["#", "object", "kg", "s", "task", *gates]
        rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for s in sums[:max_rows]:
            mass = f"{s.mass:.3g}" if s.mass is not None else "?"
            cells = [str(s.index), s.object, mass, f"{s.length / self.store.fps:.1f}", s.task]
            cells += [f"{s.gates[g]:.3g}" if g in s.gates else "" for g in gates]
            rows.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
        if len(sums) > max_rows:
            rows.append(f"\n({len(sums) - max_rows} more episodes: pick them by index above)")
        return "\n".join(rows)

    def _on_episode(self) -> None:
        label = self.gui["episode"].value
        i = int(label.split(" ", 1)[0].lstrip("#"))
        if i != self.episode_index:
            self.load_episode(i)

    def _on_phase_jump(self) -> None:
        if self._syncing or self.shown is None:
            return
        value = self.gui["phase_jump"].value
        for i, (name, a, _) in enumerate(self.phases):
            if value == f"{i + 1}. {name}":
                self.set_frame(min(a, self.n_frames - 1))
                return

    def _on_slider(self) -> None:
        if self._syncing:
            return
        self.set_frame(int(self.gui["frame"].value))
        if self.playing:
            self._restart_clock()

    def _on_follow(self) -> None:
        self.follow = bool(self.gui["follow"].value)
        self._cam_anchor = None
        if self.follow and self.shown is not None:
            self._follow_camera(force=True)

    def _on_hulls(self) -> None:
        self.object.show_hulls = bool(self.gui["hulls"].value)

    def _on_overlay(self, name: str) -> None:
        self.overlays[name].visible = bool(self.gui[f"overlay:{name}"].value)

    def _on_ghost(self) -> None:
        v = bool(self.gui["ghost"].value)
        self.ghost_robot.visible = v
        self.ghost_object.root.visible = v

    def set_overlay(self, name: str, visible: bool) -> None:
        """Toggle an overlay as its checkbox would."""
        if name not in self.overlays:
            raise ViewerError(f"no overlay {name!r}; overlays: {', '.join(self.overlays)}")
        self.gui[f"overlay:{name}"].value = bool(visible)
        self._on_overlay(name)

    # -- episodes ------------------------------------------------------------
    def load_episode(self, i: int) -> None:
        """Read episode ``i`` (only its rows) and show its first frame."""
        i = self.store.check_index(i)
        t0 = time.perf_counter()
        ep = self.store.load(i)
        other = None
        if self.compare is not None:
            # A policy rollout (haul eval --rollouts) names the reference episode
            # and the time it started from; compare against exactly that.
            j = int(ep.meta.get("reference_episode", i))
            if j < len(self.compare):
                other = self.compare.load(j)
                start = int(round(float(ep.meta.get("reference_start_s", 0.0)) * other.fps))
                if start:
                    other = other.from_frame(start)
            else:
                log.warning("compared dataset %s has no episode %d", self.compare.name, j)
        self.show_episode(ep, other=other)
        log.info("episode %d: %d frames loaded in %.2f s", i, ep.n_frames,
                 time.perf_counter() - t0)

    def show_episode(self, ep: Episode, *, other: Episode | None = None) -> None:
        with self._lock:
            self.playing = False
            self._set_play_label()
            traj = robot_trajectory(ep.root_pose, ep.joint_pos)
            other_traj = (robot_trajectory(other.root_pose, other.joint_pos)
                          if other is not None else None)
            self.shown = _Shown(ep, traj, other, other_traj)
            self.episode_index = ep.index
            meta = ep.meta
            self.object.set_build(self.store.object_build_dir(meta.get("build_hash")),
                                  dimensions=meta.get("dimensions"))
            if self.ghost_object is not None and other is not None:
                self.ghost_object.set_build(
                    self.compare.object_build_dir(other.meta.get("build_hash")),
                    dimensions=other.meta.get("dimensions"))
            pts = [traj.pos[:, 0, :2]]
            obj = ep.get("observation.object_pose")
            if obj is not None:
                pts.append(obj[:, :2])
            allp = np.concatenate(pts)
            self.static.set_episode(allp.min(axis=0), allp.max(axis=0), meta.get("stands", []))
            grasp = self.overlays.get("grasp")
            if isinstance(grasp, GraspOverlay):
                grasp.object_grasps = self.object.grasps
            for ov in self.overlays.values():
                ov.set_episode(ep, traj)
            self._syncing = True
            try:
                label = self.store.summaries[ep.index].label(self.store.fps)
                if self.gui["episode"].value != label:
                    self.gui["episode"].value = label
                self.gui["frame"].max = max(ep.n_frames - 1, 1)
                self.gui["frame"].value = 0
            finally:
                self._syncing = False
            self.gui["info"].content = self._episode_markdown(ep)
            self.phases = phase_runs(ep)
            self._syncing = True
            try:
                options = ["-"] + [f"{i + 1}. {n}" for i, (n, _, _) in enumerate(self.phases)]
                self.gui["phase_jump"].options = options
                self.gui["phase_jump"].value = "-"
            finally:
                self._syncing = False
            self._rebuild_plots()
            self.frame = -1
            self._cam_anchor = None
            self._aim_cameras(traj.pos[0, 0])
            self.set_frame(0)

    def _episode_markdown(self, ep: Episode) -> str:
        s = self.store.summaries[ep.index]
        mass = f"{s.mass:.3g} kg" if s.mass is not None else "unknown"
        lines = [f"**{s.object}**, nominal mass {mass}, {s.length} frames "
                 f"({s.length / self.store.fps:.1f} s)", "", f"*{s.task}*", ""]
        if s.gates:
            lines += ["| gate figure | value |", "|---|---|"]
            lines += [f"| {k} | {v:.4g} |" for k, v in s.gates.items()]
        for k in ("min_support_margin", "critical_mass"):
            if isinstance(s.meta.get(k), int | float):
                lines.append(f"\n{k}: {s.meta[k]:.3g}")
        if self.compare is not None:
            lines.append(f"\nghost: **{self.compare.name}** episode {ep.index}"
                         + ("" if self.shown and self.shown.other is not None
                            else " (missing)"))
        return "\n".join(lines)

    def _rebuild_plots(self) -> None:
        if self.shown is None:
            return
        with self._lock:
            for p in self.plots:
                p.remove()
            joint = [j.removesuffix("_joint") for j in g1.JOINT_NAMES].index(
                self.gui["joint"].value)
            specs = episode_plots(self.shown.ep, joint=joint)
            if self.shown.other is not None:
                specs += compare_plots(self.shown.ep, self.shown.other)
            with self._plot_folder:
                self.plots = [Plot(self.server.gui, s, self.store.fps) for s in specs]
            for p in self.plots:
                p.set_cursor(max(self.frame, 0))

    # -- frames --------------------------------------------------------------
    @property
    def n_frames(self) -> int:
        return self.shown.ep.n_frames if self.shown else 0

    def set_frame(self, k: int, *, from_playback: bool = False) -> None:
        """Show frame ``k`` of the current episode: robot, object, ghost,
        overlays, slider and plot cursors."""
        if self.shown is None:
            raise ViewerError("no episode is loaded")
        n = self.n_frames
        if not isinstance(k, int | np.integer) or not 0 <= int(k) < n:
            raise ViewerError(f"frame {k} is out of range: episode {self.episode_index} has "
                              f"{n} frames (0..{n - 1})")
        k = int(k)
        with self._lock:
            sh = self.shown
            with self.server.atomic():
                self.robot.set_pose(sh.traj.pos[k], sh.traj.wxyz[k])
                obj = sh.ep.get("observation.object_pose")
                if obj is not None:
                    self.object.set_pose(obj[k])
                if sh.other is not None and self.ghost_robot is not None:
                    ko = min(k, sh.other.n_frames - 1)
                    self.ghost_robot.set_pose(sh.other_traj.pos[ko], sh.other_traj.wxyz[ko])
                    oo = sh.other.get("observation.object_pose")
                    if oo is not None:
                        self.ghost_object.set_pose(oo[ko])
                for ov in self.overlays.values():
                    ov.update(k)
                self.frame = k
                self._syncing = True
                try:
                    self.gui["frame"].value = k
                finally:
                    self._syncing = False
                self.gui["time"].content = (f"t = {k / self.store.fps:.2f} s "
                                            f"/ {(n - 1) / self.store.fps:.2f} s")
                self.gui["phases"].content = phase_timeline(self.phases, k, self.store.fps)
                now = time.perf_counter()
                if not from_playback or now - self._last_plot_t >= PLOT_PERIOD_S:
                    self._last_plot_t = now
                    for p in self.plots:
                        p.set_cursor(k)
                if self.follow:
                    self._follow_camera(force=not from_playback)

    def _follow_camera(self, *, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self._last_cam_t < CAMERA_PERIOD_S:
            return
        self._last_cam_t = now
        target = self.shown.traj.pos[self.frame, 0].copy()
        target[2] = 0.8
        prev = self._cam_anchor
        self._cam_anchor = target
        for client in self.server.get_clients().values():
            cam = client.camera
            if prev is None:
                cam.look_at = target
                cam.position = target + CAMERA_OFFSET
            else:
                delta = target - prev
                with client.atomic():
                    cam.look_at = np.asarray(cam.look_at) + delta
                    cam.position = np.asarray(cam.position) + delta

    def _aim_cameras(self, pelvis: np.ndarray) -> None:
        """Point new (and, on an episode change, current) views at the robot."""
        look = np.array([pelvis[0], pelvis[1], 0.6])
        pos = look + CAMERA_OFFSET
        self.server.initial_camera.look_at = look
        self.server.initial_camera.position = pos
        for client in self.server.get_clients().values():
            with client.atomic():
                client.camera.look_at = look
                client.camera.position = pos

    def step(self, d: int) -> None:
        self.pause()
        self.set_frame(int(np.clip(self.frame + d, 0, self.n_frames - 1)))

    # -- playback ------------------------------------------------------------
    def set_speed(self, speed: float) -> None:
        if not 0.25 <= speed <= 4.0:
            raise ViewerError(f"speed {speed} is out of range; choose one of {', '.join(SPEEDS)}")
        with self._lock:
            self.speed = float(speed)
            self._restart_clock()

    def _set_play_label(self) -> None:
        if "play" in getattr(self, "gui", {}):
            self.gui["play"].label = "pause" if self.playing else "play"

    def play(self) -> None:
        with self._lock:
            if self.frame >= self.n_frames - 1:
                self.set_frame(0)
            self.playing = True
            self._restart_clock()
            self._set_play_label()

    def pause(self) -> None:
        with self._lock:
            self.playing = False
            self._set_play_label()
            self.stats.target_fps = 0.0
            self.gui["status"].content = self.stats.text()

    def toggle_play(self) -> None:
        if self.playing:
            self.pause()
        else:
            self.play()

    def _restart_clock(self) -> None:
        self._clock0 = time.perf_counter()
        self._frame0 = self.frame
        self._win_t = self._clock0
        self._win_shown = 0
        self._win_skipped = 0

    def _play_loop(self) -> None:
        while not self._stop.is_set():
            if not self.playing or self.shown is None:
                self._stop.wait(0.02)
                continue
            fps = self.store.fps * self.speed
            with self._lock:
                if not self.playing:
                    continue
                now = time.perf_counter()
                target = self._frame0 + int((now - self._clock0) * fps)
                n = self.n_frames
                if target >= n:
                    if self.loop:
                        self._clock0 = now
                        self._frame0 = 0
                        target = 0
                    else:
                        self.set_frame(n - 1, from_playback=True)
                        self.pause()
                        continue
                if target != self.frame:
                    jump = target - self.frame
                    if jump > 1:
                        self._win_skipped += jump - 1
                    self.set_frame(target, from_playback=True)
                    self._win_shown += 1
                if now - self._win_t >= 1.0:
                    dt = now - self._win_t
                    st = self.stats
                    st.shown, st.skipped = self._win_shown, self._win_skipped
                    st.fps = self._win_shown / dt
                    st.target_fps = fps
                    st.skipping = self._win_skipped > 0
                    self.gui["status"].content = st.text()
                    self._win_t, self._win_shown, self._win_skipped = now, 0, 0
                next_t = self._clock0 + (target - self._frame0 + 1) / fps
            self._stop.wait(max(0.0, next_t - time.perf_counter()))

    # -- lifecycle -----------------------------------------------------------
    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.stop_server()


def phase_runs(ep: Episode) -> list[tuple[str, int, int]]:
    """The episode's task-script phases as (name, first frame, one past the last):
    from the per-episode phase times haul records, else from the recorded phase
    ids (named by number) of a dataset without them."""
    fps = ep.fps
    times = ep.meta.get("phases")
    if isinstance(times, list) and times:
        return [(str(p["phase"]), int(round(float(p["start_s"]) * fps)),
                 int(round(float(p["end_s"]) * fps))) for p in times]
    ids = ep.get("observation.task_phase")
    if ids is None or not len(ids):
        return []
    ids = np.asarray(ids).reshape(len(ids), -1)[:, 0]
    cuts = np.flatnonzero(np.diff(ids)) + 1
    starts = np.concatenate([[0], cuts]).astype(int)
    ends = np.concatenate([cuts, [len(ids)]]).astype(int)
    return [(f"phase {int(ids[a])}", int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


def phase_timeline(phases: list[tuple[str, int, int]], k: int, fps: float) -> str:
    """One markdown line of the phases and their start times, the one holding
    frame ``k`` in bold."""
    parts = []
    for name, a, b in phases:
        text = f"{name} {a / fps:.1f} s"
        parts.append(f"**▶ {text}**" if a <= k < b else text)
    return " · ".join(parts)
