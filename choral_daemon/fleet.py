"""The fleet: every robot adapter, connected in the background, read, and restarted with a rate limit.

Starting the fleet connects nobody in the foreground: each robot gets a task that connects
it, reads its updates, and connects it again when it cannot be reached (every
``reconnect_s`` seconds, for ever) or when its adapter crashed (with a rate limit, then it
gives up loudly). A robot that cannot be reached is reported with ``LinkChanged(LOST)``
and a reason, so the mission plans without it until it appears.
"""

from __future__ import annotations

import asyncio
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import structlog

from adapters.protocol import Robot
from adapters.types import LinkChanged, LinkState, RobotUpdate, Telemetry
from planners.team import RobotSpec

from .service import Service

log = structlog.get_logger("choral.fleet")


@dataclass(frozen=True, slots=True)
class RestartPolicy:
    """Restart a crashed adapter at most ``max_restarts`` times per ``window_s`` wall seconds."""

    max_restarts: int = 5
    window_s: float = 60.0
    backoff_s: float = 0.5


@dataclass(frozen=True, slots=True)
class FleetMember:
    adapter: Robot
    spec: RobotSpec


class Fleet(Service):
    """Owns the robot adapters; forwards every update to its subscribers and keeps the last telemetry."""

    name = "fleet"

    def __init__(
        self,
        members: Sequence[FleetMember],
        *,
        restart: RestartPolicy = RestartPolicy(),
        reconnect_s: float = 5.0,
    ) -> None:
        super().__init__()
        self.members = {m.spec.name: m for m in members}
        self.restart = restart
        self.reconnect_s = reconnect_s
        self.last: dict[str, Telemetry] = {}
        self.connected: set[str] = set()
        self.unreachable: dict[str, str] = {}  # robot -> why it cannot be reached now
        self.gave_up: set[str] = set()
        self._sinks: list[Callable[[RobotUpdate], None]] = []

    def subscribe(self, sink: Callable[[RobotUpdate], None]) -> Callable[[], None]:
        """Call ``sink`` with every robot update; returns the unsubscribe function."""
        self._sinks.append(sink)
        return lambda: self._sinks.remove(sink) if sink in self._sinks else None

    def adapter(self, name: str) -> Robot:
        return self.members[name].adapter

    async def on_start(self) -> None:
        for name in self.members:
            self.spawn(self._serve(name), f"robot:{name}")

    async def on_stop(self) -> None:
        for m in reversed(list(self.members.values())):
            try:
                await m.adapter.close()
            except Exception as e:
                log.error("adapter_close_failed", robot=m.spec.name, error=repr(e))
        self.connected.clear()

    def _deliver(self, update: RobotUpdate) -> None:
        if isinstance(update, Telemetry):
            self.last[update.robot] = update
        for sink in list(self._sinks):
            sink(update)

    async def _connect(self, name: str) -> None:
        """Connect ``name``, trying again every ``reconnect_s`` seconds until it answers."""
        adapter = self.members[name].adapter
        reported = False
        while True:
            try:
                await adapter.connect()
            except asyncio.CancelledError:
                raise
            except Exception as e:
                if not reported:  # say so once per outage, not on every attempt
                    reported = True
                    why = self.unreachable[name] = f"cannot be reached: {e}"
                    log.warning("robot_unreachable", robot=name, error=str(e), retry_s=self.reconnect_s)
                    self._deliver(LinkChanged(name, 0.0, LinkState.LOST, why))
                await asyncio.sleep(self.reconnect_s)
                continue
            self.connected.add(name)
            self.unreachable.pop(name, None)
            if reported:
                log.info("robot_reached", robot=name)
            return

    async def _serve(self, name: str) -> None:
        adapter = self.members[name].adapter
        crashes: deque[float] = deque()
        while True:
            await self._connect(name)
            try:
                async for update in adapter.updates():
                    self._deliver(update)
                return
            except asyncio.CancelledError:
                raise
            except Exception as e:
                self.connected.discard(name)
                now = time.monotonic()
                crashes.append(now)
                while crashes and crashes[0] < now - self.restart.window_s:
                    crashes.popleft()
                if len(crashes) > self.restart.max_restarts:
                    log.error("adapter_gave_up", robot=name, restarts=len(crashes) - 1, error=repr(e))
                    self.gave_up.add(name)
                    self._deliver(LinkChanged(name, 0.0, LinkState.LOST, f"its adapter kept failing: {e!r}"))
                    return
                log.warning("adapter_crashed", robot=name, error=repr(e), restart=len(crashes))
                await asyncio.sleep(self.restart.backoff_s * len(crashes))
                try:
                    await adapter.close()
                except Exception as e2:
                    log.error("adapter_close_failed", robot=name, error=repr(e2))
