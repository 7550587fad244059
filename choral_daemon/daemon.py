"""The daemon: journal, fleet, the current mission, and their supervisor."""

from __future__ import annotations

import asyncio
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import Any

import structlog

from adapters.clock import Clock, ScaledClock
from adapters.protocol import Robot
from adapters.sim import SimRobotSpec, SimulatedRobot

from .config import DaemonConfig, RobotConfig, mission_from_dict
from .fleet import Fleet, FleetMember
from .journal import EventRecord, Journal
from .locks import PidLock
from .mission import CommandError, MissionPhase, MissionRunner, MissionSpec
from .mission.planning import warm_up
from .mission_check import WORLD_TIMEOUT_S, WorldProblem, check_world, in_thread
from .planning_worker import PlanWorker
from .service import Service

log = structlog.get_logger("choral.daemon")


def make_adapters(
    robots: Sequence[RobotConfig], clock: Clock, default_start: tuple[float, float]
) -> list[Robot]:
    """One adapter per robot; drones on one MAVSDK URL share its hub, ground robots with the
    same Zenoh endpoints share one session. Nothing is connected here."""
    hubs: dict[str, Any] = {}
    sessions: dict[tuple[tuple[str, ...], tuple[str, ...]], Any] = {}
    out: list[Robot] = []
    for robot in robots:
        if robot.adapter == "sim":
            start = robot.spec.start or default_start
            spec = SimRobotSpec(name=robot.spec.name, start=start, speed=robot.spec.speed)
            out.append(SimulatedRobot(spec, clock, robot.faults))
        elif robot.adapter == "mavsdk":
            from adapters.mavsdk_drone import MavsdkDrone, MavsdkHub

            link = robot.link
            if link.speed is None:  # fly at the speed the plan assumes
                link = replace(link, speed=robot.spec.speed)
            hub = hubs.setdefault(link.url, MavsdkHub(link.url))
            out.append(MavsdkDrone(link, clock, hub))
        elif robot.adapter == "zenoh":
            from adapters.zenoh_ground import ZenohGroundRobot, ZenohSession

            link = robot.link
            key = (tuple(link.connect), tuple(link.listen))
            session = sessions.setdefault(key, ZenohSession(connect=link.connect, listen=link.listen))
            out.append(ZenohGroundRobot(link, clock, session))
        else:
            raise ValueError(f"robot {robot.spec.name}: unknown adapter {robot.adapter!r}")
    return out


