"""The view's channels: every topic, its Foxglove schema, its colours, and the messages on it.

One module says what the live view and the recordings carry. Everything is in the planning
frame (``map``: ENU metres on the mission's map, x east, y north, z up). Topics and their
schemas (the ``foxglove.*`` ones are Foxglove's well-known protobuf schemas; ``choral.*``
are JSON with a JSON Schema):

========================== ======================== ===================================================
topic                      schema                   what
========================== ======================== ===================================================
``/map/grid``              ``foxglove.Grid``        the semantic grid the mission plans on, class colours
``/map/distance``          ``foxglove.Grid``        its distance to the nearest obstacle (m, float32)
``/map/classes``           ``choral.MapClasses``    the class table with each class's colour
``/robots``                ``foxglove.SceneUpdate`` a model per platform and a label for every robot;
                                                    its home, and the way it was sent home by
``/robots/NAME/pose``      ``foxglove.PoseInFrame`` one per telemetry report
``/robots/NAME/status``    ``choral.RobotStatus``   battery, link, state, route, on change
``/robots/NAME/fix``       ``foxglove.LocationFix`` robots with a geodetic origin (drones)
``/robots/NAME/telemetry`` ``choral.Telemetry``     the raw telemetry (recordings only)
``/fleet/updates``         ``choral.RobotUpdate``   targets reached, routes done or failed, link changes
                                                    as the robots report them (recordings only)
``/plan/routes``           ``foxglove.SceneUpdate`` each plan's routes, with its number, one per plan
``/plan/summary``          ``choral.Plan``          each plan's triggers, solve time, warm start
``/routes/driven``         ``foxglove.SceneUpdate`` the polyline each robot has driven or flown
``/mission/targets``       ``foxglove.SceneUpdate`` targets coloured by status, unserved ones labelled
``/mission/targets/status`` ``choral.TargetStatus`` one message per change of a target's status
``/mission/status``        ``choral.MissionStatus`` phase, outcome and target counts, on change
``/mission/blocked``       ``foxglove.SceneUpdate`` blocked areas in force
``/mission/events``        ``foxglove.Log``         every journal record but robot reports
``/mission/decisions``     ``foxglove.Log``         plans, replan triggers, monitor decisions, refusals,
                                                    operator requests
``/survey/path``           ``foxglove.SceneUpdate`` the survey's coverage path
``/survey/coverage``       ``foxglove.Grid``        the ground the survey camera has seen, as it grows
========================== ======================== ===================================================

Builders here are pure: plain values in, Foxglove messages out.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import foxglove
import foxglove.channels
import numpy as np
import numpy.typing as npt
from foxglove.messages import (
    Color,
    CubePrimitive,
    CylinderPrimitive,
    Grid,
    LinePrimitive,
    LinePrimitiveLineType,
    LocationFix,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    Pose,
    PoseInFrame,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from planners.grid import CellKind, SemanticGrid

FRAME = "map"

GRID = "/map/grid"
DISTANCE = "/map/distance"
CLASSES = "/map/classes"
ROBOTS = "/robots"
FLEET_UPDATES = "/fleet/updates"
PLAN_ROUTES = "/plan/routes"
PLAN_SUMMARY = "/plan/summary"
DRIVEN = "/routes/driven"
TARGETS = "/mission/targets"
TARGET_STATUS = "/mission/targets/status"
MISSION_STATUS = "/mission/status"
BLOCKED = "/mission/blocked"
EVENTS = "/mission/events"
DECISIONS = "/mission/decisions"
SURVEY_PATH = "/survey/path"
SURVEY_COVERAGE = "/survey/coverage"


def robot_topic(name: str, what: str) -> str:
    """``/robots/NAME/WHAT``: ``pose``, ``status``, ``fix`` or ``telemetry``."""
    return f"/robots/{name}/{what}"


#: Topics that show the state of things rather than a moment: a sink that starts late (a
#: new recording file, a client that subscribes) is given their latest message first.
LATCHED = frozenset(
    {GRID, DISTANCE, CLASSES, ROBOTS, PLAN_ROUTES, PLAN_SUMMARY, DRIVEN, TARGETS, MISSION_STATUS}
    | {BLOCKED, SURVEY_PATH, SURVEY_COVERAGE}
)


def latched(topic: str) -> bool:
    return topic in LATCHED or (topic.startswith("/robots/") and topic.endswith("/status"))


def record_only(topic: str) -> bool:
    """The raw robot reports go to recordings, not to the live view."""
    return topic == FLEET_UPDATES or (topic.startswith("/robots/") and topic.endswith("/telemetry"))


# -- colours ---------------------------------------------------------------------------------

RGBA = tuple[float, float, float, float]


def _hex(text: str, alpha: float = 1.0) -> RGBA:
    return (int(text[1:3], 16) / 255, int(text[3:5], 16) / 255, int(text[5:7], 16) / 255, alpha)


#: One colour per robot, in the fleet's order (matplotlib's tab10).
ROBOT_COLOURS = tuple(
    _hex(c)
    for c in (
        "#1f77b4",
        "#ff7f0e",
        "#2ca02c",
        "#d62728",
        "#9467bd",
        "#8c564b",
        "#e377c2",
        "#7f7f7f",
        "#bcbd22",
        "#17becf",
    )
)

#: A class's colour by its kind; classes of one kind after the first are shaded darker.
KIND_COLOURS: Mapping[CellKind, RGBA] = {
    CellKind.FREE: _hex("#f7f7f2"),
    CellKind.OBSTACLE: _hex("#404040"),
    CellKind.TERRAIN: _hex("#d9c8a0"),
    CellKind.TASK: _hex("#f2a65a"),
}

#: A target's colour by its status; a pending target that a route has ahead takes that
#: robot's colour instead.
STATUS_COLOURS: Mapping[str, RGBA] = {
    "pending": _hex("#9e9e9e"),
    "inspected": _hex("#2a9d2a"),
    "unserved": _hex("#d62728"),
    "removed": _hex("#cccccc", 0.35),
}
SURVEY_COLOUR = _hex("#7fb8e6", 0.8)
BLOCKED_COLOUR = _hex("#d62728", 0.35)
LOST_COLOUR = _hex("#9e9e9e", 0.5)


def robot_colour(index: int) -> RGBA:
    return ROBOT_COLOURS[index % len(ROBOT_COLOURS)]


def class_colours(grid: SemanticGrid) -> list[RGBA]:
    """The colour of each class of ``grid``, in its class order."""
    seen: dict[CellKind, int] = {}
    out = []
    for c in grid.classes:
        r, g, b, a = KIND_COLOURS[c.kind]
        k = seen[c.kind] = seen.get(c.kind, -1) + 1
        shade = 0.82**k
        out.append((r * shade, g * shade, b * shade, a))
    return out


def lighter(colour: RGBA, amount: float = 0.55, alpha: float | None = None) -> RGBA:
    r, g, b, a = colour
    return (r + (1 - r) * amount, g + (1 - g) * amount, b + (1 - b) * amount, a if alpha is None else alpha)


def _color(c: RGBA) -> Color:
    return Color(r=c[0], g=c[1], b=c[2], a=c[3])


# -- small values ----------------------------------------------------------------------------


def timestamp(ns: int) -> Timestamp:
    return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def _pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(
        position=Vector3(x=x, y=y, z=z),
        orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)),
    )


def _points(path: Iterable[Sequence[float]], z: float) -> list[Point3]:
    return [Point3(x=float(p[0]), y=float(p[1]), z=z) for p in path]


def _clear(ts: Timestamp) -> list[SceneEntityDeletion]:
    return [SceneEntityDeletion(timestamp=ts, type=SceneEntityDeletionType.All)]


# -- the map ---------------------------------------------------------------------------------

_U8 = PackedElementFieldNumericType.Uint8
_F32 = PackedElementFieldNumericType.Float32


def _grid(
    origin: tuple[float, float],
    cell: float,
    fields: list[PackedElementField],
    data: npt.NDArray[Any],
    ts: Timestamp,
    z: float = 0.0,
) -> Grid:
    """A grid of ``data[iy, ix]`` cells (a record or a number each), row 0 the southernmost."""
    w = data.shape[1]
    return Grid(
        timestamp=ts,
        frame_id=FRAME,
        pose=_pose(origin[0], origin[1], z),
        column_count=w,
        cell_size=Vector2(x=cell, y=cell),
        row_stride=data.dtype.itemsize * w,
        cell_stride=data.dtype.itemsize,
        fields=fields,
        data=np.ascontiguousarray(data).tobytes(),
    )


def _fields(dtype: np.dtype[Any]) -> list[PackedElementField]:
    types = {"u1": _U8, "<u2": PackedElementFieldNumericType.Uint16, "<f4": _F32}
    assert dtype.fields is not None
    return [
        PackedElementField(name=name, offset=offset, type=types[sub.str.lstrip("|")])
        for name, (sub, offset, *_) in dtype.fields.items()
    ]


_RGBA = [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
_CLASS_CELL = np.dtype([*_RGBA, ("class", "u1")])
_DISTANCE_CELL = np.dtype([("distance", "<f4")])
_COVERAGE_CELL = np.dtype([*_RGBA, ("frames", "<u2")])


def grid_message(grid: SemanticGrid, ns: int) -> Grid:
    """The grid in its class colours (``red``, ``green``, ``blue``, ``alpha``) with each cell's
    class index (``class``), rows from the south as the grid stores them."""
    lut = (np.array(class_colours(grid)) * 255).round().astype(np.uint8)
    cells = np.empty(grid.labels.shape, dtype=_CLASS_CELL)
    for i, name in enumerate(("red", "green", "blue", "alpha")):
        cells[name] = lut[grid.labels, i]
    cells["class"] = grid.labels
    return _grid(grid.origin, grid.resolution, _fields(_CLASS_CELL), cells, timestamp(ns))


def distance_message(grid: SemanticGrid, ns: int) -> Grid:
    """The distance field (metres to the nearest obstacle) as a float32 ``distance`` field."""
    cells = np.empty(grid.labels.shape, dtype=_DISTANCE_CELL)
    cells["distance"] = grid.distance
    return _grid(grid.origin, grid.resolution, _fields(_DISTANCE_CELL), cells, timestamp(ns))


def classes_message(grid: SemanticGrid) -> dict[str, Any]:
    colours = class_colours(grid)
    return {
        "source": grid.source,
        "resolution": grid.resolution,
        "classes": [
            {"index": i, "value": c.value, "name": c.name, "kind": c.kind.value, "colour": list(colours[i])}
            for i, c in enumerate(grid.classes)
        ],
    }


@dataclass(slots=True)
class Coverage:
    """The ground a nadir camera has seen: a count of frames per cell over a rectangle."""

    origin: tuple[float, float]
    cell: float
    seen: npt.NDArray[np.uint16]

    @classmethod
    def around(cls, points: Sequence[Sequence[float]], margin: float, max_cells: int = 250_000) -> Coverage:
        xy = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        lo, hi = xy.min(axis=0) - margin, xy.max(axis=0) + margin
        w, h = hi - lo
        cell = max(margin / 8, math.sqrt(w * h / max_cells), 0.05)
        shape = (max(1, math.ceil(h / cell)), max(1, math.ceil(w / cell)))
        return cls((float(lo[0]), float(lo[1])), float(cell), np.zeros(shape, dtype=np.uint16))

    def add_frame(self, x: float, y: float, half_w: float, half_h: float) -> None:
        """One frame centred on (x, y) covering ``2 half_w`` by ``2 half_h`` metres."""
        h, w = self.seen.shape
        ix0 = max(0, int((x - half_w - self.origin[0]) / self.cell))
        ix1 = min(w, math.ceil((x + half_w - self.origin[0]) / self.cell))
        iy0 = max(0, int((y - half_h - self.origin[1]) / self.cell))
        iy1 = min(h, math.ceil((y + half_h - self.origin[1]) / self.cell))
        if ix0 < ix1 and iy0 < iy1:
            view = self.seen[iy0:iy1, ix0:ix1]
            np.minimum(view.astype(np.uint32) + 1, 65535, out=view, casting="unsafe")

    def message(self, ns: int) -> Grid:
        """Seen cells in the survey colour (more opaque the more frames saw them) with the
        ``frames`` count of each; unseen cells are transparent."""
        cells = np.zeros(self.seen.shape, dtype=_COVERAGE_CELL)
        r, g, b, _ = SURVEY_COLOUR
        cells["red"], cells["green"], cells["blue"] = round(r * 255), round(g * 255), round(b * 255)
        cells["alpha"] = np.where(self.seen > 0, np.minimum(80 + 40 * self.seen.astype(np.int32), 200), 0)
        cells["frames"] = self.seen
        return _grid(self.origin, self.cell, _fields(_COVERAGE_CELL), cells, timestamp(ns), z=0.02)


# -- robots ----------------------------------------------------------------------------------

#: The height at which a drone is drawn (the planning frame is 2D).
DRONE_Z_M = 2.0


@dataclass(frozen=True, slots=True)
class RobotPose:
    """A robot as the view draws it."""

    name: str
    aerial: bool
    x: float
    y: float
    yaw: float
    colour: RGBA
    label: str
    lost: bool = False
    home: tuple[float, float] | None = None  # where its return home takes it
    way_home: tuple[tuple[float, float], ...] = ()  # while it is sent home: the way it was given

    @property
    def z(self) -> float:
        return DRONE_Z_M if self.aerial else 0.0


def pose_message(p: RobotPose, ns: int) -> PoseInFrame:
    return PoseInFrame(timestamp=timestamp(ns), frame_id=FRAME, pose=_pose(p.x, p.y, p.z, p.yaw))


def _at(p: RobotPose, dx: float, dy: float, dz: float, orientation: Quaternion | None = None) -> Pose:
    """The pose ``(dx, dy, dz)`` from the robot's centre in its own frame (x ahead)."""
    c, s = math.cos(p.yaw), math.sin(p.yaw)
    position = Vector3(x=p.x + c * dx - s * dy, y=p.y + s * dx + c * dy, z=p.z + dz)
    return Pose(position=position, orientation=orientation or _yaw(p.yaw))


