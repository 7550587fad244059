"""The view's feed: what the daemon does, turned into Foxglove messages off the event loop.

The feed is a thin consumer of the daemon. On the event loop it only appends: every journal
record (``daemon.subscribe``) and every robot update (``fleet.subscribe``) goes into a
bounded queue, with the wall time it arrived. Every ``period_s`` its pump hands what has
arrived, with the current mission's state (``runner.state``, an immutable value) and the map
it plans on, to the view's own thread, where a :class:`Translator` turns them into messages
(:mod:`.channels`) and gives them to the outlets: the live server and the recorder.

Nothing there can block or break the mission: the loop never waits for the thread; when the
thread falls behind, telemetry beyond ``backlog`` items is dropped (and the drop logged once);
an outlet that raises is logged and kept from the others.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, TypeVar

import structlog

from adapters.geo import GeoOrigin, to_geodetic
from adapters.types import LinkChanged, RobotUpdate, RouteCompleted, RouteFailed, TargetReached, Telemetry
from planners.grid import SemanticGrid
from planners.team import Platform

from ..journal import EventRecord
from ..mission.state import AT_HOME_M, Link, MissionState, TargetStatus
from ..mission.survey import CameraTrigger
from ..service import Service
from . import channels as ch

if TYPE_CHECKING:
    from ..daemon import Daemon
    from ..mission.runner import MissionRunner

log = structlog.get_logger("choral.view")
T = TypeVar("T")

Item = tuple[str, ch.Message, int]
"""A message for an outlet: its topic, the message, its log time (ns since the epoch)."""


@dataclass(frozen=True, slots=True)
class MissionInfo:
    """The mission a batch belongs to; ``resumed`` when a restarted daemon carries it on."""

    mission_id: int
    name: str
    resumed: bool
    spec: Mapping[str, Any] = field(default_factory=dict)


class Outlet(Protocol):
    """Where the feed's messages go (the live server, the recorder). Called on the view thread."""

    def begin(self, mission: MissionInfo) -> None:
        """A mission starts (or a restarted daemon resumes one): what follows belongs to it."""

    def write(self, items: Sequence[Item]) -> None: ...

    def end(self) -> None:
        """The current mission has ended."""

    def tick(self, now_ns: int) -> None:
        """Called after every batch and at least twice a second."""


@dataclass(frozen=True, slots=True)
class RobotInfo:
    name: str
    platform: Platform
    colour: ch.RGBA
    origin: GeoOrigin | None = None  # where the planning frame is on the globe, for its LocationFix


@dataclass(frozen=True, slots=True)
class Switch:
    """The feed's queue says: from here on, this mission (with its journal so far)."""

    info: MissionInfo | None
    history: tuple[EventRecord, ...] = ()


Arrival = tuple[EventRecord | RobotUpdate | Switch, int]


@dataclass(frozen=True, slots=True)
class Batch:
    """What arrived since the last batch, and the mission as it is now."""

    arrivals: Sequence[Arrival]
    state: MissionState | None
    grid: SemanticGrid | None
    now_ns: int


@dataclass(slots=True)
class Output:
    items: list[Item]
    begun: list[MissionInfo]
    ended: bool = False


#: Wall seconds between two snapshots of a kind (robots, driven tracks, survey coverage).
ROBOTS_PERIOD_S = 0.2
SNAPSHOT_PERIOD_S = 1.0
#: Wall seconds between two LocationFix messages of one robot.
FIX_PERIOD_S = 0.5
#: A driven track takes a point once the robot is this far from the last one; a track of more
#: points than TRACK_POINTS keeps every other one of its older half.
TRACK_STEP_M = 0.2
TRACK_POINTS = 4000


@dataclass(slots=True)
class _Robot:
    info: RobotInfo
    x: float = math.nan
    y: float = math.nan
    yaw: float = 0.0
    battery: float = math.nan
    telemetry: Telemetry | None = None
    fix_ns: int = 0
    status: dict[str, Any] | None = None
    track: list[tuple[float, float, float]] = field(default_factory=list)


