"""Ground robots running Nav2, reached over Zenoh through zenoh-bridge-ros2dds.

A :class:`ZenohGroundRobot` is one robot behind the :class:`~adapters.protocol.Robot`
interface. It follows a route with Nav2's ``navigate_through_poses`` action and reports
from the robot's topics, all under the robot's namespace as the bridge maps them
(``/ugv1`` + ``/odom`` -> ``ugv1/odom``):

- telemetry from ``NS/odom`` (nav_msgs/Odometry, taken to be in the planning frame) and
  ``NS/battery_state`` (sensor_msgs/BatteryState) when the robot publishes it;
- per-target progress from the action's feedback (``number_of_poses_remaining``);
- the route's outcome from ``get_result``: SUCCEEDED completes it, ABORTED (or a CANCELED
  we did not ask for) fails it with the status name as the code. How the outcomes of replaced
  and cancelled goals are told apart, whatever order the replies come in, is set out in
  :class:`ZenohGroundRobot`;
- the link from odometry: no message for ``link_timeout_s`` wall seconds is a lost link.

Robots that reach the same endpoints share one :class:`ZenohSession`: a Zenoh peer with
scouting off that connects (and optionally listens) only where it is told. Zenoh calls back
on its own network threads; every callback hands its payload to the event loop and nothing
else. (The callbacks are not "indirect": Zenoh would otherwise run each handler on a Python
thread of its own, and an unclosed session would then keep the interpreter from exiting.)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import uuid
from collections.abc import AsyncIterator, Callable, Coroutine, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

from .clock import Clock
from .errors import CommandRejectedError, NotConnectedError
from .ros_messages import (
    NAV2_ERRORS,
    CancelCode,
    GoalStatus,
    NavGoal,
    Pose2D,
    action_keys,
    codec,
    ros_key,
)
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
from .zenoh_config import ZenohGroundConfig, check_endpoint

log = logging.getLogger(__name__)

MOVING_SPEED = 0.05  # m/s (or rad/s) above which odometry's twist counts as moving


class ZenohQueryError(Exception):
    """A queryable answered with an error reply."""


class ZenohSession:
    """One Zenoh peer session, shared by the robots that reach the same endpoints.

    Constructing it does no I/O. The first :meth:`acquire` opens the session in an executor
    (opening blocks while Zenoh tries the endpoints); the last :meth:`release` closes it.
    Multicast and gossip scouting are off, so it talks only to the endpoints it is given.
    """

    def __init__(self, connect: Sequence[str] = (), listen: Sequence[str] = ()) -> None:
        self.connect = tuple(check_endpoint(e) for e in connect)
        self.listen = tuple(check_endpoint(e) for e in listen)
        self._session: Any = None
        self._users = 0
        self._lock = asyncio.Lock()

    @property
    def endpoints(self) -> tuple[tuple[str, ...], tuple[str, ...]]:
        return self.connect, self.listen

    @property
    def is_open(self) -> bool:
        return self._session is not None

    def zenoh_config(self) -> Any:
        import json

        import zenoh

        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        # Keep retrying a robot that is not up yet, but not so slowly that it looks lost.
        config.insert_json5(
            "connect/retry", "{period_init_ms: 250, period_max_ms: 2000, period_increase_factor: 2}"
        )
        return config

    async def acquire(self) -> None:
        async with self._lock:
            if self._session is None:
                import zenoh

                config = self.zenoh_config()
                self._session = await asyncio.get_running_loop().run_in_executor(None, zenoh.open, config)
            self._users += 1

    async def release(self) -> None:
        async with self._lock:
            if self._users == 0:
                return
            self._users -= 1
            if self._users == 0 and self._session is not None:
                session, self._session = self._session, None
                await asyncio.get_running_loop().run_in_executor(None, session.close)

    @property
    def session(self) -> Any:
        if self._session is None:
            raise RuntimeError("the Zenoh session is not open: await acquire() first")
        return self._session

    def subscribe(self, key: str, handler: Callable[[bytes], None]) -> Any:
        """Declare a subscriber whose payloads reach ``handler`` on the running event loop."""
        import zenoh

        loop = asyncio.get_running_loop()

        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody is listening
                loop.call_soon_threadsafe(handler, data)

        return self.session.declare_subscriber(key, zenoh.handlers.Callback(on_sample, indirect=False))

    async def undeclare(self, declared: Iterable[Any]) -> None:
        """Undeclare subscribers or queryables (off the event loop: undeclaring waits for callbacks)."""
        items = list(declared)
        if not items or self._session is None:
            return

        def undeclare_all() -> None:
            for item in items:
                item.undeclare()

        await asyncio.get_running_loop().run_in_executor(None, undeclare_all)

    async def query(self, key: str, payload: bytes, timeout_s: float) -> bytes | None:
        """The first reply's payload, or None when nothing answered within ``timeout_s`` wall seconds.

        Raises :class:`ZenohQueryError` when the queryable replies with an error.
        """
        import zenoh

        loop = asyncio.get_running_loop()
        done: asyncio.Future[bytes | None] = loop.create_future()

        def settle(value: bytes | None, error: bytes | None = None) -> None:
            if done.done():
                return
            if error is not None:
                done.set_exception(ZenohQueryError(error.decode(errors="replace")))
            else:
                done.set_result(value)

        def on_reply(reply: zenoh.Reply) -> None:
            ok = reply.ok
            with contextlib.suppress(RuntimeError):
                if ok is not None:
                    loop.call_soon_threadsafe(settle, ok.payload.to_bytes())
                else:
                    err = reply.err
                    message = b"error" if err is None else err.payload.to_bytes()
                    # Zenoh ends an unanswered query with an error reply that says "Timeout".
                    loop.call_soon_threadsafe(settle, None, None if message == b"Timeout" else message)

        def on_final() -> None:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(settle, None)

        try:
            self.session.get(
                key,
                zenoh.handlers.Callback(on_reply, on_final, indirect=False),
                payload=payload,
                timeout=timeout_s,
                consolidation=zenoh.ConsolidationMode.NONE,  # deliver the reply as it comes
            )
        except zenoh.ZError as e:
            raise ZenohQueryError(f"query {key} failed: {e}") from None
        try:
            async with asyncio.timeout(timeout_s + 1.0):
                return await done
        except TimeoutError:
            return None


def shared_sessions(configs: Iterable[ZenohGroundConfig]) -> dict[str, ZenohSession]:
    """Robot name -> session, one session per distinct set of endpoints."""
    by_endpoints: dict[tuple[tuple[str, ...], tuple[str, ...]], ZenohSession] = {}
    out: dict[str, ZenohSession] = {}
    for c in configs:
        key = (tuple(sorted(c.connect)), tuple(sorted(c.listen)))
        if key not in by_endpoints:
            by_endpoints[key] = ZenohSession(c.connect, c.listen)
        out[c.name] = by_endpoints[key]
    return out


@dataclass(eq=False, slots=True)
class _Run:
    """A route being followed; ``leg`` is the goal the robot was last seen to accept for it."""

    route: Route
    leg: _Leg | None = None
    paused: bool = False
    over: bool = False  # completed or failed, and reported so
    reported: set[int] = field(default_factory=set)

    def remaining(self) -> tuple[Waypoint, ...]:
        if self.leg is None:
            return self.route.waypoints
        return self.leg.waypoints[self.leg.passed :]


@dataclass(eq=False, slots=True)
class _Leg:
    """One NavigateThroughPoses goal sent for a run (a resumed run sends another)."""

    goal_id: bytes
    run: _Run
    waypoints: tuple[Waypoint, ...]
    passed: int = 0  # waypoints of this goal reached so far
    accepted: bool = False
    early: int = 0  # waypoints passed by feedback that came before the goal's accept reply
    cancel_requested: bool = False
    ended: bool = False  # its outcome has been taken
    held: tuple[GoalStatus, str, int] | None = None  # an outcome waiting for a command in flight


class ZenohGroundRobot:
    """A Nav2 ground robot over Zenoh, behind the :class:`~adapters.protocol.Robot` interface.

    Goals, outcomes and orderings. A route is one goal (and one more per resume). A new route
    replaces the goal the robot is following: Nav2 accepts the new goal, replies, and only then
    (on its next behaviour-tree tick) aborts the old one. Over the bridge the old goal's
    ``get_result`` reply and the new goal's ``send_goal`` reply are separate queries and may
    arrive in either order, and feedback may overtake either. So:

    - while a command that may change what an outcome means is in flight (a ``send_goal`` that
      replaces the current goal, a ``cancel_goal``), the current goal's outcome is held, and
      judged once the command's reply says whether the goal is still the one followed;
    - every goal's progress and success are reported under the route it was sent for, whenever
      they come (a target passed is a target passed; a goal that succeeded just before its
      replacement reached the robot completes its own route);
    - a failure is reported only for the route being followed. A goal that was replaced or
      cancelled ends (ABORTED for a preemption, CANCELED for a cancel) without a report: the
      daemon replaced or cancelled it itself, and a ``RouteFailed`` would read as a fault;
    - a cancel answered ERROR_UNKNOWN_GOAL_ID or ERROR_GOAL_TERMINATED finds the goal already
      over: ``pause()`` and ``cancel()`` succeed, and the goal's own result, when it comes,
      still says how it ended (SUCCEEDED completes the route, ABORTED fails a paused route,
      CANCELED or UNKNOWN leaves it paused for ``resume()``). ERROR_REJECTED raises
      :class:`CommandRejectedError` with that code and the robot carries on.
    """

    def __init__(self, config: ZenohGroundConfig, clock: Clock, session: ZenohSession) -> None:
        self._config = config
        self._clock = clock
        self._zenoh = session
        self._keys = action_keys(config.namespace)
        self._odom_key = ros_key(config.namespace, "odom")
        self._battery_key = ros_key(config.namespace, "battery_state")
        self._queue: asyncio.Queue[RobotUpdate | None] = asyncio.Queue()
        self._declared: list[Any] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._connected = False
        self._acquired = False
        self._link: LinkState | None = None  # None until the first odometry
        self._last_odom = 0.0  # loop time (wall)
        self._first_odom: asyncio.Event | None = None
        self._pose: Pose2D | None = None
        self._moving = False
        self._battery = 1.0  # until the robot reports one
        self._home = config.home
        self._next_telemetry = -math.inf
        self._run: _Run | None = None
        self._legs: dict[bytes, _Leg] = {}  # goals sent whose outcome may still come
        self._in_flight = 0  # commands in flight that hold the current goal's outcome

    # -- Robot protocol ------------------------------------------------------------------

    @property
    def name(self) -> str:
        return self._config.name

    @property
    def config(self) -> ZenohGroundConfig:
        return self._config

    @property
    def link(self) -> LinkState | None:
        """The link as last judged from odometry; None before the first message."""
        return self._link

    async def connect(self) -> None:
        """Join the Zenoh network and wait (up to ``connect_timeout_s``) for the first odometry.

        A robot that stays silent is reported with ``LinkChanged(LOST)``; connect() still
        returns, and commands are refused with code ``no_link`` until it reports.
        """
        if self._connected:
            return
        loop = asyncio.get_running_loop()
        self._first_odom = asyncio.Event()
        # Building the typestore imports rosbags and takes a fraction of a second: not on the loop.
        await loop.run_in_executor(None, codec, self._config.distro)
        await self._zenoh.acquire()
        self._acquired = True
        try:
            self._declared = [
                self._zenoh.subscribe(self._odom_key, self._on_odometry),
                self._zenoh.subscribe(self._battery_key, self._on_battery),
                self._zenoh.subscribe(self._keys.feedback, self._on_feedback),
            ]
            self._last_odom = loop.time()
            self._connected = True
            self._spawn(self._watch_link(), "link")
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(self._config.connect_timeout_s):
                    await self._first_odom.wait()
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        self._connected = False
        tasks, self._tasks = self._tasks, set()
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._legs.clear()
        declared, self._declared = self._declared, []
        await self._zenoh.undeclare(declared)
        if self._acquired:
            self._acquired = False
            await self._zenoh.release()
            self._queue.put_nowait(None)  # ends updates()

    async def updates(self) -> AsyncIterator[RobotUpdate]:
        self._require_connected()
        while True:
            update = await self._queue.get()
            if update is None:
                return
            yield update

    async def follow(self, route: Route) -> None:
        """Send ``route`` as a goal; it replaces (preempts) the goal the robot is following."""
        self._command("follow")
        if not route.waypoints:
            raise CommandRejectedError(self.name, "follow", "empty", "the route has no waypoints")
        await self._drive(route, "follow")

    async def _drive(self, route: Route, command: str) -> None:
        run = _Run(route)
        with self._holding():
            leg = await self._send_goal(run, route.waypoints, command)
            self._install(leg)

    async def pause(self) -> None:
        """Cancel the goal and keep what is left of the route for :meth:`resume`."""
        self._command("pause")
        run = self._run
        if run is None or run.paused:
            return
        with self._holding():
            if run.leg is not None:
                await self._cancel_goal(run.leg, "pause")
            run.paused = True

    async def resume(self) -> None:
        self._command("resume")
        run = self._run
        if run is None or not run.paused:
            return
        remaining = run.remaining()
        if not remaining:
            self._complete(run)
            return
        with self._holding():
            leg = await self._send_goal(run, remaining, "resume")
            run.paused = False
            self._install(leg)

    async def cancel(self) -> None:
        """Cancel the goal and forget the route: nothing more is reported for it but targets it
        had reached and its success, if the goal turns out to have ended so before the cancel.

        Goals sent earlier whose end has not been heard are cancelled too, in the background:
        one may still be driving the robot (Nav2 keeps the old goal when it turns a preemption
        down, and a goal whose accept reply was lost may have reached it).
        """
        self._command("cancel")
        run = self._run
        for leg in list(self._legs.values()):
            if leg.accepted and not leg.ended and (run is None or leg is not run.leg):
                self._spawn(self._cancel_quietly(leg.goal_id), f"cancel:{leg.goal_id.hex()[:8]}")
        if run is None:
            return
        with self._holding():
            if run.leg is not None and not run.paused:
                await self._cancel_goal(run.leg, "cancel")  # refused: the route goes on
            if self._run is run:
                self._run = None

    @property
    def home(self) -> tuple[float, float] | None:
        """The configured home, else the one restored, else the first position the robot
        reported."""
        return self._home

    def restore_home(self, home: tuple[float, float]) -> None:
        """Take ``home`` (the mission's, journaled) over the first position the robot reported
        since the daemon started; a configured home is kept."""
        if self._config.home is None:
            self._home = home

    async def return_home(self, way: Sequence[Waypoint] = ()) -> None:
        self._command("return_home")
        home = self._home
        if home is None:
            raise CommandRejectedError(self.name, "return_home", "no_home", "no position reported yet")
        await self._drive(Route(home_route_id(self.name), (*way, Waypoint(*home))), "return_home")

    # -- commands ------------------------------------------------------------------------

    def _require_connected(self) -> None:
        if not self._connected:
            raise NotConnectedError(self.name, "not connected: call await connect() first")

    def _command(self, command: str) -> None:
        self._require_connected()
        if self._link is not LinkState.UP:
            raise CommandRejectedError(self.name, command, "no_link", "no odometry from the robot")

    @contextlib.contextmanager
    def _holding(self) -> Iterator[None]:
        """Hold the current goal's outcome until the command in this block has been answered."""
        self._in_flight += 1
        try:
            yield
        finally:
            self._in_flight -= 1
            if self._in_flight == 0:
                for leg in [leg for leg in self._legs.values() if leg.held is not None]:
                    assert leg.held is not None
                    status, message, error = leg.held
                    leg.held = None
                    self._settle(leg, status, message, error)

    def _poses(self, waypoints: Sequence[Waypoint]) -> tuple[Pose2D, ...]:
        """The waypoints as poses heading along the path (from the robot's position)."""
        here = self._pose
        x, y, yaw = (here.x, here.y, here.yaw) if here is not None else (waypoints[0].x, waypoints[0].y, 0.0)
        poses = []
        for w in waypoints:
            if math.hypot(w.x - x, w.y - y) > 1e-6:
                yaw = math.atan2(w.y - y, w.x - x)
            poses.append(Pose2D(w.x, w.y, yaw))
            x, y = w.x, w.y
        return tuple(poses)

    async def _send_goal(self, run: _Run, waypoints: tuple[Waypoint, ...], command: str) -> _Leg:
        """Send a goal for ``run``; returns its leg once the robot has accepted it."""
        c = codec(self._config.distro)
        leg = _Leg(uuid.uuid4().bytes, run, waypoints)
        goal = NavGoal(
            goal_id=leg.goal_id,
            poses=self._poses(waypoints),
            frame_id=self._config.frame_id,
            behavior_tree=self._config.behavior_tree,
            stamp_s=self._clock.now(),
        )
        self._legs[leg.goal_id] = leg  # its feedback may come before the reply
        try:
            try:
                reply = await self._zenoh.query(
                    self._keys.send_goal, c.encode_send_goal_request(goal), self._config.goal_timeout_s
                )
            except ZenohQueryError as e:
                raise CommandRejectedError(self.name, command, "error", str(e)) from None
            if reply is None:
                # The goal may have reached the robot and be driving it unseen: cancel it.
                self._spawn(self._cancel_quietly(leg.goal_id), f"cancel:{leg.goal_id.hex()[:8]}")
                raise CommandRejectedError(
                    self.name,
                    command,
                    "timeout",
                    f"no reply to send_goal within {self._config.goal_timeout_s} s",
                )
            if not c.decode_send_goal_response(reply):
                raise CommandRejectedError(self.name, command, "rejected", "the robot rejected the goal")
        except BaseException:
            self._legs.pop(leg.goal_id, None)
            raise
        return leg

    def _install(self, leg: _Leg) -> None:
        """``leg`` was accepted: it is now the goal its run follows, in place of any other."""
        run = leg.run
        leg.accepted = True
        if self._run is not None and self._run.leg is not None and self._run.leg is not leg:
            log.debug(
                "%s: goal %s replaces %s", self.name, leg.goal_id.hex()[:8], self._run.leg.goal_id.hex()[:8]
            )
        self._run = run
        run.leg = leg
        self._spawn(self._await_result(leg), f"result:{leg.goal_id.hex()[:8]}")
        if leg.early:
            self._advance(run, leg, leg.early)

    async def _cancel_goal(self, leg: _Leg, command: str) -> None:
        """Cancel ``leg``'s goal (only that goal: a zero stamp); returns when it is over or ending."""
        c = codec(self._config.distro)
        leg.cancel_requested = True
        try:
            reply = await self._zenoh.query(
                self._keys.cancel_goal, c.encode_cancel_request(leg.goal_id), self._config.goal_timeout_s
            )
        except ZenohQueryError as e:
            leg.cancel_requested = False
            raise CommandRejectedError(self.name, command, "error", str(e)) from None
        if reply is None:
            leg.cancel_requested = False
            raise CommandRejectedError(
                self.name,
                command,
                "timeout",
                f"no reply to cancel_goal within {self._config.goal_timeout_s} s",
            )
        response = c.decode_cancel_response(reply)
        if response.code is CancelCode.NONE and leg.goal_id in response.goals_canceling:
            return
        if response.code in (CancelCode.UNKNOWN_GOAL_ID, CancelCode.GOAL_TERMINATED):
            log.info(
                "%s: %s found goal %s already over (%s)",
                self.name,
                command,
                leg.goal_id.hex()[:8],
                response.code.name,
            )
            return
        # ERROR_REJECTED, or ERROR_NONE without this goal among those canceling (an rclcpp
        # older than the rule that makes that a rejection): the goal goes on.
        leg.cancel_requested = False
        raise CommandRejectedError(
            self.name, command, "ERROR_REJECTED", "the robot refused to cancel the goal"
        )

    async def _cancel_quietly(self, goal_id: bytes) -> None:
        c = codec(self._config.distro)
        try:
            reply = await self._zenoh.query(
                self._keys.cancel_goal, c.encode_cancel_request(goal_id), self._config.goal_timeout_s
            )
        except ZenohQueryError as e:
            log.warning("%s: cancelling goal %s failed: %s", self.name, goal_id.hex()[:8], e)
            return
        if reply is not None:
            log.info(
                "%s: goal %s no longer followed: its cancel was answered %s",
                self.name,
                goal_id.hex()[:8],
                c.decode_cancel_response(reply).code.name,
            )

    # -- background ----------------------------------------------------------------------

    def _spawn(self, coro: Coroutine[Any, Any, None], label: str) -> None:
        task: asyncio.Task[None] = asyncio.create_task(coro, name=f"zenoh-ground:{self.name}:{label}")
        self._tasks.add(task)
        task.add_done_callback(self._task_done)

    def _task_done(self, task: asyncio.Task[None]) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("%s: background task %s failed", self.name, task.get_name(), exc_info=task.exception())

    async def _watch_link(self) -> None:
        loop = asyncio.get_running_loop()
        period = min(0.2, self._config.link_timeout_s / 5)
        while True:
            await asyncio.sleep(period)
            limit = self._config.link_timeout_s
            if self._link is None:  # the first message may take longer: it waits for routing
                limit = max(limit, self._config.connect_timeout_s)
            if self._link is not LinkState.LOST and loop.time() - self._last_odom > limit:
                self._link = LinkState.LOST
                log.warning("%s: link lost (no odometry for %.1f s)", self.name, limit)
                self._queue.put_nowait(LinkChanged(self.name, self._clock.now(), LinkState.LOST))

    def _is_current(self, leg: _Leg) -> bool:
        return self._run is leg.run and leg.run.leg is leg

    async def _await_result(self, leg: _Leg) -> None:
        """Ask for the goal's result until it comes (get_result answers only when the goal ends).

        A goal no longer followed (replaced or cancelled) is still asked: Nav2 ends it at once,
        and how it ended may be a success to report, or (when Nav2 turned the preemption down
        and aborted the new goal instead) the old goal may drive on and succeed.
        """
        c = codec(self._config.distro)
        loop = asyncio.get_running_loop()
        request = c.encode_get_result_request(leg.goal_id)
        while not leg.ended and leg.held is None:
            started = loop.time()
            try:
                reply = await self._zenoh.query(self._keys.get_result, request, self._config.result_poll_s)
            except ZenohQueryError as e:
                log.warning("%s: get_result failed: %s", self.name, e)
                reply = None
            if reply is not None:
                result = c.decode_get_result_response(reply)
                if result.status.terminal or result.status is GoalStatus.UNKNOWN:
                    self._on_result(leg, result.status, result.error_msg, result.error_code)
                    return
            if loop.time() - started < 0.5:  # nothing is serving the action yet: do not spin
                await asyncio.sleep(0.5)

    # -- handlers (on the event loop) ----------------------------------------------------

    def _emit(self, update: RobotUpdate) -> None:
        self._queue.put_nowait(update)

    def _on_odometry(self, data: bytes) -> None:
        if not self._connected:
            return
        try:
            odom = codec(self._config.distro).decode_odometry(data)
        except Exception as e:
            log.warning("%s: malformed odometry: %s", self.name, e)
            return
        now = self._clock.now()
        self._last_odom = asyncio.get_running_loop().time()
        self._pose = odom.pose
        self._moving = math.hypot(odom.vx, odom.vy) > MOVING_SPEED or abs(odom.wz) > MOVING_SPEED
        if self._home is None:
            self._home = (odom.pose.x, odom.pose.y)
        if self._link is not LinkState.UP:
            if self._link is LinkState.LOST:
                log.info("%s: link up again", self.name)
                self._emit(LinkChanged(self.name, now, LinkState.UP))
            self._link = LinkState.UP
            self._next_telemetry = -math.inf
            if self._first_odom is not None:
                self._first_odom.set()
        if now >= self._next_telemetry:
            self._next_telemetry = now + self._config.telemetry_period_s
            self._emit(self._telemetry(now))

    def _telemetry(self, now: float) -> Telemetry:
        assert self._pose is not None
        run = self._run
        mode = "hold" if run is None else ("paused" if run.paused else "mission")
        return Telemetry(
            robot=self.name,
            at_s=now,
            x=self._pose.x,
            y=self._pose.y,
            battery=self._battery,
            moving=self._moving,
            armed=self._battery > 0.0,
            mode=mode,
            healthy=self._battery > 0.0,
        )

    def _on_battery(self, data: bytes) -> None:
        if not self._connected:
            return
        try:
            percentage = codec(self._config.distro).decode_battery(data)
        except Exception as e:
            log.warning("%s: malformed battery state: %s", self.name, e)
            return
        if math.isfinite(percentage):
            self._battery = min(1.0, max(0.0, percentage))

    def _on_feedback(self, data: bytes) -> None:
        if not self._connected:
            return
        try:
            feedback = codec(self._config.distro).decode_feedback(data)
        except Exception as e:
            log.warning("%s: malformed feedback: %s", self.name, e)
            return
        leg = self._legs.get(feedback.goal_id)
        if leg is None or leg.ended:
            return
        passed = len(leg.waypoints) - max(0, feedback.number_of_poses_remaining)
        if not leg.accepted:  # feedback overtook the accept reply: count it once accepted
            leg.early = max(leg.early, passed)
            return
        self._advance(leg.run, leg, passed)

    def _advance(self, run: _Run, leg: _Leg, passed: int) -> None:
        """Report the targets among ``leg``'s first ``passed`` waypoints, each once, in order."""
        passed = min(len(leg.waypoints), passed)
        if passed <= leg.passed:
            return
        now = self._clock.now()
        for w in leg.waypoints[leg.passed : passed]:
            if w.target is not None and w.target not in run.reported:
                run.reported.add(w.target)
                self._emit(TargetReached(self.name, run.route.id, w.target, now))
        leg.passed = passed

    def _complete(self, run: _Run) -> None:
        if self._run is run:
            self._run = None
        if not run.over:
            run.over = True
            self._emit(RouteCompleted(self.name, run.route.id, self._clock.now()))

    def _on_result(self, leg: _Leg, status: GoalStatus, message: str, error: int = 0) -> None:
        if leg.ended or leg.held is not None:
            return
        if self._in_flight and self._is_current(leg):
            leg.held = (status, message, error)  # judged once the command in flight is answered
            return
        self._settle(leg, status, message, error)

    def _settle(self, leg: _Leg, status: GoalStatus, message: str, error: int = 0) -> None:
        """Take ``leg``'s outcome (see the class docstring for what is reported)."""
        leg.ended = True
        self._legs.pop(leg.goal_id, None)
        run = leg.run
        current = self._is_current(leg)
        if status is GoalStatus.SUCCEEDED:
            self._advance(run, leg, len(leg.waypoints))
            if current or self._run is not run:  # a replaced leg of the same run: its successor ends it
                self._complete(run)
            return
        if not current:
            log.debug(
                "%s: goal %s, no longer followed, ended %s", self.name, leg.goal_id.hex()[:8], status.name
            )
            return
        if leg.cancel_requested and status in (GoalStatus.CANCELED, GoalStatus.UNKNOWN):
            return  # paused: the run keeps its remaining waypoints
        self._run = None
        run.over = True
        reason = message or f"the robot ended the route with status {status.name}"
        code = NAV2_ERRORS.get(error, status.name)  # Nav2's own error (Jazzy) says more than the status
        self._emit(RouteFailed(self.name, run.route.id, self._clock.now(), reason, code))
