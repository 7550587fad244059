"""What the mission journals: facts that the fold reads, and notices that it does not.

A *fact* is something that happened to the mission: a robot reported, reached a target or
gave up its route, the operator asked for something, the monitor decided a robot is late,
a plan was made, a robot accepted or refused a command. The mission's state is the fold of
its facts (:func:`choral_daemon.mission.fold.replay`), so a fact is journaled before anything
is done about it.

A *notice* is what the fold concluded, written beside the fact that caused it for the
operator's event stream (a phase change, a target inspected, a target that cannot be
served); replaying the journal ignores notices.

Every fact is a frozen dataclass with a ``kind`` (its journal type) and ``at_s`` (mission
seconds); :func:`encode` and :func:`decode` turn it into a journal row's ``data`` and back.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cache
from typing import Any, ClassVar

from pydantic import TypeAdapter, ValidationError

from planners.blocking import BlockedArea

Point = tuple[float, float]


class EventDecodeError(ValueError):
    """A journal row that is not a well-formed fact."""


# -- the mission's life --------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Started:
    """The mission started with these robots."""

    kind: ClassVar[str] = "started"
    at_s: float
    robots: tuple[str, ...]


@dataclass(frozen=True, slots=True)
class Restarted:
    """The daemon restarted and resumed the mission from its journal."""

    kind: ClassVar[str] = "restarted"
    at_s: float


@dataclass(frozen=True, slots=True)
class SurveyStarted:
    """The surveyor was given the coverage pattern to fly as route ``route_id``, bent around
    the blocked areas ``around`` that apply to it (their ids); ``unreached``: the stretches of
    the pattern those areas close in, left out."""

    kind: ClassVar[str] = "survey_started"
    at_s: float
    robot: str
    route_id: str
    waypoints: tuple[Point, ...]
    speed: float | None
    length_m: float
    altitude_m: float
    frame_spacing_m: float
    source: str = "simulated"  # "simulated": the daemon's own camera; "zenoh": a camera's topics
    around: tuple[int, ...] = ()
    unreached: int = 0


@dataclass(frozen=True, slots=True)
class SurveyRerouted:
    """An area blocked for the surveyor while it flies its pattern (``area_id``) comes in its
    way ahead: the rest of the survey flight is route ``route_id`` from where it is, around
    the blocked areas ``around`` (their ids), as :class:`SurveyStarted` says."""

    kind: ClassVar[str] = "survey_rerouted"
    at_s: float
    robot: str
    route_id: str
    waypoints: tuple[Point, ...]
    speed: float | None
    altitude_m: float
    area_id: int
    length_m: float
    around: tuple[int, ...] = ()
    unreached: int = 0


@dataclass(frozen=True, slots=True)
class CameraLost:
    """The survey's camera stopped, or never started: the survey ends short of its pattern. The
    shell decided, by the mission's ``on_camera_loss``, whether the mission then plans on what
    was mapped (``plan``) or fails."""

    kind: ClassVar[str] = "camera_lost"
    at_s: float
    robot: str
    reason: str
    plan: bool = False


@dataclass(frozen=True, slots=True)
class Surveyed:
    """The survey flight ended and its frames were fused into a map.

    ``source`` is where the frames came from (``simulated``: the daemon's own simulated camera;
    ``zenoh``: a camera's topics); ``frames_received`` colour images arrived, ``frames_fused``
    were fused, ``frames_dropped`` found the queue full and ``frames_unpaired`` had no partner;
    ``fused_per_s`` is the frames fused per second of fusion work. ``reason`` says why the survey
    ended short (empty when the pattern was flown whole).
    """

    kind: ClassVar[str] = "survey"
    at_s: float
    robot: str
    frames: int
    rays: int
    voxel_blocks: int
    iou: Mapping[str, float]
    true_targets: int
    surveyed_targets: int
    recovered: int
    spurious: int
    source: str = "simulated"
    frames_received: int = 0
    frames_fused: int = 0
    frames_dropped: int = 0
    frames_unpaired: int = 0
    fused_per_s: float = 0.0
    reason: str = ""


@dataclass(frozen=True, slots=True)
class TargetSpec:
    """A target as the map shows it: ``inspect_xy`` None when no safe point reaches it."""

    id: int
    xy: Point
    inspect_xy: Point | None
    kind: str = "task"


@dataclass(frozen=True, slots=True)
class Mapped:
    """The map to plan on is made; these are its targets (ids are positions)."""

    kind: ClassVar[str] = "mapped"
    at_s: float
    targets: tuple[TargetSpec, ...]


@dataclass(frozen=True, slots=True)
class MissionFailed:
    kind: ClassVar[str] = "failed"
    at_s: float
    reason: str


# -- what robots report ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Reported:
    """A robot's position (planning frame) and state of charge."""

    kind: ClassVar[str] = "report"
    at_s: float
    robot: str
    x: float
    y: float
    battery: float
    moving: bool = False


@dataclass(frozen=True, slots=True)
class Reached:
    """A robot reports a target of route ``route_id`` reached."""

    kind: ClassVar[str] = "reached"
    at_s: float
    robot: str
    route_id: str
    target: int


@dataclass(frozen=True, slots=True)
class RouteDone:
    kind: ClassVar[str] = "route_done"
    at_s: float
    robot: str
    route_id: str


@dataclass(frozen=True, slots=True)
class LegFailed:
    """The robot gave up route ``route_id``: a failed leg, a flat battery, an aborted goal."""

    kind: ClassVar[str] = "leg_failed"
    at_s: float
    robot: str
    route_id: str
    reason: str
    code: str = "failed"


@dataclass(frozen=True, slots=True)
class RobotLost:
    """The robot cannot be heard: link loss, silence, or never reachable."""

    kind: ClassVar[str] = "robot_lost"
    at_s: float
    robot: str
    reason: str


# -- what the monitor decides ----------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BatteryLow:
    kind: ClassVar[str] = "battery_low"
    at_s: float
    robot: str
    battery: float
    threshold: float


@dataclass(frozen=True, slots=True)
class BehindSchedule:
    kind: ClassVar[str] = "behind_schedule"
    at_s: float
    robot: str
    target: int
    late_s: float


@dataclass(frozen=True, slots=True)
class Stalled:
    """A robot following a route has not moved for ``still_s`` seconds."""

    kind: ClassVar[str] = "stalled"
    at_s: float
    robot: str
    still_s: float


# -- map changes -----------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class AreaBlocked:
    """Robots (those the area applies to) keep out of ``area`` from now, until ``until_s``
    (None: until unblocked). ``held`` are the robots whose route ahead came into it (they do
    not know the area): they hold until a replan gives them a way around."""

    kind: ClassVar[str] = "area_blocked"
    at_s: float
    area_id: int
    area: BlockedArea
    reason: str
    until_s: float | None = None
    held: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class AreaUnblocked:
    kind: ClassVar[str] = "area_unblocked"
    at_s: float
    area_id: int
    reason: str = ""


@dataclass(frozen=True, slots=True)
class WayBlocked:
    """A robot gave up route ``route_id`` because its way is blocked (its own planner found no
    path): the way ahead of it is blocked for robots of its kind, and the robot is fine."""

    kind: ClassVar[str] = "way_blocked"
    at_s: float
    robot: str
    route_id: str
    reason: str
    code: str
    area_id: int
    area: BlockedArea
    until_s: float | None = None
    held: tuple[str, ...] = ()  # other robots of its kind on their way there, as for AreaBlocked


@dataclass(frozen=True, slots=True)
class MapUpdated:
    """The mission plans on a new map from now (a survey update): update ``number``, kept in
    ``file`` (relative to the state directory), ``changed`` cells differing from the map before.
    Targets stay as they are: ``cut_off`` are those the robots could reach before and cannot
    now, ``reopened`` those an earlier update cut off that they can reach again. ``held`` are
    the robots whose route ahead came within the safety distance of an obstacle it adds: they
    hold until a replan gives them a way around."""

    kind: ClassVar[str] = "map_updated"
    at_s: float
    number: int
    file: str
    changed: int
    source: str
    cut_off: tuple[int, ...] = ()
    reopened: tuple[int, ...] = ()
    held: tuple[str, ...] = ()


# -- plans and commands ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PlannedRoute:
    """One robot's part of a plan: its path from where it was planned, and when each target is
    due, in seconds after the robot accepts the route."""

    route_id: str
    path: tuple[Point, ...]
    targets: tuple[int, ...]
    reached_at: tuple[int, ...]  # index into ``path`` of each target's inspection point
    eta_s: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Planned:
    """Plan number ``seq``, computed from the state at ``requested_at_s``.

    ``starts`` is where each robot was planned from: its last report before the request.
    Robots of the team without a route get no work; ``stranded`` names those that could reach
    none of the targets, and why.
    """

    kind: ClassVar[str] = "plan"
    at_s: float
    seq: int
    requested_at_s: float
    triggers: tuple[str, ...]
    starts: Mapping[str, Point]
    routes: Mapping[str, PlannedRoute]
    unserved: Mapping[int, str] = field(default_factory=dict)
    solve_ms: float = 0.0
    plan_ms: float = 0.0
    warm_start: bool = False
    stranded: Mapping[str, str] = field(default_factory=dict)  # robot -> why it reaches no target


@dataclass(frozen=True, slots=True)
class Acked:
    """A robot accepted ``command`` (follow, hold, pause, resume, return_home). For
    return_home, ``path`` is the way it was sent, from where it was to its home (empty: its
    own way, not known to the mission)."""

    kind: ClassVar[str] = "acked"
    at_s: float
    robot: str
    command: str
    route_id: str | None = None
    path: tuple[Point, ...] = ()


@dataclass(frozen=True, slots=True)
class Refused:
    """A robot refused ``command``, or could not be reached to carry it out."""

    kind: ClassVar[str] = "refused"
    at_s: float
    robot: str
    command: str
    error: str
    route_id: str | None = None


# -- what the operator asks ------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class PauseRequested:
    kind: ClassVar[str] = "pause"
    at_s: float


@dataclass(frozen=True, slots=True)
class ResumeRequested:
    kind: ClassVar[str] = "resume"
    at_s: float


@dataclass(frozen=True, slots=True)
class AbortRequested:
    kind: ClassVar[str] = "abort"
    at_s: float


@dataclass(frozen=True, slots=True)
class ReplanRequested:
    kind: ClassVar[str] = "replan"
    at_s: float


@dataclass(frozen=True, slots=True)
class TargetAdded:
    kind: ClassVar[str] = "target_added"
    at_s: float
    target: int
    xy: Point
    inspect_xy: Point


@dataclass(frozen=True, slots=True)
class TargetRemoved:
    kind: ClassVar[str] = "target_removed"
    at_s: float
    target: int


@dataclass(frozen=True, slots=True)
class RobotDisabled:
    kind: ClassVar[str] = "robot_disabled"
    at_s: float
    robot: str


@dataclass(frozen=True, slots=True)
class RobotEnabled:
    kind: ClassVar[str] = "robot_enabled"
    at_s: float
    robot: str


@dataclass(frozen=True, slots=True)
class HomeKnown:
    """Where a robot's return home takes it, as its adapter told the mission (first, or after
    it moved): a daemon that resumes the mission gives it back to the adapter."""

    kind: ClassVar[str] = "home"
    at_s: float
    robot: str
    x: float
    y: float


@dataclass(frozen=True, slots=True)
class SentHome:
    kind: ClassVar[str] = "return_home"
    at_s: float
    robots: tuple[str, ...]


Fact = (
    Started
    | Restarted
    | SurveyStarted
    | SurveyRerouted
    | CameraLost
    | Surveyed
    | Mapped
    | MissionFailed
    | Reported
    | Reached
    | RouteDone
    | LegFailed
    | RobotLost
    | BatteryLow
    | BehindSchedule
    | Stalled
    | AreaBlocked
    | AreaUnblocked
    | WayBlocked
    | MapUpdated
    | Planned
    | Acked
    | Refused
    | PauseRequested
    | ResumeRequested
    | AbortRequested
    | ReplanRequested
    | TargetAdded
    | TargetRemoved
    | RobotDisabled
    | RobotEnabled
    | SentHome
    | HomeKnown
)

FACTS: dict[str, type[Fact]] = {
    cls.kind: cls
    for cls in (
        Started,
        Restarted,
        SurveyStarted,
        SurveyRerouted,
        CameraLost,
        Surveyed,
        Mapped,
        MissionFailed,
        Reported,
        Reached,
        RouteDone,
        LegFailed,
        RobotLost,
        BatteryLow,
        BehindSchedule,
        Stalled,
        AreaBlocked,
        AreaUnblocked,
        WayBlocked,
        MapUpdated,
        Planned,
        Acked,
        Refused,
        PauseRequested,
        ResumeRequested,
        AbortRequested,
        ReplanRequested,
        TargetAdded,
        TargetRemoved,
        RobotDisabled,
        RobotEnabled,
        SentHome,
        HomeKnown,
    )
}


@dataclass(frozen=True, slots=True)
class Notice:
    """A conclusion of the fold for the operator: journaled, not folded."""

    kind: str
    data: Mapping[str, Any]


#: Notice kinds; none of them is a fact kind.
NOTICES = frozenset(
    {
        "phase",
        "target_inspected",
        "target_unserved",
        "robot_found",
        "plan_superseded",
        "plan_failed",
        "waiting",
        "robot_stranded",
        "robot_held",
        "note",
    }
)
assert not NOTICES & set(FACTS)


def encode(fact: Fact) -> dict[str, Any]:
    """A fact's journal ``data``: its fields but ``at_s``, as JSON-ready values."""
    return {f.name: plain(getattr(fact, f.name)) for f in dataclasses.fields(fact) if f.name != "at_s"}


def plain(value: Any) -> Any:
    """Dataclasses, mappings and sequences as JSON-ready dicts and lists, recursively."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [plain(v) for v in value]
    return value


@cache
def _adapter(kind: str) -> TypeAdapter[Any]:
    return TypeAdapter(FACTS[kind])


def decode(kind: str, at_s: float, data: Mapping[str, Any]) -> Fact:
    """The fact of a journal row; :class:`EventDecodeError` names what is wrong with it."""
    if kind not in FACTS:
        raise EventDecodeError(f"unknown fact kind {kind!r}")
    try:
        fact: Fact = _adapter(kind).validate_python({**data, "at_s": at_s})
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise EventDecodeError(f"{kind} event: {where}: {first['msg']}") from None
    return fact
