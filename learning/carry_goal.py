"""``haul carry``: carry an object at its mass through goal waypoints, and say
whether each was reached.

From a standing start at the origin (facing +x), the waypoints become a path of
Stage-1 segments (turn to face the goal and walk to it, a side-step for a short
sideways move, a final turn to a given heading, a short stand at each goal) at
the recipe's speeds; Stage 1 makes its massless reference, and the carrying
policy carries the object at its mass along it (``learning.heavy_demos``). A
waypoint is reached when the pelvis came within the tolerance of it, in
position and heading, while the reference stood there; the last one when the
robot ends within it.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datagen.demos.path import Segment
from datagen.demos.recipe import DEFAULT_RECIPE, RECIPES_DIR, Recipe, load_recipe, parse_recipe
from datagen.sim.rig import CONTROL_DT
from datagen.sim.rotations import wrap_angle, yaw_of
from learning.heavy_demos import CarryingPolicy, HeavyDemoError, HeavyRunner, heavy_gates

DWELL_S = 1.0  # s the reference stands at each goal before going on
SIDE_STEP_MAX_M = 0.5  # longest sideways move made as a side-step (the recipe's side_distance)
MIN_MOVE_M = 0.05
MIN_TURN_RAD = math.radians(2.0)
# Shots after the first that re-aim the last goal (``carry_to``, ``AimCorrector``).
CORRECTIONS = 4


@dataclass(frozen=True)
class Waypoint:
    x: float
    y: float
    yaw: float | None = None  # rad; None: any heading the path arrives with

    def to_dict(self) -> dict:
        return {"x": self.x, "y": self.y,
                "yaw_deg": None if self.yaw is None else math.degrees(self.yaw)}


@dataclass(frozen=True)
class Tolerance:
    position: float = 0.3  # m
    heading_deg: float = 15.0

    def __post_init__(self) -> None:
        if not (self.position > 0 and 0 < self.heading_deg <= 180):
            raise HeavyDemoError(f"the tolerance needs a positive distance (m) and a heading in "
                                 f"(0, 180] degrees, got {self.position}, {self.heading_deg}")


def parse_waypoint(text: str) -> Waypoint:
    """``X,Y`` or ``X,Y,YAW_DEG`` (metres, degrees)."""
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        vals = []
    if len(vals) not in (2, 3) or not all(math.isfinite(v) for v in vals):
        raise HeavyDemoError(f"--to {text!r}: give X,Y or X,Y,YAW_DEG in metres and degrees, "
                             "e.g. --to 3,1.5,90")
    return Waypoint(vals[0], vals[1], math.radians(vals[2]) if len(vals) == 3 else None)


def parse_tolerance(text: str) -> Tolerance:
    """``M`` or ``M,DEG``."""
    try:
        vals = [float(p) for p in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) not in (1, 2):
        raise HeavyDemoError(f"--tolerance {text!r}: give METRES or METRES,DEGREES, e.g. 0.3,15")
    return Tolerance(*vals)


@dataclass(frozen=True)
class Speeds:
    walk: float  # m/s
    side: float  # m/s
    turn: float  # rad/s


def recipe_speeds(recipe: Recipe) -> Speeds:
    """The middle of the recipe's random-path speed ranges: what the carrying
    policies were trained on."""
    r = recipe.path.random
    return Speeds(walk=float(np.mean(r.walk_speed)), side=float(np.mean(r.side_speed)),
                  turn=float(np.mean(r.turn_rate)))


def waypoint_segments(waypoints: list[Waypoint], speeds: Speeds
                      ) -> tuple[list[Segment], list[int]]:
    """The path through ``waypoints`` from the origin facing +x, and for each
    waypoint the index of its dwell (the stand segment at the goal)."""
    x = y = yaw = 0.0
    segs: list[Segment] = []
    dwell: list[int] = []
    for w in waypoints:
        dx, dy = w.x - x, w.y - y
        dist = math.hypot(dx, dy)
        # The goal in the robot's heading frame.
        fwd = math.cos(yaw) * dx + math.sin(yaw) * dy
        lat = -math.sin(yaw) * dx + math.cos(yaw) * dy
        if dist >= MIN_MOVE_M:
            if abs(lat) <= SIDE_STEP_MAX_M and abs(fwd) < MIN_MOVE_M:
                segs.append(Segment("side", distance=lat, speed=speeds.side))
            else:
                turn = float(wrap_angle(math.atan2(dy, dx) - yaw))
                if abs(turn) >= MIN_TURN_RAD:
                    segs.append(Segment("turn", angle=turn, rate=speeds.turn))
                    yaw += turn
                segs.append(Segment("walk", distance=dist, speed=speeds.walk))
        x, y = w.x, w.y
        if w.yaw is not None:
            turn = float(wrap_angle(w.yaw - yaw))
            if abs(turn) >= MIN_TURN_RAD:
                segs.append(Segment("turn", angle=turn, rate=speeds.turn))
            yaw = w.yaw
        dwell.append(len(segs))
        segs.append(Segment("stand", seconds=DWELL_S))
    return segs, dwell


def object_recipe(build) -> Recipe:
    """The recipe ``haul carry`` takes its speeds and gates from when none is
    given: a catalog kind's own (``datasets/<kind>_carry.toml``, whose references
    the catalog policy trained on), else the default recipe; in either, the carry
    pose is the one planned from the object's extents (an explicit ``[carry]
    hands`` is dropped). Under load that lever decides whether the robot can
    stand still: the catalog policy reached 5 of 10 goals with the scaffold frame
    held 0.40 m ahead and 10 of 10 in its planned pose, 0.35 m ahead (3 kg)."""
    own = RECIPES_DIR / f"{build.name}_carry.toml"
    path = own if own.is_file() else DEFAULT_RECIPE
    text = path.read_text(encoding="utf-8")
    if not re.search(r"(?m)^hands\s*=", text):
        return load_recipe(path)
    # From the recipe's text without its pose, so the recipe a carry's dataset
    # records is the one it ran.
    return parse_recipe(re.sub(r"(?m)^hands\s*=.*\n", "", text),
                        name=f"{path.stem}_planned_pose",
                        origin=f"{path} without [carry] hands")


def carry_recipe(recipe: Recipe, segments: list[Segment], *, mass: float) -> Recipe:
    """``recipe`` with ``segments`` as its path from the origin facing +x, the
    object at ``mass``, and nothing randomized."""
    path = dataclasses.replace(recipe.path, mode="segments", segments=tuple(segments))
    seconds = sum(s.duration for s in segments) + recipe.task.settle + recipe.task.end_stand
    return dataclasses.replace(
        recipe, name="carry", episodes=1,
        object=dataclasses.replace(recipe.object, vary={}, params={}, mass=mass, mass_range=None),
        carry=dataclasses.replace(recipe.carry, height_range=(0.0, 0.0),
                                  forward_range=(0.0, 0.0)),
        path=path,
        randomize=dataclasses.replace(recipe.randomize, start_yaw_deg=(0.0, 0.0),
                                      speed_scale=(1.0, 1.0), floor_friction=(1.0, 1.0)),
        max_seconds=seconds + 30.0, video=None)


@dataclass
class CarryResult:
    report: dict
    frames: dict[str, np.ndarray]
    info: dict  # the episode's record, as generated datasets keep it
    task: str


def judge_waypoints(waypoints: list[Waypoint], frames: dict[str, np.ndarray], ref, dwell: list[int],
                    *, tolerance: Tolerance, completed: bool) -> list[dict]:
    """Per waypoint: reached, when, and the position and heading error then."""
    root = frames["root_pose"]
    yaw = yaw_of(root[:, 3:7])
    # The path's segments are preceded by the settle stand in the episode plan.
    seg_of_step = np.asarray(ref.segment) - 1
    n = len(root)
    results = []
    dwell_steps = [np.nonzero(seg_of_step == d)[0] for d in dwell]
    for i, w in enumerate(waypoints):
        steps = dwell_steps[i]
        goal_yaw = w.yaw if w.yaw is not None else float(ref.pose[steps[-1], 2])
        pos_err = np.linalg.norm(root[:, :2] - [w.x, w.y], axis=1)
        head_err = np.degrees(np.abs(wrap_angle(yaw - goal_yaw)))
        ok = (pos_err <= tolerance.position) & (head_err <= tolerance.heading_deg)
        if i == len(waypoints) - 1:
            # The last goal: where the robot ends up, having carried to the end.
            k = n - 1
            reached = bool(ok[k]) and completed
            settled = np.nonzero(~ok)[0]
            when = (float((settled[-1] + 1 if len(settled) else 0) * CONTROL_DT)
                    if reached else None)
        else:
            # Between the previous goal's dwell and the next one's: a robot
            # ahead of or behind its reference passes the goal off the dwell.
            lo = int(dwell_steps[i - 1][-1]) + 1 if i else 0
            window = np.arange(lo, min(int(dwell_steps[i + 1][0]), n))
            hit = window[ok[window]]
            reached = bool(len(hit))
            k = (int(hit[0]) if reached else int(window[np.argmin(pos_err[window])])
                 if len(window) else n - 1)
            when = float(k * CONTROL_DT) if reached else None
        results.append({**w.to_dict(), "reached": reached, "time_s": when,
                        "position_error_m": float(pos_err[k]),
                        "heading_error_deg": float(head_err[k]),
                        "reference_arrives_s": float(steps[0] * CONTROL_DT)})
    return results


def last_walk_start(waypoints: list[Waypoint], speeds: Speeds) -> tuple[float, float, float]:
    """(x, y, heading) the path through ``waypoints`` has when it sets off for the
    last one: the previous goal (the origin facing +x for the first)."""
    if len(waypoints) < 2:
        return 0.0, 0.0, 0.0
    segs, _ = waypoint_segments(waypoints[:-1], speeds)
    yaw = sum(s.angle for s in segs if s.type == "turn")
    return waypoints[-2].x, waypoints[-2].y, float(wrap_angle(yaw))


class AimCorrector:
    """Where to aim the last goal's next shot so the carry ends on the goal.

    The map from aim to end point is unknown but smooth in polar coordinates
    about where the last walk starts, the bearing taken from the heading there:
    under load the robot walks on past where its reference stops, by an amount
    that grows with the walk, and drifts sideways as it turns. Moving the aim
    back by the miss converges only as fast as that overshoot's fraction
    shrinks (a 60 % overshoot leaves 22 % of the distance after two
    corrections), and in x, y a short aim behind the robot swings the walk's
    direction. So the aim's distance and bearing follow Broyden's method: a
    2x2 estimate of the map's Jacobian, the identity at first (the first step
    moves the aim by the miss), updated from each pair of shots. The bearing
    never crosses the robot's back: the path would turn the other way round,
    a different carry, whose turn drifts the other way (measured: trying it
    when a goal behind asked for past the back ended as far off on the other
    side). The heading is aimed by its miss."""

    MAX_STEP_FACTOR = 2.0  # a step moves the aim's distance at most this many misses
    MIN_DISTANCE_FRACTION = 0.25  # of the goal's: the aim's distance never goes below
    BACK_MARGIN_RAD = 0.1  # how close to straight behind the bearing may be aimed

    def __init__(self, goal: Waypoint, *, start: tuple[float, float, float] = (0.0, 0.0, 0.0)
                 ) -> None:
        self.goal = goal
        self.origin = np.asarray(start[:2], dtype=float)
        self.heading = float(start[2])
        self._goal = self._polar(np.array([goal.x, goal.y]))
        self._aim = self._goal.copy()  # the bearing unwrapped: it stays on its side
        self.jac = np.eye(2)
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def _polar(self, xy: np.ndarray) -> np.ndarray:
        d = np.asarray(xy, dtype=float)[:2] - self.origin
        return np.array([math.hypot(d[0], d[1]),
                         float(wrap_angle(math.atan2(d[1], d[0]) - self.heading))])

    @staticmethod
    def _diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([a[0] - b[0], float(wrap_angle(a[1] - b[1]))])

    def next_aim(self, aim: Waypoint, end_xy: np.ndarray, end_yaw: float) -> Waypoint:
        """The aim after a shot aimed at ``aim`` (the last one this returned, or
        the goal) ended at ``end_xy`` facing ``end_yaw``."""
        a, e = self._aim, self._polar(end_xy)
        if self._last is not None:
            da, de = a - self._last[0], self._diff(e, self._last[1])
            if da @ da > 1e-8:
                jac = self.jac + np.outer(de - self.jac @ da, da) / (da @ da)
                # A near-singular estimate (shots that barely moved the end)
                # would send the aim far off: keep the last one then.
                if np.linalg.cond(jac) < 1e3:
                    self.jac = jac
        self._last = (a.copy(), e)
        miss = self._diff(e, self._goal)
        step = np.linalg.solve(self.jac, miss)
        cap = self.MAX_STEP_FACTOR * float(np.linalg.norm(np.asarray(end_xy[:2])
                                                          - [self.goal.x, self.goal.y]))
        step[0] = float(np.clip(step[0], -cap, cap))
        step[1] = float(np.clip(step[1], -math.pi / 2, math.pi / 2))
        back = math.pi - self.BACK_MARGIN_RAD
        self._aim = np.array([max(a[0] - step[0], self.MIN_DISTANCE_FRACTION * self._goal[0]),
                              float(np.clip(a[1] - step[1], -back, back))])
        r, bearing = self._aim[0], self._aim[1] + self.heading
        yaw = None
        if aim.yaw is not None and self.goal.yaw is not None:
            yaw = aim.yaw - float(wrap_angle(end_yaw - self.goal.yaw))
        return Waypoint(float(self.origin[0] + r * math.cos(bearing)),
                        float(self.origin[1] + r * math.sin(bearing)), yaw)


def carry_to(policy: CarryingPolicy, build, *, mass: float, waypoints: list[Waypoint],
             tolerance: Tolerance = Tolerance(), recipe: Recipe | None = None,
             corrections: int = CORRECTIONS) -> CarryResult:
    """Carry ``build`` at ``mass`` kg through ``waypoints`` and judge each.

    Up to ``corrections`` times, a carry that ends outside the last goal's
    tolerance is planned again with that goal re-aimed (``AimCorrector``;
    shooting: the simulation is deterministic, so the robot's overshoot under
    the load is measured, not guessed); every shot is reported, and the one
    reaching most goals, then ending closest, is the result."""
    from datagen.demos.episode import plan_episode

    if not waypoints:
        raise HeavyDemoError("give at least one goal with --to X,Y[,YAW_DEG]")
    if corrections < 0:
        raise HeavyDemoError(f"corrections must be 0 or more, got {corrections}")
    policy.check_object(build)
    policy.check_mass(mass)
    base = recipe or object_recipe(build)
    aim = list(waypoints)
    corrector = AimCorrector(waypoints[-1],
                             start=last_walk_start(waypoints, recipe_speeds(base)))
    runner = None
    shots = []
    best = None
    for shot in range(corrections + 1):
        segs, dwell = waypoint_segments(aim, recipe_speeds(base))
        rec = carry_recipe(base, segs, mass=mass)
        ep, _ = plan_episode(rec, 0, lambda _params: build)
        runner = runner or HeavyRunner(rec, policy)
        res = runner.run(ep, build)
        run = runner.last_run
        results = judge_waypoints(waypoints, res.frames, ep.reference, dwell,
                                  tolerance=tolerance, completed=run.end == "completed")
        end = res.frames["root_pose"][-1]
        shots.append({"aim": aim[-1].to_dict(), "end": run.end,
                      "end_pose": [float(end[0]), float(end[1]),
                                   math.degrees(float(yaw_of(end[3:7])))],
                      "final_position_error_m": results[-1]["position_error_m"],
                      "final_heading_error_deg": results[-1]["heading_error_deg"],
                      "reached": sum(r["reached"] for r in results)})
        # The shot kept: most goals reached, then the smallest final miss.
        score = (-shots[-1]["reached"], shots[-1]["final_position_error_m"])
        if best is None or score < best[0]:
            best = (score, shot, res, run, ep, segs, results)
        if all(r["reached"] for r in results) or run.end != "completed" or shot == corrections:
            break
        nxt = corrector.next_aim(aim[-1], end[:2], float(yaw_of(end[3:7])))
        if nxt == aim[-1]:
            break  # the same aim again: the deterministic carry would repeat
        aim[-1] = nxt
    _, kept, res, run, ep, segs, results = best
    _, figures = heavy_gates(run, build, max_divergence=base.gates.max_joint_divergence)
    f = res.frames
    root = f["root_pose"]
    yaw = yaw_of(root[:, 3:7])
    ref = ep.reference
    n = len(root)
    final = results[-1]
    report = {
        "object": build.name, "build_hash": build.build_hash, "mass_kg": mass,
        "policy": policy.record(),
        "tolerance": {"position_m": tolerance.position, "heading_deg": tolerance.heading_deg},
        "waypoints": results,
        "reached": sum(r["reached"] for r in results),
        "all_reached": all(r["reached"] for r in results),
        "final_position_error_m": final["position_error_m"],
        "final_heading_error_deg": final["heading_error_deg"],
        "final_pose": [float(root[-1, 0]), float(root[-1, 1]), math.degrees(float(yaw[-1]))],
        "duration_s": run.carried_s, "reference_s": len(ref.t) * CONTROL_DT,
        "end": run.end, "dropped": run.end == "dropped", "fell": run.end == "fell",
        "path": [s.describe() for s in segs if s.type != "stand"],
        "shots": shots, "shot_kept": kept,
        "max_wrench_residual_n": figures["max_wrench_residual_n"],
        "max_torque_residual_nm": figures["max_torque_residual_nm"],
    }
    info = {"seed": ep.seed, "task": ep.task, "mode": ep.mode, "object": build.name,
            "build_hash": build.build_hash, "build_dir": str(build.dir),
            "nominal_mass": mass, "simulated_mass": mass, "policy": policy.record(),
            "heavy": figures, "carry_report": report,
            "dimensions": [float(v) for v in build.extents],
            "grasp_frames": {k: {"pos": v[0].tolist(), "quat": v[1].tolist()}
                             for k, v in build.grasp_frames.items()},
            "frames": n, "duration_s": run.carried_s}
    return CarryResult(report, f, info, ep.task)


def object_build(spec: str, *, mass: float):
    """The build ``--object`` names: a catalog kind, a build folder or a mesh file
    (whose grasps are planned as ``haul objects build`` plans them)."""
    from objects import build_object, catalog_names, load_build
    from objects.errors import ObjectError

    path = Path(spec)
    try:
        if path.is_dir():
            return load_build(path)
        if path.is_file():
            from datagen.sim.carry_plan import plan_build

            return plan_build(path, mass=mass, progress=False)
        if spec in catalog_names():
            return build_object(spec, progress=False)
    except ObjectError as exc:
        raise HeavyDemoError(f"--object {spec}: {exc}") from None
    raise HeavyDemoError(f"--object {spec!r} is neither a catalog kind "
                         f"({', '.join(catalog_names())}), a build folder nor a mesh file")
