"""Services: long-lived parts that own their tasks, and a supervisor that starts and stops them.

Lifecycle: ``start()`` runs ``on_start()`` (which may spawn owned tasks); ``stop()`` cancels
and awaits every owned task, then runs ``on_stop()``. A :class:`Supervisor` starts its
children in order and stops them in reverse order. A crashed owned task is logged and
reported to ``on_crash`` (by default: ask the owner's supervisor to stop everything).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Coroutine, Sequence
from types import TracebackType
from typing import Any, Self

import structlog

log = structlog.get_logger("choral")


class Service:
    """A component with a start/stop lifecycle that owns its background tasks."""

    name = "service"

    def __init__(self) -> None:
        self._tasks: set[asyncio.Task[Any]] = set()
        self._started = False
        self._crashed: asyncio.Future[BaseException] | None = None

    @property
    def started(self) -> bool:
        return self._started

    async def start(self) -> None:
        if self._started:
            return
        self._crashed = asyncio.get_running_loop().create_future()
        await self.on_start()
        self._started = True
        log.debug("service_started", service=self.name)

    async def stop(self) -> None:
        if not self._started:
            return
        self._started = False
        tasks, self._tasks = list(self._tasks), set()
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                try:
                    await t
                except Exception as e:  # already reported when it crashed
                    log.debug("task_error_on_stop", service=self.name, task=t.get_name(), error=str(e))
        await self.on_stop()
        log.debug("service_stopped", service=self.name)

    async def on_start(self) -> None:
        """Set up; spawn owned tasks with :meth:`spawn`."""

    async def on_stop(self) -> None:
        """Tear down what ``on_start`` set up (owned tasks are already stopped)."""

    def spawn(self, coro: Coroutine[Any, Any, Any], name: str) -> asyncio.Task[Any]:
        """Run ``coro`` as a task this service owns: cancelled and awaited by ``stop()``."""
        task = asyncio.create_task(coro, name=f"{self.name}:{name}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task[Any]) -> None:
        self._tasks.discard(task)
        if task.cancelled():
            return
        exc = task.exception()
        if exc is not None:
            log.error("task_crashed", service=self.name, task=task.get_name(), error=repr(exc), exc_info=exc)
            self.on_crash(exc)

    def on_crash(self, exc: BaseException) -> None:
        if self._crashed is not None and not self._crashed.done():
            self._crashed.set_result(exc)

    async def wait_crashed(self) -> BaseException:
        """Wait until an owned task crashes; returns its exception."""
        assert self._crashed is not None, "start() the service first"
        return await self._crashed

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.stop()


class Supervisor(Service):
    """Starts children in order, stops them in reverse order."""

    name = "supervisor"

    def __init__(self, children: Sequence[Service]) -> None:
        super().__init__()
        self.children = list(children)

    async def on_start(self) -> None:
        started: list[Service] = []
        try:
            for child in self.children:
                await child.start()
                started.append(child)
        except BaseException:
            for child in reversed(started):
                await child.stop()
            raise

    async def on_stop(self) -> None:
        for child in reversed(self.children):
            try:
                await child.stop()
            except Exception as e:
                log.error("service_stop_failed", service=child.name, error=repr(e))

    async def wait_any_crashed(self) -> tuple[Service, BaseException]:
        """Wait until any child (or the supervisor itself) reports a crashed task."""
        waiters = {asyncio.ensure_future(c.wait_crashed()): c for c in [self, *self.children]}
        try:
            done, _ = await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
            first = done.pop()
            return waiters[first], first.result()
        finally:
            for w in waiters:
                w.cancel()
            await asyncio.gather(*waiters, return_exceptions=True)
