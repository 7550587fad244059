"""The Zenoh ground adapter against the orderings and cancel codes a real Nav2 can produce.

Nav2 (nav2_util::SimpleActionServer behind bt_navigator) accepts a goal that arrives while
another runs, replies, and aborts the old goal on its next tick; over zenoh-bridge-ros2dds the
old goal's get_result reply and the new goal's send_goal reply are separate queries and can
arrive in either order. A ROS 2 cancel is answered ERROR_NONE, ERROR_REJECTED,
ERROR_UNKNOWN_GOAL_ID or ERROR_GOAL_TERMINATED. The fake robot produces each on demand
(``--preempt-result``, ``--cancel-code``); a recording session checks which order the
adapter actually saw.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import threading
from collections.abc import Callable, Sequence
from typing import Any

import pytest

from adapters.errors import CommandRejectedError
from adapters.ros_messages import GoalStatus
from adapters.types import (
    RobotUpdate,
    Route,
    RouteCompleted,
    RouteFailed,
    TargetReached,
    Telemetry,
    Waypoint,
)
from adapters.zenoh_ground import ZenohGroundRobot, ZenohSession
from tests.test_ros_messages import (
    CancelGoalRequest,
    CancelGoalResponse,
    Empty,
    GoalInfo,
    HumbleGetResultResponse,
    HumbleResult,
    SendGoalRequest,
    SendGoalResponse,
    Time,
    odometry_cdr,
)
from tests.test_zenoh_sitl import (
    LINE,
    WAIT_S,
    RawNav2Peer,
    collect,
    collect_for,
    ended,
    endpoint,
    fake_robot,
    ground_robot,
    targets,
    telemetry,
)

sitl = pytest.mark.sitl

LONG = Route("A", (Waypoint(30.0, 0.0, 1), Waypoint(40.0, 0.0, 2)))  # 60 mission s to target 1: 3 wall s
# The replan: a new route that takes target 1 over from A, with two of its own.
REPLAN = Route("B", (Waypoint(3.0, 2.0, 5), Waypoint(5.0, 2.0, 1), Waypoint(5.0, 4.0, 6)))


class RecordingSession(ZenohSession):
    """A session that notes which of the action's queries were answered, in the order the
    adapter took the answers."""

    def __init__(self, connect: Sequence[str]) -> None:
        super().__init__(connect)
        self.answered: list[str] = []

    async def query(self, key: str, payload: bytes, timeout_s: float) -> bytes | None:
        reply = await super().query(key, payload, timeout_s)
        if reply is not None:
            self.answered.append(key.rsplit("/", 1)[-1])
        return reply


def moving_away(u: RobotUpdate) -> bool:
    return isinstance(u, Telemetry) and u.moving and u.x > 0.5


def of_route(updates: Sequence[RobotUpdate], route_id: str) -> list[RobotUpdate]:
    return [u for u in updates if getattr(u, "route_id", None) == route_id]


# -- a replaced goal, in both orders --------------------------------------------------------


@sitl
@pytest.mark.parametrize("order", ["before", "after"])
async def test_a_replaced_goal_never_speaks_for_the_route_that_replaced_it(order: str) -> None:
    async with fake_robot("ugv1", "--preempt-result", order) as where:
        session = RecordingSession([where])
        async with ground_robot("ugv1", [where], session) as robot:
            await robot.follow(LONG)
            first = await collect(robot, moving_away)
            await robot.follow(REPLAN)
            rest = await collect(robot, lambda u: ended(u) and getattr(u, "route_id", "") == "B")
            rest += await collect_for(robot, 0.3)  # anything late about A
    # The adapter saw the order asked for: A's result (ABORTED, the preemption) overtook B's
    # accept reply, or came after it.
    a_result, b_accepted = ["get_result", "send_goal"], ["send_goal", "get_result"]
    assert session.answered[:3] == ["send_goal", *(a_result if order == "before" else b_accepted)]
    seen = first + rest
    for_b = of_route(seen, "B")
    assert all(isinstance(u, TargetReached | RouteCompleted) for u in for_b)
    assert [u.target for u in for_b if isinstance(u, TargetReached)] == [5, 1, 6]
    assert isinstance(for_b[-1], RouteCompleted) and sum(isinstance(u, RouteCompleted) for u in for_b) == 1
    # A was replaced, not failed: nothing reports it (or anything else) failed.
    assert not any(isinstance(u, RouteFailed) for u in seen)
    assert of_route(seen, "A") == []
    last = telemetry(rest)[-1]
    assert (last.x, last.y) == pytest.approx((5.0, 4.0), abs=0.05) and last.mode == "hold"


@sitl
async def test_the_robot_drives_the_replacement_and_reports_only_its_progress() -> None:
    """Replaced twice in a row, the last route is the one followed and reported."""
    async with fake_robot("ugv1") as where, ground_robot("ugv1", [where]) as robot:
        await robot.follow(LONG)
        await collect(robot, moving_away)
        await robot.follow(Route("B", (Waypoint(30.0, 5.0, 8),)))
        await robot.follow(dataclasses.replace(REPLAN, id="C"))
        seen = await collect(robot, lambda u: ended(u) and getattr(u, "route_id", "") == "C")
        seen += await collect_for(robot, 0.3)
    assert targets(of_route(seen, "C")) == [5, 1, 6]
    assert of_route(seen, "A") == [] and of_route(seen, "B") == []
    assert not any(isinstance(u, RouteFailed) for u in seen)


class CrossingPeer:
    """A stand-in robot on a raw Zenoh session: its first goal succeeds just as a second goal
    arrives, and the first goal's get_result reply and the second's accept reply cross in the
    order asked for. Replies are built with the pycdr2 types, apart from the adapter's codec."""

    def __init__(self, namespace: str, listen: str, order: str) -> None:
        self.namespace, self.listen, self.order = namespace, listen, order
        self.goals: list[bytes] = []
        self.cancels: list[bytes] = []
        self._waiting: dict[bytes, list[Any]] = {}
        self._succeeded: set[bytes] = set()
        self._lock = threading.Lock()
        self._session: Any = None
        self._declared: list[Any] = []
        self._timers: list[threading.Timer] = []

    def _key(self, name: str) -> str:
        return f"{self.namespace}/navigate_through_poses/_action/{name}"

    def _accept(self, query: Any) -> None:
        query.reply(self._key("send_goal"), SendGoalResponse(True, Time(0, 0)).serialize())
        query.drop()

    def _succeed(self, goal_id: bytes) -> None:
        reply = HumbleGetResultResponse(int(GoalStatus.SUCCEEDED), HumbleResult(Empty(0))).serialize()
        with self._lock:
            self._succeeded.add(goal_id)
            waiting = self._waiting.pop(goal_id, [])
        for query in waiting:
            query.reply(self._key("get_result"), reply)
            query.drop()

    def _later(self, action: Callable[[], None]) -> None:
        timer = threading.Timer(0.1, action)
        self._timers.append(timer)
        timer.start()

    def _on_goal(self, query: Any) -> None:
        goal_id = bytes(SendGoalRequest.deserialize(query.payload.to_bytes()).goal_id.uuid)
        with self._lock:
            self.goals.append(goal_id)
            first = self.goals[0]
        if goal_id == first:
            self._accept(query)
        elif self.order == "before":
            self._succeed(first)
            self._later(lambda: self._accept(query))
        else:
            self._accept(query)
            self._later(lambda: self._succeed(first))

    def _on_result(self, query: Any) -> None:
        goal_id = query.payload.to_bytes()[4:20]  # CDR header, then the 16-byte goal id
        with self._lock:
            if goal_id not in self._succeeded:
                self._waiting.setdefault(goal_id, []).append(query)
                return
        self._succeed(goal_id)
        query.reply(
            self._key("get_result"),
            HumbleGetResultResponse(int(GoalStatus.SUCCEEDED), HumbleResult(Empty(0))).serialize(),
        )
        query.drop()

    def _on_cancel(self, query: Any) -> None:
        info = CancelGoalRequest.deserialize(query.payload.to_bytes()).goal_info
        with self._lock:
            self.cancels.append(bytes(info.goal_id.uuid))
        query.reply(
            self._key("cancel_goal"),
            CancelGoalResponse(0, [GoalInfo(info.goal_id, Time(0, 0))]).serialize(),
        )
        query.drop()

    async def __aenter__(self) -> CrossingPeer:
        import zenoh

        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps([self.listen]))
        self._session = await asyncio.get_running_loop().run_in_executor(None, zenoh.open, config)
        self._declared = [
            self._session.declare_queryable(self._key("send_goal"), self._on_goal),
            self._session.declare_queryable(self._key("get_result"), self._on_result),
            self._session.declare_queryable(self._key("cancel_goal"), self._on_cancel),
        ]
        self._odometry = asyncio.create_task(self._publish_odometry())
        return self

    async def _publish_odometry(self) -> None:
        publisher = self._session.declare_publisher(f"{self.namespace}/odom")
        try:
            while True:
                publisher.put(odometry_cdr(1.0, 2.0))
                await asyncio.sleep(0.05)
        finally:
            publisher.undeclare()

    async def __aexit__(self, *exc: object) -> None:
        self._odometry.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await self._odometry
        for timer in self._timers:
            timer.cancel()
            timer.join()
        with self._lock:
            waiting, self._waiting = self._waiting, {}
        for queries in waiting.values():
            for query in queries:
                query.drop()

        def close() -> None:
            for item in self._declared:
                item.undeclare()
            self._session.close()

        await asyncio.get_running_loop().run_in_executor(None, close)


