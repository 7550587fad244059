"""The robot interface every adapter implements."""

from __future__ import annotations

from collections.abc import AsyncIterator, Sequence
from typing import Protocol, runtime_checkable

from .types import RobotUpdate, Route, Waypoint


@runtime_checkable
class Robot(Protocol):
    """One robot as the daemon sees it.

    Constructing an adapter does no I/O; ``connect()`` does. ``updates()`` streams
    telemetry, per-target progress, route outcomes and link changes until ``close()``.
    Commands return once the robot has accepted them and raise
    :class:`~adapters.errors.CommandRejectedError` when it refuses.

    ``home`` is where ``return_home`` takes the robot, in the planning frame (None until the
    robot has told it); ``return_home(way)`` goes there by way of ``way``'s points first (the
    daemon's way around the areas blocked for it), then as the robot's own return home does.
    ``restore_home(home)`` gives back the home the robot had before the daemon restarted;
    an adapter whose robot keeps its own home (a configured one, an autopilot's) ignores it.
    """

    @property
    def name(self) -> str: ...

    @property
    def home(self) -> tuple[float, float] | None: ...

    def restore_home(self, home: tuple[float, float]) -> None: ...

    async def connect(self) -> None: ...

    async def close(self) -> None: ...

    def updates(self) -> AsyncIterator[RobotUpdate]: ...

    async def follow(self, route: Route) -> None: ...

    async def pause(self) -> None: ...

    async def resume(self) -> None: ...

    async def cancel(self) -> None: ...

    async def return_home(self, way: Sequence[Waypoint] = ()) -> None: ...