def _yaw(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))


def _wheel(yaw: float) -> Quaternion:
    """A cylinder (its axis along z) turned to roll along ``yaw``: its axis across the robot."""
    # A quarter turn about x (the axis onto y), then ``yaw`` about z.
    cx, sx = math.cos(math.pi / 4), math.sin(math.pi / 4)
    cz, sz = math.cos(yaw / 2), math.sin(yaw / 2)
    return Quaternion(x=cz * sx, y=sz * sx, z=sz * cx, w=cz * cx)


#: Model parts, from the robot's centre: rotors and wheels (dx, dy); a ground robot's body
#: (dx, dy, dz, size x, y, z, dark).
_DRONE_ROTORS = ((0.32, 0.32), (0.32, -0.32), (-0.32, 0.32), (-0.32, -0.32))
_GROUND_BODY = ((0.0, 0.0, 0.2, 0.8, 0.5, 0.25, False), (0.3, 0.0, 0.36, 0.12, 0.3, 0.08, True))
_GROUND_WHEELS = ((0.28, 0.3), (0.28, -0.3), (-0.28, 0.3), (-0.28, -0.3))


def robot_entity(p: RobotPose, ns: int) -> SceneEntity:
    """A quadrotor (two crossed arms, four rotors) or a ground robot (a body on four wheels),
    facing its direction of travel, with its name and state above it."""
    base = LOST_COLOUR if p.lost else p.colour
    colour, dark = _color(base), _color(lighter(base, -0.4))
    cubes: list[CubePrimitive] = []
    cylinders: list[CylinderPrimitive] = []
    if p.aerial:
        arm = Vector3(x=0.9, y=0.08, z=0.05)
        cubes += [
            CubePrimitive(pose=_at(p, 0, 0, 0, _yaw(p.yaw + turn)), size=arm, color=dark)
            for turn in (math.pi / 4, -math.pi / 4)
        ]
        body = Vector3(x=0.16, y=0.1, z=0.08)
        cubes.append(CubePrimitive(pose=_at(p, 0.12, 0, 0.02), size=body, color=colour))
        rotor = Vector3(x=0.34, y=0.34, z=0.03)
        cylinders += [
            CylinderPrimitive(
                pose=_at(p, dx, dy, 0.04), size=rotor, bottom_scale=1, top_scale=1, color=colour
            )
            for dx, dy in _DRONE_ROTORS
        ]
    else:
        for dx, dy, dz, sx, sy, sz, is_dark in _GROUND_BODY:
            size = Vector3(x=sx, y=sy, z=sz)
            cubes.append(CubePrimitive(pose=_at(p, dx, dy, dz), size=size, color=dark if is_dark else colour))
        wheel, turned = Vector3(x=0.24, y=0.24, z=0.1), _wheel(p.yaw)
        cylinders += [
            CylinderPrimitive(
                pose=_at(p, dx, dy, 0.12, turned), size=wheel, bottom_scale=1, top_scale=1, color=dark
            )
            for dx, dy in _GROUND_WHEELS
        ]
    label = TextPrimitive(
        pose=_pose(p.x, p.y, p.z + 0.8),
        billboard=True,
        font_size=14.0,
        scale_invariant=True,
        color=_color((1.0, 1.0, 1.0, 1.0)),
        text=p.label,
    )
    return SceneEntity(
        timestamp=timestamp(ns), frame_id=FRAME, id=p.name, cubes=cubes, cylinders=cylinders, texts=[label]
    )


