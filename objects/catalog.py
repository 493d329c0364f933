"""Parametric catalog of construction objects.

Every kind is modelled in its *carry frame*: when carried in the nominal pose, +x points in
the robot's forward direction, +y to the robot's left and +z up. The origin is placed at the
bounding-box centre by :func:`objects.build.build_object` (kinds build their geometry in any
convenient frame; grasps are moved with it).

Dimensions are real-world defaults (metres) from the standard or product sheet cited in each
kind's docstring. ``scale`` shrinks the whole object uniformly so a Unitree G1 (1.3 m tall,
hands 0.35-0.5 m apart in front of the chest) can carry it. The default mass of each kind is a
G1-carryable *carry mass* at the default parameters; it follows the object's volume when the
parameters change (``carry_mass * V(params) / V(defaults)``). The full-size real mass is
documented in each docstring.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import ObjectError
from .geometry import Part, bar, box, disk, quat_about_x, tube

#: Target distance between the two hands (m); the G1 holds objects with its hands
#: 0.35-0.5 m apart in front of the chest.
HAND_SEPARATION = 0.42
HAND_SEPARATION_RANGE = (0.35, 0.5)
IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)

Grasp = tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class ParamSpec:
    """One parameter of a kind: a float/int/bool/choice with its valid range."""

    name: str
    default: Any
    doc: str
    type: str = "float"  # "float" | "int" | "bool" | "choice"
    lo: float | None = None  # exclusive lower bound for floats, inclusive for ints
    hi: float | None = None  # inclusive upper bound
    choices: tuple[str, ...] = ()
    unit: str = ""

    def range_text(self) -> str:
        if self.type == "bool":
            return "true or false"
        if self.type == "choice":
            return "one of " + ", ".join(self.choices)
        lo_op = "<=" if self.type == "int" else "<"
        lo = "" if self.lo is None else f"{self.lo:g} {lo_op} "
        hi = "" if self.hi is None else f" <= {self.hi:g}"
        return f"{lo}{self.name}{hi}" + (f" ({self.unit})" if self.unit else "")

    def coerce(self, value: Any, kind: str) -> Any:
        """Convert (strings from the command line included) and range-check ``value``."""
        where = f"{kind} parameter {self.name}={value!r}"
        try:
            if self.type == "bool":
                if isinstance(value, str):
                    low = value.strip().lower()
                    if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                        raise ValueError
                    v: Any = low in ("true", "1", "yes", "on")
                elif isinstance(value, bool | int | np.bool_):
                    v = bool(value)
                else:
                    raise ValueError
            elif self.type == "choice":
                v = str(value)
                if v not in self.choices:
                    raise ValueError
            elif self.type == "int":
                f = float(value)
                if not f.is_integer():
                    raise ValueError
                v = int(f)
            else:
                if isinstance(value, bool):
                    raise ValueError
                v = float(value)
                if not math.isfinite(v):
                    raise ValueError
        except (TypeError, ValueError):
            raise ObjectError(f"invalid {where}: must be {self.range_text()}") from None
        if self.type in ("float", "int"):
            bad_lo = self.lo is not None and (v < self.lo if self.type == "int" else v <= self.lo)
            bad_hi = self.hi is not None and v > self.hi
            if bad_lo or bad_hi:
                raise ObjectError(f"invalid {where}: valid range is {self.range_text()}")
        return v


@dataclass
class KindGeometry:
    """What a kind's builder returns (any frame; build_object recentres it)."""

    parts: list[Part]
    grasps: dict[str, Grasp]
    notes: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class Kind:
    name: str
    summary: str
    source: str
    full_mass: float  # real mass at full size and default dimensions (kg)
    carry_mass: float  # default mass at the default parameters (kg)
    params: tuple[ParamSpec, ...]
    builder: Callable[[dict[str, Any]], KindGeometry]
    checks: Callable[[dict[str, Any]], None] = lambda p: None

    @property
    def doc(self) -> str:
        return (self.builder.__doc__ or "").strip()

    def defaults(self) -> dict[str, Any]:
        return {p.name: p.default for p in self.params}

    def resolve(self, params: Mapping[str, Any] | None) -> dict[str, Any]:
        """Defaults overridden by ``params``, every value validated."""
        specs = {p.name: p for p in self.params}
        out = self.defaults()
        for key, value in (params or {}).items():
            if key not in specs:
                raise ObjectError(
                    f"unknown parameter {key!r} for {self.name}; valid parameters: "
                    + ", ".join(specs)
                )
            out[key] = specs[key].coerce(value, self.name)
        self.checks(out)
        return out

    def default_mass(self, params: dict[str, Any]) -> float:
        return self.carry_mass * _volume(self, params) / _default_volume(self.name)