class Translator:
    """Turns batches into messages; keeps what the view knows of the mission. One thread only."""

    def __init__(self, robots: Sequence[RobotInfo]) -> None:
        self.robots = {r.name: _Robot(r) for r in robots}
        self.colours = {r.name: r.colour for r in robots}
        self.latched: dict[str, Item] = {}
        self.mission: MissionInfo | None = None
        self._reset()

    def _reset(self) -> None:
        for r in self.robots.values():
            r.track = []
            r.status = None
        self._plan: Mapping[str, Any] | None = None
        self._grid: SemanticGrid | None = None
        self._targets: dict[int, tuple[str, str | None, str | None]] = {}
        self._marks: tuple[ch.TargetMark, ...] | None = None
        self._status: dict[str, Any] | None = None
        self._blocks: Any = None
        self._survey: _Survey | None = None
        self._state: MissionState | None = None
        self._ended = False
        self._due: dict[str, int] = {}  # snapshot topic -> when it may go out next
        self._dirty: set[str] = set()

    # -- one batch -------------------------------------------------------------------------

    def process(self, batch: Batch) -> Output:
        out = Output([], [])
        state = batch.state
        for what, ns in batch.arrivals:
            if isinstance(what, Switch):
                self._switch(what, state, ns, out)
            elif isinstance(what, EventRecord):
                self._record(what, ns, out, state)
            elif isinstance(what, Telemetry):
                self._telemetry(what, ns, out, state)
            else:
                self._update(what, ns, out)
        if self.mission is not None and state is not None:
            self._from_state(state, batch.grid, batch.now_ns, out)
        self._snapshots(batch.now_ns, out)
        return out

    def _emit(self, out: Output, topic: str, message: ch.Message, ns: int) -> None:
        item = (topic, message, ns)
        out.items.append(item)
        if ch.latched(topic):
            self.latched[topic] = item

    def _switch(self, s: Switch, state: MissionState | None, ns: int, out: Output) -> None:
        self._reset()
        shown = set(self.latched)  # what the last mission left on screen
        self.latched = {k: v for k, v in self.latched.items() if k.startswith("/robots")}
        self.mission = s.info
        if s.info is None:
            return
        out.begun.append(s.info)
        for record in s.history:  # the journal so far: what the snapshots need, logged once already
            if record.type == "plan":
                self._plan = record.data
            elif record.type == "survey_started":
                self._survey = _Survey.of(record.data, None)
            elif record.type == "survey_rerouted" and self._survey is not None:
                self._survey.reroute(record.data)
            elif record.type == "report":
                r = self.robots.get(str(record.data.get("robot")))
                if r is not None:
                    _extend(r, float(record.data["x"]), float(record.data["y"]))
        # The snapshots a resumed mission already had, or empty ones over the last mission's.
        if self._plan is not None or ch.PLAN_ROUTES in shown:
            self._emit(out, ch.PLAN_ROUTES, ch.route_scene(self._plan or {}, self.colours, ns), ns)
        if self._plan is not None:
            self._emit(out, ch.PLAN_SUMMARY, _plan_summary(self._plan, None), ns)
        if self._survey is not None or ch.SURVEY_PATH in shown:
            waypoints = self._survey.waypoints if self._survey is not None else ()
            self._emit(out, ch.SURVEY_PATH, ch.survey_path_scene(waypoints, ns), ns)
        self._dirty |= {ch.DRIVEN, ch.ROBOTS}

    def _record(self, r: EventRecord, ns: int, out: Output, state: MissionState | None) -> None:
        if r.type != "report":
            self._emit(out, ch.EVENTS, ch.log_message(r.type, r.at_s, r.data, ns), ns)
        if r.type in ch.DECISION_TYPES:
            self._emit(out, ch.DECISIONS, ch.log_message(r.type, r.at_s, r.data, ns), ns)
        if self.mission is None:
            return
        if r.type == "plan":
            self._plan = r.data
            self._emit(out, ch.PLAN_ROUTES, ch.route_scene(r.data, self.colours, ns), ns)
            self._emit(out, ch.PLAN_SUMMARY, _plan_summary(r.data, r.at_s), ns)
        elif r.type == "survey_started":
            robot = state.robots.get(str(r.data.get("robot"))) if state is not None else None
            self._survey = _Survey.of(r.data, robot.position if robot is not None else None)
            self._emit(out, ch.SURVEY_PATH, ch.survey_path_scene(self._survey.waypoints, ns), ns)
            self._dirty.add(ch.SURVEY_COVERAGE)
        elif r.type == "survey_rerouted" and self._survey is not None:
            self._survey.reroute(r.data)
            self._emit(out, ch.SURVEY_PATH, ch.survey_path_scene(self._survey.waypoints, ns), ns)

    def _telemetry(self, t: Telemetry, ns: int, out: Output, state: MissionState | None) -> None:
        robot = self.robots.get(t.robot)
        if robot is None:
            return
        if math.isfinite(robot.x) and math.hypot(t.x - robot.x, t.y - robot.y) > 0.02:
            robot.yaw = math.atan2(t.y - robot.y, t.x - robot.x)
        robot.x, robot.y, robot.battery, robot.telemetry = t.x, t.y, t.battery, t
        pose = self._pose(robot, state)
        self._emit(out, ch.robot_topic(t.robot, "pose"), ch.pose_message(pose, ns), ns)
        self._emit(out, ch.robot_topic(t.robot, "telemetry"), _telemetry_dict(t), ns)
        origin = robot.info.origin
        if origin is not None and ns - robot.fix_ns >= FIX_PERIOD_S * 1e9:
            robot.fix_ns = ns
            p = to_geodetic(origin, t.x, t.y, pose.z)
            self._emit(
                out,
                ch.robot_topic(t.robot, "fix"),
                ch.fix_message(p.lat, p.lon, p.alt, robot.info.colour, t.robot, ns),
                ns,
            )
        if self.mission is not None and _extend(robot, t.x, t.y):
            self._dirty.add(ch.DRIVEN)
        self._dirty.add(ch.ROBOTS)
        survey = self._survey
        flying = state is not None and state.survey is not None and state.survey.status == "flying"
        if survey is not None and flying and survey.robot == t.robot and survey.frame(t.x, t.y):
            self._dirty.add(ch.SURVEY_COVERAGE)
        self._robot_status(robot, state, ns, out)

    def _update(self, u: RobotUpdate, ns: int, out: Output) -> None:
        data: dict[str, Any] = {"kind": type(u).__name__, "robot": u.robot, "at_s": u.at_s}
        match u:
            case TargetReached():
                data |= {"route_id": u.route_id, "target": u.target}
            case RouteCompleted():
                data |= {"route_id": u.route_id}
            case RouteFailed():
                data |= {"route_id": u.route_id, "reason": u.reason, "code": u.code}
            case LinkChanged():
                data |= {"state": u.state.value, "reason": u.reason}
        self._emit(out, ch.FLEET_UPDATES, data, ns)

    # -- what the state shows --------------------------------------------------------------

    def _from_state(self, state: MissionState, grid: SemanticGrid | None, ns: int, out: Output) -> None:
        if grid is not None and grid is not self._grid:
            self._grid = grid
            self._emit(out, ch.GRID, ch.grid_message(grid, ns), ns)
            self._emit(out, ch.DISTANCE, ch.distance_message(grid, ns), ns)
            self._emit(out, ch.CLASSES, ch.classes_message(grid), ns)
        if state is self._state:
            return
        self._state = state
        self._dirty.add(ch.ROBOTS)
        self._targets_from(state, ns, out)
        assert self.mission is not None
        counts: dict[str, int] = {}
        for t in state.targets.values():
            if t.kind == "task":
                counts[t.status.value] = counts.get(t.status.value, 0) + 1
        outcome = {"DONE": "done", "ABORTED": "aborted", "FAILED": "failed"}.get(state.phase.value, "running")
        status = {
            "mission": self.mission.name,
            "mission_id": self.mission.mission_id,
            "phase": state.phase.value,
            "outcome": outcome,
            "targets": counts,
            "plans": state.plan_seq,
            "restarts": state.restarts,
        }
        if status != self._status:
            self._status = status
            self._emit(out, ch.MISSION_STATUS, {**status, "at_s": round(state.at_s, 3)}, ns)
        blocks = getattr(state, "blocks", None)  # blocked areas, where the mission has them
        if isinstance(blocks, Mapping) and blocks is not self._blocks:
            self._blocks = blocks
            self._emit(
                out, ch.BLOCKED, ch.blocked_scene([_area(i, b) for i, b in sorted(blocks.items())], ns), ns
            )
        for robot in self.robots.values():
            self._robot_status(robot, state, ns, out)
        if state.phase.terminal and not self._ended:
            self._ended = out.ended = True
            self._dirty |= {ch.DRIVEN, ch.SURVEY_COVERAGE}

    def _targets_from(self, state: MissionState, ns: int, out: Output) -> None:
        assigned = state.assigned()
        marks = []
        for tid, t in sorted(state.targets.items()):
            if t.kind != "task":
                continue
            by = t.by if t.status is TargetStatus.INSPECTED else assigned.get(tid)
            marks.append(ch.TargetMark(tid, t.xy[0], t.xy[1], t.status.value, by, t.reason))
            now = (t.status.value, t.by, t.reason)
            before = self._targets.get(tid)
            if before is None or before[0] != now[0]:
                self._targets[tid] = now
                message = {
                    "target": tid,
                    "status": now[0],
                    "previous": None if before is None else before[0],
                    "by": t.by,
                    "at_s": t.at_s,
                    "reason": t.reason,
                    "x": t.xy[0],
                    "y": t.xy[1],
                }
                self._emit(out, ch.TARGET_STATUS, message, ns)
        if tuple(marks) != self._marks:
            self._marks = tuple(marks)
            self._emit(out, ch.TARGETS, ch.targets_scene(marks, self.colours, ns), ns)

    def _robot_status(self, robot: _Robot, state: MissionState | None, ns: int, out: Output) -> None:
        t = robot.telemetry
        if t is None:
            return
        r = state.robots.get(robot.info.name) if state is not None else None
        status = {
            "name": robot.info.name,
            "platform": robot.info.platform.value,
            "battery": round(t.battery, 2),
            "link": r.link.value if r is not None else "up",
            "moving": t.moving,
            "mode": t.mode,
            "healthy": t.healthy,
            "state": r.describe() if r is not None else "not in the mission",
            "route": None if r is None or r.route is None else r.route.route_id,
            "remaining": [] if r is None or r.route is None else list(r.route.targets),
            "inspected": r.inspected if r is not None else 0,
            "distance_m": round(r.distance_m, 1) if r is not None else 0.0,
        }
        if status != robot.status:
            robot.status = status
            self._emit(
                out, ch.robot_topic(robot.info.name, "status"), {**status, "at_s": round(t.at_s, 3)}, ns
            )

    def _pose(self, robot: _Robot, state: MissionState | None) -> ch.RobotPose:
        r = state.robots.get(robot.info.name) if state is not None else None
        lost = r is not None and r.link is Link.LOST
        battery = f"{robot.battery:.0%}" if math.isfinite(robot.battery) else "?"
        label = f"{robot.info.name} {battery}" + (f" · {r.describe()}" if r is not None else "")
        return ch.RobotPose(
            robot.info.name,
            robot.info.platform is Platform.AERIAL,
            robot.x,
            robot.y,
            robot.yaw,
            robot.info.colour,
            label,
            lost,
            r.home if r is not None else None,
            r.home_path if r is not None and r.home_bound and not _home(robot, r.home) else (),
        )

    def _snapshots(self, ns: int, out: Output) -> None:
        for topic, period in (
            (ch.ROBOTS, ROBOTS_PERIOD_S),
            (ch.DRIVEN, SNAPSHOT_PERIOD_S),
            (ch.SURVEY_COVERAGE, SNAPSHOT_PERIOD_S),
        ):
            if topic not in self._dirty or ns < self._due.get(topic, 0):
                continue
            self._dirty.discard(topic)
            self._due[topic] = ns + int(period * 1e9)
            if topic == ch.ROBOTS:
                poses = [self._pose(r, self._state) for r in self.robots.values() if math.isfinite(r.x)]
                self._emit(out, ch.ROBOTS, ch.robots_scene(poses, ns), ns)
            elif topic == ch.DRIVEN:
                tracks = {n: r.track for n, r in self.robots.items()}
                self._emit(out, ch.DRIVEN, ch.tracks_scene(tracks, self.colours, ns), ns)
            elif self._survey is not None and self._survey.coverage is not None:
                self._emit(out, ch.SURVEY_COVERAGE, self._survey.coverage.message(ns), ns)