def home_entity(p: RobotPose, ns: int) -> SceneEntity:
    """The robot's home as a ring on the ground with its name, and (sent home) the way it was
    given, dashed in its colour at the height it goes at."""
    assert p.home is not None
    colour = _color(lighter(p.colour, 0.2, 0.9))
    ring = [
        (p.home[0] + 0.4 * math.cos(a), p.home[1] + 0.4 * math.sin(a))
        for a in np.linspace(0, 2 * math.pi, 17)
    ]
    lines = [
        LinePrimitive(
            type=LinePrimitiveLineType.LineLoop, thickness=0.06, points=_points(ring[:-1], 0.03), color=colour
        )
    ]
    if len(p.way_home) >= 2:
        dashes = _points(_dashed(p.way_home), p.z + 0.05)
        lines.append(
            LinePrimitive(type=LinePrimitiveLineType.LineList, thickness=0.1, points=dashes, color=colour)
        )
    label = TextPrimitive(
        pose=_pose(p.home[0], p.home[1], 0.4),
        billboard=True,
        font_size=11.0,
        scale_invariant=True,
        color=colour,
        text=f"{p.name} home",
    )
    return SceneEntity(
        timestamp=timestamp(ns), frame_id=FRAME, id=f"home/{p.name}", lines=lines, texts=[label]
    )


