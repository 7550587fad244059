"""The operator command socket: a Unix stream socket speaking JSON lines.

Each request is one JSON object on one line, ``{"cmd": "pause"}`` or ``{"cmd": "add-target",
"x": 3.0, "y": 4.5}``; each gets exactly one reply line, ``{"ok": true, ...}`` or ``{"ok":
false, "error": "..."}``. A malformed request gets an error reply that says what was wrong,
changes nothing, and leaves the connection open for the next line.

``{"cmd": "events", "follow": true}`` is answered with ``{"ok": true, "following": true}``;
from then on the connection carries one event object per line (``id``, ``type``, ``at_s``
and the event's data), first those after ``after`` and then live ones, until the client
hangs up or the server stops. Lines a follower sends are ignored.

Who may connect: root, the daemon's own user, and members of the configured group (as the
peer's primary group at connect time, or as listed for its user in the group database). The
socket file is ``0660`` and belongs to that group, and every connection's credentials
(``SO_PEERCRED``) are checked again, so a socket left open by mistake still refuses.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import grp
import json
import math
import os
import pwd
import socket
import stat
import struct
from collections.abc import Awaitable, Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from .config import ConfigError, load_mission, mission_from_dict
from .daemon import Daemon
from .journal import EventRecord, JournalError
from .locks import LockError, PidLock
from .mission import CommandError, MissionSpec, Outcome
from .mission.runner import MissionRunner
from .mission_check import in_thread
from .service import Service

log = structlog.get_logger("choral.control")

#: Longest request line in bytes (an inline mission with many targets fits easily).
MAX_LINE = 1 << 20
#: Events a follower may fall behind before it is disconnected.
FOLLOW_BACKLOG = 10_000
#: sun_path holds 108 bytes including the terminating NUL.
MAX_SOCKET_PATH = 107
#: Open connections at most (well under systemd's default of 1,024 open files); at the cap the
#: connection idle the longest makes room for a new one.
MAX_CONNECTIONS = 256
#: Connections the kernel queues for accept (asyncio's default, 100, overflows under a burst).
LISTEN_BACKLOG = 1024
#: Connections following events at most (they are never idle, so they are capped apart).
MAX_FOLLOWERS = 64
#: Seconds a connection may wait without sending a whole request line before it is closed.
IDLE_TIMEOUT_S = 60.0
#: Seconds a client may take to read a reply (or the events it follows) before it is dropped.
WRITE_TIMEOUT_S = 30.0


class ControlError(Exception):
    """The command socket cannot be set up (path, permissions, group)."""


class RequestError(Exception):
    """A request line that cannot be understood; nothing was changed."""


# -- who may connect -------------------------------------------------------------------------


def user_groups(uid: int) -> set[int]:
    """Every group the user ``uid`` belongs to per the user and group databases (empty if unknown)."""
    try:
        entry = pwd.getpwuid(uid)
    except KeyError:
        return set()
    return set(os.getgrouplist(entry.pw_name, entry.pw_gid))


def resolve_group(name: str) -> int:
    """A group name (or a numeric gid) to its gid."""
    try:
        return grp.getgrnam(name).gr_gid
    except KeyError:
        if name.isdigit():
            return int(name)
        raise ControlError(f"daemon.group {name!r}: no such group on this host") from None


@dataclass(frozen=True, slots=True)
class PeerPolicy:
    """Who may use the socket: root, ``own_uid``, and members of ``group`` when one is set."""

    own_uid: int
    group: str | None = None
    group_gid: int | None = None
    groups_of: Callable[[int], set[int]] = user_groups

    @classmethod
    def for_group(cls, group: str | None, own_uid: int | None = None) -> PeerPolicy:
        uid = os.geteuid() if own_uid is None else own_uid
        return cls(uid, group, None if group is None else resolve_group(group))

    def refusal(self, uid: int, gid: int) -> str | None:
        """None when a peer with these credentials may connect, else why not."""
        if uid in (0, self.own_uid):
            return None
        if self.group_gid is not None and (gid == self.group_gid or self.group_gid in self.groups_of(uid)):
            return None
        allowed = f"root, the daemon's user (uid {self.own_uid})"
        if self.group is not None:
            allowed += f" or a member of group {self.group!r} (gid {self.group_gid})"
        return f"permission denied: uid {uid} (gid {gid}) is not {allowed}"


def peer_credentials(sock: Any) -> tuple[int, int, int]:
    """``(pid, uid, gid)`` of the process at the other end of a connected Unix socket."""
    fmt = "3i"
    raw = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize(fmt))
    pid, uid, gid = struct.unpack(fmt, raw)
    return int(pid), int(uid), int(gid)


# -- request validation ----------------------------------------------------------------------


#: The largest coordinate or other number a request may carry (metres: 1000 km).
MAX_NUMBER = 1e6
#: The largest integer a request may carry (SQLite's integers are 64-bit).
MAX_INT = 2**63 - 1
#: The longest name (robot, group) and path in a request.
MAX_NAME, MAX_PATH = 256, 4096
#: How deeply a request's objects and arrays may nest (an inline mission needs 3).
MAX_DEPTH = 16


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    if _is_int(v):
        return bool(-MAX_NUMBER <= v <= MAX_NUMBER)  # compared as integers: never overflows
    return isinstance(v, float) and math.isfinite(v) and abs(v) <= MAX_NUMBER


def _is_text(v: Any, longest: int) -> bool:
    if not isinstance(v, str) or not 0 < len(v) <= longest or "\0" in v:
        return False
    try:
        v.encode("utf-8")  # a lone surrogate ("\ud800") is valid JSON but no file name or text
    except UnicodeEncodeError:
        return False
    return True


#: argument kind -> (check, what the reply calls it)
_KINDS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "number": (_is_number, f"a number in -{MAX_NUMBER:g}..{MAX_NUMBER:g}"),
    "int": (lambda v: _is_int(v) and -MAX_INT <= v <= MAX_INT, "an integer of at most 64 bits"),
    "count": (lambda v: _is_int(v) and 0 <= v <= MAX_INT, "an integer >= 0 of at most 64 bits"),
    "name": (lambda v: _is_text(v, MAX_NAME), f"a non-empty string of at most {MAX_NAME} characters"),
    "path": (lambda v: _is_text(v, MAX_PATH), "a non-empty path without NUL characters"),
    "bool": (lambda v: isinstance(v, bool), "true or false"),
    "object": (lambda v: isinstance(v, dict), "an object"),
}


def _too_deep(value: Any, limit: int = MAX_DEPTH) -> bool:
    """Whether objects and arrays nest more than ``limit`` deep in ``value`` (without recursion)."""
    level: list[Any] = [value]
    for _ in range(limit + 1):
        inner: list[Any] = []
        for v in level:
            if isinstance(v, dict):
                inner.extend(v.values())
            elif isinstance(v, list):
                inner.extend(v)
        if not inner:
            return False
        level = inner
    return True


@dataclass(frozen=True, slots=True)
class Arg:
    name: str
    kind: str
    required: bool = True


def _check_args(cmd: str, request: Mapping[str, Any], spec: tuple[Arg, ...]) -> dict[str, Any]:
    known = {a.name for a in spec}
    extra = sorted(k for k in request if k != "cmd" and k not in known)
    if extra:
        expected = ", ".join(a.name for a in spec) or "none"
        raise RequestError(f"{cmd}: unexpected argument(s) {extra}; expected: {expected}")
    args: dict[str, Any] = {}
    for a in spec:
        check, what = _KINDS[a.kind]
        if a.name not in request:
            if a.required:
                raise RequestError(f"{cmd}: missing argument {a.name!r} ({what})")
            continue
        value = request[a.name]
        if not check(value):
            raise RequestError(f"{cmd}: argument {a.name!r} must be {what}, got {_shown(value)}")
        args[a.name] = value
    return args


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def parse_request(line: bytes) -> dict[str, Any]:
    """One request line to its JSON object, or :class:`RequestError` saying what is wrong."""
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as e:
        raise RequestError(f"not UTF-8 text (byte {e.start})") from None
    try:
        request = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise RequestError(f"not valid JSON: {e.msg} at column {e.colno}") from None
    except ValueError as e:  # NaN, Infinity, an integer of more than 4300 digits
        raise RequestError(f"not valid JSON: {e}") from None
    except RecursionError:
        raise RequestError(f"nested too deeply (at most {MAX_DEPTH} levels)") from None
    if _too_deep(request):
        raise RequestError(f"nested too deeply (at most {MAX_DEPTH} levels)")
    if not isinstance(request, dict):
        kind = type(request).__name__.replace("dict", "object").replace("list", "array")
        raise RequestError(f'a request must be a JSON object like {{"cmd": "status"}}, got {kind}')
    if "cmd" not in request:
        raise RequestError(f'missing "cmd"; commands: {", ".join(sorted(COMMANDS))}')
    if not isinstance(request["cmd"], str):
        raise RequestError(f'"cmd" must be a string, got {_shown(request["cmd"])}')
    return request


def _shown(value: Any) -> str:
    """A value from a request, as JSON, shortened for a reply."""
    try:
        text = json.dumps(value)
    except (ValueError, RecursionError):
        text = f"a {type(value).__name__}"
    return text if len(text) <= 80 else text[:77] + "..."


def _json_default(value: Any) -> Any:
    item = getattr(value, "item", None)  # numpy scalars
    if callable(item):
        return item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def encode(obj: Mapping[str, Any]) -> bytes:
    return (json.dumps(obj, separators=(",", ":"), default=_json_default) + "\n").encode()


def event_dict(record: EventRecord) -> dict[str, Any]:
    return {"id": record.id, **record.as_dict()}


# -- commands --------------------------------------------------------------------------------

Reply = dict[str, Any]
Handler = Callable[[Daemon, dict[str, Any]], Awaitable[Reply]]


async def _status(d: Daemon, a: dict[str, Any]) -> Reply:
    return {"report": d.status()}


#: Seconds the daemon gives itself to read a mission file (a regular file of at most 1 MiB).
READ_TIMEOUT_S = 5.0


def _read_mission(path: Path) -> MissionSpec:
    """A mission file the daemon reads itself: a regular UTF-8 TOML file of at most 1 MiB."""
    return load_mission(path)


async def _prepare_submit(d: Daemon, a: dict[str, Any]) -> dict[str, Any]:
    """Everything ``submit`` checks before it takes the command lock: the mission file read
    (only a regular file of bounded size, with a time limit), its schema, and its world
    loaded (off the event loop, with a time limit). A mission that cannot run is refused
    here, with its reason."""
    if ("path" in a) == ("mission" in a):
        raise RequestError(
            "submit: give exactly one of 'path' (a mission TOML file the daemon can read) "
            "or 'mission' (the mission as an object)"
        )
    if "source" in a and "mission" not in a:
        raise RequestError("submit: 'source' names the file an inline 'mission' came from")
    try:
        if "path" in a:
            path = Path(a["path"])
            if not path.is_absolute():
                raise RequestError(f"submit: 'path' must be an absolute path, got {a['path']!r}")
            source = str(path)
            try:
                spec = await in_thread(_read_mission, path, timeout_s=READ_TIMEOUT_S)
            except TimeoutError:
                raise RequestError(f"submit: {path}: not read within {READ_TIMEOUT_S:g} s") from None
        else:
            source = a.get("source", "inline mission")
            spec = mission_from_dict(a["mission"], source)
    except ConfigError as e:
        raise RequestError(f"submit: {e}") from None
    d.check_submittable(spec, source)  # cheap refusals first: a running mission, unknown robots
    await d.check_mission(spec, source=source)
    return {"spec": spec}


async def _submit(d: Daemon, a: dict[str, Any]) -> Reply:
    spec: MissionSpec = a["spec"]
    mission_id = await d.submit(spec)
    return {"mission_id": mission_id, "mission": spec.name}


class RobotsRefused(Exception):
    """A command the mission took but some robots refused; the reply names them."""

    def __init__(self, command: str, outcome: Outcome) -> None:
        refused = "; ".join(f"{robot} refused: {error}" for robot, error in sorted(outcome.refused.items()))
        tail = " and is still moving" if command == "pause" and len(outcome.refused) == 1 else ""
        tail = " and are still moving" if command == "pause" and len(outcome.refused) > 1 else tail
        super().__init__(f"{command}: {refused}{tail} (mission phase {outcome.phase})")
        self.outcome = outcome


def _answer_of(command: str, outcome: Outcome) -> Reply:
    if outcome.refused:
        raise RobotsRefused(command, outcome)
    return {"phase": outcome.phase.value}


async def _pause(d: Daemon, a: dict[str, Any]) -> Reply:
    return _answer_of("pause", await d.running("pause").pause())


async def _resume(d: Daemon, a: dict[str, Any]) -> Reply:
    return _answer_of("resume", await d.running("resume").resume_mission())


async def _abort(d: Daemon, a: dict[str, Any]) -> Reply:
    return _answer_of("abort", await d.running("abort").abort())


async def _replan(d: Daemon, a: dict[str, Any]) -> Reply:
    return _answer_of("replan", await d.running("replan").replan())


#: An added target inspected further than this from where it was asked for is said so.
FAR_INSPECTION_M = 0.05


async def _add_target(d: Daemon, a: dict[str, Any]) -> Reply:
    x, y = float(a["x"]), float(a["y"])
    mission = d.running("add-target")
    tid = await mission.add_target(x, y)
    reply: Reply = {"target": tid}
    target = mission.state.targets.get(tid)
    if target is not None and target.inspect_xy is not None:
        ix, iy = target.inspect_xy
        away = math.hypot(ix - x, iy - y)
        reply["inspect_at"] = [round(ix, 3), round(iy, 3)]
        reply["distance_m"] = round(away, 3)
        if away > FAR_INSPECTION_M:
            blocked = mission.world is not None and _in_obstacle(mission.world.grid, (x, y))
            why = "inside an obstacle" if blocked else "closer to an obstacle than the safety distance"
            reply["note"] = (
                f"({x:g}, {y:g}) is {why}: it will be inspected from ({ix:.2f}, {iy:.2f}), {away:.2f} m away"
            )
    return reply


def _in_obstacle(grid: Any, xy: tuple[float, float]) -> bool:
    from planners.grid import CellKind

    label = int(grid.labels_at(xy))
    return label >= 0 and grid.classes[label].kind == CellKind.OBSTACLE


async def _remove_target(d: Daemon, a: dict[str, Any]) -> Reply:
    return {
        "target": a["id"],
        **_answer_of("remove-target", await d.running("remove-target").remove_target(a["id"])),
    }


async def _disable_robot(d: Daemon, a: dict[str, Any]) -> Reply:
    outcome = await d.running("disable-robot").set_robot_enabled(a["name"], False)
    return {"robot": a["name"], **_answer_of("disable-robot", outcome)}


async def _enable_robot(d: Daemon, a: dict[str, Any]) -> Reply:
    outcome = await d.running("enable-robot").set_robot_enabled(a["name"], True)
    return {"robot": a["name"], **_answer_of("enable-robot", outcome)}


async def _return_home(d: Daemon, a: dict[str, Any]) -> Reply:
    outcome = await d.running("return-home").return_home(a["name"])
    return {"robots": list(outcome.robots), **_answer_of("return-home", outcome)}


async def _block(d: Daemon, a: dict[str, Any]) -> Reply:
    from planners.blocking import BlockedArea
    from planners.errors import AreaError
    from planners.team import Platform

    platform = a.get("platform")
    platforms = [p.value for p in Platform]
    if platform is not None and platform not in platforms:
        raise RequestError(f"block: argument 'platform' must be one of {platforms}, got {platform!r}")
    if a.get("for_s", 1.0) <= 0:
        raise RequestError(f"block: argument 'for_s' must be a positive number of seconds, got {a['for_s']}")
    try:
        area = BlockedArea(
            centre=(float(a["x"]), float(a["y"])),
            radius=float(a["radius"]),
            platform=None if platform is None else Platform(platform),
        )
    except AreaError as e:
        raise RequestError(f"block: {e}") from None
    runner = d.running("block")
    area_id, held, rerouted = await runner.block(area, for_s=a.get("for_s"))
    return {"area": area_id, **_held_or_home(runner, held), "rerouted": list(rerouted)}


async def _prepare_map(d: Daemon, a: dict[str, Any]) -> dict[str, Any]:
    """The map of a ``map`` request decoded (its labels unpacked, its distance field computed)
    off the event loop, before the command lock is taken."""
    from planners.errors import MapError
    from planners.maps import grid_from_payload

    source = a.get("source", "the request's map")
    try:
        grid = await in_thread(grid_from_payload, a["map"], source, timeout_s=READ_TIMEOUT_S)
    except MapError as e:
        raise RequestError(f"map: {e}") from None
    except TimeoutError:
        raise RequestError(f"map: {source}: not decoded within {READ_TIMEOUT_S:g} s") from None
    return {"grid": grid, "source": source}


async def _map(d: Daemon, a: dict[str, Any]) -> Reply:
    runner = d.running("map")
    number, changed, held = await runner.update_map(a["grid"], a["source"])
    return {"update": number, "changed": changed, **_held_or_home(runner, held), "phase": runner.phase.value}


def _held_or_home(runner: MissionRunner, names: tuple[str, ...]) -> dict[str, list[str]]:
    """The robots a map change holds until the replan, and those it sends home again instead
    (they were on their way home)."""
    home = [n for n in names if n in runner.state.robots and runner.state.robots[n].home_bound]
    return {"held": [n for n in names if n not in home], "home": home}


async def _unblock(d: Daemon, a: dict[str, Any]) -> Reply:
    return {"area": a["id"], **_answer_of("unblock", await d.running("unblock").unblock(a["id"]))}


async def _events(d: Daemon, a: dict[str, Any]) -> Reply:
    return {"events": [event_dict(r) for r in d.events(a.get("after", 0))]}


Prepare = Callable[[Daemon, dict[str, Any]], Awaitable[dict[str, Any]]]


@dataclass(frozen=True, slots=True)
class Command:
    handler: Handler
    args: tuple[Arg, ...] = ()
    mutates: bool = True  # serialised with the other mutating commands
    #: Checks that may take a while (reading and loading a mission) and change nothing: run
    #: before the command lock is taken; what they return are the handler's arguments.
    prepare: Prepare | None = None


COMMANDS: dict[str, Command] = {
    "status": Command(_status, mutates=False),
    "submit": Command(
        _submit,
        (Arg("path", "path", False), Arg("mission", "object", False), Arg("source", "path", False)),
        prepare=_prepare_submit,
    ),
    "pause": Command(_pause),
    "resume": Command(_resume),
    "abort": Command(_abort),
    "replan": Command(_replan),
    "add-target": Command(_add_target, (Arg("x", "number"), Arg("y", "number"))),
    "remove-target": Command(_remove_target, (Arg("id", "int"),)),
    "disable-robot": Command(_disable_robot, (Arg("name", "name"),)),
    "enable-robot": Command(_enable_robot, (Arg("name", "name"),)),
    "return-home": Command(_return_home, (Arg("name", "name"),)),
    "block": Command(
        _block,
        (
            Arg("x", "number"),
            Arg("y", "number"),
            Arg("radius", "number"),
            Arg("platform", "name", False),
            Arg("for_s", "number", False),
        ),
    ),
    "unblock": Command(_unblock, (Arg("id", "int"),)),
    "map": Command(_map, (Arg("map", "object"), Arg("source", "path", False)), prepare=_prepare_map),
    "events": Command(_events, (Arg("after", "count", False), Arg("follow", "bool", False)), mutates=False),
}


class _LineTooLong(Exception):
    pass


async def _drain(writer: asyncio.StreamWriter) -> None:
    """Wait until the reply is on its way; TimeoutError for a client that does not read."""
    async with asyncio.timeout(WRITE_TIMEOUT_S):
        await writer.drain()


async def _read_line(reader: asyncio.StreamReader) -> bytes | None:
    """The next line (without its end), None at end of input; skips and reports a too-long line."""
    try:
        return (await reader.readuntil(b"\n"))[:-1]
    except asyncio.IncompleteReadError as e:
        return e.partial or None
    except asyncio.LimitOverrunError as e:
        consumed = e.consumed
    try:
        while True:  # drop the rest of the long line, up to and including its newline
            await reader.readexactly(consumed)
            try:
                await reader.readuntil(b"\n")
                break
            except asyncio.LimitOverrunError as e:
                consumed = e.consumed
    except asyncio.IncompleteReadError:
        return None
    raise _LineTooLong


# -- the server ------------------------------------------------------------------------------


class ControlServer(Service):
    """Serves operator commands for ``daemon`` on the Unix socket at ``path``."""

    name = "control"

    def __init__(
        self,
        daemon: Daemon,
        path: Path,
        *,
        group: str | None = None,
        policy: PeerPolicy | None = None,
    ) -> None:
        super().__init__()
        self.daemon = daemon
        self.path = Path(path)
        self.group = group
        self._policy = policy
        self._server: asyncio.Server | None = None
        self._inode: int | None = None
        self._lock_file: PidLock | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._lock = asyncio.Lock()
        self._accepting = False
        self._connections = 0
        self._idle: dict[asyncio.StreamWriter, float] = {}  # connections waiting for a request: since
        self._followers = 0
        self._full = False
        self._evicted = 0

    # -- lifecycle ---------------------------------------------------------------------------

    async def on_start(self) -> None:
        if self._policy is None:
            self._policy = PeerPolicy.for_group(self.group)
        sock = self._bind()
        try:
            self._server = await asyncio.get_running_loop().create_unix_server(
                self._protocol, sock=sock, backlog=LISTEN_BACKLOG
            )
        except BaseException:
            sock.close()
            self._remove_socket_file()
            raise
        self._accepting = True
        log.info("control_listening", socket=str(self.path), group=self.group)

    async def stop(self) -> None:
        # Refuse new connections before the owned handlers are cancelled.
        self._accepting = False
        if self._server is not None:
            self._server.close()
        await super().stop()

    async def on_stop(self) -> None:
        for w in list(self._writers):
            w.close()
        self._writers.clear()
        server, self._server = self._server, None
        if server is not None:
            server.close()
            await server.wait_closed()
        self._remove_socket_file()

    def _bind(self) -> socket.socket:
        path = self.path
        # Bind under a temporary name, set mode and group, then rename into place: the
        # socket never appears at its real path with looser permissions.
        tmp = path.with_name(f".{path.name}.{os.getpid()}")
        if len(os.fsencode(tmp)) > MAX_SOCKET_PATH:
            limit = MAX_SOCKET_PATH - (len(os.fsencode(tmp)) - len(os.fsencode(path)))
            raise ControlError(f"{path}: socket path too long for AF_UNIX (at most {limit} bytes here)")
        assert self._policy is not None
        gid = self._policy.group_gid
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ControlError(f"{path.parent}: cannot create the socket directory: {e.strerror}") from e
        # The lock proves whether a daemon of ours is behind the path: held, it is; free, none is.
        lock = PidLock(path.with_name(path.name + ".lock"), f"socket {path}")
        try:
            lock.acquire()
        except LockError as e:
            if e.held:
                who = f"pid {e.pid}" if e.pid is not None else "its pid unknown"
                raise ControlError(
                    f"{path}: another daemon is listening on this socket ({who}; lock {lock.path})"
                ) from None
            raise ControlError(str(e)) from None
        try:
            existing = self._check_stale(path)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
            try:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
                sock.bind(os.fspath(tmp))
                os.chmod(tmp, 0o660)
                if gid is not None and tmp.stat().st_gid != gid:  # already right under Group= in the unit
                    os.chown(tmp, -1, gid)
                os.replace(tmp, path)
                self._inode = path.stat().st_ino
            except OSError as e:
                sock.close()
                with contextlib.suppress(OSError):
                    tmp.unlink()
                raise ControlError(self._bind_failure(e, existing, gid)) from e
        except BaseException:
            lock.release()
            raise
        self._lock_file = lock
        return sock

    def _bind_failure(self, e: OSError, existing: os.stat_result | None, gid: int | None) -> str:
        path = self.path
        if (
            e.errno in (errno.EPERM, errno.EACCES)
            and existing is not None
            and existing.st_uid != os.geteuid()
        ):
            sticky = bool(path.parent.stat().st_mode & stat.S_ISVTX)
            why = "in a sticky directory only its owner may replace it" if sticky else e.strerror
            return (
                f"{path}: cannot replace the stale socket left by uid {existing.st_uid}: {why}; "
                "remove it as that user or choose another --socket"
            )
        what = f"set group {self.group!r} on" if gid is not None and e.errno == errno.EPERM else "bind"
        return f"{path}: cannot {what} the command socket: {e.strerror or e}"

    @staticmethod
    def _check_stale(path: Path) -> os.stat_result | None:
        """The stale socket file at ``path`` that may be replaced (None when there is none);
        :class:`ControlError` when something listens there or it cannot be told."""
        try:
            st = path.lstat()
        except FileNotFoundError:
            return None
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlError(f"{path}: exists and is not a socket; refusing to replace it")
        owner = "this daemon's user" if st.st_uid == os.geteuid() else f"uid {st.st_uid}"
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
        try:
            probe.settimeout(1.0)
            probe.connect(os.fspath(path))
        except ConnectionRefusedError:  # nobody listens: what a killed daemon leaves behind
            log.info("control_stale_socket_replaced", socket=str(path), owner_uid=st.st_uid)
            return st
        except FileNotFoundError:
            return None
        except TimeoutError:
            raise ControlError(
                f"{path}: a process of {owner} holds this socket and does not accept (its backlog is "
                "full); refusing to replace it"
            ) from None
        except OSError as e:
            raise ControlError(
                f"{path}: cannot tell whether a process of {owner} listens on this socket "
                f"({e.strerror or e}); refusing to replace it"
            ) from None
        finally:
            probe.close()
        raise ControlError(
            f"{path}: another daemon is listening on this socket (a process of {owner} that holds "
            "no choral lock); refusing to replace it"
        )

    def _remove_socket_file(self) -> None:
        """Remove the socket file if it is still the one this server made, then drop its lock."""
        if self._inode is not None:
            with contextlib.suppress(OSError):
                if self.path.lstat().st_ino == self._inode:
                    self.path.unlink()
            self._inode = None
        lock, self._lock_file = self._lock_file, None
        if lock is not None:
            lock.release()

    # -- connections -------------------------------------------------------------------------

    def _protocol(self) -> asyncio.StreamReaderProtocol:
        reader = asyncio.StreamReader(limit=MAX_LINE)
        return asyncio.StreamReaderProtocol(reader, self._on_connect)

    def _on_connect(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if not self._accepting:
            writer.close()
            return
        if len(self._writers) >= MAX_CONNECTIONS and not self._make_room():
            writer.write(
                encode({"ok": False, "error": f"too many connections ({MAX_CONNECTIONS}); retry later"})
            )
            writer.close()
            return
        self._connections += 1
        self._writers.add(writer)
        self._idle[writer] = asyncio.get_running_loop().time()  # idle until its first request
        self.spawn(self._serve(reader, writer), f"connection:{self._connections}")

    def _make_room(self) -> bool:
        """At the connection cap: close the connection idle the longest (one waiting for a
        request, not one being answered or following events). False when none is idle."""
        if not self._full:
            self._full = True
            log.warning("control_connection_cap_reached", connections=len(self._writers), cap=MAX_CONNECTIONS)
        if not self._idle:
            return False
        victim = min(self._idle, key=lambda w: self._idle[w])
        del self._idle[victim]
        self._writers.discard(victim)
        victim.close()  # its reader sees the end of input and its task ends
        self._evicted += 1
        return True

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        loop = asyncio.get_running_loop()
        try:
            if writer.is_closing():  # closed to make room before it was served
                return
            refusal = self._check_peer(writer)
            if refusal is not None:
                writer.write(encode({"ok": False, "error": refusal}))
                await _drain(writer)
                return
            while True:
                self._idle[writer] = loop.time()
                try:
                    async with asyncio.timeout(IDLE_TIMEOUT_S):
                        line = await _read_line(reader)
                except _LineTooLong:
                    writer.write(encode({"ok": False, "error": f"request line longer than {MAX_LINE} bytes"}))
                    await _drain(writer)
                    continue
                except TimeoutError:
                    error = f"no request in {IDLE_TIMEOUT_S:g} s; closing the connection"
                    writer.write(encode({"ok": False, "error": error}))
                    await _drain(writer)
                    return
                finally:
                    self._idle.pop(writer, None)
                if line is None:
                    return
                if not line.strip():
                    continue
                follow = await self._answer(line, writer)
                if follow is not None:
                    self._followers += 1
                    try:
                        await self._follow(reader, writer, follow)
                    finally:
                        self._followers -= 1
                    return
        except (OSError, TimeoutError) as e:  # the client went away mid-reply, or does not read
            log.debug("control_connection_lost", error=str(e) or type(e).__name__)
        finally:
            self._idle.pop(writer, None)
            self._writers.discard(writer)
            if self._full and len(self._writers) < MAX_CONNECTIONS // 2:
                self._full = False
                log.info(
                    "control_connection_cap_cleared", connections=len(self._writers), evicted=self._evicted
                )
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()

    def _check_peer(self, writer: asyncio.StreamWriter) -> str | None:
        assert self._policy is not None
        try:
            pid, uid, gid = peer_credentials(writer.get_extra_info("socket"))
        except (OSError, AttributeError) as e:  # (no socket: the connection is gone already)
            return f"permission denied: cannot read the peer's credentials ({getattr(e, 'strerror', e)})"
        refusal = self._policy.refusal(uid, gid)
        if refusal is not None:
            log.warning("control_peer_refused", pid=pid, uid=uid, gid=gid)
        return refusal

    async def _answer(self, line: bytes, writer: asyncio.StreamWriter) -> int | None:
        """Answer one request line; returns ``after`` when the connection turns into a follow."""
        follow: int | None = None
        try:
            request = parse_request(line)
            cmd = request["cmd"]
            command = COMMANDS.get(cmd)
            if command is None:
                raise RequestError(f"unknown command {cmd[:40]!r}; commands: {', '.join(sorted(COMMANDS))}")
            args = _check_args(cmd, request, command.args)
            if cmd == "events" and args.get("follow"):
                if self._followers >= MAX_FOLLOWERS:
                    raise RequestError(
                        f"events: {MAX_FOLLOWERS} connections follow events already; retry later"
                    )
                follow = args.get("after", 0)
                reply: Reply = {"ok": True, "following": True}
            elif command.mutates:
                prepared = args if command.prepare is None else await command.prepare(self.daemon, args)
                async with self._lock:
                    reply = {"ok": True, **await command.handler(self.daemon, prepared)}
                logged = {k: v for k, v in args.items() if k not in ("mission", "spec")}
                log.info("operator_command", cmd=cmd, **logged)
            else:
                reply = {"ok": True, **await command.handler(self.daemon, args)}
        except (RequestError, CommandError) as e:
            follow = None
            reply = {"ok": False, "error": str(e)}
            log.info("operator_command_refused", error=str(e))
        except JournalError as e:  # not the request's fault, but no bug either: say what failed
            follow = None
            reply = {"ok": False, "error": f"the journal failed: {e}"}
            log.error("control_journal_failed", error=str(e))
        except RobotsRefused as e:  # carried out, but not by every robot: say who refused
            follow = None
            reply = {
                "ok": False,
                "error": str(e),
                "refused": e.outcome.refused,
                "phase": e.outcome.phase.value,
            }
            log.warning("operator_command_refused_by_robots", error=str(e))
        except Exception as e:  # a bug in a command must not take the daemon down
            log.exception("control_command_failed", request=line[:200].decode(errors="replace"))
            follow = None
            reply = {"ok": False, "error": f"internal error: {e!r}"}
        writer.write(encode(reply))
        await _drain(writer)
        return follow

    async def _follow(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter, after: int) -> None:
        queue: asyncio.Queue[EventRecord] = asyncio.Queue(maxsize=FOLLOW_BACKLOG)
        overflowed = False

        def sink(record: EventRecord) -> None:
            nonlocal overflowed
            try:
                queue.put_nowait(record)
            except asyncio.QueueFull:
                overflowed = True

        unsubscribe = self.daemon.subscribe(sink)
        get: asyncio.Future[EventRecord] | None = None
        hangup: asyncio.Future[bytes] | None = None
        try:
            seen = after
            for record in self.daemon.events(after):
                writer.write(encode(event_dict(record)))
                seen = max(seen, record.id)
            await _drain(writer)
            get = asyncio.ensure_future(queue.get())
            hangup = asyncio.ensure_future(reader.read(65536))
            while True:
                done, _ = await asyncio.wait({get, hangup}, return_when=asyncio.FIRST_COMPLETED)
                if hangup in done:
                    if not hangup.result():
                        return  # the client hung up
                    hangup = asyncio.ensure_future(reader.read(65536))  # and what it sent is ignored
                if get in done:
                    records = [get.result()]
                    while not queue.empty():
                        records.append(queue.get_nowait())
                    for record in records:
                        if record.id > seen:
                            writer.write(encode(event_dict(record)))
                            seen = record.id
                    await _drain(writer)
                    get = asyncio.ensure_future(queue.get())
                if overflowed:
                    error = f"events: fell {FOLLOW_BACKLOG} events behind; follow again with after={seen}"
                    writer.write(encode({"ok": False, "error": error}))
                    await _drain(writer)
                    return
        finally:
            unsubscribe()
            waiting = [f for f in (get, hangup) if f is not None]
            for f in waiting:
                f.cancel()
            await asyncio.gather(*waiting, return_exceptions=True)