def _home(robot: _Robot, home: tuple[float, float] | None) -> bool:
    """Whether the robot is at ``home`` (as near as the mission takes a robot to be there)."""
    return home is not None and math.hypot(robot.x - home[0], robot.y - home[1]) <= AT_HOME_M


def _extend(robot: _Robot, x: float, y: float) -> bool:
    """Add (x, y) to the robot's driven track if it has moved far enough; True if it did."""
    track = robot.track
    if track and math.hypot(x - track[-1][0], y - track[-1][1]) < TRACK_STEP_M:
        return False
    z = ch.DRONE_Z_M if robot.info.platform is Platform.AERIAL else 0.02
    track.append((x, y, z))
    if len(track) > TRACK_POINTS:
        half = len(track) // 2
        robot.track = track[:half:2] + track[half:]
    return True


@dataclass(slots=True)
class _Survey:
    robot: str
    waypoints: tuple[tuple[float, float], ...]
    half: tuple[float, float]  # half the camera's ground footprint, metres
    spacing: float
    coverage: ch.Coverage | None
    trigger: CameraTrigger | None = None

    @classmethod
    def of(cls, data: Mapping[str, Any], home: tuple[float, float] | None) -> _Survey:
        from planners.mapping import SurveyParams

        waypoints = tuple((float(p[0]), float(p[1])) for p in data.get("waypoints", ()))
        altitude = float(data.get("altitude_m") or 1.0)
        fw, fh = SurveyParams().camera().footprint(altitude)
        spacing = float(data.get("frame_spacing_m") or fh)
        coverage = ch.Coverage.around(waypoints, max(fw, fh) / 2) if waypoints else None
        trigger = CameraTrigger((home, *waypoints), spacing) if home is not None else None
        return cls(str(data.get("robot")), waypoints, (fw / 2, fh / 2), spacing, coverage, trigger)

    def reroute(self, data: Mapping[str, Any]) -> None:
        """The rest of the flight goes along new waypoints, from the drone's next report (the
        frames taken so far stay)."""
        self.waypoints = tuple((float(p[0]), float(p[1])) for p in data.get("waypoints", ()))
        self.trigger = None

    def frame(self, x: float, y: float) -> bool:
        """The drone reports (x, y): mark the frames its camera took on the way; True if any."""
        if self.coverage is None:
            return False
        if self.trigger is None:
            self.trigger = CameraTrigger(((x, y), *self.waypoints), self.spacing)
        shots = self.trigger.advance(x, y)
        for sx, sy in shots:
            self.coverage.add_frame(sx, sy, *self.half)
        return bool(shots)