def _dashed(path: Sequence[tuple[float, float]], dash: float = 0.4) -> list[tuple[float, float]]:
    """The pairs of points (a line list) of ``path`` drawn as dashes ``dash`` long, as far
    apart, the dashes running on across its corners (dash k starts 2 * k * dash along it)."""
    out: list[tuple[float, float]] = []
    period = 2 * dash
    lengths = [math.dist(a, b) for a, b in itertools.pairwise(path)]
    starts = itertools.accumulate(lengths, initial=0.0)
    for ((ax, ay), (bx, by)), c0, length in zip(itertools.pairwise(path), starts, lengths, strict=False):
        if length < 1e-9:
            continue
        k = math.floor(c0 / period)
        while k * period < c0 + length:
            s0, s1 = max(c0, k * period), min(c0 + length, k * period + dash)
            if s1 > s0:
                t0, t1 = (s0 - c0) / length, (s1 - c0) / length
                out += [
                    (ax + (bx - ax) * t0, ay + (by - ay) * t0),
                    (ax + (bx - ax) * t1, ay + (by - ay) * t1),
                ]
            k += 1
    return out


def robots_scene(robots: Sequence[RobotPose], ns: int) -> SceneUpdate:
    """Every robot and its home, in place of what was drawn before (a home of the last
    mission, a way home that has been gone)."""
    homes = [home_entity(p, ns) for p in robots if p.home is not None]
    entities = [*(robot_entity(p, ns) for p in robots), *homes]
    return SceneUpdate(deletions=_clear(timestamp(ns)), entities=entities)


