"""Checking a mission before it is acknowledged: its map loads and its targets can be inspected.

A mission that cannot run is refused at ``submit`` with its reason, instead of being
acknowledged and failing a moment later. Loading a big map takes a while, so the check runs
in a thread of its own with a time limit; a daemon thread, so that a map that hangs (a slow
network file system) neither holds the command socket nor keeps the daemon from exiting.
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
from collections.abc import Callable
from typing import Any, TypeVar

from planners.errors import PlanningError

from .mission.spec import MissionSpec
from .mission.world import World, load_grid, world_on

T = TypeVar("T")

#: Seconds a mission's world may take to load at submit.
WORLD_TIMEOUT_S = 60.0


class WorldProblem(Exception):
    """The mission's map or targets cannot be used; the message says which and why."""


def check_world(spec: MissionSpec, source: str = "mission") -> World:
    """The mission's world, loaded as the mission will load it; :class:`WorldProblem` if it cannot be."""
    try:
        grid = load_grid(spec)
    except PlanningError as e:
        raise WorldProblem(f"{source}: map: {e}") from None
    except (OSError, ValueError, MemoryError) as e:
        raise WorldProblem(f"{source}: map {spec.map}: cannot be loaded: {e}") from None
    ny, nx = grid.labels.shape
    x0, y0 = float(grid.origin[0]), float(grid.origin[1])
    x1, y1 = x0 + nx * grid.resolution, y0 + ny * grid.resolution
    for i, (x, y) in enumerate(spec.extra_targets):
        if not bool(grid.cells_of((x, y))[2]):
            raise WorldProblem(
                f"{source}: targets[{i}]: [{x:g}, {y:g}] lies outside the map "
                f"(x in {x0:g}..{x1:g}, y in {y0:g}..{y1:g} m)"
            )
    try:
        world = world_on(grid, spec)
    except PlanningError as e:
        raise WorldProblem(f"{source}: the mission's targets cannot be found on its map: {e}") from None
    extra = world.targets[len(world.targets) - len(spec.extra_targets) :]
    for i, target in enumerate(extra):
        if target.inspect_xy is None:
            x, y = target.xy
            raise WorldProblem(
                f"{source}: targets[{i}]: no point near [{x:g}, {y:g}] keeps the safety distance "
                f"{spec.safety_distance:g} m"
            )
    return world


async def in_thread(fn: Callable[..., T], *args: Any, timeout_s: float) -> T:
    """``fn(*args)`` in a daemon thread of its own; TimeoutError after ``timeout_s`` (it runs on)."""
    loop = asyncio.get_running_loop()
    future: asyncio.Future[T] = loop.create_future()

    def settle(result: T | None, error: BaseException | None) -> None:
        if future.done():
            return
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(result)  # type: ignore[arg-type]

    def run() -> None:
        result: T | None = None
        error: BaseException | None = None
        try:
            result = fn(*args)
        except BaseException as e:
            error = e
        with contextlib.suppress(RuntimeError):  # the loop has closed meanwhile: nobody waits
            loop.call_soon_threadsafe(settle, result, error)

    threading.Thread(target=run, name=f"check:{getattr(fn, '__name__', 'fn')}", daemon=True).start()
    async with asyncio.timeout(timeout_s):
        return await asyncio.shield(future)