@sitl
@pytest.mark.parametrize("order", ["before", "after"])
async def test_a_goal_that_succeeded_as_it_was_replaced_completes_its_own_route(order: str) -> None:
    """The old goal reached its last pose just before the new one reached the robot: it
    succeeded, and its targets and completion are reported under its own route; the new
    route is the one followed (a cancel now names its goal)."""
    where = endpoint()
    first = Route("A", (Waypoint(3.0, 2.0, 1), Waypoint(5.0, 2.0, 2)))
    second = Route("B", (Waypoint(6.0, 2.0, 3),))
    async with (
        CrossingPeer("ugv7", where, order) as peer,
        ground_robot("ugv7", [where], goal_timeout_s=2.0) as robot,
    ):
        await robot.follow(first)
        await robot.follow(second)
        seen = await collect(robot, lambda u: isinstance(u, RouteCompleted))
        seen += await collect_for(robot, 0.3)
        await robot.cancel()
        async with asyncio.timeout(WAIT_S):
            while not peer.cancels:
                await asyncio.sleep(0.02)
    assert [(type(u).__name__, getattr(u, "target", None)) for u in of_route(seen, "A")] == [
        ("TargetReached", 1),
        ("TargetReached", 2),
        ("RouteCompleted", None),
    ]
    assert of_route(seen, "B") == [] and not any(isinstance(u, RouteFailed) for u in seen)
    assert peer.cancels == [peer.goals[1]]