def fix_message(lat: float, lon: float, alt: float, colour: RGBA, name: str, ns: int) -> LocationFix:
    return LocationFix(
        timestamp=timestamp(ns),
        frame_id=name,
        latitude=lat,
        longitude=lon,
        altitude=alt,
        color=_color(colour),
    )


# -- routes, tracks, targets, areas ------------------------------------------------------------


def route_scene(plan: Mapping[str, Any], colours: Mapping[str, RGBA], ns: int) -> SceneUpdate:
    """A plan (a ``plan`` event's data): each robot's path from where it was planned, its
    inspection points numbered in order, and the plan's number and triggers at its start."""
    ts = timestamp(ns)
    seq = plan.get("seq", 0)
    entities = []
    for robot, route in sorted(plan.get("routes", {}).items()):
        colour = colours.get(robot, ROBOT_COLOURS[0])
        path = route.get("path") or []
        z = 0.05
        lines = []
        if len(path) >= 2:
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    thickness=0.12,
                    points=_points(path, z),
                    color=_color(lighter(colour, 0.25, 0.9)),
                )
            )
        stops = [path[i] for i in route.get("reached_at", []) if 0 <= i < len(path)]
        spheres = [
            SpherePrimitive(
                pose=_pose(p[0], p[1], z), size=Vector3(x=0.3, y=0.3, z=0.3), color=_color(colour)
            )
            for p in stops
        ]
        texts = [
            TextPrimitive(
                pose=_pose(p[0], p[1], 0.5),
                billboard=True,
                font_size=11.0,
                scale_invariant=True,
                color=_color(colour),
                text=str(k + 1),
            )
            for k, p in enumerate(stops)
        ]
        if path:
            texts.append(
                TextPrimitive(
                    pose=_pose(path[0][0], path[0][1], 1.2),
                    billboard=True,
                    font_size=13.0,
                    scale_invariant=True,
                    color=_color(colour),
                    text=f"plan #{seq} {robot}: {len(route.get('targets', []))} targets",
                )
            )
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME,
                id=f"plan/{robot}",
                lines=lines,
                spheres=spheres,
                texts=texts,
                metadata=_meta({"plan": str(seq), "route_id": str(route.get("route_id", ""))}),
            )
        )
    return SceneUpdate(deletions=_clear(ts), entities=entities)


def _meta(items: Mapping[str, str]) -> list[foxglove.messages.KeyValuePair]:
    return [foxglove.messages.KeyValuePair(key=k, value=v) for k, v in items.items()]


def tracks_scene(
    tracks: Mapping[str, Sequence[tuple[float, float, float]]], colours: Mapping[str, RGBA], ns: int
) -> SceneUpdate:
    """The polyline each robot has driven or flown (points ``(x, y, z)``)."""
    ts = timestamp(ns)
    entities = []
    for robot, track in sorted(tracks.items()):
        if len(track) < 2:
            continue
        line = LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            thickness=0.06,
            points=[Point3(x=x, y=y, z=z) for x, y, z in track],
            color=_color(colours.get(robot, ROBOT_COLOURS[0])),
        )
        entities.append(SceneEntity(timestamp=ts, frame_id=FRAME, id=f"driven/{robot}", lines=[line]))
    return SceneUpdate(deletions=_clear(ts), entities=entities)