def _volume(kind: Kind, params: dict[str, Any]) -> float:
    return float(sum(p.visual.volume for p in kind.builder(params).parts))


@functools.cache
def _default_volume(name: str) -> float:
    k = KINDS[name]
    return _volume(k, k.defaults())


def _scale(desc: str, default: float) -> ParamSpec:
    return ParamSpec("scale", default, desc, lo=0.05, hi=2.0)


def _len(name: str, default: float, doc: str, lo: float = 0.0, hi: float = 20.0) -> ParamSpec:
    return ParamSpec(name, default, doc, lo=lo, hi=hi, unit="m, full size")


def _wall_check(p: dict[str, Any], od: str, wall: str) -> None:
    if p[wall] >= p[od] / 2.0:
        raise ObjectError(
            f"invalid parameter {wall}={p[wall]:g}: a tube wall must be thinner than half its "
            f"outer diameter {od}={p[od]:g} (valid range: 0 < {wall} < {p[od] / 2.0:g})"
        )


def _less(p: dict[str, Any], a: str, b: str, factor: float = 1.0, why: str = "") -> None:
    if p[a] >= factor * p[b]:
        lim = factor * p[b]
        raise ObjectError(
            f"invalid parameter {a}={p[a]:g}: must be less than {lim:g}"
            + (f" ({why})" if why else "")
            + f" (valid range: 0 < {a} < {lim:g})"
        )


def lateral_grasps(
    x: float,
    z: float,
    y_center: float,
    y_lo: float,
    y_hi: float,
    *,
    roll: float = 0.0,
    y_origin: float | None = None,
) -> dict[str, Grasp]:
    """Two grasps on a lateral (y) member, HAND_SEPARATION apart around ``y_center``,
    shifted (then shrunk if needed) to stay within [y_lo, y_hi]. With ``y_origin`` (the
    future object origin) the pair is kept straddling it: left y > origin > right y."""
    half = HAND_SEPARATION / 2.0
    span = y_hi - y_lo
    if span < 2 * half:
        half = span / 2.0
    if y_origin is not None:
        y_center = min(max(y_center, y_origin - half + 0.02), y_origin + half - 0.02)
    yc = min(max(y_center, y_lo + half), y_hi - half)
    q = np.array(IDENTITY_QUAT)
    ql = quat_about_x(roll) if roll else q
    qr = quat_about_x(-roll) if roll else q
    return {
        "left": (np.array([x, yc + half, z]), ql),
        "right": (np.array([x, yc - half, z]), qr),
    }


# --------------------------------------------------------------------------- kinds