# -- cancel codes --------------------------------------------------------------------------


@sitl
@pytest.mark.parametrize("command", ["pause", "cancel"])
async def test_a_refused_cancel_raises_its_code_and_the_route_goes_on(command: str) -> None:
    async with fake_robot("ugv1", "--cancel-code", "1") as where, ground_robot("ugv1", [where]) as robot:
        await robot.follow(LINE)
        before = await collect(robot, moving_away)
        with pytest.raises(CommandRejectedError) as info:
            await getattr(robot, command)()
        assert (info.value.command, info.value.code) == (command, "ERROR_REJECTED")
        after = await collect(robot, ended)
    assert isinstance(after[-1], RouteCompleted) and after[-1].route_id == "line"
    assert targets(before + after) == [1, 2, 3, 4]
    tel = telemetry(after)
    assert all(t.mode == "mission" for t in tel[:-1]) and any(t.moving for t in tel)


@sitl
async def test_a_pause_the_robot_answers_with_an_unknown_goal_pauses_and_resume_finishes() -> None:
    """ERROR_UNKNOWN_GOAL_ID: the robot (a restarted Nav2) no longer knows the goal and has
    stopped. The pause holds; the goal's result, asked again, is UNKNOWN, which is no
    failure for a goal we asked to cancel; resume drives the rest of the route."""
    async with fake_robot("ugv1", "--cancel-code", "2") as where:
        session = RecordingSession([where])
        async with ground_robot("ugv1", [where], session) as robot:
            await robot.follow(LINE)
            before = await collect(robot, lambda u: isinstance(u, TargetReached))
            await robot.pause()
            answered = len(session.answered)
            await asyncio.sleep(0.2)
            during = await collect_for(robot, 1.2)  # the adapter asks for the result again meanwhile
            assert "get_result" in session.answered[answered:]
            assert not any(isinstance(u, TargetReached | RouteCompleted | RouteFailed) for u in during)
            tel = telemetry(during)
            assert tel and tel[-1].mode == "paused" and not any(t.moving for t in tel)
            assert tel[-1].x < 8.0
            await robot.resume()
            after = await collect(robot, ended)
    assert isinstance(after[-1], RouteCompleted) and after[-1].route_id == "line"
    assert targets(before + during + after) == [1, 2, 3, 4]