@dataclass(frozen=True, slots=True)
class TargetMark:
    id: int
    x: float
    y: float
    status: str  # pending, inspected, unserved, removed
    by: str | None = None  # who inspected it, or whose route has it ahead
    reason: str | None = None


def target_colour(t: TargetMark, colours: Mapping[str, RGBA]) -> RGBA:
    if t.status == "pending" and t.by is not None and t.by in colours:
        return colours[t.by]
    return STATUS_COLOURS.get(t.status, STATUS_COLOURS["pending"])


def targets_scene(targets: Sequence[TargetMark], colours: Mapping[str, RGBA], ns: int) -> SceneUpdate:
    """A sphere per target in its status colour; an unserved target is labelled with why."""
    ts = timestamp(ns)
    spheres = []
    texts = []
    for t in targets:
        colour = target_colour(t, colours)
        size = 0.45 if t.status == "inspected" else 0.35
        spheres.append(
            SpherePrimitive(
                pose=_pose(t.x, t.y, 0.1), size=Vector3(x=size, y=size, z=size), color=_color(colour)
            )
        )
        text = f"{t.id}" if t.status != "unserved" else f"{t.id}: {t.reason or 'unserved'}"
        texts.append(
            TextPrimitive(
                pose=_pose(t.x, t.y, 0.45),
                billboard=True,
                font_size=11.0 if t.status != "unserved" else 13.0,
                scale_invariant=True,
                color=_color(colour if t.status == "unserved" else (1.0, 1.0, 1.0, 0.9)),
                text=text,
            )
        )
    entity = SceneEntity(timestamp=ts, frame_id=FRAME, id="targets", spheres=spheres, texts=texts)
    return SceneUpdate(deletions=_clear(ts), entities=[entity])


def survey_path_scene(waypoints: Sequence[Sequence[float]], ns: int) -> SceneUpdate:
    """The survey's coverage path, thin and light, under the inspection routes."""
    ts = timestamp(ns)
    entities = []
    if len(waypoints) >= 2:
        line = LinePrimitive(
            type=LinePrimitiveLineType.LineStrip,
            thickness=0.05,
            points=_points(waypoints, 0.03),
            color=_color(SURVEY_COLOUR),
        )
        entities.append(SceneEntity(timestamp=ts, frame_id=FRAME, id="survey", lines=[line]))
    return SceneUpdate(deletions=_clear(ts), entities=entities)


@dataclass(frozen=True, slots=True)
class AreaMark:
    id: int
    centre: tuple[float, float] | None
    radius: float
    polygon: tuple[tuple[float, float], ...]
    label: str


def blocked_scene(areas: Sequence[AreaMark], ns: int) -> SceneUpdate:
    """Each blocked area as a translucent disc or outline, labelled with why."""
    ts = timestamp(ns)
    entities = []
    for a in areas:
        colour = _color(BLOCKED_COLOUR)
        cylinders, lines = [], []
        if a.centre is not None:
            x, y = a.centre
            d = 2 * a.radius
            cylinders.append(
                CylinderPrimitive(
                    pose=_pose(x, y, 0.05),
                    size=Vector3(x=d, y=d, z=0.1),
                    bottom_scale=1.0,
                    top_scale=1.0,
                    color=colour,
                )
            )
            at = (x, y)
        else:
            lines.append(
                LinePrimitive(
                    type=LinePrimitiveLineType.LineLoop,
                    thickness=0.15,
                    points=_points(a.polygon, 0.05),
                    color=colour,
                )
            )
            at = (
                sum(p[0] for p in a.polygon) / len(a.polygon),
                sum(p[1] for p in a.polygon) / len(a.polygon),
            )
        text = TextPrimitive(
            pose=_pose(at[0], at[1], 0.6),
            billboard=True,
            font_size=12.0,
            scale_invariant=True,
            color=_color(_hex("#d62728")),
            text=a.label,
        )
        entities.append(
            SceneEntity(
                timestamp=ts,
                frame_id=FRAME,
                id=f"area/{a.id}",
                cylinders=cylinders,
                lines=lines,
                texts=[text],
            )
        )
    return SceneUpdate(deletions=_clear(ts), entities=entities)


# -- events ----------------------------------------------------------------------------------

#: Records that change the mission's course: the decisions log.
DECISION_TYPES = frozenset(
    {
        "plan",
        "plan_superseded",
        "plan_failed",
        "robot_lost",
        "robot_found",
        "battery_low",
        "behind_schedule",
        "stalled",
        "leg_failed",
        "refused",
        "pause",
        "resume",
        "abort",
        "replan",
        "target_added",
        "target_removed",
        "robot_disabled",
        "robot_enabled",
        "return_home",
        "area_blocked",
        "area_unblocked",
        "way_blocked",
        "target_unserved",
        "waiting",
        "robot_stranded",
        "robot_held",
        "failed",
        "restarted",
        "phase",
    }
)
_ERRORS = frozenset({"failed", "leg_failed", "refused"})
_WARNINGS = frozenset(
    {
        "robot_lost",
        "battery_low",
        "behind_schedule",
        "stalled",
        "target_unserved",
        "waiting",
        "robot_stranded",
        "robot_held",
        "note",
        "way_blocked",
    }
)
_DEBUG = frozenset({"acked", "report"})