def _area(area_id: int, block: Any) -> ch.AreaMark:
    a = block.area
    centre = None if a.centre is None else (float(a.centre[0]), float(a.centre[1]))
    polygon = tuple((float(p[0]), float(p[1])) for p in a.polygon)
    who = f" ({a.platform.value} robots)" if getattr(a, "platform", None) is not None else ""
    return ch.AreaMark(area_id, centre, float(a.radius), polygon, f"blocked{who}: {block.reason}")


def _plan_summary(data: Mapping[str, Any], at_s: float | None) -> dict[str, Any]:
    routes = {
        r: {"route_id": v.get("route_id"), "targets": v.get("targets", []), "eta_s": v.get("eta_s", [])}
        for r, v in data.get("routes", {}).items()
    }
    keys = ("seq", "triggers", "solve_ms", "plan_ms", "warm_start", "unserved", "starts")
    return {**{k: data[k] for k in keys if k in data}, "at_s": at_s, "routes": routes}


def _telemetry_dict(t: Telemetry) -> dict[str, Any]:
    return {
        "robot": t.robot,
        "at_s": t.at_s,
        "x": t.x,
        "y": t.y,
        "battery": t.battery,
        "moving": t.moving,
        "armed": t.armed,
        "mode": t.mode,
        "healthy": t.healthy,
    }


