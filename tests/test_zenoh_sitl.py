"""The Zenoh ground adapter against fake Nav2 robots in their own processes, on loopback.

Every fake runs at SCALE mission seconds per wall second and exits with its test (and by
itself after a bound). The wire-format tests stand in for the robot with a raw Zenoh
session and read what the adapter sends with the pycdr2 types of tests/test_ros_messages.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import socket
import threading
from collections.abc import AsyncIterator, Callable, Sequence
from typing import Any

import pytest

from adapters.clock import ScaledClock
from adapters.errors import AdapterConfigError, CommandRejectedError, NotConnectedError
from adapters.protocol import Robot
from adapters.sitl import SitlProcess, free_port
from adapters.types import (
    LinkChanged,
    LinkState,
    RobotUpdate,
    Route,
    RouteCompleted,
    RouteFailed,
    TargetReached,
    Telemetry,
    Waypoint,
)
from adapters.zenoh_config import ZenohGroundConfig, zenoh_config_from_table
from adapters.zenoh_ground import ZenohGroundRobot, ZenohSession, shared_sessions
from tests.test_ros_messages import (
    CancelGoalRequest,
    CancelGoalResponse,
    GoalInfo,
    SendGoalRequest,
    SendGoalResponse,
    Time,
    odometry_cdr,
)

SCALE = 20.0  # mission seconds per wall second
WAIT_S = 10.0  # wall bound on any one wait

sitl = pytest.mark.sitl


def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"


@contextlib.asynccontextmanager
async def fake_robot(namespace: str, *args: str, start: str = "0,0") -> AsyncIterator[str]:
    """A fake Nav2 robot process; yields the endpoint it listens on."""
    where = endpoint()
    argv = ["--zenoh", where, "--namespace", namespace, "--start", start, "--time-scale", str(SCALE)]
    async with SitlProcess("adapters.fake_ground", [*argv, "--exit-after", "60", *args]):
        yield where


@contextlib.asynccontextmanager
async def ground_robot(
    name: str, connect: Sequence[str], session: ZenohSession | None = None, **settings: Any
) -> AsyncIterator[ZenohGroundRobot]:
    config = ZenohGroundConfig(name, connect=tuple(connect), **settings)
    robot = ZenohGroundRobot(config, ScaledClock(SCALE), session or ZenohSession(connect))
    await robot.connect()
    try:
        yield robot
    finally:
        await robot.close()


async def collect(
    robot: Robot, until: Callable[[RobotUpdate], bool], timeout_s: float = WAIT_S
) -> list[RobotUpdate]:
    """Updates up to and including the first for which ``until`` holds."""
    seen: list[RobotUpdate] = []
    async with asyncio.timeout(timeout_s), contextlib.aclosing(robot.updates()) as updates:
        async for u in updates:
            seen.append(u)
            if until(u):
                return seen
    raise AssertionError(f"the updates ended without the one awaited: {seen[-5:]}")


async def collect_for(robot: Robot, seconds: float) -> list[RobotUpdate]:
    """Every update during ``seconds`` wall seconds."""
    seen: list[RobotUpdate] = []
    with contextlib.suppress(TimeoutError):
        await collect(robot, lambda u: seen.append(u) is not None, seconds)
    return seen


def ended(u: RobotUpdate) -> bool:
    return isinstance(u, RouteCompleted | RouteFailed)


def targets(updates: Sequence[RobotUpdate]) -> list[int]:
    return [u.target for u in updates if isinstance(u, TargetReached)]


def telemetry(updates: Sequence[RobotUpdate]) -> list[Telemetry]:
    return [u for u in updates if isinstance(u, Telemetry)]


SQUARE = Route(
    "square",
    (Waypoint(3.0, 1.0, 10), Waypoint(3.0, 3.0), Waypoint(5.0, 3.0, 11), Waypoint(5.0, 5.0, 12)),
)
LINE = Route(
    "line", (Waypoint(2.0, 0.0, 1), Waypoint(4.0, 0.0, 2), Waypoint(6.0, 0.0, 3), Waypoint(8.0, 0.0, 4))
)
FAR = Route("far", (Waypoint(40.0, 0.0, 7),))  # 80 mission seconds: 4 wall seconds


# -- configuration (no processes) ------------------------------------------------------------


def test_config_from_a_table() -> None:
    config = zenoh_config_from_table(
        "ugv1",
        {"connect": ["tcp/127.0.0.1:7447"], "distro": "jazzy", "link_timeout_s": 2, "home": [1, 2]},
        "robots[0].zenoh",
    )
    assert config.namespace == "ugv1" and config.connect == ("tcp/127.0.0.1:7447",) and config.listen == ()
    assert (config.distro, config.link_timeout_s, config.home, config.frame_id) == (
        "jazzy",
        2.0,
        (1.0, 2.0),
        "map",
    )
    other = zenoh_config_from_table("b", {"namespace": "/fleet/b", "listen": ["tcp/127.0.0.1:7448"]}, "x")
    assert other.namespace == "/fleet/b" and other.connect == ()


@pytest.mark.parametrize(
    ("table", "field", "expected"),
    [
        ({}, "connect", "at least one Zenoh endpoint"),
        ({"connect": "tcp/127.0.0.1:7447"}, "connect", "an array, got 'tcp/127.0.0.1:7447'"),
        ({"connect": ["127.0.0.1:7447"]}, "connect[0]", "a Zenoh endpoint like 'tcp/127.0.0.1:7447'"),
        ({"connect": ["tcp/127.0.0.1:1"], "distro": "kilted"}, "distro", "one of ['humble', 'jazzy']"),
        ({"connect": ["tcp/127.0.0.1:1"], "namespace": ""}, "namespace", "a non-empty string"),
        ({"connect": ["tcp/127.0.0.1:1"], "link_timeout_s": 0}, "link_timeout_s", "a positive number"),
        ({"connect": ["tcp/127.0.0.1:1"], "goal_timeout_s": True}, "goal_timeout_s", "a number, got True"),
        ({"connect": ["tcp/127.0.0.1:1"], "goal_timeout_s": "5"}, "goal_timeout_s", "a number, got '5'"),
        ({"connect": ["tcp/127.0.0.1:1"], "home": [1]}, "home", "more items, got [1]"),
        ({"connect": ["tcp/127.0.0.1:1"], "conect": []}, "conect", "a known key; did you mean 'connect'?"),
        ({"connect": ["tcp/127.0.0.1:1"], "name": "b"}, "name", "no name here"),
    ],
)
def test_config_errors_name_the_field_and_what_was_expected(
    table: dict[str, Any], field: str, expected: str
) -> None:
    with pytest.raises(AdapterConfigError) as info:
        zenoh_config_from_table("ugv1", table, "robots[0].zenoh")
    assert info.value.where == "robots[0].zenoh" and info.value.field == field
    assert str(info.value).startswith(f"robots[0].zenoh.{field}: expected {expected}")
    assert isinstance(info.value, ValueError)


def test_config_checks_itself() -> None:
    assert ZenohGroundConfig("ugv1", connect=("tcp/127.0.0.1:7447",)).namespace == "ugv1"
    with pytest.raises(ValueError, match="endpoint"):
        ZenohGroundConfig("ugv1")
    with pytest.raises(ValueError, match="link_timeout_s"):
        ZenohGroundConfig("ugv1", connect=("tcp/127.0.0.1:7447",), link_timeout_s=-1.0)


def test_robots_with_the_same_endpoints_share_a_session() -> None:
    a = ZenohGroundConfig("a", connect=("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"))
    b = ZenohGroundConfig("b", connect=("tcp/127.0.0.1:2", "tcp/127.0.0.1:1"))
    c = ZenohGroundConfig("c", connect=("tcp/127.0.0.1:3",))
    sessions = shared_sessions([a, b, c])
    assert sessions["a"] is sessions["b"] is not sessions["c"]
    assert not sessions["a"].is_open  # constructing does no I/O


async def test_commands_before_connect_fail_loudly() -> None:
    robot = ZenohGroundRobot(
        ZenohGroundConfig("ugv1", connect=("tcp/127.0.0.1:1",)), ScaledClock(SCALE), ZenohSession()
    )
    assert isinstance(robot, Robot)
    with pytest.raises(NotConnectedError, match="connect"):
        await robot.follow(SQUARE)
    with pytest.raises(NotConnectedError):
        await anext(robot.updates())


def test_a_restored_home_replaces_the_first_position_but_not_a_configured_home() -> None:
    def robot(home: tuple[float, float] | None) -> ZenohGroundRobot:
        config = ZenohGroundConfig("ugv1", connect=("tcp/127.0.0.1:1",), home=home)
        return ZenohGroundRobot(config, ScaledClock(SCALE), ZenohSession())

    unset = robot(None)
    assert unset.home is None
    unset.restore_home((4.0, 5.0))
    assert unset.home == (4.0, 5.0)
    configured = robot((1.0, 2.0))
    configured.restore_home((4.0, 5.0))
    assert configured.home == (1.0, 2.0)


# -- against the fake process ----------------------------------------------------------------


@sitl
async def test_route_reports_each_target_once_in_order_then_returns_home() -> None:
    async with fake_robot("ugv1", start="1,1") as where, ground_robot("ugv1", [where]) as robot:
        assert robot.link is LinkState.UP
        await robot.follow(SQUARE)  # accepted
        seen = await collect(robot, ended)
        assert isinstance(seen[-1], RouteCompleted) and seen[-1].route_id == "square"
        assert targets(seen) == [10, 11, 12]
        reached = [u for u in seen if isinstance(u, TargetReached)]
        assert all(u.route_id == "square" and u.robot == "ugv1" for u in reached)
        assert [u.at_s for u in reached] == sorted(u.at_s for u in reached)
        tel = telemetry(seen)
        assert tel and any(t.moving for t in tel)
        assert all(0.9 <= t.x <= 5.1 and 0.9 <= t.y <= 5.1 for t in tel)
        assert tel[-1].battery < 1.0
        assert not any(isinstance(u, LinkChanged | RouteFailed) for u in seen)

        await robot.return_home()
        back = await collect(robot, ended)
        assert isinstance(back[-1], RouteCompleted) and back[-1].route_id == "ugv1:home"
        assert targets(back) == []
        rest = await collect(robot, lambda u: isinstance(u, Telemetry))
        last = telemetry(rest)[-1]
        assert math.hypot(last.x - 1.0, last.y - 1.0) < 0.05


@sitl
async def test_return_home_by_a_way_drives_through_it_to_the_first_position_reported() -> None:
    async with fake_robot("ugv1", start="1,1") as where, ground_robot("ugv1", [where]) as robot:
        await collect(robot, lambda u: isinstance(u, Telemetry))
        assert robot.home == (1.0, 1.0)
        await robot.return_home((Waypoint(3.0, 1.0), Waypoint(3.0, 3.0)))
        back = await collect(robot, ended)
        assert isinstance(back[-1], RouteCompleted) and back[-1].route_id == "ugv1:home"
        tel = telemetry(back) + telemetry(await collect(robot, lambda u: isinstance(u, Telemetry)))
        assert min(math.hypot(t.x - 3.0, t.y - 3.0) for t in tel) < 0.3, "it went by the way"
        assert math.hypot(tel[-1].x - 1.0, tel[-1].y - 1.0) < 0.05


@sitl
async def test_a_rejected_goal_raises_with_its_code() -> None:
    async with fake_robot("ugv1", "--reject-goals") as where, ground_robot("ugv1", [where]) as robot:
        with pytest.raises(CommandRejectedError) as info:
            await robot.follow(SQUARE)
        assert (info.value.command, info.value.code) == ("follow", "rejected")
        await collect(robot, lambda u: isinstance(u, Telemetry))  # (its home: the first position)
        with pytest.raises(CommandRejectedError) as info:
            await robot.return_home((Waypoint(2.0, 2.0),))
        assert (info.value.command, info.value.code) == ("return_home", "rejected")
        assert "return_home rejected (rejected)" in str(info.value)


@sitl
async def test_cancel_stops_the_robot_and_forgets_the_route() -> None:
    async with fake_robot("ugv1") as where, ground_robot("ugv1", [where]) as robot:
        await robot.follow(FAR)
        await collect(robot, lambda u: isinstance(u, Telemetry) and u.x > 2.0)
        await robot.cancel()
        await asyncio.sleep(0.2)  # let the last moving odometry drain
        after = await collect_for(robot, 0.5)
        assert not any(isinstance(u, TargetReached | RouteCompleted | RouteFailed) for u in after)
        tel = telemetry(after)
        assert tel and not any(t.moving for t in tel)
        assert tel[-1].x == pytest.approx(tel[0].x) and 2.0 < tel[-1].x < 40.0


@sitl
async def test_pause_then_resume_reports_every_target_once() -> None:
    async with fake_robot("ugv1") as where, ground_robot("ugv1", [where]) as robot:
        await robot.follow(LINE)
        before = await collect(robot, lambda u: isinstance(u, TargetReached))
        await robot.pause()
        await asyncio.sleep(0.2)
        during = await collect_for(robot, 0.4)
        assert not any(isinstance(u, TargetReached | RouteCompleted | RouteFailed) for u in during)
        tel = telemetry(during)
        assert tel and tel[-1].mode == "paused" and not tel[-1].moving
        x_paused = tel[-1].x
        assert x_paused < 8.0
        await robot.resume()
        after = await collect(robot, ended)
        assert isinstance(after[-1], RouteCompleted) and after[-1].route_id == "line"
        assert targets(before + during + after) == [1, 2, 3, 4]


@sitl
async def test_a_failed_leg_is_a_route_failure_with_the_status_name() -> None:
    async with (
        fake_robot("ugv1", "--fault", "failed_leg:0.5", "--distro", "jazzy") as where,
        ground_robot("ugv1", [where], distro="jazzy") as robot,
    ):
        await robot.follow(FAR)
        seen = await collect(robot, ended)
        failed = seen[-1]
        assert isinstance(failed, RouteFailed) and failed.route_id == "far"
        assert failed.code == "ABORTED" and "leg" in failed.reason  # Jazzy's result carries error_msg
        assert targets(seen) == []


@sitl
async def test_a_flat_battery_aborts_the_goal_and_refuses_the_next() -> None:
    async with (
        fake_robot("ugv1", "--fault", "flat_battery:20") as where,
        ground_robot("ugv1", [where]) as robot,
    ):
        await robot.follow(FAR)
        seen = await collect(robot, ended)
        assert isinstance(seen[-1], RouteFailed) and seen[-1].code == "ABORTED"
        last = telemetry(await collect(robot, lambda u: isinstance(u, Telemetry) and u.battery == 0.0))[-1]
        assert not last.healthy
        with pytest.raises(CommandRejectedError) as info:
            await robot.follow(SQUARE)
        assert info.value.code == "rejected"


@sitl
async def test_a_stuck_robot_keeps_reporting_then_carries_on() -> None:
    async with (
        fake_robot("ugv1", "--fault", "stuck:0:30", start="1,1") as where,  # for 1.5 wall s from connect
        ground_robot("ugv1", [where]) as robot,
    ):
        await robot.follow(SQUARE)
        stuck = await collect_for(robot, 0.3)
        tel = telemetry(stuck)
        assert tel and tel[-1].mode == "mission" and not any(t.moving for t in tel)
        assert all((t.x, t.y) == pytest.approx((1.0, 1.0)) for t in tel)
        seen = await collect(robot, ended)
        assert isinstance(seen[-1], RouteCompleted) and targets(stuck + seen) == [10, 11, 12]


@sitl
async def test_a_robot_that_never_reports_is_lost_and_refuses_commands() -> None:
    nobody = endpoint()
    config = ZenohGroundConfig("ugv1", connect=(nobody,), link_timeout_s=0.3, connect_timeout_s=0.3)
    robot = ZenohGroundRobot(config, ScaledClock(SCALE), ZenohSession([nobody]))
    await robot.connect()  # returns: the robot may come up later
    try:
        assert robot.link is None
        seen = await collect(robot, lambda u: isinstance(u, LinkChanged))
        assert seen == [LinkChanged("ugv1", seen[0].at_s, LinkState.LOST)]
        with pytest.raises(CommandRejectedError) as info:
            await robot.return_home()
        assert info.value.code == "no_link"
    finally:
        await robot.close()


@sitl
async def test_the_fake_exits_cleanly_on_sigterm() -> None:
    proc = SitlProcess(
        "adapters.fake_ground", ["--zenoh", endpoint(), "--namespace", "ugv1", "--exit-after", "30"]
    )
    async with proc:
        assert proc.ready_line == "READY namespace=ugv1"
    assert proc.returncode == 0


@sitl
async def test_link_loss_is_reported_within_the_timeout_and_recovery_after() -> None:
    timeout_s = 0.5
    async with (
        fake_robot("ugv1", "--fault", "link_loss:20:30") as where,  # 1 wall s after connect, for 1.5 s
        ground_robot("ugv1", [where], link_timeout_s=timeout_s) as robot,
    ):
        await robot.follow(FAR)
        seen = await collect(robot, lambda u: isinstance(u, LinkChanged))
        lost = seen[-1]
        assert isinstance(lost, LinkChanged) and lost.state is LinkState.LOST
        silence_s = (lost.at_s - telemetry(seen)[-1].at_s) / SCALE  # wall seconds without odometry
        assert timeout_s <= silence_s <= timeout_s + 1.0
        with pytest.raises(CommandRejectedError) as info:
            await robot.follow(SQUARE)
        assert info.value.code == "no_link"
        # The robot held when the link went (its goal aborted); the result and the link come back
        # together, in either order.
        seen = await collect(robot, lambda u: isinstance(u, LinkChanged))
        assert isinstance(seen[-1], LinkChanged) and seen[-1].state is LinkState.UP
        if not any(ended(u) for u in seen):
            seen += await collect(robot, ended)
        failed = [u for u in seen if ended(u)]
        assert len(failed) == 1 and isinstance(failed[0], RouteFailed) and failed[0].code == "ABORTED"
        await robot.follow(SQUARE)  # accepted again


@sitl
async def test_two_robots_in_their_namespaces_share_one_session() -> None:
    async with (
        fake_robot("ugv1", start="0,0") as a,
        fake_robot("ugv2", start="10,10") as b,
    ):
        session = ZenohSession([a, b])
        async with (
            ground_robot("ugv1", [a, b], session) as one,
            ground_robot("ugv2", [a, b], session) as two,
        ):
            assert session.is_open
            await one.follow(Route("r1", (Waypoint(2.0, 0.0, 1), Waypoint(2.0, 2.0, 2))))
            await two.follow(Route("r2", (Waypoint(12.0, 10.0, 5),)))
            seen_one, seen_two = await asyncio.gather(collect(one, ended), collect(two, ended))
            assert isinstance(seen_one[-1], RouteCompleted) and seen_one[-1].route_id == "r1"
            assert isinstance(seen_two[-1], RouteCompleted) and seen_two[-1].route_id == "r2"
            assert targets(seen_one) == [1, 2] and targets(seen_two) == [5]
            assert all(t.robot == "ugv1" and t.x <= 2.1 and t.y <= 2.1 for t in telemetry(seen_one))
            assert all(t.robot == "ugv2" and t.x >= 9.9 and t.y >= 9.9 for t in telemetry(seen_two))
        assert not session.is_open  # closed with the last robot


# -- the wire format, read independently --------------------------------------------------


class RawNav2Peer:
    """A stand-in robot on a raw Zenoh session: odometry out, goals captured and answered."""

    def __init__(self, namespace: str, listen: str) -> None:
        self.namespace = namespace
        self.listen = listen
        self.answer_goals = True
        self.goals: asyncio.Queue[bytes] = asyncio.Queue()
        self.cancels: asyncio.Queue[bytes] = asyncio.Queue()
        self._held: list[Any] = []
        self._lock = threading.Lock()
        self._session: Any = None
        self._declared: list[Any] = []

    def _key(self, name: str) -> str:
        return f"{self.namespace}/navigate_through_poses/_action/{name}"

    async def __aenter__(self) -> RawNav2Peer:
        import zenoh

        loop = asyncio.get_running_loop()
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps([self.listen]))
        config.insert_json5("connect/endpoints", "[]")
        self._session = await loop.run_in_executor(None, zenoh.open, config)

        def on_goal(query: Any) -> None:
            payload = query.payload.to_bytes()
            loop.call_soon_threadsafe(self.goals.put_nowait, payload)
            if self.answer_goals:
                query.reply(self._key("send_goal"), SendGoalResponse(True, Time(0, 0)).serialize())
                query.drop()
            else:
                with self._lock:
                    self._held.append(query)

        def on_cancel(query: Any) -> None:
            payload = query.payload.to_bytes()
            loop.call_soon_threadsafe(self.cancels.put_nowait, payload)
            info = CancelGoalRequest.deserialize(payload).goal_info
            query.reply(
                self._key("cancel_goal"),
                CancelGoalResponse(0, [GoalInfo(info.goal_id, Time(0, 0))]).serialize(),
            )
            query.drop()

        def hold(query: Any) -> None:  # get_result answers when the goal ends: here, never
            with self._lock:
                self._held.append(query)

        self._declared = [
            self._session.declare_queryable(self._key("send_goal"), on_goal),
            self._session.declare_queryable(self._key("cancel_goal"), on_cancel),
            self._session.declare_queryable(self._key("get_result"), hold),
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
        with self._lock:
            held, self._held = self._held, []
        for query in held:
            query.drop()

        def close() -> None:
            for item in self._declared:
                item.undeclare()
            self._session.close()

        await asyncio.get_running_loop().run_in_executor(None, close)


@sitl
async def test_the_goal_on_the_wire_reads_the_same_with_pycdr2() -> None:
    where = endpoint()
    async with (
        RawNav2Peer("ugv7", where) as peer,
        ground_robot("ugv7", [where], frame_id="map", goal_timeout_s=0.5) as robot,
    ):
        route = Route("r", (Waypoint(4.0, 2.0, 1), Waypoint(4.0, 6.0), Waypoint(1.0, 6.0, 2)))
        await robot.follow(route)
        async with asyncio.timeout(WAIT_S):
            raw = await peer.goals.get()
        assert raw[:4] == b"\x00\x01\x00\x00"
        msg = SendGoalRequest.deserialize(raw)
        poses = msg.goal.poses
        assert len(poses) == 3
        assert [(p.pose.position.x, p.pose.position.y) for p in poses] == [(4.0, 2.0), (4.0, 6.0), (1.0, 6.0)]
        assert {p.header.frame_id for p in poses} == {"map"}
        assert msg.goal.behavior_tree == ""
        # heading along the path: east from the robot at (1, 2), then north, then west
        yaws = [2 * math.atan2(p.pose.orientation.z, p.pose.orientation.w) for p in poses]
        assert yaws == pytest.approx([0.0, math.pi / 2, math.pi])

        await robot.cancel()
        async with asyncio.timeout(WAIT_S):
            cancel = CancelGoalRequest.deserialize(await peer.cancels.get())
        assert bytes(cancel.goal_info.goal_id.uuid) == bytes(msg.goal_id.uuid)

        peer.answer_goals = False
        with pytest.raises(CommandRejectedError) as info:
            await robot.follow(route)
        assert info.value.code == "timeout"


def test_the_fake_runs_from_the_choral_command_line() -> None:
    from adapters import fake_ground
    from choral_daemon.cli import build_parser

    args = build_parser().parse_args(
        ["sim", "ground", "--zenoh", "tcp/127.0.0.1:7447", "--namespace", "ugv1", "--fault", "stuck:10:5"]
    )
    assert args.run is fake_ground.run
    assert args.namespace == "ugv1" and args.speed == 0.5 and args.distro == "humble"
    assert [(f.kind.value, f.at_s, f.duration_s) for f in args.fault] == [("stuck", 10.0, 5.0)]