def _scaffold_frame(p: dict[str, Any]) -> KindGeometry:
    """Walk-through scaffold frame: two posts joined by horizontal ledgers (optional diagonal).

    Source: JIS A 8951 (steel pipe scaffolding) frame "tatewaku" 1219 x 1700 mm, posts
    phi 42.7 x 2.5 mm (STK500, JIS G 3444), ledgers phi 27.2 x 2.0 mm; a full-size frame
    weighs about 16 kg. Carry frame: the frame plane is y-z (width along y, height along z,
    thin in x); the hands hold the ledger nearest mid-height, 0.42 m apart.
    """
    s = p["scale"]
    w, h = p["width"] * s, p["height"] * s
    pr, lr = p["post_od"] * s / 2, p["ledger_od"] * s / 2
    parts = [
        tube("post_left", (0, w / 2, 0), (0, w / 2, h), 2 * pr, p["post_wall"] * s),
        tube("post_right", (0, -w / 2, 0), (0, -w / 2, h), 2 * pr, p["post_wall"] * s),
    ]
    inset = math.sqrt(max(pr * pr - lr * lr, 0.0))  # ledger ends meet the post's outer skin
    n = p["ledgers"]
    z0, z1 = 0.15 * h, h - lr
    heights = [z0 + (z1 - z0) * i / (n - 1) for i in range(n)]
    for i, z in enumerate(heights):
        parts.append(
            tube(
                f"ledger_{i}",
                (0, -w / 2 + inset, z),
                (0, w / 2 - inset, z),
                2 * lr,
                p["ledger_wall"] * s,
            )
        )
    if p["diagonal"]:
        parts.append(
            tube(
                "diagonal",
                (0, -w / 2 + inset, heights[0]),
                (0, w / 2 - inset, heights[-1]),
                2 * lr,
                p["ledger_wall"] * s,
            )
        )
    zg = min(heights, key=lambda z: abs(z - 0.55 * h))
    margin = pr + 0.05
    grasps = lateral_grasps(0.0, zg, 0.0, -w / 2 + margin, w / 2 - margin)
    return KindGeometry(parts, grasps)


def _scaffold_frame_checks(p: dict[str, Any]) -> None:
    _wall_check(p, "post_od", "post_wall")
    _wall_check(p, "ledger_od", "ledger_wall")
    _less(p, "ledger_od", "post_od", 1.0001, "ledgers cannot be wider than the posts")
    _less(p, "post_od", "width", 0.25, "posts must be narrow compared to the frame width")
    _less(p, "post_od", "height", 0.25)


def _cross_brace(p: dict[str, Any]) -> KindGeometry:
    """Cross brace: two tubes pinned at their middle, forming an X, with flattened ends.

    Source: JIS A 8951 frame-scaffold cross brace ("kosa sujikai") for a 1829 mm bay and
    1700 mm frame height, tubes phi 21.7 x 2.0 mm (STK500); about 4.5 kg full size. Carry
    frame: the X lies in the y-z plane (span along y, height along z), the two tubes are
    offset by one diameter in x. The hands hold the two upper arms at equal height above the
    pivot, each rolled about x to follow its tube (about +-43 degrees at default proportions).
    """
    s = p["scale"]
    span, h = p["span"] * s, p["height"] * s
    od, wall, flat = p["tube_od"] * s, p["tube_wall"] * s, p["end_flat"] * s
    parts: list[Part] = []
    length = math.hypot(span, h)
    f = flat / length  # fraction of the diagonal that is flattened at each end
    for tag, x, sign in (("a", -od / 2, 1.0), ("b", od / 2, -1.0)):
        a = np.array([x, -span / 2, -sign * h / 2])
        b = np.array([x, span / 2, sign * h / 2])
        d = b - a
        parts.append(tube(f"tube_{tag}", a + f * d, b - f * d, od, wall))
        for end, (p0, p1) in (("0", (a, a + f * d)), ("1", (b - f * d, b))):
            parts.append(bar(f"flat_{tag}{end}", p0, p1, (1.6 * od, 0.25 * od), up=(1, 0, 0)))
    theta = math.atan2(h, span)
    a_half = min(HAND_SEPARATION / 2, (span / 2 - flat) * 0.9)
    zg = a_half * h / span
    grasps = {
        "left": (np.array([-od / 2, a_half, zg]), quat_about_x(theta)),
        "right": (np.array([od / 2, -a_half, zg]), quat_about_x(-theta)),
    }
    return KindGeometry(parts, grasps)


def _cross_brace_checks(p: dict[str, Any]) -> None:
    _wall_check(p, "tube_od", "tube_wall")
    _less(p, "end_flat", "span", 0.25, "flattened ends must be short compared to the span")
    _less(p, "tube_od", "span", 0.1)
    _less(p, "tube_od", "height", 0.1)


