"""In-process simulated robots: kinematic motion, battery drain and injected faults.

A :class:`SimulatedRobot` moves along its route's polyline at its speed in mission time
(so a :class:`~adapters.clock.ScaledClock` makes it faster than real time), reports
telemetry at a fixed mission-time period, and reports each target it reaches.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import AsyncIterator, Sequence
from dataclasses import dataclass
from enum import StrEnum

from .clock import Clock
from .errors import CommandRejectedError, NotConnectedError
from .types import (
    LinkChanged,
    LinkState,
    RobotUpdate,
    Route,
    RouteCompleted,
    RouteFailed,
    TargetReached,
    Telemetry,
    Waypoint,
    home_route_id,
)

_PENDING, _ACTIVE, _OVER = range(3)


class FaultKind(StrEnum):
    LINK_LOSS = "link_loss"  # silent and holding; commands are refused until the link returns
    FAILED_LEG = "failed_leg"  # the current route fails and the robot holds
    FLAT_BATTERY = "flat_battery"  # the battery empties and the robot stops for good
    STUCK = "stuck"  # stops moving but keeps reporting
    NO_PATH = "no_path"  # its own planner finds no way on: the current route fails with NO_VALID_PATH


@dataclass(frozen=True, slots=True)
class Fault:
    """A fault that starts ``at_s`` mission seconds after ``connect()``; None lasts for good."""

    kind: FaultKind
    at_s: float
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.at_s) and self.at_s >= 0):
            raise ValueError(f"fault time must be >= 0 seconds, got {self.at_s}")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"fault duration must be positive, got {self.duration_s}")


def split_fault(text: str, kinds: Sequence[str]) -> tuple[str, float, float | None]:
    """``KIND:SECONDS[:DURATION]`` as (kind, seconds, duration or None), the one fault syntax of
    configs, demo injections and fake robots; ``ValueError`` says what was expected."""
    parts = text.split(":")
    if len(parts) not in (2, 3) or parts[0] not in kinds:
        raise ValueError(f"expected KIND:SECONDS[:DURATION] with KIND one of {list(kinds)}")
    try:
        return parts[0], float(parts[1]), float(parts[2]) if len(parts) == 3 else None
    except ValueError:
        raise ValueError("SECONDS and DURATION must be numbers") from None


def parse_fault(text: str) -> Fault:
    """A simulated robot's fault from ``KIND:SECONDS[:DURATION]``, e.g. ``stuck:10:5``."""
    try:
        kind, at_s, duration = split_fault(text, [k.value for k in FaultKind])
        return Fault(FaultKind(kind), at_s, duration)
    except ValueError as e:
        raise ValueError(f"fault {text!r}: {e}") from None


@dataclass(frozen=True, slots=True)
class SimRobotSpec:
    name: str
    start: tuple[float, float]
    speed: float
    battery_per_m: float = 1.0 / 3000.0
    battery_per_s: float = 1.0 / 20000.0
    telemetry_period_s: float = 0.5
    tick_s: float = 0.1
    #: Obstacles the mission's map does not show, as (x, y, radius) circles: a route that
    #: would take the robot into one fails with NO_VALID_PATH where the robot stands.
    hidden: tuple[tuple[float, float, float], ...] = ()