def robot_infos(daemon: Daemon) -> list[RobotInfo]:
    """The fleet's robots in config order, each with its colour and, for drones, the geodetic
    origin of the planning frame (its MAVSDK table's, else ``[daemon] origin``)."""
    configs = {r.spec.name: r for r in daemon.config.robots}
    out = []
    for i, (name, member) in enumerate(daemon.fleet.members.items()):
        origin = getattr(getattr(configs.get(name), "link", None), "origin", None)
        if origin is None and member.spec.platform is Platform.AERIAL:
            origin = daemon.config.origin
        out.append(RobotInfo(name, member.spec.platform, ch.robot_colour(i), origin))
    return out


class MissionFeed(Service):
    """Collects the daemon's records and robot updates on the loop; translates and hands them
    to the outlets on the view's thread."""

    name = "view-feed"

    def __init__(
        self,
        daemon: Daemon,
        *,
        period_s: float = 0.05,
        backlog: int = 20_000,
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        super().__init__()
        self.daemon = daemon
        self.period_s = period_s
        self.backlog = backlog
        self.clock_ns = clock_ns
        self.translator = Translator(robot_infos(daemon))
        self.outlets: list[Outlet] = []
        self.dropped = 0
        self._pending: deque[Arrival] = deque()
        self._runner: MissionRunner | None = None
        self._seen_id = 0  # the last journal record id the feed has taken
        self._executor: ThreadPoolExecutor | None = None
        self._unsubscribe: list[Callable[[], None]] = []
        self._failed: set[int] = set()
        self._last_tick = 0

    # -- lifecycle ---------------------------------------------------------------------------

    async def on_start(self) -> None:
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="choral-view")
        self._unsubscribe = [
            self.daemon.subscribe(self._on_record),
            self.daemon.fleet.subscribe(self._on_update),
        ]
        self.spawn(self._pump(), "pump")

    async def on_stop(self) -> None:
        for unsubscribe in self._unsubscribe:
            unsubscribe()
        self._unsubscribe = []
        executor, self._executor = self._executor, None
        if executor is not None:
            executor.shutdown(wait=False)

    def attach(self, outlet: Outlet) -> None:
        self.outlets.append(outlet)

    def detach(self, outlet: Outlet) -> None:
        if outlet in self.outlets:
            self.outlets.remove(outlet)

    async def call(self, fn: Callable[[], T], timeout_s: float = 10.0) -> T:
        """Run ``fn`` on the view's thread (after what it is doing now)."""
        assert self._executor is not None, "start() the feed first"
        loop = asyncio.get_running_loop()
        return await asyncio.wait_for(loop.run_in_executor(self._executor, fn), timeout_s)

    async def drain(self, timeout_s: float = 10.0) -> None:
        """Translate and hand out everything that has arrived so far."""
        if self._executor is not None:
            await self.call(lambda: self._process(self._take()), timeout_s)

    # -- on the event loop -------------------------------------------------------------------

    def _on_record(self, record: EventRecord) -> None:
        self._follow_mission(before=record.id)
        if record.id <= self._seen_id:
            return
        self._seen_id = record.id
        if len(self._pending) >= 2 * self.backlog:
            self._drop()
            return
        self._pending.append((record, self.clock_ns()))

    def _on_update(self, update: RobotUpdate) -> None:
        if len(self._pending) >= self.backlog:
            self._drop()
            return
        self._pending.append((update, self.clock_ns()))

    def _drop(self) -> None:
        if self.dropped == 0:
            log.warning("view_falling_behind", backlog=len(self._pending))
        self.dropped += 1

    def _follow_mission(self, before: int | None = None) -> None:
        """When the daemon's mission is another one, queue the switch with its journal so far
        (the records before ``before``, which is arriving now)."""
        runner = self.daemon.mission
        if runner is self._runner:
            return
        self._runner = runner
        if runner is None:
            self._pending.append((Switch(None), self.clock_ns()))
            return
        history = tuple(r for r in self.daemon.events() if before is None or r.id < before)
        self._seen_id = max((r.id for r in history), default=self._seen_id)
        info = MissionInfo(runner.mission_id, runner.spec.name, runner.resumed, runner.spec.to_dict())
        self._pending.append((Switch(info, history), self.clock_ns()))

    def _take(self) -> Batch:
        self._follow_mission()
        arrivals = list(self._pending)
        self._pending.clear()
        if self.dropped and not arrivals:
            log.info("view_caught_up", dropped=self.dropped)
            self.dropped = 0
        runner = self._runner
        state = runner.state if runner is not None else None
        grid = runner.world.grid if runner is not None and runner.world is not None else None
        return Batch(arrivals, state, grid, self.clock_ns())

    async def _pump(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(self.period_s)
            if (
                not self._pending
                and self.clock_ns() - self._last_tick < 5e8
                and self._runner is self.daemon.mission
            ):
                continue
            batch = self._take()
            executor = self._executor
            if executor is None:
                return
            await loop.run_in_executor(executor, self._process, batch)

    # -- on the view's thread ----------------------------------------------------------------

    def _process(self, batch: Batch) -> None:
        self._last_tick = batch.now_ns
        try:
            out = self.translator.process(batch)
        except Exception:
            log.exception("view_translation_failed")
            return
        for outlet in list(self.outlets):
            try:
                for info in out.begun:
                    outlet.begin(info)
                if out.items:
                    outlet.write(out.items)
                if out.ended:
                    outlet.end()
                outlet.tick(batch.now_ns)
            except Exception:
                if id(outlet) not in self._failed:  # say so once per outlet
                    self._failed.add(id(outlet))
                    log.exception("view_outlet_failed", outlet=type(outlet).__name__)

    def latched(self) -> list[Item]:
        """The latest message of every topic that shows a state (on the view's thread)."""
        return list(self.translator.latched.values())
