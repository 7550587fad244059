"""The command socket, ``choral ctl`` and ``choral daemon``: every command over a real socket."""

from __future__ import annotations

import asyncio
import contextlib
import grp
import io
import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import pytest_asyncio
import structlog

from choral_daemon.cli import build_parser, ctl, main
from choral_daemon.config import DaemonConfig, RobotConfig
from choral_daemon.control import (
    MAX_LINE,
    ControlError,
    ControlServer,
    PeerPolicy,
    peer_credentials,
    resolve_group,
    user_groups,
)
from choral_daemon.daemon import Daemon
from choral_daemon.mission import ReplanPolicy
from choral_daemon.notify import Notifier, Watchdog, watchdog_interval_s
from choral_daemon.service import Supervisor
from planners.scenarios import orchard_team

REPO = Path(__file__).resolve().parents[1]
DEPOT = (1.5, 1.5)  # the built-in orchard's depot
NEW_TARGET = (5.0, 2.0)  # free ground near the depot, 1.9 m from the nearest obstacle
TERMINAL = ("DONE", "ABORTED", "FAILED")


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A directory with a short path: AF_UNIX socket paths are limited to 107 bytes."""
    path = Path(tempfile.mkdtemp(prefix="choral-", dir="/tmp"))
    yield path
    shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def quiet_logs() -> Iterator[None]:
    """Keep the daemon's log lines out of captured stdout."""
    structlog.configure(logger_factory=structlog.ReturnLoggerFactory())
    yield
    structlog.reset_defaults()


def make_daemon(short_dir: Path) -> Daemon:
    config = DaemonConfig(
        socket=short_dir / "choral.sock",
        state_dir=short_dir / "state",
        time_scale=20.0,
        robots=tuple(RobotConfig(r) for r in orchard_team().robots),
        # behind_schedule_s: a paused mission keeps its old schedule (see the report), so a
        # long pause would mark every robot late on resume.
        policy=ReplanPolicy(lost_after_s=5, behind_schedule_s=1e6, replan_time_limit_s=0.5),
    )
    return Daemon(config, default_start=DEPOT)