def _level(kind: str) -> LogLevel:
    if kind in _ERRORS:
        return LogLevel.Error
    if kind in _WARNINGS:
        return LogLevel.Warning
    if kind in _DEBUG:
        return LogLevel.Debug
    return LogLevel.Info


def _left_out(d: Mapping[str, Any]) -> str:
    """A survey route's stretches of the pattern the blocked areas close in, if any."""
    n = int(d.get("unreached", 0))
    return f" ({n} stretch{'es' if n > 1 else ''} of the pattern they close in left out)" if n else ""


def describe(kind: str, at_s: float, data: Mapping[str, Any]) -> str:
    """A journal record in one line, as an operator reads it."""
    d = data
    robot = d.get("robot")
    match kind:
        case "plan":
            routes = ", ".join(
                f"{r} {len(v.get('targets', []))}" for r, v in sorted(d.get("routes", {}).items())
            )
            unserved = d.get("unserved") or {}
            extra = (
                f"; unserved {', '.join(f'{t} ({why})' for t, why in unserved.items())}" if unserved else ""
            )
            warm = "warm start" if d.get("warm_start") else "cold start"
            return (
                f"plan #{d.get('seq')} for {', '.join(d.get('triggers', [])) or 'no trigger'}: "
                f"{routes or 'no routes'}; solve {float(d.get('solve_ms', 0.0)):.0f} ms, {warm}{extra}"
            )
        case "phase":
            rest = ", ".join(f"{k} {v}" for k, v in d.items() if k != "phase")
            return f"phase {d.get('phase')}" + (f" ({rest})" if rest else "")
        case "target_inspected":
            return f"target {d.get('target')} inspected by {robot}"
        case "target_unserved":
            return f"target {d.get('target')} cannot be served: {d.get('reason')}"
        case "robot_stranded":
            return f"{robot} gets no route: {d.get('reason')}"
        case "robot_held":
            return f"{robot} holds until the replan: {d.get('reason')}"
        case "waiting":
            awaited = ", ".join(d.get("waiting_for", []))
            return f"targets are left that no robot can serve now; waiting for {awaited}"
        case "refused":
            return f"{robot} refused {d.get('command')}: {d.get('error')}"
        case "acked":
            return f"{robot} accepted {d.get('command')}" + (
                f" ({d['route_id']})" if d.get("route_id") else ""
            )
        case "robot_lost":
            return f"{robot} lost: {d.get('reason')}"
        case "battery_low":
            return (
                f"{robot} battery {float(d.get('battery', 0)):.0%} below {float(d.get('threshold', 0)):.0%}"
            )
        case "behind_schedule":
            return f"{robot} {float(d.get('late_s', 0)):.0f} s late for target {d.get('target')}"
        case "stalled":
            return f"{robot} has not moved for {float(d.get('still_s', 0)):.0f} s"
        case "leg_failed":
            return f"{robot} gave up route {d.get('route_id')}: {d.get('reason')} ({d.get('code')})"
        case "survey_started":
            around = d.get("around") or []
            return (
                f"survey: {robot} flies {float(d.get('length_m', 0)):.0f} m "
                f"at {float(d.get('altitude_m', 0)):.1f} m, "
                f"a frame every {float(d.get('frame_spacing_m', 0)):.1f} m"
                + (f", around blocked area{'s' if len(around) > 1 else ''} "
                   f"{', '.join(str(i) for i in around)}" if around else "")
                + _left_out(d)
            )  # fmt: skip
        case "survey_rerouted":
            around = ", ".join(str(i) for i in d.get("around") or [])
            return (
                f"survey: blocked area {d.get('area_id')} comes in {robot}'s way: the rest of the flight, "
                f"{float(d.get('length_m', 0)):.0f} m, goes around blocked areas {around}" + _left_out(d)
            )
        case "mapped":
            return f"mapped: {len(d.get('targets', []))} targets"
        case "plan_superseded":
            return f"a plan for {', '.join(d.get('triggers', []))} was superseded before it was used"
        case "plan_failed":
            again = "" if d.get("retry_s") is None else f"; the routes stand, again in {d.get('retry_s')} s"
            return (
                f"no plan for {', '.join(d.get('triggers', []))} "
                f"(attempt {d.get('attempt')} of {d.get('attempts')}): {d.get('error')}{again}"
            )
        case "note":
            return str(d.get("text", ""))
    fields = ", ".join(f"{k} {_short(v)}" for k, v in d.items() if k != "robot")
    return f"{kind.replace('_', ' ')}" + (f" {robot}" if robot else "") + (f": {fields}" if fields else "")


