"""The mission's state: immutable values that the fold computes from the journal.

Mappings in these values are never changed after construction: the fold builds new ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from planners.blocking import BlockedArea

from .events import Point
from .phases import MissionPhase

P = MissionPhase


class TargetStatus(StrEnum):
    PENDING = "pending"
    INSPECTED = "inspected"
    UNSERVED = "unserved"
    REMOVED = "removed"


@dataclass(frozen=True, slots=True)
class TargetState:
    id: int
    xy: Point
    inspect_xy: Point | None
    kind: str = "task"
    status: TargetStatus = TargetStatus.PENDING
    by: str | None = None
    at_s: float | None = None
    reason: str | None = None

    @property
    def open(self) -> bool:
        """Still to be inspected: pending, or unserved by the last plan."""
        return self.kind == "task" and self.status in (TargetStatus.PENDING, TargetStatus.UNSERVED)


class Link(StrEnum):
    UNKNOWN = "unknown"  # not heard since the mission started or the daemon restarted
    UP = "up"
    LOST = "lost"


@dataclass(frozen=True, slots=True)
class RouteState:
    """The route the mission gave a robot, and what is left of it.

    ``targets`` are the open targets still ahead, in order. ``due`` holds when each is
    expected (mission seconds), set once the robot accepts the route. A route that is
    ``stopping`` belongs to a robot the mission is taking out of work: its targets stay
    reserved for it until the robot has answered the hold (or return-home) command, then
    they are released with ``release`` as the replan trigger. A route ``held`` (why) is one the
    robot was told to stop on, keeping its targets, until the next plan gives it another.
    """

    route_id: str
    path: tuple[Point, ...]
    targets: tuple[int, ...]
    eta_s: Mapping[int, float] = field(default_factory=dict)
    accepted: bool = False
    accepted_at: float = 0.0
    due: Mapping[int, float] = field(default_factory=dict)
    survey: bool = False
    stopping: bool = False
    release: str = ""
    held: str = ""  # why the robot was told to hold on it until the next plan (it is not followed)


#: A robot sent home this near its home is there: a map change does not send it again, and the
#: view draws its way home no more.
AT_HOME_M = 1.0


@dataclass(frozen=True, slots=True)
class RobotState:
    """What the mission knows of one robot."""

    name: str
    link: Link = Link.UNKNOWN
    lost_reason: str = ""
    position: Point | None = None
    reported_at: float = -math.inf
    battery: float = 1.0
    moving: bool = False
    fresh: bool = False  # reported since the mission started or the daemon last restarted
    disabled: bool = False
    sent_home: bool = False
    home_bound: bool = False  # sent home (by the operator, or for a low battery) and not enabled since
    # Sent home, why it is not going: no way home (sent again as an area lifts), or its way
    # home failed.
    not_going_home: str | None = None
    home_pending: int = 0  # return-home commands it has not answered (asked again on a restart)
    home: Point | None = None  # where its return home takes it, as its adapter said
    home_path: tuple[Point, ...] = ()  # the way it was last sent home by (empty: its own way)
    fault: str | None = None
    paused: bool = False
    pause_refused: str | None = None
    stranded: str | None = None  # why the last plan could give it no target
    route: RouteState | None = None
    routes: frozenset[str] = frozenset()  # every route id the mission ever gave it
    still_since: float = 0.0  # when it last moved further than STILL_RADIUS_M
    anchor: Point | None = None
    distance_m: float = 0.0
    inspected: int = 0

    @property
    def available(self) -> bool:
        """May be given work: heard since the last start, and not taken out of the mission."""
        return (
            self.link is Link.UP
            and self.fresh
            and not (self.disabled or self.sent_home or self.fault is not None)
            and not (self.route is not None and self.route.stopping)
        )

    @property
    def following(self) -> bool:
        route = self.route
        return route is not None and route.accepted and not route.stopping and not route.held

    def describe(self) -> str:
        """The robot's state in a few words, as status shows it."""
        if self.link is Link.LOST:
            what = f"lost: {self.lost_reason}"
        elif self.sent_home:
            why = self.not_going_home
            what = "sent home" if why is None else f"sent home, not going: {why}"
        elif self.disabled:
            what = "disabled"
        elif self.fault is not None:
            why = self.not_going_home
            what = f"faulted: {self.fault}" + ("" if why is None else f"; not going home: {why}")
        elif self.link is Link.UNKNOWN:
            what = "not heard yet"
        elif self.route is None:
            what = "idle" if self.stranded is None else f"idle: {self.stranded}"
        elif self.route.held:
            what = f"holding on route {self.route.route_id}: {self.route.held}"
        elif not self.route.accepted:
            what = f"sending route {self.route.route_id}"
        elif self.paused:
            what = f"paused on route {self.route.route_id}"
        else:
            what = f"following route {self.route.route_id}"
        if self.route is not None and self.route.stopping:
            what += ", being stopped"
        if self.pause_refused is not None:
            what += f", refused to pause ({self.pause_refused})"
        return what