def _walk_board(p: dict[str, Any]) -> KindGeometry:
    """Walk board: a steel plank with a hook at each end that hooks over a ledger.

    Source: Japanese frame-scaffold steel plank ("koseinunoita", certified to the Kasetsu
    Kogyo Kai standard that accompanies JIS A 8951) 500 x 1829 mm, 45 mm deep, hooks for
    phi 42.7 ledgers; about 15 kg full size. Carry frame: the board is carried on its edge
    (length along y, width along z, thickness along x, hooks pointing to -x), the hands on the
    top edge 0.42 m apart.
    """
    s = p["scale"]
    length, width, t = p["length"] * s, p["width"] * s, p["thickness"] * s
    hl, hd, ht = p["hook_length"] * s, p["hook_drop"] * s, p["hook_thickness"] * s
    parts = [box("deck", (0, 0, 0), (t, length, width))]
    hw = 0.9 * width
    for tag, sign in (("left", 1.0), ("right", -1.0)):
        y_tab = sign * (length / 2 + hl / 2)
        parts.append(box(f"hook_{tag}_tab", (t / 2 - ht / 2, y_tab, 0), (ht, hl, hw)))
        y_lip = sign * (length / 2 + hl - ht / 2)
        lip_h = hd - ht
        parts.append(box(f"hook_{tag}_lip", (t / 2 - ht - lip_h / 2, y_lip, 0), (lip_h, ht, hw)))
    grasps = lateral_grasps(0.0, width / 2, 0.0, -length / 2 + 0.05, length / 2 - 0.05)
    return KindGeometry(parts, grasps)


def _walk_board_checks(p: dict[str, Any]) -> None:
    _less(p, "thickness", "width", 1.0, "a board is thinner than it is wide")
    _less(p, "width", "length", 1.0, "a board is narrower than it is long")
    _less(p, "hook_thickness", "hook_drop", 1.0, "the hook lip must be longer than its sheet")
    _less(p, "hook_thickness", "hook_length", 1.0)
    _less(p, "hook_length", "length", 0.25)


def _scaffold_tube(p: dict[str, Any]) -> KindGeometry:
    """Scaffold tube: a plain steel tube.

    Source: EN 39 type 4 scaffold tube, 48.3 mm outside diameter x 4.0 mm wall, 4.37 kg/m;
    a 2.0 m tube weighs about 8.7 kg. Carry frame: the tube lies along y, the hands hold it
    0.42 m apart about its middle.
    """
    s = p["scale"]
    length = p["length"] * s
    parts = [tube("tube", (0, -length / 2, 0), (0, length / 2, 0), p["od"] * s, p["wall"] * s)]
    grasps = lateral_grasps(0.0, 0.0, 0.0, -length / 2 + 0.03, length / 2 - 0.03)
    return KindGeometry(parts, grasps)


def _scaffold_tube_checks(p: dict[str, Any]) -> None:
    _wall_check(p, "od", "wall")
    _less(p, "od", "length", 0.2, "a tube is much longer than it is wide")


def _ladder(p: dict[str, Any]) -> KindGeometry:
    """Ladder: an aluminium single (leaning) ladder with two stiles and round rungs.

    Source: EN 131-1 (ladders; terms, types, functional sizes): rung pitch 250-300 mm (280 mm
    used), inside width >= 280 mm (350 mm used); typical aluminium stile 64 x 25 mm and
    30 mm rungs from a trade product sheet; an 8-rung 2.3 m ladder weighs about 6 kg.
    Carry frame: the ladder is carried on its side, length along y, the ladder plane y-z
    (one stile above the other); the hands hold the upper stile 0.42 m apart.
    """
    s = p["scale"]
    n, pitch = p["rungs"], p["rung_pitch"] * s
    iw, sd, st = p["inside_width"] * s, p["stile_depth"] * s, p["stile_thickness"] * s
    end = p["end_length"] * s
    length = (n - 1) * pitch + 2 * end
    zc = iw / 2 + st / 2
    parts = [
        bar("stile_top", (0, -length / 2, zc), (0, length / 2, zc), (sd, st)),
        bar("stile_bottom", (0, -length / 2, -zc), (0, length / 2, -zc), (sd, st)),
    ]
    for i in range(n):
        y = -length / 2 + end + i * pitch
        parts.append(
            tube(f"rung_{i}", (0, y, -iw / 2), (0, y, iw / 2), p["rung_od"] * s, p["rung_wall"] * s)
        )
    grasps = lateral_grasps(0.0, zc, 0.0, -length / 2 + 0.03, length / 2 - 0.03)
    return KindGeometry(parts, grasps)