def _short(value: Any) -> str:
    text = value if isinstance(value, str) else json.dumps(value, default=str)
    return text if len(text) <= 80 else text[:77] + "..."


def log_message(kind: str, at_s: float, data: Mapping[str, Any], ns: int) -> Log:
    """A journal record as a ``foxglove.Log``: its type as the name, the mission time first."""
    return Log(
        timestamp=timestamp(ns),
        level=_level(kind),
        message=f"[{at_s:8.1f} s] {describe(kind, at_s, data)}",
        name=kind,
    )


# -- JSON channels ---------------------------------------------------------------------------


def _object(title: str, properties: Mapping[str, Any]) -> dict[str, Any]:
    return {"title": title, "type": "object", "properties": dict(properties)}


_NUM, _STR, _BOOL, _INT = {"type": "number"}, {"type": "string"}, {"type": "boolean"}, {"type": "integer"}
_OPT_STR = {"type": ["string", "null"]}

JSON_SCHEMAS: Mapping[str, dict[str, Any]] = {
    "status": _object(
        "choral.RobotStatus",
        {
            "name": _STR,
            "platform": _STR,
            "at_s": _NUM,
            "x": _NUM,
            "y": _NUM,
            "battery": _NUM,
            "link": _STR,
            "moving": _BOOL,
            "mode": _STR,
            "healthy": _BOOL,
            "state": _STR,
            "route": _OPT_STR,
            "remaining": {"type": "array", "items": _INT},
            "inspected": _INT,
            "distance_m": _NUM,
        },
    ),
    "telemetry": _object(
        "choral.Telemetry",
        {
            "robot": _STR,
            "at_s": _NUM,
            "x": _NUM,
            "y": _NUM,
            "battery": _NUM,
            "moving": _BOOL,
            "armed": _BOOL,
            "mode": _STR,
            "healthy": _BOOL,
        },
    ),
    FLEET_UPDATES: _object(
        "choral.RobotUpdate",
        {
            "kind": _STR,
            "robot": _STR,
            "at_s": _NUM,
            "route_id": _STR,
            "target": _INT,
            "state": _STR,
            "reason": _STR,
            "code": _STR,
        },
    ),
    PLAN_SUMMARY: _object(
        "choral.Plan",
        {
            "seq": _INT,
            "at_s": _NUM,
            "triggers": {"type": "array", "items": _STR},
            "solve_ms": _NUM,
            "plan_ms": _NUM,
            "warm_start": _BOOL,
            "routes": {"type": "object"},
            "unserved": {"type": "object"},
        },
    ),
    TARGET_STATUS: _object(
        "choral.TargetStatus",
        {
            "target": _INT,
            "status": _STR,
            "previous": _OPT_STR,
            "by": _OPT_STR,
            "at_s": {"type": ["number", "null"]},
            "reason": _OPT_STR,
            "x": _NUM,
            "y": _NUM,
        },
    ),
    MISSION_STATUS: _object(
        "choral.MissionStatus",
        {
            "mission": _STR,
            "mission_id": _INT,
            "phase": _STR,
            "outcome": _STR,
            "at_s": _NUM,
            "targets": {"type": "object"},
            "plans": _INT,
            "restarts": _INT,
        },
    ),
    CLASSES: _object("choral.MapClasses", {"source": _STR, "resolution": _NUM, "classes": {"type": "array"}}),
}


def json_schema_for(topic: str) -> dict[str, Any]:
    if topic.startswith("/robots/"):
        return JSON_SCHEMAS[topic.rsplit("/", 1)[1]]
    return JSON_SCHEMAS[topic]


Message = Any  # a foxglove.messages value, or a dict for a JSON channel


class ChannelSet:
    """The view's channels on one Foxglove context, each made when first logged to: a
    well-known message type's typed channel, or a JSON channel with its JSON Schema."""

    def __init__(self, context: foxglove.Context) -> None:
        self.context = context
        self._channels: dict[str, Any] = {}

    def log(self, topic: str, message: Message, log_time: int) -> None:
        channel = self._channels.get(topic)
        if channel is None:
            channel = self._channels[topic] = self._make(topic, message)
        channel.log(message, log_time=log_time)

    def has(self, topic: str) -> bool:
        return topic in self._channels

    def close(self) -> None:
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()

    def _make(self, topic: str, message: Message) -> Any:
        if isinstance(message, dict):
            return foxglove.Channel(topic, schema=json_schema_for(topic), context=self.context)
        kind = getattr(foxglove.channels, f"{type(message).__name__}Channel")
        return kind(topic, context=self.context)