class Client:
    """One JSON-lines connection to the command socket."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader = reader
        self.writer = writer

    @classmethod
    async def open(cls, path: Path) -> Client:
        reader, writer = await asyncio.open_unix_connection(os.fspath(path), limit=1 << 22)
        return cls(reader, writer)

    async def send(self, request: dict[str, Any] | bytes) -> None:
        data = request if isinstance(request, bytes) else json.dumps(request).encode()
        self.writer.write(data + b"\n")
        await self.writer.drain()

    async def line(self, timeout_s: float = 10.0) -> dict[str, Any] | None:
        raw = await asyncio.wait_for(self.reader.readline(), timeout_s)
        if not raw:
            return None
        assert raw.endswith(b"\n")
        doc = json.loads(raw)
        assert isinstance(doc, dict)
        return doc

    async def ask(self, request: dict[str, Any] | bytes) -> dict[str, Any]:
        await self.send(request)
        reply = await self.line()
        assert reply is not None, f"no reply to {request!r}"
        return reply

    async def ok(self, request: dict[str, Any]) -> dict[str, Any]:
        reply = await self.ask(request)
        assert reply["ok"] is True, reply
        return reply

    async def error(self, request: dict[str, Any] | bytes, *words: str) -> str:
        reply = await self.ask(request)
        assert reply["ok"] is False and set(reply) == {"ok", "error"}, reply
        for w in words:
            assert w in reply["error"], (w, reply["error"])
        return str(reply["error"])

    async def close(self) -> None:
        self.writer.close()
        with contextlib.suppress(OSError):
            await self.writer.wait_closed()


@contextlib.asynccontextmanager
async def connect(path: Path) -> AsyncIterator[Client]:
    client = await Client.open(path)
    try:
        yield client
    finally:
        await client.close()


def state_of(report: dict[str, Any]) -> tuple[str, dict[int, str]]:
    return report["phase"], {t["id"]: t["status"] for t in report["targets"]}


async def wait_report(client: Client, until: Any, timeout_s: float, what: str) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        report: dict[str, Any] = (await client.ok({"cmd": "status"}))["report"]
        if until(report):
            return report
        assert report["phase"] not in TERMINAL, f"the mission ended ({report['phase']}) before {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}; phase {report['phase']}"
        await asyncio.sleep(0.05)


def run_ctl(*argv: str) -> tuple[int, str, str]:
    """``choral ctl ARGV`` through the real parser; (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    code = ctl.run(build_parser().parse_args(["ctl", *argv]), out=out, err=err)
    return code, out.getvalue(), err.getvalue()


# -- who may connect ---------------------------------------------------------------------------


def test_peer_policy_allows_root_the_daemon_user_and_group_members_only() -> None:
    alone = PeerPolicy(own_uid=1000)
    assert alone.refusal(0, 0) is None
    assert alone.refusal(1000, 4242) is None
    why = alone.refusal(1001, 1001)
    assert why is not None and "uid 1001" in why and "permission denied" in why

    members = {2000: {100, 4242}}
    team = PeerPolicy(
        own_uid=1000, group="ops", group_gid=4242, groups_of=lambda uid: members.get(uid, set())
    )
    assert team.refusal(1001, 4242) is None  # the group is the peer's primary group
    assert team.refusal(2000, 100) is None  # a supplementary member per the group database
    why = team.refusal(3000, 100)
    assert why is not None and "'ops'" in why and "uid 3000" in why


def test_group_and_credential_lookups() -> None:
    assert 0 in user_groups(0)
    assert user_groups(987_654_321) == set()
    assert resolve_group(grp.getgrgid(0).gr_name) == 0
    assert resolve_group("4242") == 4242
    with pytest.raises(ControlError, match="no-such-group-here"):
        resolve_group("no-such-group-here")
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    with a, b:
        assert peer_credentials(a) == (os.getpid(), os.geteuid(), os.getegid())


# -- the socket file -----------------------------------------------------------------------------


async def test_socket_file_mode_group_stale_file_and_removal(short_dir: Path) -> None:
    daemon = make_daemon(short_dir)  # not started: the socket itself is under test
    path = short_dir / "run" / "choral.sock"
    # A group other than ours that we may give the socket to (any one, as root).
    candidates = [g.gr_gid for g in grp.getgrall()] if os.geteuid() == 0 else os.getgroups()
    gid = next((g for g in candidates if g != os.getegid()), None)
    group = None if gid is None else grp.getgrgid(gid).gr_name

    path.parent.mkdir()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(os.fspath(path))  # a socket file nobody listens on, as a killed daemon leaves
    stale.close()
    async with asyncio.timeout(10), ControlServer(daemon, path, group=group):
        st = path.stat()
        assert stat.S_ISSOCK(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o660
        if group is not None:
            assert st.st_gid == grp.getgrnam(group).gr_gid
        async with connect(path) as c:
            assert (await c.ok({"cmd": "status"}))["report"]["phase"] == "IDLE"
        with pytest.raises(ControlError, match="another daemon is listening"):
            await ControlServer(daemon, path).start()
        assert path.exists()
    assert not path.exists()

    nested = short_dir / "new" / "nested" / "c.sock"  # missing parent directories are made
    async with asyncio.timeout(10), ControlServer(daemon, nested):
        assert stat.S_ISSOCK(nested.stat().st_mode)

    path.write_text("not a socket")
    with pytest.raises(ControlError, match="not a socket"):
        await ControlServer(daemon, path).start()
    with pytest.raises(ControlError, match="no such group"):
        await ControlServer(daemon, short_dir / "x.sock", group="no-such-group-here").start()
    with pytest.raises(ControlError, match="too long"):
        await ControlServer(daemon, short_dir / ("x" * 120)).start()


# -- malformed requests --------------------------------------------------------------------------


async def test_malformed_requests_get_an_error_and_change_nothing(short_dir: Path) -> None:
    daemon = make_daemon(short_dir)
    server = ControlServer(daemon, short_dir / "c.sock")
    async with asyncio.timeout(20), server, connect(server.path) as c:
        before = (await c.ok({"cmd": "status"}))["report"]
        await c.error(b"{not json", "not valid JSON")
        await c.error(b'{"cmd": "add-target", "x": NaN, "y": 1}', "NaN")
        await c.error(b"\xff\xfe", "UTF-8")
        await c.error(b'["status"]', "JSON object", "array")
        await c.error(b"42", "JSON object")
        await c.error({"command": "status"}, 'missing "cmd"')
        await c.error({"cmd": 7}, '"cmd" must be a string')
        await c.error({"cmd": "launch"}, "unknown command 'launch'", "add-target")
        await c.error({"cmd": "add-target", "x": 1}, "add-target", "missing argument 'y'")
        await c.error({"cmd": "add-target", "x": "1", "y": 2}, "argument 'x' must be a number", '"1"')
        await c.error({"cmd": "add-target", "x": True, "y": 2}, "argument 'x' must be a number")
        await c.error({"cmd": "remove-target", "id": 1.5}, "argument 'id' must be an integer")
        await c.error({"cmd": "remove-target", "id": "3"}, "argument 'id' must be an integer")
        await c.error({"cmd": "disable-robot", "name": ""}, "argument 'name' must be a non-empty string")
        await c.error({"cmd": "return-home"}, "missing argument 'name'")
        await c.error({"cmd": "events", "after": -1}, "argument 'after' must be an integer >= 0")
        await c.error({"cmd": "events", "follow": "yes"}, "argument 'follow' must be true or false")
        await c.error({"cmd": "pause", "now": True}, "pause: unexpected argument(s) ['now']")
        await c.error({"cmd": "submit"}, "submit: give exactly one of 'path'")
        await c.error({"cmd": "submit", "path": "mission.toml"}, "must be an absolute path")
        await c.error({"cmd": "submit", "path": str(short_dir / "none.toml")}, "none.toml", "cannot read")
        await c.error({"cmd": "submit", "mission": {"name": "m"}}, "inline mission", "scenario")
        unknown_robot = {"name": "m", "scenario": "orchard", "robots": ["r9"]}
        await c.error({"cmd": "submit", "mission": unknown_robot}, "robots this daemon does not have")
        # Nothing runs: every mission command is refused, naming itself.
        await c.error({"cmd": "pause"}, "pause: no mission")
        await c.error({"cmd": "resume"}, "resume: no mission")
        await c.error({"cmd": "abort"}, "abort: no mission")
        await c.error({"cmd": "replan"}, "replan: no mission")
        await c.error({"cmd": "add-target", "x": 1, "y": 2}, "add-target: no mission")
        await c.error({"cmd": "remove-target", "id": 0}, "remove-target: no mission")
        await c.error({"cmd": "enable-robot", "name": "uav1"}, "enable-robot: no mission")
        await c.error({"cmd": "return-home", "name": "all"}, "return-home: no mission")
        # A line longer than the limit is skipped whole, and the next one is read as usual.
        await c.error(b'{"cmd": "status", "pad": "' + b"x" * (MAX_LINE + 10) + b'"}', "longer than")
        await c.send(b"   ")  # blank lines are ignored, not answered
        assert (await c.ok({"cmd": "events"}))["events"] == []
        assert (await c.ok({"cmd": "status"}))["report"] == before


async def test_refused_peer_end_to_end(short_dir: Path) -> None:
    if os.geteuid() != 0:
        pytest.skip("needs root to run a client under another uid")
    python = next((p for p in ("/usr/bin/python3", sys.executable) if _world_executable(Path(p))), None)
    if python is None:
        pytest.skip("no Python interpreter that an unprivileged user may run")
    nobody, gid = 65534, 4242
    client = textwrap.dedent("""
        import contextlib, socket, sys
        s = socket.socket(socket.AF_UNIX)
        s.connect(sys.argv[1])
        with contextlib.suppress(OSError):  # a refused peer may be hung up on before it sends
            s.sendall(b'{"cmd": "status"}\\n')
        print(s.makefile().readline().strip())
    """)
    short_dir.chmod(0o755)
    daemon = make_daemon(short_dir)
    async with asyncio.timeout(20), ControlServer(daemon, short_dir / "c.sock", group=str(gid)) as server:
        server.path.chmod(0o666)  # let the filesystem through: the credential check is under test

        async def as_user(group: int) -> dict[str, Any]:
            proc = await asyncio.create_subprocess_exec(
                python, "-I", "-c", client, str(server.path),
                user=nobody, group=group, extra_groups=[], stdout=subprocess.PIPE,
            )  # fmt: skip
            out, _ = await proc.communicate()
            assert proc.returncode == 0
            doc: dict[str, Any] = json.loads(out)
            return doc

        refused = await as_user(nobody)
        assert refused["ok"] is False and "permission denied" in refused["error"]
        assert f"uid {nobody}" in refused["error"] and f"gid {gid}" in refused["error"]
        allowed = await as_user(gid)  # the configured group as its primary group
        assert allowed["ok"] is True and allowed["report"]["phase"] == "IDLE"


class RefuseEveryone(PeerPolicy):
    def refusal(self, uid: int, gid: int) -> str | None:
        return f"permission denied: uid {uid} is not on the list"


async def test_ctl_prints_the_refusal(short_dir: Path) -> None:
    daemon = make_daemon(short_dir)
    policy = RefuseEveryone(own_uid=os.geteuid())
    async with asyncio.timeout(10), ControlServer(daemon, short_dir / "c.sock", policy=policy) as server:
        code, out, err = await asyncio.to_thread(run_ctl, "--socket", str(server.path), "status")
    assert code == 1 and out == ""
    assert f"choral ctl status: error: permission denied: uid {os.geteuid()} is not on the list" in err


def _world_executable(path: Path) -> bool:
    real = path.resolve()
    if not real.exists() or not real.stat().st_mode & stat.S_IXOTH:
        return False
    return all(p.stat().st_mode & stat.S_IXOTH for p in real.parents)


# -- a whole mission over the socket -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Live:
    daemon: Daemon
    server: ControlServer

    @property
    def path(self) -> Path:
        return self.server.path


@pytest_asyncio.fixture
async def live(short_dir: Path) -> AsyncIterator[Live]:
    """A started daemon (simulated orchard team, 20x time) and its command socket."""
    daemon = make_daemon(short_dir)
    server = ControlServer(daemon, short_dir / "choral.sock")
    async with asyncio.timeout(30), Supervisor([daemon, server]):
        yield Live(daemon, server)


async def _follow(path: Path, into: list[dict[str, Any]]) -> None:
    async with connect(path) as c:
        assert await c.ask({"cmd": "events", "follow": True}) == {"ok": True, "following": True}
        while (event := await c.line(timeout_s=60)) is not None:
            into.append(event)


async def test_mission_commands_over_the_socket(live: Live, short_dir: Path, quiet_logs: None) -> None:
    path = live.path
    followed: list[dict[str, Any]] = []
    follower = asyncio.create_task(_follow(path, followed))
    async with asyncio.timeout(90), connect(path) as c:
        # A first mission, inline: sent home and aborted right after its first dispatch, so
        # the robots are back near the depot for the second (see the report on why). Paused
        # first, so that nothing the robots do before the abort changes the mission.
        reply = await c.ok({"cmd": "submit", "mission": {"name": "first", "scenario": "orchard"}})
        assert reply["mission"] == "first" and isinstance(reply["mission_id"], int)
        await wait_report(c, lambda r: r["phase"] == "MONITOR", 30, "the first dispatch")
        await c.error({"cmd": "submit", "mission": {"name": "again", "scenario": "orchard"}}, "still running")
        assert (await c.ok({"cmd": "pause"}))["phase"] == "PAUSED"
        assert (await c.ok({"cmd": "return-home", "name": "uav1"}))["robots"] == ["uav1"]
        assert (await c.ok({"cmd": "return-home", "name": "all"}))["robots"] == ["uav1", "ugv1", "ugv2"]
        assert (await c.ok({"cmd": "abort"}))["phase"] == "ABORTED"
        after_abort = state_of((await c.ok({"cmd": "status"}))["report"])
        await c.error({"cmd": "pause"}, "pause: no mission is running")
        await c.error({"cmd": "abort"}, "abort: no mission is running")
        await c.error({"cmd": "resume"}, "resume: the mission is not paused")
        await c.error({"cmd": "add-target", "x": 5, "y": 2}, "add-target: no mission is running")
        assert state_of((await c.ok({"cmd": "status"}))["report"]) == after_abort

        # The second mission, from a file.
        mission_file = short_dir / "mission.toml"
        mission_file.write_text('name = "second"\nscenario = "orchard"\ntime_limit_s = 1.0\n')
        assert (await c.ok({"cmd": "submit", "path": str(mission_file)}))["mission"] == "second"
        await wait_report(c, lambda r: r["phase"] == "MONITOR", 30, "the second dispatch")

        # Paused, nothing moves, so refused commands can be seen to change nothing.
        assert (await c.ok({"cmd": "pause"}))["phase"] == "PAUSED"
        before = state_of((await c.ok({"cmd": "status"}))["report"])
        await c.error({"cmd": "pause"}, "already paused")
        await c.error({"cmd": "remove-target", "id": 999}, "remove-target: no target 999")
        await c.error({"cmd": "add-target", "x": -50.0, "y": -50.0}, "add-target", "outside the map")
        await c.error({"cmd": "add-target", "x": "5", "y": 2}, "must be a number")
        await c.error(
            {"cmd": "block", "x": 500.0, "y": 500.0, "radius": 1.0}, "block: the area", "no cell of the map"
        )
        await c.error({"cmd": "disable-robot", "name": "robbie"}, "disable-robot: unknown robot 'robbie'")
        await c.error({"cmd": "enable-robot", "name": "uav1"}, "already enabled")
        await c.error({"cmd": "return-home", "name": "robbie"}, "unknown robot")
        await c.error(b"{oops", "not valid JSON")
        await c.error({"cmd": "submit", "path": str(mission_file)}, "still running")
        assert state_of((await c.ok({"cmd": "status"}))["report"]) == before

        # A block on a robot's way ahead names it held (paused, it stands already), and lifts.
        plan = [e for e in (await c.ok({"cmd": "events"}))["events"] if e["type"] == "plan"][-1]
        robot, route = next(iter(sorted(plan["routes"].items())))
        x, y = route["path"][-1]
        reply = await c.ok({"cmd": "block", "x": x, "y": y, "radius": 0.3})
        assert robot in reply["held"], reply
        robots = {r["name"]: r for r in (await c.ok({"cmd": "status"}))["report"]["robots"]}
        assert robots[robot]["final_state"].startswith(f"holding on route {route['route_id']}")
        await c.ok({"cmd": "unblock", "id": reply["area"]})

        added = (await c.ok({"cmd": "add-target", "x": NEW_TARGET[0], "y": NEW_TARGET[1]}))["target"]
        dropped = [t for t, s in before[1].items() if s == "pending"][-1]
        assert (await c.ok({"cmd": "remove-target", "id": dropped}))["target"] == dropped
        await c.error({"cmd": "remove-target", "id": dropped}, "already removed")
        assert (await c.ok({"cmd": "disable-robot", "name": "ugv2"}))["robot"] == "ugv2"
        robots = {r["name"]: r for r in (await c.ok({"cmd": "status"}))["report"]["robots"]}
        assert robots["ugv2"]["final_state"] == "disabled"
        await c.ok({"cmd": "enable-robot", "name": "ugv2"})
        assert (await c.ok({"cmd": "resume"}))["phase"] in ("MONITOR", "REPLAN")
        await c.ok({"cmd": "replan"})

        # The added target gets planned, dispatched and inspected; the removed one never.
        report = await wait_report(c, lambda r: r["phase"] in TERMINAL, 60, "the second mission to end")
        targets = {t["id"]: t for t in report["targets"]}
        assert report["phase"] == "DONE"
        assert targets[added]["status"] == "inspected" and targets[added]["by"] in ("uav1", "ugv1", "ugv2")
        assert targets[dropped]["status"] == "removed"
        events = (await c.ok({"cmd": "events"}))["events"]
        types = {e["type"] for e in events}
        assert {"target_added", "target_removed", "robot_disabled", "robot_enabled", "plan"} <= types
        ids = [e["id"] for e in events]
        assert ids == sorted(ids) and len(set(ids)) == len(ids)
        assert [e["id"] for e in (await c.ok({"cmd": "events", "after": ids[-3]}))["events"]] == ids[-2:]

        # A new follower gets the mission's events so far first.
        async with connect(path) as f:
            await f.ok({"cmd": "events", "follow": True})
            replay = [await f.line() for _ in range(len(events))]
            assert [e["id"] for e in replay if e] == ids
            phases = [e["phase"] for e in replay if e and e["type"] == "phase"]
            assert phases[:3] == ["SURVEY", "MAP", "PLAN"]
    await asyncio.sleep(0.1)
    # The first follower saw both missions live, one event per line.
    assert all({"id", "type", "at_s"} <= set(e) for e in followed)
    inspected = [e for e in followed if e["type"] == "target_inspected"]
    assert inspected and all(isinstance(e["target"], int) and e["robot"] for e in inspected)
    assert any(e["target"] == added for e in inspected)
    phases = [e["phase"] for e in followed if e["type"] == "phase"]
    assert "ABORTED" in phases and phases[-1] == "DONE"
    assert not follower.done()  # still following: it ends when the server stops
    async with asyncio.timeout(10):
        await live.server.stop()
        await follower


async def test_follow_ends_when_the_server_stops(short_dir: Path) -> None:
    daemon = make_daemon(short_dir)
    server = ControlServer(daemon, short_dir / "c.sock")
    async with asyncio.timeout(10):
        await server.start()
        events: list[dict[str, Any]] = []
        follower = asyncio.create_task(_follow(server.path, events))
        async with connect(server.path) as c:  # a plain connection, closed by the server too
            await c.ok({"cmd": "status"})
            await asyncio.sleep(0.1)
            await server.stop()
            assert await c.line() is None
        await follower  # the stream ended: EOF, no exception
        assert events == []
        assert not server.path.exists()


# -- choral ctl ------------------------------------------------------------------------------------


async def test_ctl_against_a_live_server(
    live: Live, short_dir: Path, quiet_logs: None, capsys: pytest.CaptureFixture[str]
) -> None:
    sock = str(live.path)
    async with asyncio.timeout(60):
        code, out, _ = await asyncio.to_thread(run_ctl, "--socket", sock, "status")
        assert code == 0 and "phase IDLE" in out and "uav1" in out and "ugv2" in out
        code, out, err = await asyncio.to_thread(run_ctl, "--socket", sock, "pause")
        assert code == 1 and out == "" and "choral ctl pause: error: pause: no mission" in err
        code, out, err = await asyncio.to_thread(run_ctl, "--socket", str(short_dir / "gone.sock"), "status")
        assert code == 3 and str(short_dir / "gone.sock") in err

        mission = short_dir / "m.toml"
        mission.write_text('name = "cli"\nscenario = "orchard"\ntime_limit_s = 1.0\n')
        code, out, err = await asyncio.to_thread(run_ctl, "--socket", sock, "submit", str(mission))
        assert code == 0 and "'cli'" in out, err
        async with connect(live.path) as c:
            await wait_report(c, lambda r: r["phase"] == "MONITOR", 30, "dispatch")
        # A survey update, read by ctl and sent whole: the mission's map with a new obstacle
        # in a corner; a map of another size is refused, naming both sizes.
        from planners.grid import make_grid
        from planners.maps import save_map
        from planners.scenarios import scenario

        grid = scenario("orchard").grid
        labels = grid.labels.copy()
        obstacle = next(i for i, k in enumerate(grid.classes) if k.kind.value == "obstacle")
        labels[:5, :5] = obstacle
        update = make_grid(
            labels, grid.classes, resolution=grid.resolution, origin=grid.origin, depot=grid.depot
        )
        up = (grid.origin[0], grid.origin[1] + 20 * grid.resolution)  # 20 rows up: 10 beyond the top
        smaller = make_grid(labels[:-10].copy(), grid.classes, resolution=grid.resolution, origin=up)
        save_map(update, short_dir / "update")
        save_map(smaller, short_dir / "smaller")
        code, out, err = await asyncio.to_thread(
            run_ctl, "--socket", sock, "map", str(short_dir / "smaller/map.yaml")
        )
        spans = f"{grid.width} x {grid.height - 10} cells (columns x rows) from column 0, row 20 reach beyond"
        assert code == 1 and spans in err, err
        code, out, err = await asyncio.to_thread(
            run_ctl, "--socket", sock, "map", str(short_dir / "nothing.yaml")
        )
        assert code != 0 and "nothing.yaml" in err and out == ""
        for argv, said in [
            (["map", str(short_dir / "update/map.yaml")], "map update 1: "),
            (["pause"], "paused (phase PAUSED)"),
            (["add-target", str(NEW_TARGET[0]), str(NEW_TARGET[1])], "added target"),
            (["disable-robot", "ugv1"], "disabled ugv1"),
            (["enable-robot", "ugv1"], "enabled ugv1"),
            (["resume"], "resumed"),
            (["replan"], "replan requested"),
            (["return-home", "ugv2"], "returning home: ugv2"),
        ]:
            code, out, err = await asyncio.to_thread(run_ctl, "--socket", sock, *argv)
            assert code == 0 and said in out, (argv, out, err)
        code, _, err = await asyncio.to_thread(run_ctl, "--socket", sock, "remove-target", "999")
        assert code == 1 and "no target 999" in err
        code, out, _ = await asyncio.to_thread(run_ctl, "--socket", sock, "status")
        assert code == 0 and "mission 'cli'" in out and "inspected" in out and "sent home" in out
        assert "map update 1 (surveys/" in out

        # Through main(), as the console script runs it.
        capsys.readouterr()
        assert await asyncio.to_thread(main, ["ctl", "--socket", sock, "status", "--json"]) == 0
        report = json.loads(capsys.readouterr().out)
        assert report["schema"] == "choral.report/1" and report["mission"] == "cli"
        assert await asyncio.to_thread(main, ["ctl", "--socket", sock, "events"]) == 0
        lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
        assert lines and all({"id", "type", "at_s"} <= set(e) for e in lines)

        code, out, _ = await asyncio.to_thread(run_ctl, "--socket", sock, "abort")
        assert code == 0 and "aborted" in out
        # events --follow prints the backlog and then waits, until the server goes away.
        follow = asyncio.create_task(asyncio.to_thread(run_ctl, "--socket", sock, "events", "--follow"))
        await asyncio.sleep(0.5)
        assert not follow.done()
        await live.server.stop()
        code, out, _ = await follow
        assert code == 0
        followed = [json.loads(line) for line in out.splitlines()]
        assert [e["id"] for e in followed[: len(lines)]] == [e["id"] for e in lines]
        # (an abort can be followed by a plan_superseded event, from the plan then in flight)
        assert any(e["type"] == "phase" and e.get("phase") == "ABORTED" for e in followed)


# -- notify ----------------------------------------------------------------------------------------


def _notify_listener(path: Path | str) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path if isinstance(path, str) else os.fspath(path))
    sock.settimeout(5)
    return sock


def test_notifier_paths_abstract_names_and_unset(short_dir: Path) -> None:
    assert not Notifier.from_env({}).ready()
    with _notify_listener(short_dir / "notify") as listener:
        n = Notifier.from_env({"NOTIFY_SOCKET": str(short_dir / "notify")})
        assert n.ready(status="up") and n.watchdog() and n.stopping()
        assert listener.recv(4096) == b"READY=1\nSTATUS=up"
        assert listener.recv(4096) == b"WATCHDOG=1"
        assert listener.recv(4096) == b"STOPPING=1"
        n.close()
    name = f"choral-test-{os.getpid()}"
    with _notify_listener("\0" + name) as listener:
        n = Notifier(f"@{name}")
        assert n.status("multi\nline")
        assert listener.recv(4096) == b"STATUS=multi line"
        n.close()
    gone = Notifier(str(short_dir / "nobody-listens"))
    assert gone.watchdog() is False  # a failed send is reported, never raised
    gone.close()


def test_watchdog_interval_from_the_environment() -> None:
    assert watchdog_interval_s({}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "30000000"}) == 15.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": str(os.getpid())}) == 15.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "30000000", "WATCHDOG_PID": "1"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None