@sitl
async def test_a_cancel_the_robot_answers_with_an_unknown_goal_stops_and_forgets_the_route() -> None:
    async with fake_robot("ugv1", "--cancel-code", "2") as where, ground_robot("ugv1", [where]) as robot:
        await robot.follow(LINE)
        await collect(robot, moving_away)
        await robot.cancel()
        await asyncio.sleep(0.2)
        after = await collect_for(robot, 1.2)
        assert not any(isinstance(u, TargetReached | RouteCompleted | RouteFailed) for u in after)
        tel = telemetry(after)
        assert tel and tel[-1].mode == "hold" and not any(t.moving for t in tel)
        await robot.follow(Route("next", (Waypoint(tel[-1].x, 2.0, 9),)))  # the robot takes goals again
        done = await collect(robot, ended)
    assert isinstance(done[-1], RouteCompleted) and targets(done) == [9]


@sitl
async def test_a_pause_that_finds_the_goal_already_aborted_reports_the_abort() -> None:
    """ERROR_GOAL_TERMINATED: the goal ended before the cancel was read. The pause does not
    fail; the goal's own result says how it ended (here ABORTED), reported once for its route,
    and there is nothing left to resume."""
    async with (
        fake_robot("ugv1", "--cancel-code", "3", "--distro", "jazzy") as where,
        ground_robot("ugv1", [where], distro="jazzy") as robot,
    ):
        await robot.follow(LINE)
        before = await collect(robot, moving_away)
        await robot.pause()
        after = await collect(robot, ended)
        failed = after[-1]
        assert isinstance(failed, RouteFailed) and (failed.route_id, failed.code) == ("line", "ABORTED")
        assert "before the cancel" in failed.reason  # Jazzy's result carries error_msg
        await robot.resume()  # nothing to resume: no goal is sent
        await asyncio.sleep(0.2)
        later = await collect_for(robot, 0.5)
    assert not any(isinstance(u, TargetReached | RouteCompleted | RouteFailed) for u in later)
    tel = telemetry(later)
    assert tel and tel[-1].mode == "hold" and not any(t.moving for t in tel)
    assert sum(isinstance(u, RouteFailed) for u in before + after + later) == 1


@sitl
async def test_a_cancel_that_finds_the_goal_already_aborted_reports_nothing() -> None:
    async with fake_robot("ugv1", "--cancel-code", "3") as where, ground_robot("ugv1", [where]) as robot:
        await robot.follow(LINE)
        await collect(robot, moving_away)
        await robot.cancel()
        await asyncio.sleep(0.2)
        after = await collect_for(robot, 0.8)
    assert not any(isinstance(u, TargetReached | RouteCompleted | RouteFailed) for u in after)
    tel = telemetry(after)
    assert tel and tel[-1].mode == "hold" and not any(t.moving for t in tel)


@sitl
async def test_a_cancel_names_only_its_goal() -> None:
    """A non-zero stamp would also cancel every goal accepted up to that time (CancelGoal.srv):
    the adapter's cancel carries a zero stamp."""
    where = endpoint()
    async with (
        RawNav2Peer("ugv7", where) as peer,
        ground_robot("ugv7", [where], goal_timeout_s=0.5) as robot,
    ):
        assert isinstance(robot, ZenohGroundRobot)
        await robot.follow(LINE)
        await robot.cancel()
        async with asyncio.timeout(WAIT_S):
            cancel = CancelGoalRequest.deserialize(await peer.cancels.get())
    stamp = cancel.goal_info.stamp
    assert (stamp.sec, stamp.nanosec) == (0, 0) and any(cancel.goal_info.goal_id.uuid)