@dataclass(frozen=True, slots=True)
class BlockState:
    """A blocked area in force: why, since when, until when (None: until unblocked), and the
    robot whose own planner found no way through it (None: the operator's or the mission's)."""

    area: BlockedArea
    reason: str
    since_s: float
    until_s: float | None = None
    robot: str | None = None


@dataclass(frozen=True, slots=True)
class Trigger:
    """Why a (re)plan is wanted."""

    kind: str
    robot: str | None = None
    detail: str = ""


@dataclass(frozen=True, slots=True)
class PlanSummary:
    seq: int
    at_s: float
    triggers: tuple[str, ...]
    solve_ms: float
    warm_start: bool
    starts: Mapping[str, Point]
    routes: Mapping[str, str]  # robot -> route id


@dataclass(frozen=True, slots=True)
class SurveyState:
    robot: str
    route_id: str
    status: str = "flying"  # flying, flown, cut (the camera was lost: map what was seen), failed
    reason: str = ""


@dataclass(frozen=True, slots=True)
class MissionState:
    """Everything the mission knows, as a fold of its facts."""

    robots: Mapping[str, RobotState] = field(default_factory=dict)
    targets: Mapping[int, TargetState] = field(default_factory=dict)
    phase: MissionPhase = P.IDLE
    phases: tuple[tuple[MissionPhase, float], ...] = ()
    triggers: tuple[Trigger, ...] = ()
    epoch: int = 0  # counts the triggers ever added: a plan computed at another epoch is stale
    plans: tuple[PlanSummary, ...] = ()
    paused_at: float | None = None
    waiting_since: float = 0.0  # when the mission started waiting for every robot's first report
    survey: SurveyState | None = None
    surveyed: bool = False
    survey_stats: Mapping[str, Any] | None = None
    mapped: bool = False
    blocks: Mapping[int, BlockState] = field(default_factory=dict)
    last_area_id: int = 0
    map_update: int = 0  # the map updates so far; the latest is kept in ``map_file``
    map_file: str | None = None  # relative to the state directory
    cut_off: Mapping[int, str] = field(default_factory=dict)  # target -> the map update that cut it off
    failure: str | None = None
    at_s: float = 0.0
    restarts: int = 0

    @property
    def plan_seq(self) -> int:
        return self.plans[-1].seq if self.plans else 0

    def open_targets(self) -> list[int]:
        return sorted(t.id for t in self.targets.values() if t.open)

    def reserved(self) -> set[int]:
        """Targets held by routes the mission is stopping: not to be given to anyone else yet."""
        out: set[int] = set()
        for r in self.robots.values():
            if r.route is not None and r.route.stopping:
                out.update(r.route.targets)
        return out

    def awaited(self) -> tuple[str, ...]:
        """What may yet let a plan serve targets it cannot serve now: each robot of the mission
        that may not be given work (lost, not heard yet, disabled, sent home, faulted, being
        stopped), and each area the operator blocked for a time. (Not the ways robots found
        blocked: their time limit lets later plans try them again, but nothing waits for it.)"""
        robots = tuple(f"{n} ({r.describe()})" for n, r in self.robots.items() if not r.available)
        areas = tuple(
            f"blocked area {i} (lifts at {b.until_s:.0f} s)"
            for i, b in sorted(self.blocks.items())
            if b.until_s is not None and b.robot is None
        )
        return robots + areas

    def waiting_for(self) -> tuple[str, ...]:
        """What the mission waits for, when no route has a target ahead and targets are left that
        the last plan could not serve (see :meth:`awaited`); empty otherwise."""
        if self.phase not in (P.DISPATCH, P.MONITOR, P.PAUSED) or not self.mapped:
            return ()
        if any(r.route is not None and r.route.targets for r in self.robots.values()):
            return ()
        left = [t for t in self.targets.values() if t.open]
        if not left or any(t.status is TargetStatus.PENDING for t in left):
            return ()
        return self.awaited()

    def assigned(self) -> dict[int, str]:
        """Open target -> the robot whose route has it ahead."""
        out: dict[int, str] = {}
        for r in self.robots.values():
            if r.route is not None:
                for t in r.route.targets:
                    out[t] = r.name
        return out