class SimulatedRobot:
    """A kinematic robot behind the :class:`~adapters.protocol.Robot` interface."""

    def __init__(self, spec: SimRobotSpec, clock: Clock, faults: Sequence[Fault] = ()) -> None:
        self._spec = spec
        self._clock = clock
        self._faults = tuple(faults)
        self._x, self._y = spec.start
        self._hidden = spec.hidden
        self._battery = 1.0
        self._route: Route | None = None
        self._next = 0  # index of the waypoint being approached
        self._paused = False
        self._dead = False
        self._queue: asyncio.Queue[RobotUpdate] = asyncio.Queue()
        self._task: asyncio.Task[None] | None = None
        self._t0 = 0.0
        self._link_up = True
        self._stuck = False
        self._phase = [_PENDING] * len(self._faults)

    # -- Robot protocol ------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self._spec.name

    @property
    def position(self) -> tuple[float, float]:
        return self._x, self._y

    @property
    def home(self) -> tuple[float, float]:
        return self._spec.start

    def restore_home(self, home: tuple[float, float]) -> None:
        """Ignored: the simulated robot's home is its start."""

    def hide_obstacles(self, obstacles: tuple[tuple[float, float, float], ...]) -> None:
        """From now on, ``obstacles`` (x, y, radius) are the ones the map does not have (a
        fallen tree, a parked car) in place of the spec's: the robot stops short of one and
        fails its route with NO_VALID_PATH, as Nav2's planner would."""
        self._hidden = obstacles

    async def connect(self) -> None:
        if self._task is None:
            self._t0 = self._clock.now()
            self._task = asyncio.create_task(self._run(), name=f"sim:{self.name}")

    async def close(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    async def updates(self) -> AsyncIterator[RobotUpdate]:
        self._require_connected()
        while True:
            yield await self._queue.get()

    async def follow(self, route: Route) -> None:
        self._command("follow")
        if self._dead:
            raise CommandRejectedError(self.name, "follow", "battery", "the battery is flat")
        self._route, self._next, self._paused = route, 0, False

    async def pause(self) -> None:
        self._command("pause")
        self._paused = True

    async def resume(self) -> None:
        self._command("resume")
        self._paused = False

    async def cancel(self) -> None:
        self._command("cancel")
        self._route = None

    async def return_home(self, way: Sequence[Waypoint] = ()) -> None:
        self._command("return_home")
        home = Route(home_route_id(self.name), (*way, Waypoint(*self._spec.start)))
        self._route, self._next, self._paused = home, 0, False

    # -- internals -----------------------------------------------------------------------

    def _require_connected(self) -> None:
        if self._task is None:
            raise NotConnectedError(self.name, "not connected: call await connect() first")

    def _command(self, command: str) -> None:
        self._require_connected()
        if not self._link_up:
            raise CommandRejectedError(self.name, command, "no_link", "the link is down")

    def _emit(self, update: RobotUpdate) -> None:
        if self._link_up:
            self._queue.put_nowait(update)

    def _telemetry(self, now: float) -> Telemetry:
        moving = self._route is not None and not self._paused and not self._stuck and not self._dead
        return Telemetry(
            robot=self.name,
            at_s=now,
            x=self._x,
            y=self._y,
            battery=self._battery,
            moving=moving,
            armed=not self._dead,
            mode="mission" if self._route is not None else "hold",
            healthy=not self._dead,
        )

    def _apply_faults(self, now: float) -> None:
        """Start and end faults whose time has come (each fault starts and ends once)."""
        elapsed = now - self._t0
        for i, f in enumerate(self._faults):
            if self._phase[i] == _PENDING and elapsed >= f.at_s:
                if f.kind in (FaultKind.FAILED_LEG, FaultKind.NO_PATH) and self._route is None:
                    continue  # fails the next leg flown
                self._phase[i] = _ACTIVE
                self._start_fault(f, now)
            if self._phase[i] == _ACTIVE and f.duration_s is not None and elapsed >= f.at_s + f.duration_s:
                self._phase[i] = _OVER
                if f.kind is FaultKind.LINK_LOSS:
                    self._link_up = True
                    self._emit(LinkChanged(self.name, now, LinkState.UP))
                elif f.kind is FaultKind.STUCK:
                    self._stuck = False

    def _start_fault(self, fault: Fault, now: float) -> None:
        if fault.kind is FaultKind.LINK_LOSS:
            self._link_up = False
            self._route = None  # holds where it is, as a lost-link failsafe would
        elif fault.kind is FaultKind.STUCK:
            self._stuck = True
        elif fault.kind is FaultKind.FLAT_BATTERY:
            self._battery = 0.0
        elif fault.kind is FaultKind.FAILED_LEG and self._route is not None:
            route, self._route = self._route, None
            self._emit(RouteFailed(self.name, route.id, now, "a leg of the route failed", "leg_failed"))
        elif fault.kind is FaultKind.NO_PATH and self._route is not None:
            self._no_path(now)

    def _no_path(self, now: float) -> None:
        route, self._route = self._route, None
        assert route is not None
        why = f"no valid path on from ({self._x:.1f}, {self._y:.1f})"
        self._emit(RouteFailed(self.name, route.id, now, why, "NO_VALID_PATH"))

    def _blocked(self, x: float, y: float) -> bool:
        """Whether the way from where the robot is to ``(x, y)`` meets a hidden obstacle
        (however far one step of the simulation takes it)."""
        ax, ay = self._x, self._y
        dx, dy = x - ax, y - ay
        n2 = dx * dx + dy * dy
        for hx, hy, hr in self._hidden:
            t = min(max(((hx - ax) * dx + (hy - ay) * dy) / n2, 0.0), 1.0) if n2 > 0 else 0.0
            if math.hypot(ax + t * dx - hx, ay + t * dy - hy) < hr:
                return True
        return False

    def _move(self, dt: float, now: float) -> None:
        route = self._route
        if route is None or self._paused or self._stuck or self._dead:
            return
        speed = route.speed or self._spec.speed
        budget = speed * dt
        travelled = 0.0
        while budget > 0 and self._next < len(route.waypoints):
            w = route.waypoints[self._next]
            d = math.hypot(w.x - self._x, w.y - self._y)
            if d <= budget:
                if self._blocked(w.x, w.y):
                    self._no_path(now)
                    return
                self._x, self._y = w.x, w.y
                budget -= d
                travelled += d
                self._next += 1
                if w.target is not None:
                    self._emit(TargetReached(self.name, route.id, w.target, now))
            else:
                x = self._x + (w.x - self._x) * budget / d
                y = self._y + (w.y - self._y) * budget / d
                if self._blocked(x, y):
                    self._no_path(now)
                    return
                self._x, self._y = x, y
                travelled += budget
                budget = 0.0
        self._battery = max(0.0, self._battery - travelled * self._spec.battery_per_m)
        if self._next >= len(route.waypoints):
            self._route = None
            self._emit(RouteCompleted(self.name, route.id, now))

    async def _run(self) -> None:
        last = self._clock.now()
        next_report = last
        while True:
            await self._clock.sleep(self._spec.tick_s)
            now = self._clock.now()
            self._apply_faults(now)
            self._move(now - last, now)
            self._battery = max(0.0, self._battery - (now - last) * self._spec.battery_per_s)
            if self._battery <= 0.0 and not self._dead:
                self._dead = True
                if self._route is not None:
                    route, self._route = self._route, None
                    self._emit(RouteFailed(self.name, route.id, now, "the battery is flat", "battery"))
            last = now
            if now >= next_report:
                self._emit(self._telemetry(now))
                next_report = now + self._spec.telemetry_period_s