class Daemon(Service):
    """Owns the journal, the fleet and the mission runner; the command surface for operators."""

    name = "daemon"

    def __init__(
        self,
        config: DaemonConfig,
        *,
        clock: Clock | None = None,
        adapters: Sequence[Robot] | None = None,
        default_start: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        super().__init__()
        self.config = config
        self.clock = clock or ScaledClock(config.time_scale)
        self.journal = Journal(config.state_dir / "journal.sqlite3")
        self.state_lock = PidLock(config.state_dir / "daemon.lock", f"state directory {config.state_dir}")
        if adapters is None:
            adapters = make_adapters(config.robots, self.clock, default_start)
        members = [FleetMember(a, r.spec) for a, r in zip(adapters, config.robots, strict=True)]
        self.fleet = Fleet(members, reconnect_s=config.policy.reconnect_s)
        self.mission: MissionRunner | None = None
        self.planner = PlanWorker(second_solve=config.second_solve)
        self.recording: str | None = None  # the MCAP file the mission is recorded to (set by the view)
        self._subscribers: list[Callable[[EventRecord], None]] = []

    # -- lifecycle -------------------------------------------------------------------------

    async def on_start(self) -> None:
        self.state_lock.acquire()  # one daemon per journal: a second one refuses, naming the first
        try:
            self.journal.open()
        except BaseException:
            self.state_lock.release()
            raise
        # The planning worker's warm-up runs in its own process while this one warms up.
        await asyncio.gather(self.planner.start(), asyncio.to_thread(warm_up))
        await self.fleet.start()
        latest = self.journal.latest_mission()
        if latest is not None:
            # A mission that was acknowledged, even one that had not started, goes on; one
            # that has ended is there for status and events.
            spec = mission_from_dict(latest.spec, f"journal mission {latest.id}")
            if not MissionPhase(latest.phase).terminal:
                log.info("mission_resuming", mission=spec.name, phase=latest.phase, at_s=latest.at_s)
            await self._start_mission(latest.id, spec, offset=latest.at_s)

    async def on_stop(self) -> None:
        if self.mission is not None:
            await self.mission.stop()
        await self.fleet.stop()
        await self.planner.stop()
        self.journal.close()
        self.state_lock.release()

    # -- events ----------------------------------------------------------------------------

    def subscribe(self, sink: Callable[[EventRecord], None]) -> Callable[[], None]:
        self._subscribers.append(sink)
        return lambda: self._subscribers.remove(sink) if sink in self._subscribers else None

    def _publish(self, record: EventRecord) -> None:
        for sink in list(self._subscribers):
            try:
                sink(record)
            except Exception:  # a broken subscriber (a closed stream) must not break the mission
                log.exception("subscriber_dropped", event=record.type)
                if sink in self._subscribers:
                    self._subscribers.remove(sink)

    # -- missions --------------------------------------------------------------------------

    async def _start_mission(self, mission_id: int, spec: MissionSpec, *, offset: float) -> None:
        runner = MissionRunner(
            mission_id=mission_id,
            spec=spec,
            fleet=self.fleet,
            journal=self.journal,
            clock=self.clock,
            policy=self.config.policy,
            publish=self._publish,
            planner=self.planner.compute,
            time_offset=offset,
        )
        await runner.start()
        self.mission = runner

    def check_submittable(self, spec: MissionSpec, source: str | None = None) -> None:
        """:class:`CommandError` when ``spec`` (from ``source``) cannot be submitted now (cheap)."""
        if self.mission is not None and not self.mission.phase.terminal:
            raise CommandError(f"submit: mission {self.mission.spec.name!r} is still running; abort it first")
        unknown = [n for n in spec.robots if n not in self.fleet.members]
        if unknown:
            where = f"{source}: robots: " if source else ""
            why = f"the mission names robots this daemon does not have: {unknown}"
            raise CommandError(f"submit: {where}{why}")

    async def check_mission(
        self, spec: MissionSpec, *, source: str = "mission", timeout_s: float = WORLD_TIMEOUT_S
    ) -> None:
        """Load the mission's world (its map and targets) as it would run: :class:`CommandError`
        with the reason when it cannot. Off the event loop, in a thread of its own (a map that
        takes too long is given up on, not waited for), and bounded by ``timeout_s``."""
        try:
            await in_thread(check_world, spec, source, timeout_s=timeout_s)
        except WorldProblem as e:
            raise CommandError(f"submit: {e}") from None
        except TimeoutError:
            raise CommandError(
                f"submit: the mission's map did not load within {timeout_s:g} s; nothing was started"
            ) from None

    async def submit(self, spec: MissionSpec) -> int:
        """Start a new mission; refused while another is running."""
        self.check_submittable(spec)
        if self.mission is not None:
            await self.mission.stop()
        mission_id = self.journal.create_mission(spec.name, spec.to_dict(), MissionPhase.IDLE.value)
        await self._start_mission(mission_id, spec, offset=0.0)
        return mission_id

    def running(self, command: str) -> MissionRunner:
        if self.mission is None:
            raise CommandError(f"{command}: no mission has been submitted")
        return self.mission

    def status(self) -> dict[str, Any]:
        return {**self._report(), "recording": self.recording}

    def _report(self) -> dict[str, Any]:
        if self.mission is None:
            return {
                "schema": "choral.report/1",
                "mission": None,
                "phase": MissionPhase.IDLE.value,
                "outcome": None,
                "targets": [],
                "robots": [
                    {"name": n, "platform": m.spec.platform.value, "final_state": self._robot_state(n)}
                    for n, m in self.fleet.members.items()
                ],
                "replans": [],
                "phases": [],
                "survey": None,
            }
        return self.mission.report()

    def _robot_state(self, name: str) -> str:
        if name in self.fleet.unreachable:
            return self.fleet.unreachable[name]
        return "idle" if name in self.fleet.connected else "connecting"

    def events(self, after: int = 0) -> list[EventRecord]:
        if self.mission is None:
            return []
        return self.journal.events(self.mission.mission_id, after)