async def test_watchdog_pings_and_reports_status_changes(short_dir: Path) -> None:
    phase = ["IDLE"]
    with _notify_listener(short_dir / "n") as listener:
        listener.setblocking(False)
        notifier = Notifier(str(short_dir / "n"))
        async with (
            asyncio.timeout(5),
            Watchdog(notifier, interval_s=0.05, status=lambda: phase[0], poll_s=0.02),
        ):
            await asyncio.sleep(0.3)
            phase[0] = "MONITOR"
            await asyncio.sleep(0.3)
        notifier.close()
        got = []
        with contextlib.suppress(BlockingIOError):
            while True:
                got.append(listener.recv(4096))
    assert got.count(b"STATUS=IDLE") == 1 and got.count(b"STATUS=MONITOR") == 1
    assert 5 <= got.count(b"WATCHDOG=1") <= 20


# -- choral daemon ---------------------------------------------------------------------------------


def test_daemon_config_error_exits_2_naming_file_and_field(
    short_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = short_dir / "bad.toml"
    bad.write_text('[daemon]\ntime_scale = -1\n[[robots]]\nname = "a"\nplatform = "ground"\nspeed = 1\n')
    assert main(["daemon", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("choral daemon: error: ") and str(bad) in err and "daemon.time_scale" in err
    assert main(["daemon", "--config", str(short_dir / "missing.toml")]) == 2
    assert "missing.toml" in capsys.readouterr().err


def test_choral_daemon_process_answers_status_and_stops_on_sigterm(short_dir: Path) -> None:
    example = (REPO / "config" / "choral.example.toml").read_text()
    sock, state = short_dir / "d.sock", short_dir / "state"
    config = example.replace("/tmp/choral/choral.sock", str(sock)).replace("/tmp/choral/state", str(state))
    assert config != example
    (short_dir / "choral.toml").write_text(config)
    notify = _notify_listener(short_dir / "notify")
    env = {
        **os.environ,
        "NOTIFY_SOCKET": str(short_dir / "notify"),
        "WATCHDOG_USEC": "400000",  # a ping every 0.2 s
    }
    env.pop("WATCHDOG_PID", None)
    proc = subprocess.Popen(
        [sys.executable, "-m", "choral_daemon.cli", "daemon", "--config", "choral.toml"],
        cwd=short_dir, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    try:
        # Start-up waits for the planning worker's warm-up; on a fresh install that compiles the
        # planning kernels (about 30 s on two cores), later starts load them from numba's cache.
        deadline = time.monotonic() + 120
        while True:
            assert proc.poll() is None, proc.communicate()
            try:
                with ctl.ControlClient(sock, timeout_s=5) as client:
                    report = client.request("status")["report"]
                break
            except ctl.CtlError:
                assert time.monotonic() < deadline, "the daemon did not answer in 120 s"
                time.sleep(0.1)
        assert report["phase"] == "IDLE" and [r["name"] for r in report["robots"]] == ["uav1", "ugv1", "ugv2"]
        assert stat.S_IMODE(sock.stat().st_mode) == 0o660
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    with notify:
        notify.setblocking(False)
        messages = []
        with contextlib.suppress(BlockingIOError):
            while True:
                messages.append(notify.recv(4096).decode())
    assert proc.returncode == 0, err.decode()
    assert not sock.exists()
    assert messages[0].startswith("READY=1\nSTATUS=listening on ")
    assert any(m.startswith("STATUS=idle") for m in messages)
    assert messages.count("WATCHDOG=1") >= 2
    assert messages[-1].startswith("STOPPING=1")
    logs = [json.loads(line) for line in out.decode().splitlines()]
    names = [e["event"] for e in logs]
    assert "daemon_ready" in names and "signal_received" in names and names[-1] == "daemon_stopped"
    assert all({"level", "timestamp"} <= set(e) for e in logs)


@pytest.mark.parametrize(
    ("argv", "argument", "bad"),
    [
        (["add-target", "nan", "5"], "x", "nan"),
        (["add-target", "5", "inf"], "y", "inf"),
        (["block", "5", "5", "Infinity"], "radius", "Infinity"),
        (["block", "5", "5", "1", "--for-s", "nan"], "--for-s", "nan"),
        (["add-target", "five", "5"], "x", "five"),
    ],
)
def test_ctl_refuses_a_number_that_is_not_finite_naming_the_argument(
    argv: list[str], argument: str, bad: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["ctl", *argv])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    what = "a number" if bad == "five" else "a finite number"
    assert f"choral ctl {argv[0]}: error: argument {argument}: expected {what}, got {bad!r}" in err


def test_status_lists_what_is_left_and_what_a_waiting_mission_waits_for() -> None:
    report = {
        "mission": "m",
        "phase": "MONITOR",
        "at_s": 5.0,
        "targets": [{"id": 1, "status": "inspected"}, {"id": 2, "status": "removed"}],
        "waiting_for": ["uav1 (lost: no telemetry for 10 s)", "blocked area 2 (lifts at 40 s)"],
        "robots": [],
    }
    lines = ctl.format_status(report).splitlines()
    assert lines[1] == "targets 1/1 inspected (1 removed)"
    assert lines[2] == "waiting for uav1 (lost: no telemetry for 10 s), blocked area 2 (lifts at 40 s)"
    report["targets"] = [{"id": 1, "status": "unserved"}, {"id": 2, "status": "removed"}]
    report["waiting_for"] = []
    lines = ctl.format_status(report).splitlines()
    assert lines[1] == "targets 0/1 inspected (1 unserved, 1 removed)" and not lines[2].startswith("waiting")


def test_block_and_map_name_the_robots_they_hold() -> None:
    from choral_daemon.cli.ctl import _say

    reply = {"area": 3, "held": ["ugv1", "ugv2"], "phase": "REPLAN"}
    assert _say(reply, "block") == (
        "blocked area 3; holding ugv1, ugv2 until the replan: the way ahead comes into it (phase REPLAN)"
    )
    assert _say({"area": 4, "held": []}, "block") == "blocked area 4"
    assert _say({"area": 6, "held": ["ugv1"], "home": ["ugv2"]}, "block") == (
        "blocked area 6; holding ugv1 until the replan: the way ahead comes into it; sending ugv2 home"
        " again by a way that knows it"
    )
    assert _say({"area": 5, "held": [], "rerouted": ["uav1"], "phase": "SURVEY"}, "block") == (
        "blocked area 5; the survey flight of uav1 goes around it (phase SURVEY)"
    )
    assert _say({"update": 1, "changed": 700, "held": ["uav1"]}, "map") == (
        "map update 1: 700 cells changed; holding uav1 until the replan: the way ahead comes near an"
        " obstacle it adds"
    )