def _ladder_checks(p: dict[str, Any]) -> None:
    _wall_check(p, "rung_od", "rung_wall")
    _less(p, "rung_od", "rung_pitch", 1.0, "rungs may not touch each other")
    _less(p, "rung_od", "stile_depth", 1.0001, "rungs must fit inside the stile")


def _pipe_with_fitting(p: dict[str, Any]) -> KindGeometry:
    """Pipe with a heavy fitting at one end, so its centre of mass is far off-centre.

    Source: ASME B36.10M NPS 2 schedule 40 steel pipe, 60.3 mm OD x 3.91 mm wall, 5.44 kg/m
    (2.0 m: 10.9 kg); fitting "flange": ASME B16.5 class 150 NPS 2 weld-neck flange, 152.4 mm
    OD, 19.1 mm thick (about 3 kg); fitting "valve": ASME B16.10 class 150 NPS 2 flanged gate
    valve, 178 mm face to face with handwheel (about 18 kg). Carry frame: the pipe lies along
    y with the fitting at +y (a valve's handwheel points up, +z); the hands hold the bare pipe
    0.42 m apart, shifted towards the centre of mass as far as the frame convention allows
    (left hand at y > 0, right hand at y < 0), so the carry has a real eccentric load.
    """
    s = p["scale"]
    lp, od, wall = p["length"] * s, p["od"] * s, p["wall"] * s
    fod, ft = 0.1524 * s, 0.0191 * s
    bore = od - 2 * wall
    parts = [tube("pipe", (0, 0, 0), (0, lp, 0), od, wall)]
    parts.append(disk("flange", (0, lp + ft / 2, 0), (0, 1, 0), fod, ft, bore=bore))
    if p["fitting"] == "valve":
        f2f = 0.178 * s
        y0 = lp + ft
        parts.append(disk("valve_flange_in", (0, y0 + ft / 2, 0), (0, 1, 0), fod, ft, bore=bore))
        parts.append(
            disk("valve_flange_out", (0, y0 + f2f - ft / 2, 0), (0, 1, 0), fod, ft, bore=bore)
        )
        bl = f2f - 2 * ft
        bh = 0.11 * s
        parts.append(box("valve_body", (0, y0 + f2f / 2, 0), (0.09 * s, bl, bh)))
        yc = y0 + f2f / 2
        top = 0.25 * s
        parts.append(tube("bonnet", (0, yc, bh / 2), (0, yc, top), 0.06 * s))
        parts.append(
            disk("handwheel", (0, yc, top + 0.01 * s), (0, 0, 1), 0.18 * s, 0.02 * s, bore=0.14 * s)
        )
    # grasp around the uniform-density centre of mass, on the bare pipe
    vols = np.array([q.visual.volume for q in parts])
    coms = np.array([q.visual.center_mass for q in parts])
    com_y = float((vols[:, None] * coms).sum(0)[1] / vols.sum())
    lo = min(float(q.visual.bounds[0, 1]) for q in parts)
    hi = max(float(q.visual.bounds[1, 1]) for q in parts)
    grasps = lateral_grasps(0.0, 0.0, com_y, 0.03, lp - 0.03, y_origin=(lo + hi) / 2)
    return KindGeometry(parts, grasps)


