"""``haul view --object BUILD_DIR``: an object build on the standing G1 before any
generation — its grasp frames, its planned carry pose and the plan's figures."""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from web.errors import ViewerError
from web.scene import ObjectNodes, RobotNodes, StaticScene
from web.server import Served

log = logging.getLogger(__name__)


def plan_markdown(meta: dict) -> str:
    """The build's grasps and carry pose, and its grasp plan's ranked candidates."""
    pose = meta.get("carry_pose") or {}
    lines = [f"**{meta['name']}** — grasps: {meta.get('grasp_source')}, separation "
             f"{meta.get('grasp_separation', 0):.2f} m",
             f"carry pose: hands at {pose.get('hands')} m (heading frame)"]
    plan = meta.get("grasp_plan")
    if plan:
        checks = {c["index"]: c for c in plan.get("rig_checks") or []}
        lines.append("")
        lines.append("| # | kind | orientation | cost | rig |")
        lines.append("|---|---|---|---|---|")
        for i, c in enumerate(plan["candidates"][:8]):
            rc = checks.get(i)
            verdict = "—" if rc is None else ("passed" if rc["passed"] else rc["reason"])
            mark = " (chosen)" if i == plan["choice"] else ""
            lines.append(f"| {i}{mark} | {c['kind']} | {c['orientation']} | {c['cost']:.3f} | "
                         f"{verdict} |")
    return "\n".join(lines)


class BuildViewer(Served):
    """A viser server showing one build held by the standing robot."""

    def __init__(self, build_dir: str | Path, *, host: str = "127.0.0.1", port: int = 8080,
                 server=None, allow_origins: Sequence[str] = ()) -> None:
        from datagen.sim.carry_plan import standing_carry
        from objects import ObjectError, load_build

        try:
            self.build = load_build(Path(build_dir))
        except ObjectError as exc:
            raise ViewerError(f"--object {str(build_dir)!r}: {exc}") from None
        self.carry = standing_carry(self.build)
        if server is None:
            from web.server import open_server

            server = open_server(host=host, port=port, allow_origins=allow_origins)
        self.server = server
        try:
            self._setup()
        except BaseException:
            self.server.stop()
            raise

    def _setup(self) -> None:
        from datagen.sim.rotations import mat_to_quat
        from web.robot_mesh import robot_trajectory

        scene = self.server.scene
        StaticScene(scene).set_episode(np.array([-1.0, -1.0]), np.array([1.5, 1.0]), [])
        self.robot = RobotNodes(scene)
        traj = robot_trajectory(self.carry.root_pose[None], self.carry.joint_pos[None])
        self.robot.set_pose(traj.pos[0], traj.wxyz[0])
        self.object = ObjectNodes(scene)
        self.object.set_build(self.build.dir)
        self.object.set_pose(self.carry.object_pose)
        self.grasp_nodes = {}
        for side, t in self.carry.palm_targets.items():
            self.grasp_nodes[side] = scene.add_frame(
                f"/grasps/{side}", position=t[:3, 3], wxyz=mat_to_quat(t[:3, :3]),
                axes_length=0.08, axes_radius=0.004)
        self.carry_node = scene.add_icosphere("/carry_pose", radius=0.015, color=(220, 40, 40),
                                              position=self.build.carry_hands)
        gui = self.server.gui
        self.markdown = gui.add_markdown(plan_markdown(self.build.meta))
        self.hulls = gui.add_checkbox("collision hulls", initial_value=False)

        @self.hulls.on_update
        def _(_event) -> None:
            self.object.show_hulls = self.hulls.value

    def summary(self) -> dict:
        return {"object": self.build.name, "carry_pose": self.build.carry_pose,
                "ik_position_error": self.carry.ik_position_error,
                "grasps": json.loads(json.dumps(self.build.meta["grasps"]))}

    def close(self) -> None:
        self.stop_server()