def _pipe_checks(p: dict[str, Any]) -> None:
    _wall_check(p, "od", "wall")
    _less(p, "od", "length", 0.2, "a pipe is much longer than it is wide")
    if p["od"] >= 0.1524 * 0.95:
        raise ObjectError(
            f"invalid parameter od={p['od']:g}: the NPS 2 fitting (152.4 mm) must be wider than "
            "the pipe (valid range: 0 < od < 0.1448)"
        )


def _plywood_sheet(p: dict[str, Any]) -> KindGeometry:
    """Plywood sheet: a flat panel, light but large and thin.

    Source: 4 x 8 ft panel (1220 x 2440 mm, EN 315 / PS 1-19 sizes), 18 mm thick, density
    about 550 kg/m3 (EN 636 softwood plywood): about 29 kg full size. Carry frame: the sheet
    is carried on its long edge (length along y, height along z, thickness along x), the
    hands on the top edge 0.42 m apart.
    """
    s = p["scale"]
    length, width, t = p["length"] * s, p["width"] * s, p["thickness"] * s
    parts = [box("sheet", (0, 0, 0), (t, length, width))]
    grasps = lateral_grasps(0.0, width / 2, 0.0, -length / 2 + 0.05, length / 2 - 0.05)
    return KindGeometry(parts, grasps)


def _plywood_checks(p: dict[str, Any]) -> None:
    _less(p, "thickness", "width", 0.2, "a sheet is thin")
    _less(p, "width", "length", 1.0001, "width is the short side")


_SCALE_DOC = "uniform scale applied to every dimension so a G1 can carry it"

KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind(
            "scaffold_frame",
            "walk-through scaffold frame: two posts, ledgers, optional diagonal",
            "JIS A 8951 frame 1219 x 1700 mm, posts phi 42.7 x 2.5 mm",
            16.0,
            2.5,
            (
                _scale(_SCALE_DOC, 0.5),
                _len("width", 1.219, "post centre to post centre", 0.05),
                _len("height", 1.7, "post length", 0.05),
                _len("post_od", 0.0427, "post outer diameter", 0.0, 0.5),
                _len("post_wall", 0.0025, "post wall thickness", 0.0, 0.25),
                _len("ledger_od", 0.0272, "ledger outer diameter", 0.0, 0.5),
                _len("ledger_wall", 0.002, "ledger wall thickness", 0.0, 0.25),
                ParamSpec("ledgers", 3, "number of horizontal ledgers", "int", 2, 8),
                ParamSpec(
                    "diagonal", False, "add a diagonal between lowest and top ledger", "bool"
                ),
            ),
            _scaffold_frame,
            _scaffold_frame_checks,
        ),
        Kind(
            "cross_brace",
            "cross brace: two pinned diagonal tubes with flattened ends",
            "JIS A 8951 cross brace 1829 x 1700 mm, tubes phi 21.7 x 2.0 mm",
            4.5,
            1.2,
            (
                _scale(_SCALE_DOC, 0.4),
                _len("span", 1.829, "horizontal bay length", 0.05),
                _len("height", 1.7, "vertical height of the X", 0.05),
                _len("tube_od", 0.0217, "tube outer diameter", 0.0, 0.5),
                _len("tube_wall", 0.002, "tube wall thickness", 0.0, 0.25),
                _len("end_flat", 0.06, "length of each flattened end", 0.0, 1.0),
            ),
            _cross_brace,
            _cross_brace_checks,
        ),
        Kind(
            "walk_board",
            "walk board: steel plank with end hooks",
            "frame-scaffold steel plank 500 x 1829 x 45 mm with hooks",
            15.0,
            2.5,
            (
                _scale(_SCALE_DOC, 0.4),
                _len("length", 1.829, "deck length (without hooks)", 0.05),
                _len("width", 0.5, "deck width", 0.01),
                _len("thickness", 0.045, "deck depth", 0.0, 1.0),
                _len("hook_length", 0.06, "how far each hook reaches past the deck", 0.0, 1.0),
                _len("hook_drop", 0.06, "hook lip depth", 0.0, 1.0),
                _len("hook_thickness", 0.006, "hook sheet thickness", 0.0, 0.1),
            ),
            _walk_board,
            _walk_board_checks,
        ),
        Kind(
            "scaffold_tube",
            "scaffold tube: plain steel tube",
            "EN 39 type 4, 48.3 x 4.0 mm, 4.37 kg/m",
            8.7,
            1.5,
            (
                _scale(_SCALE_DOC, 0.5),
                _len("length", 2.0, "tube length", 0.05),
                _len("od", 0.0483, "outer diameter", 0.0, 1.0),
                _len("wall", 0.004, "wall thickness", 0.0, 0.5),
            ),
            _scaffold_tube,
            _scaffold_tube_checks,
        ),
        Kind(
            "ladder",
            "ladder: two stiles and round rungs",
            "EN 131-1 single ladder, 280 mm rung pitch, 350 mm inside width",
            6.0,
            1.8,
            (
                _scale(_SCALE_DOC, 0.4),
                ParamSpec("rungs", 8, "number of rungs", "int", 2, 30),
                _len("rung_pitch", 0.28, "rung spacing (EN 131: 0.25-0.30)", 0.0, 1.0),
                _len(
                    "inside_width", 0.35, "clear width between stiles (EN 131: >= 0.28)", 0.01, 2.0
                ),
                _len("stile_depth", 0.064, "stile section depth (x)", 0.0, 0.5),
                _len("stile_thickness", 0.025, "stile section thickness (z)", 0.0, 0.5),
                _len("rung_od", 0.03, "rung outer diameter", 0.0, 0.5),
                _len("rung_wall", 0.0015, "rung wall thickness", 0.0, 0.25),
                _len("end_length", 0.14, "stile length beyond the end rungs", 0.0, 2.0),
            ),
            _ladder,
            _ladder_checks,
        ),
        Kind(
            "pipe_with_fitting",
            "steel pipe with a heavy fitting (gate valve or flange) at one end",
            "ASME B36.10M NPS 2 sch 40 pipe; ASME B16.5 / B16.10 class 150 fitting",
            29.0,
            3.0,
            (
                _scale(_SCALE_DOC, 0.5),
                _len("length", 2.0, "pipe length", 0.05),
                _len("od", 0.0603, "pipe outer diameter", 0.0, 1.0),
                _len("wall", 0.00391, "pipe wall thickness", 0.0, 0.5),
                ParamSpec(
                    "fitting",
                    "valve",
                    "fitting at the +y end",
                    "choice",
                    choices=("valve", "flange"),
                ),
            ),
            _pipe_with_fitting,
            _pipe_checks,
        ),
        Kind(
            "plywood_sheet",
            "plywood sheet: large thin panel",
            "1220 x 2440 x 18 mm panel (EN 315 sizes), 550 kg/m3",
            29.0,
            2.0,
            (
                _scale(_SCALE_DOC, 0.35),
                _len("length", 2.44, "long side", 0.05),
                _len("width", 1.22, "short side", 0.05),
                _len("thickness", 0.018, "panel thickness", 0.0, 1.0),
            ),
            _plywood_sheet,
            _plywood_checks,
        ),
    )
}


def catalog_names() -> list[str]:
    """Names of the parametric catalog kinds."""
    return list(KINDS)


def get_kind(name: str) -> Kind:
    try:
        return KINDS[name]
    except KeyError:
        raise ObjectError(
            f"unknown object {name!r}; valid catalog names: {', '.join(KINDS)} "
            "(or give a path to an .obj/.stl/.ply/.glb/.gltf/.off mesh)"
        ) from None


def describe(kind: Kind) -> dict[str, Any]:
    """A JSON-ready description of a kind (for ``haul objects list --json``)."""
    return {
        "name": kind.name,
        "summary": kind.summary,
        "source": kind.source,
        "full_size_mass_kg": kind.full_mass,
        "default_mass_kg": kind.carry_mass,
        "params": {
            p.name: {"default": p.default, "type": p.type, "valid": p.range_text(), "doc": p.doc}
            for p in kind.params
        },
    }
