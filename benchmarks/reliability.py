"""The daemon against a careful tester: bad input, hostile neighbours, damage and signals.

Each category tries many cases and counts those that held:

- **malformed requests**: generated request lines (bad JSON, bad types, numbers out of range,
  huge integers, NUL and lone surrogates, deep nesting, overlong lines, unknown commands and
  arguments, commands that do not fit the mission) sent to a daemon with a paused mission:
  each gets one plain refusal (never "internal error"), the connection stays usable, and the
  mission is as it was (phase, targets, no operator fact journaled); memory stays flat;
- **special files**: missions and maps that are FIFOs, devices, directories, sockets, too
  big, not UTF-8 or named with a NUL: refused promptly, and the daemon answers at once after;
- **socket takeover**: another user's live listener (writable and sticky directories), a
  socket this daemon cannot probe, our own live daemon's socket: never replaced; a stale
  socket of ours is;
- **two daemons**: a second daemon on the same state directory (or socket) exits 3 naming
  the first one's pid, and the first goes on;
- **journal corruption**: a database emptied or deleted, a WAL deleted, truncated or
  overwritten, a damaged page, a damaged commit marker: the daemon refuses to start (exit 3)
  naming the file, what is wrong and how to move it aside; an intact journal resumes;
- **connection flood**: 1,100 idle connections against a daemon limited to 1,024 open files:
  ``status`` keeps answering within 2 s;
- **signals per phase**: SIGTERM (once, and again every 20 ms until it is gone) right at
  start, in IDLE, SURVEY, MAP, PLAN (a 45 s solve), MONITOR, PAUSED and DONE: the daemon
  exits 0 within 5 s and leaves no process behind; a restarted one resumes;
- **bad files**: daemon configs, mission files and map files, each refused with the file and
  the field (at submit for missions and maps, before anything is acknowledged).

    python -m benchmarks.reliability [--quick] [--only CATEGORY,...] [--seed N]

``--quick`` runs a small share of each category (what ``tests/test_reliability.py`` runs).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import os
import pwd
import random
import resource
import shutil
import signal
import socket
import sqlite3
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE_CONFIG = ROOT / "config" / "choral.example.toml"
DEPOT = (1.5, 1.5)


# -- tallies -----------------------------------------------------------------------------------


@dataclass
class Tally:
    """Cases tried and held in one category; the first failures, said."""

    name: str
    tried: int = 0
    passed: int = 0
    failures: list[str] = field(default_factory=list)

    def check(self, ok: bool, what: str) -> bool:
        self.tried += 1
        if ok:
            self.passed += 1
        elif len(self.failures) < 20:
            self.failures.append(what)
        return ok


def table(tallies: list[Tally]) -> str:
    rows = [["category", "tried", "passed"]]
    rows += [[t.name, str(t.tried), str(t.passed)] for t in tallies]
    rows.append(["total", str(sum(t.tried for t in tallies)), str(sum(t.passed for t in tallies))])
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    lines = [
        "  ".join(
            c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True))
        )
        for r in rows
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    lines.insert(-1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


# -- a daemon as a process -----------------------------------------------------------------------


def short_dir(prefix: str = "choral-rel-") -> Path:
    """A directory with a short path (AF_UNIX socket paths are limited to 107 bytes)."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))


def write_config(
    base: Path, *, time_scale: float = 20.0, name: str = "choral.toml"
) -> tuple[Path, Path, Path]:
    """The example config with its socket and state under ``base``; (config, socket, state dir)."""
    sock, state = base / "c.sock", base / "state"
    text = EXAMPLE_CONFIG.read_text()
    text = text.replace("/tmp/choral/choral.sock", str(sock)).replace("/tmp/choral/state", str(state))
    text = text.replace("time_scale = 10.0", f"time_scale = {time_scale}")
    path = base / name
    path.write_text(text)
    return path, sock, state


def start_daemon(
    config: Path,
    log: Path,
    *,
    socket_path: Path | None = None,
    state_dir: Path | None = None,
    nofile: int | None = None,
) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "choral_daemon.cli", "daemon", "--config", str(config)]
    if socket_path is not None:
        cmd += ["--socket", str(socket_path)]
    if state_dir is not None:
        cmd += ["--state-dir", str(state_dir)]

    def limit() -> None:
        if nofile is not None:
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, nofile))

    with log.open("ab") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT, preexec_fn=limit)


def request(sock_path: Path, timeout_s: float = 10.0, **req: Any) -> dict[str, Any]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(sock_path))
        s.sendall((json.dumps(req) + "\n").encode())
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    reply: dict[str, Any] = json.loads(data)
    return reply


def wait_for(
    predicate: Callable[[], Any], timeout_s: float, proc: subprocess.Popen[bytes] | None = None
) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            return None
        try:
            value = predicate()
        except (OSError, ValueError, KeyError):
            value = None
        if value:
            return value
        time.sleep(0.05)
    return None


def phase_of(sock: Path) -> str | None:
    phase: str = request(sock, cmd="status")["report"]["phase"]
    return phase


def children_of(pid: int) -> set[int]:
    """Every descendant of ``pid`` (from /proc)."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for path in Path(f"/proc/{p}/task").glob("*/children"):
            with contextlib.suppress(OSError):
                for c in map(int, path.read_text().split()):
                    if c not in out:
                        out.add(c)
                        todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] not in ("Z", "X")


def stop(proc: subprocess.Popen[bytes]) -> None:
    """Kill what a case started (and its children), if it is still there."""
    kids = children_of(proc.pid) if proc.poll() is None else set()
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)
    for stream in (proc.stdout, proc.stderr):
        if stream is not None:
            stream.close()
    for k in kids:
        with contextlib.suppress(OSError):
            os.kill(k, signal.SIGKILL)


# -- malformed requests -------------------------------------------------------------------------

#: Values that no argument accepts, whatever its kind.
_BAD_ANY: list[Any] = [None, [], {}, [1, 2], {"a": 1}]
_BAD_NUMBERS: list[Any] = [
    "1",
    True,
    10**400,
    -(10**400),
    2**63,
    -(2**63) - 1,
    1e308,
    -1e308,
    1e7,
    "NaN",
    "",
    "\x00",
]
_BAD_STRINGS: list[Any] = [
    "",
    "\x00",
    "a\x00b",
    "\ud800",
    "x" * 5000,
    7,
    1.5,
    True,
    10**400,
]


def _deep(n: int, rng: random.Random) -> Any:
    value: Any = 1
    for _ in range(n):
        value = [value] if rng.random() < 0.5 else {"k": value}
    return value


def malformed_requests(rng: random.Random, n: int) -> Iterator[bytes]:
    """``n`` request lines, each of which the daemon must refuse (its mission paused)."""
    makers: list[Callable[[], Any]] = []

    def raw_bytes() -> bytes:
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 64)))
        data = data.replace(b"\n", b"\xff")
        return data if data.strip() else b"\xff"

    def truncated() -> bytes:
        doc = json.dumps(
            {"cmd": rng.choice(["add-target", "submit", "events"]), "x": 1, "y": 2, "mission": {}}
        )
        return doc[: rng.randrange(1, len(doc) - 1)].encode()

    def not_object() -> Any:
        return rng.choice([[], [1], "status", 42, None, True, 1.5])

    def constants() -> bytes:
        word = rng.choice(["NaN", "Infinity", "-Infinity"])
        return f'{{"cmd": "add-target", "x": {word}, "y": 1}}'.encode()

    def huge_digits() -> bytes:
        return ('{"cmd": "add-target", "x": ' + "9" * rng.choice([400, 5000]) + ', "y": 1}').encode()

    def unknown_command() -> Any:
        return {"cmd": rng.choice(["", "launch", "STATUS", "\x00", "\ud800", "x" * 3000, "status "])}

    def cmd_type() -> Any:
        return {"cmd": rng.choice([*_BAD_ANY, 1, 1.5, True, 10**400])}

    def missing_cmd() -> Any:
        return {"command": "status"}

    def deep() -> Any:
        if rng.random() < 0.3:
            return b"[" * rng.choice([1000, 100_000]) + b"]" * rng.choice([0, 10])
        return {"cmd": "submit", "mission": _deep(rng.randrange(17, 200), rng)}

    def add_target() -> Any:
        x, y = rng.choice(_BAD_NUMBERS), rng.choice([*_BAD_NUMBERS, 1.0])
        if rng.random() < 0.3:  # well-typed, outside the map
            x, y = rng.choice([-50.0, 1e5, -1e6, 999.0]), rng.uniform(-1e6, 1e6)
        req: dict[str, Any] = {"cmd": "add-target", "x": x, "y": y}
        if rng.random() < 0.2:
            del req[rng.choice(["x", "y"])]
        return req

    def remove_target() -> Any:
        tid = rng.choice([*_BAD_NUMBERS, 1.5, -1, 10**6, 2**62])
        return {"cmd": "remove-target", "id": tid}

    def robot_command() -> Any:
        cmd = rng.choice(["disable-robot", "enable-robot", "return-home"])
        name = rng.choice([*_BAD_STRINGS, "robbie", "uav9", "UAV1"])
        if cmd == "enable-robot" and rng.random() < 0.3:
            name = rng.choice(["uav1", "ugv1", "ugv2"])  # already enabled
        return {"cmd": cmd, "name": name}

    def events() -> Any:
        return {
            "cmd": "events",
            "after": rng.choice([-1, 2**63, 10**400, 1.5, "0", True, None]),
            **({"follow": rng.choice(["yes", 1, None])} if rng.random() < 0.5 else {}),
        }

    def extra_args() -> Any:
        cmd = rng.choice(["status", "pause", "resume", "abort", "replan", "events"])
        return {"cmd": cmd, rng.choice(["now", "x", "", "\x00", "after_"]): rng.choice([1, "a", None])}

    def pause_again() -> Any:
        return {"cmd": "pause"}  # already paused

    def submit() -> Any:
        choice = rng.randrange(6)
        if choice == 0:
            return {
                "cmd": "submit",
                "path": rng.choice(["mission.toml", "", "/no/such/file.toml", "/tmp/\x00x"]),
            }
        if choice == 1:
            return {"cmd": "submit"}
        if choice == 2:
            return {"cmd": "submit", "path": "/etc/hostname", "mission": {}}
        if choice == 3:  # a mission that runs: refused, another one is running
            return {"cmd": "submit", "mission": {"name": "again", "scenario": "orchard"}}
        key = rng.choice(["name", "scenario", "time_limit_s", "targets", "robots", "survey", "nmae"])
        value = rng.choice([*_BAD_ANY, *_BAD_NUMBERS, *_BAD_STRINGS])
        return {"cmd": "submit", "mission": {"name": "m", "scenario": "orchard", key: value}}

    def too_long() -> bytes:
        return b'{"cmd": "status", "pad": "' + b"x" * ((1 << 20) + 10) + b'"}'

    def block() -> Any:
        return {"cmd": rng.choice(["block", "unblock"]), "x": rng.choice(_BAD_STRINGS)}

    makers = [
        raw_bytes, truncated, not_object, constants, huge_digits, unknown_command, cmd_type,
        missing_cmd, deep, add_target, add_target, remove_target, robot_command, robot_command,
        events, extra_args, pause_again, submit, submit, block,
    ]  # fmt: skip
    for i in range(n):
        maker = too_long if i % 2000 == 1999 else rng.choice(makers)
        value = maker()
        if isinstance(value, bytes):
            yield value
        else:
            yield json.dumps(value).encode()


_OPERATOR_FACTS = (
    "request",
    "target_added",
    "target_removed",
    "robot_disabled",
    "robot_enabled",
    "sent_home",
    "blocked",
    "unblocked",
    "submitted",
)


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


async def _malformed(tally: Tally, n: int, seed: int) -> None:
    from choral_daemon.config import DaemonConfig, RobotConfig
    from choral_daemon.control import ControlServer
    from choral_daemon.daemon import Daemon
    from choral_daemon.mission import ReplanPolicy
    from choral_daemon.service import Supervisor
    from planners.scenarios import orchard_team

    base = short_dir()
    try:
        config = DaemonConfig(
            socket=base / "c.sock",
            state_dir=base / "state",
            time_scale=20.0,
            robots=tuple(RobotConfig(r) for r in orchard_team().robots),
            policy=ReplanPolicy(lost_after_s=5, behind_schedule_s=1e5, replan_time_limit_s=0.5),
        )
        daemon = Daemon(config, default_start=DEPOT)
        server = ControlServer(daemon, config.socket)
        async with Supervisor([daemon, server]):
            reader, writer = await asyncio.open_unix_connection(str(config.socket), limit=1 << 22)

            async def ask(line: bytes) -> dict[str, Any] | None:
                nonlocal reader, writer
                writer.write(line + b"\n")
                await writer.drain()
                raw = await asyncio.wait_for(reader.readline(), 30)
                if not raw:
                    reader, writer = await asyncio.open_unix_connection(str(config.socket), limit=1 << 22)
                    return None
                doc: dict[str, Any] = json.loads(raw)
                return doc

            async def status() -> dict[str, Any]:
                reply = await ask(b'{"cmd": "status"}')
                assert reply is not None and reply["ok"], reply
                report: dict[str, Any] = reply["report"]
                return report

            submitted = await ask(
                json.dumps({"cmd": "submit", "mission": {"name": "m", "scenario": "orchard"}}).encode()
            )
            assert submitted is not None and submitted["ok"], submitted
            deadline = time.monotonic() + 60
            while (await status())["phase"] != "MONITOR":
                assert time.monotonic() < deadline, "no dispatch in 60 s"
                await asyncio.sleep(0.1)
            paused = await ask(b'{"cmd": "pause"}')
            assert paused is not None and paused["ok"], paused
            await asyncio.sleep(0.5)
            before = await status()
            events_before = (await ask(b'{"cmd": "events"}') or {}).get("events", [])
            rss0 = _rss_mb()
            rng = random.Random(seed)
            for line in malformed_requests(rng, n):
                reply = await ask(line)
                error = "" if reply is None else str(reply.get("error", ""))
                ok = (
                    reply is not None
                    and reply.get("ok") is False
                    and error != ""
                    and "internal error" not in error
                    and "Traceback" not in error
                )
                tally.check(ok, f"{line[:120]!r} -> {reply}")
            after = await status()
            events_after = (await ask(b'{"cmd": "events"}') or {}).get("events", [])
            new_types = {e["type"] for e in events_after[len(events_before) :]}
            changed = [t for t in new_types if any(k in t for k in _OPERATOR_FACTS)]
            same = after["phase"] == before["phase"] and after["targets"] == before["targets"]
            tally.check(
                same and not changed, f"the mission changed: {before['phase']} -> {after['phase']}, {changed}"
            )
            grown = _rss_mb() - rss0
            tally.check(grown < 150, f"memory grew by {grown:.0f} MB")
            writer.close()
    finally:
        shutil.rmtree(base, ignore_errors=True)


def run_malformed(n: int, seed: int = 1) -> Tally:
    tally = Tally("malformed requests")
    asyncio.run(_malformed(tally, n, seed))
    return tally


# -- special files, bad files (in-process daemon) --------------------------------------------------


def _tiny_map(directory: Path, name: str = "m") -> Path:
    """A 20 x 12 map at 0.25 m with free ground, a wall and two task cells: (map.yaml, image)."""
    import numpy as np
    from PIL import Image

    img = np.full((12, 20), 255, dtype=np.uint8)
    img[:, 9] = 0
    img[2:10, 9] = 0
    img[5, 3] = 200
    img[6, 15] = 200
    img[0, :] = 0
    Image.fromarray(img).save(directory / f"{name}.png")
    yaml_path = directory / f"{name}.yaml"
    yaml_path.write_text(
        f"image: {name}.png\nresolution: 0.25\norigin: [0.0, 0.0, 0.0]\nclasses:\n"
        "  - {value: 0, name: obstacle, kind: obstacle}\n"
        "  - {value: 255, name: free, kind: free}\n"
        "  - {value: 200, name: poi, kind: task}\n"
        "depot: [1.0, 1.0]\n"
    )
    return yaml_path


@dataclass(frozen=True)
class FileCase:
    """A file (or files) the daemon must refuse: ``expect`` are words the refusal must hold."""

    name: str
    kind: str  # "config", "mission" (submitted by path) or "inline" (submitted as an object)
    make: Callable[[Path], Path]  # writes the case under a directory; returns the file to give
    expect: tuple[str, ...]


def _text(name: str, text: str | bytes) -> Callable[[Path], Path]:
    def make(d: Path) -> Path:
        p = d / name
        if isinstance(text, bytes):
            p.write_bytes(text)
        else:
            p.write_text(text)
        return p

    return make


def config_cases() -> list[FileCase]:
    base = EXAMPLE_CONFIG.read_text()
    cases: list[FileCase] = []

    def variant(name: str, old: str, new: str, *expect: str) -> None:
        assert old in base, old
        cases.append(
            FileCase(f"config: {name}", "config", _text(f"{name}.toml", base.replace(old, new, 1)), expect)
        )

    sock, state = 'socket = "/tmp/choral/choral.sock"', 'state_dir = "/tmp/choral/state"'
    variant("socket int", sock, "socket = 123", "daemon.socket")
    variant("socket empty", sock, 'socket = ""', "daemon.socket")
    variant("socket NUL", sock, 'socket = "/tmp/a\\u0000b"', "daemon.socket")
    variant("socket list", sock, "socket = []", "daemon.socket")
    variant("state_dir list", state, "state_dir = []", "daemon.state_dir")
    variant("state_dir bool", state, "state_dir = true", "daemon.state_dir")
    variant("state_dir empty", state, 'state_dir = ""', "daemon.state_dir")
    variant("group empty", '# group = "choral"', 'group = ""', "daemon.group")
    variant("group int", '# group = "choral"', "group = 7", "daemon.group")
    variant("time_scale zero", "time_scale = 10.0", "time_scale = 0", "daemon.time_scale")
    variant("time_scale huge", "time_scale = 10.0", "time_scale = 1e308", "daemon.time_scale")
    variant("time_scale nan", "time_scale = 10.0", "time_scale = nan", "daemon.time_scale")
    variant("time_scale string", "time_scale = 10.0", 'time_scale = "10"', "daemon.time_scale")
    variant("daemon unknown key", "time_scale = 10.0", "time_scale = 10.0\ntimescale = 2", "daemon.timescale")
    for key, old in [
        ("lost_after_s", "lost_after_s = 10.0 "),
        ("behind_schedule_s", "behind_schedule_s = 30.0 "),
        ("stall_after_s", "stall_after_s = 20.0 "),
        ("replan_time_limit_s", "replan_time_limit_s = 1.0 "),
        ("reconnect_s", "reconnect_s = 5.0 "),
    ]:
        for label, value in [
            ("zero", "0"),
            ("negative", "-1"),
            ("huge", "1e308"),
            ("inf", "inf"),
            ("string", '"5"'),
        ]:
            variant(f"{key} {label}", old, f"{key} = {value} ", f"policy.{key}")
    for label, value in [("2.0", "2.0"), ("negative", "-0.1"), ("nan", "nan"), ("bool", "true")]:
        variant(
            f"battery_threshold {label}",
            "battery_threshold = 0.2 ",
            f"battery_threshold = {value} ",
            "policy.battery_threshold",
        )
    variant(
        "first_report_s negative", "first_report_s = 15.0 ", "first_report_s = -1 ", "policy.first_report_s"
    )
    variant("first_report_s huge", "first_report_s = 15.0 ", "first_report_s = 1e9 ", "policy.first_report_s")
    variant(
        "behind_schedule_ratio huge",
        "behind_schedule_ratio = 0.5 ",
        "behind_schedule_ratio = 1e9 ",
        "policy.behind_schedule_ratio",
    )
    variant(
        "policy typo", "lost_after_s = 10.0 ", "lost_afer_s = 10.0 ", "policy.lost_afer_s", "lost_after_s"
    )
    start = "start = [1.5, 1.5]"
    variant("start nan", start, "start = [nan, nan]", "robots[0].start")
    variant("start inf", start, "start = [inf, 0.0]", "robots[0].start")
    variant("start short", start, "start = [1.5]", "robots[0].start")
    variant("start strings", start, 'start = ["a", "b"]', "robots[0].start")
    variant("speed zero", "speed = 1.0", "speed = 0", "robots[0].speed")
    variant("speed nan", "speed = 1.0", "speed = nan", "robots[0].speed")
    variant("platform", 'platform = "aerial"', 'platform = "boat"', "robots[0].platform")
    variant("adapter", 'adapter = "sim"', 'adapter = "ros1"', "robots[0].adapter")
    variant("name empty", 'name = "uav1"', 'name = ""', "robots[0].name")
    variant("name duplicate", 'name = "ugv1"', 'name = "uav1"', "robots[1].name")
    variant("fault", '# faults = ["link_loss:40:10"]', 'faults = ["melt:40"]', "robots[0].faults")
    variant(
        "terrain rate negative",
        "terrain_rates = { default = 0.0 }",
        "terrain_rates = { default = -1.0 }",
        "robots[0].terrain_rates",
    )
    variant(
        "collision beta",
        "collision = { beta = 10.0, d_half = 0.25 }",
        "collision = { beta = -1.0, d_half = 0.25 }",
        "robots[0].collision.beta",
    )
    variant("robot unknown key", 'adapter = "sim"', 'adapter = "sim"\nsped = 3', "robots[0].sped")
    cases.append(
        FileCase(
            "config: not UTF-8",
            "config",
            _text("latin1.toml", base.encode() + b"\n# caf\xe9\n"),
            ("not UTF-8", "line"),
        )
    )
    cases.append(
        FileCase("config: not TOML", "config", _text("bad.toml", base + "\n[daemon\n"), ("not valid TOML",))
    )
    cases.append(
        FileCase(
            "config: no robots", "config", _text("norobots.toml", "[daemon]\ntime_scale = 2.0\n"), ("robots",)
        )
    )
    cases.append(FileCase("config: empty", "config", _text("empty.toml", ""), ("robots",)))
    cases.append(
        FileCase(
            "config: too deep",
            "config",
            _text("deep.toml", "x = " + "[" * 5000 + "]" * 5000 + "\n"),
            ("TOML",),
        )
    )

    def fifo(d: Path) -> Path:
        p = d / "config.fifo"
        os.mkfifo(p)
        return p

    cases.append(FileCase("config: a FIFO", "config", fifo, ("FIFO",)))
    cases.append(FileCase("config: /dev/zero", "config", lambda d: Path("/dev/zero"), ("character device",)))
    cases.append(FileCase("config: a directory", "config", lambda d: d, ("directory",)))
    return cases


def mission_cases() -> list[FileCase]:
    """Mission files and the maps they name; each refused at submit with the file and field."""
    good = 'name = "m"\nscenario = "orchard"\n'
    cases: list[FileCase] = []

    def mission(name: str, text: str | bytes, *expect: str, kind: str = "mission") -> None:
        cases.append(
            FileCase(f"mission: {name}", kind, _text(f"{name.replace(' ', '_')}.toml", text), expect)
        )

    mission("name missing", 'scenario = "orchard"\n', "name")
    mission("name empty", 'name = ""\nscenario = "orchard"\n', "name")
    mission("name NUL", 'name = "a\\u0000"\nscenario = "orchard"\n', "name")
    mission("name long", f'name = "{"x" * 300}"\nscenario = "orchard"\n', "name")
    mission("no map", 'name = "m"\n', "scenario", "map")
    mission("scenario and map", good + 'map = "x.yaml"\n', "scenario", "map")
    mission("scenario unknown", 'name = "m"\nscenario = "desert"\n', "scenario")
    for key, bad in [
        ("time_limit_s", ["0", "-1", "1e308", "inf", "nan", '"2"', "true"]),
        ("safety_distance", ["-1", "nan", '"x"']),
        ("safety_weight", ["-1", "1e308"]),
        ("standoff", ["-0.5"]),
        ("eps", ["0", "-1"]),
        ("min_samples", ["0", "1.5"]),
        ("survey_noise", ["1.0", "-0.1"]),
        ("survey_seed", ["-1", "1e3", "99999999999"]),
        ("survey_speed", ["0"]),
        ("method", ['"fast"', "1"]),
        ("survey", ['"lidar"']),
        ("safety_scale", ['"log"']),
        ("robots", ['"uav1"', '[""]', "[1]"]),
        ("targets", ["[[nan, nan]]", "[[1]]", '[["a", "b"]]', "[[1e308, 1]]", "[1, 2]"]),
    ]:
        for value in bad:
            mission(f"{key} {value}", good + f"{key} = {value}\n", key)
    mission("unknown key", good + "time_limt_s = 2\n", "time_limt_s", "time_limit_s")
    mission("not UTF-8", good.encode() + b"# \xff\xfe\n", "not UTF-8")
    mission("not TOML", good + "targets = [[1, 2]\n", "not valid TOML")
    mission("too big", good + "# " + "x" * (1 << 20) + "\n", "larger than")
    mission("target outside", good + "targets = [[500.0, 500.0]]\n", "targets[0]", "outside the map")
    mission("target far outside", good + "targets = [[-900000.0, 3.0]]\n", "targets[0]", "outside the map")
    mission("robot unknown", good + 'robots = ["robbie"]\n', "robots")
    mission("inline unknown key", good + "colour = 1\n", "colour", kind="inline")
    mission("inline time limit", good + "time_limit_s = 1e308\n", "time_limit_s", kind="inline")
    mission("inline target nan", good + "targets = [[nan, 1.0]]\n", "targets[0][0]", kind="inline")

    def with_map(
        name: str, build: Callable[[Path, Path], None], *expect: str, resolution: bool = False
    ) -> None:
        def make(d: Path) -> Path:
            yaml_path = _tiny_map(d)
            build(d, yaml_path)
            target = yaml_path.name if not resolution else "m.pgm"
            extra = "resolution = 0.25\n" if resolution else ""
            p = d / f"{name.replace(' ', '_')}.toml"
            p.write_text(f'name = "m"\nmap = "{target}"\n{extra}')
            return p

        cases.append(FileCase(f"map: {name}", "mission", make, expect))

    def edit_yaml(old: str, new: str) -> Callable[[Path, Path], None]:
        def build(d: Path, y: Path) -> None:
            text = y.read_text()
            assert old in text, old
            y.write_text(text.replace(old, new))

        return build

    with_map("missing image", lambda d, y: (d / "m.png").unlink(), "m.png", "not found")
    with_map(
        "corrupt PNG",
        lambda d, y: (d / "m.png").write_bytes(b"\x89PNG\r\n\x1a\n" + os.urandom(200)),
        "m.png",
        "cannot read the image",
    )
    with_map(
        "truncated PNG", lambda d, y: (d / "m.png").write_bytes((d / "m.png").read_bytes()[:60]), "m.png"
    )
    with_map(
        "image is text", lambda d, y: (d / "m.png").write_text("hello"), "m.png", "cannot read the image"
    )
    with_map(
        "image RGB",
        lambda d, y: __import__("PIL.Image").Image.new("RGB", (4, 4)).save(d / "m.png"),
        "m.png",
        "8-bit",
    )
    with_map("image a FIFO", lambda d, y: ((d / "m.png").unlink(), os.mkfifo(d / "m.png")), "m.png", "FIFO")
    with_map(
        "image a directory",
        lambda d, y: ((d / "m.png").unlink(), (d / "m.png").mkdir()),
        "m.png",
        "directory",
    )
    with_map("resolution negative", edit_yaml("resolution: 0.25", "resolution: -1"), "resolution")
    with_map("resolution string", edit_yaml("resolution: 0.25", "resolution: fine"), "resolution")
    with_map("origin short", edit_yaml("origin: [0.0, 0.0, 0.0]", "origin: [0.0]"), "origin")
    with_map("origin rotated", edit_yaml("origin: [0.0, 0.0, 0.0]", "origin: [0.0, 0.0, 1.0]"), "origin")
    with_map("class value", edit_yaml("value: 200", "value: 300"), "classes[2].value")
    with_map("class kind", edit_yaml("kind: task", "kind: treasure"), "classes[2].kind")
    with_map(
        "class missing", edit_yaml("  - {value: 200, name: poi, kind: task}\n", ""), "pixel value(s) [200]"
    )
    with_map("unknown key", edit_yaml("depot: [1.0, 1.0]", "depot: [1.0, 1.0]\ncolour: red"), "colour")
    with_map("depot outside", edit_yaml("depot: [1.0, 1.0]", "depot: [100.0, 1.0]"), "depot", "outside")
    with_map(
        "yaml alias bomb", lambda d, y: y.write_text("a: &a [1, 1]\nb: &b [*a, *a]\nc: [*b, *b]\n"), "aliases"
    )
    with_map("yaml not UTF-8", lambda d, y: y.write_bytes(y.read_bytes() + b"# \xff\n"), "not UTF-8")
    with_map("yaml broken", lambda d, y: y.write_text("image: [m.png\n"), "not valid YAML")
    with_map("yaml a list", lambda d, y: y.write_text("- 1\n- 2\n"), "m.yaml")
    with_map("yaml a FIFO", lambda d, y: (y.unlink(), os.mkfifo(y)), "FIFO")
    with_map(
        "pgm corrupt",
        lambda d, y: (d / "m.pgm").write_bytes(b"P5\n20 12\n255\n" + b"\x00" * 10),
        "m.pgm",
        resolution=True,
    )
    with_map(
        "pgm not PGM",
        lambda d, y: (d / "m.pgm").write_bytes(b"P6\n1 1\n255\n\x00\x00\x00"),
        "not a PGM",
        resolution=True,
    )
    with_map("pgm missing", lambda d, y: None, "m.pgm", resolution=True)
    with_map(
        "pgm ASCII garbage",
        lambda d, y: (d / "m.pgm").write_bytes(b"P2\n2 1\n255\n0 x\n"),
        "m.pgm",
        resolution=True,
    )
    with_map(
        "pgm value out of range",
        lambda d, y: (d / "m.pgm").write_bytes(b"P2\n2 1\n255\n0 300\n"),
        "m.pgm",
        resolution=True,
    )
    with_map(
        "pgm huge header",
        lambda d, y: (d / "m.pgm").write_bytes(b"P5\n100000 100000\n255\n\x00"),
        "m.pgm",
        resolution=True,
    )
    with_map(
        "pgm unknown pixel",
        lambda d, y: (d / "m.pgm").write_bytes(b"P2\n2 1\n255\n0 17\n"),
        "pixel value(s) [17]",
        resolution=True,
    )
    return cases


def special_file_cases() -> list[FileCase]:
    """Special files named as a mission or as its map: refused promptly, never read."""
    cases: list[FileCase] = []

    def fifo(d: Path) -> Path:
        p = d / "m.fifo"
        os.mkfifo(p)
        return p

    def listening_socket(d: Path) -> Path:
        p = d / "m.sock"
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(p))
        _keep.append(s)  # closed once the cases have run
        return p

    for name, make, expect in [
        ("mission a FIFO", fifo, "FIFO"),
        ("mission /dev/zero", lambda d: Path("/dev/zero"), "character device"),
        ("mission /dev/urandom", lambda d: Path("/dev/urandom"), "character device"),
        ("mission /dev/null", lambda d: Path("/dev/null"), "character device"),
        ("mission a directory", lambda d: d, "directory"),
        ("mission a socket", listening_socket, "socket"),
        (
            "mission too big",
            _text("big.toml", 'name = "m"\nscenario = "orchard"\n' + "#" * (3 << 20)),
            "larger than",
        ),
        ("mission missing", lambda d: d / "absent.toml", "No such file"),
    ]:
        cases.append(FileCase(f"special: {name}", "mission", make, (expect,)))
    for name, target, expect in [
        ("map a FIFO", None, "FIFO"),
        ("map /dev/zero", "/dev/zero", "unknown map format"),
        ("map a directory", "/tmp", "unknown map format"),
        ("map.yaml a link to /dev/zero", "link:/dev/zero", "character device"),
        ("map.yaml a link to a directory", "link:/tmp", "directory"),
        ("map.pgm a link to /dev/urandom", "link:/dev/urandom", "character device"),
    ]:

        def make(d: Path, target: str | None = target) -> Path:
            if target is None:
                os.mkfifo(d / "map.yaml")
                where = str(d / "map.yaml")
            elif target.startswith("link:"):
                suffix = ".pgm" if "urandom" in target else ".yaml"
                os.symlink(target.removeprefix("link:"), d / f"map{suffix}")
                where = str(d / f"map{suffix}")
            else:
                where = target
            p = d / "uses_special_map.toml"
            p.write_text(
                f'name = "m"\nmap = "{where}"\n' + ("" if where.endswith(".yaml") else "resolution = 0.1\n")
            )
            return p

        cases.append(FileCase(f"special: {name}", "mission", make, (expect,)))
    return cases


async def _file_cases(tallies: dict[str, Tally], cases: list[FileCase], *, ctl_fifo: bool) -> None:
    from choral_daemon.cli.ctl import CtlError, read_mission_file
    from choral_daemon.config import ConfigError, DaemonConfig, RobotConfig, load_daemon_config
    from choral_daemon.control import ControlServer
    from choral_daemon.daemon import Daemon
    from choral_daemon.service import Supervisor
    from planners.scenarios import orchard_team

    base = short_dir()
    try:
        config = DaemonConfig(
            socket=base / "c.sock",
            state_dir=base / "state",
            time_scale=20.0,
            robots=tuple(RobotConfig(r) for r in orchard_team().robots),
        )
        daemon = Daemon(config, default_start=DEPOT)
        server = ControlServer(daemon, config.socket)
        async with Supervisor([daemon, server]):
            reader, writer = await asyncio.open_unix_connection(str(config.socket), limit=1 << 22)

            async def ask(req: dict[str, Any], timeout_s: float = 30.0) -> dict[str, Any]:
                writer.write((json.dumps(req) + "\n").encode())
                await writer.drain()
                doc: dict[str, Any] = json.loads(await asyncio.wait_for(reader.readline(), timeout_s))
                return doc

            for i, case in enumerate(cases):
                tally = tallies[case.name.split(":")[0]]
                d = base / f"case{i}"
                d.mkdir()
                path = case.make(d)
                t0 = time.monotonic()
                if case.kind == "config":
                    try:
                        await asyncio.to_thread(load_daemon_config, path)
                        error = "accepted"
                    except ConfigError as e:
                        error = str(e)
                    except Exception as e:
                        error = f"crashed: {e!r}"
                    ok = error != "accepted" and not error.startswith("crashed") and str(path) in error
                else:
                    if case.kind == "inline":  # as choral ctl submit sends it
                        try:
                            doc = read_mission_file(path)
                        except CtlError as e:
                            reply: dict[str, Any] = {"ok": False, "error": str(e)}
                        else:
                            reply = await ask({"cmd": "submit", "mission": doc, "source": str(path)})
                    else:
                        reply = await ask({"cmd": "submit", "path": str(path)})
                    error = str(reply.get("error", "accepted"))
                    ok = reply.get("ok") is False and "internal error" not in error and str(path) in error
                    # the daemon answers at once afterwards
                    pong = await ask({"cmd": "status"}, timeout_s=2.0)
                    ok = ok and pong.get("ok") is True and pong["report"]["mission"] is None
                ok = ok and all(word in error for word in case.expect) and time.monotonic() - t0 < 15
                tally.check(ok, f"{case.name}: {error[:300]}")
            writer.close()
        if ctl_fifo:  # choral ctl reads the file itself: a FIFO is refused at once, nothing hangs
            fifo = base / "ctl.fifo"
            os.mkfifo(fifo)
            for target in (fifo, Path("/dev/zero")):
                t0 = time.monotonic()
                argv = ["ctl", "--socket", str(base / "none.sock"), "submit", str(target)]
                out = subprocess.run(
                    [sys.executable, "-m", "choral_daemon.cli", *argv],
                    capture_output=True, text=True, timeout=30, cwd=ROOT,
                )  # fmt: skip
                said = out.stderr
                ok = (
                    out.returncode == 1
                    and ("FIFO" in said or "device" in said)
                    and time.monotonic() - t0 < 10
                )
                tallies["special"].check(ok, f"ctl submit {target}: {out.returncode} {said[:200]}")
    finally:
        while _keep:
            _keep.pop().close()
        shutil.rmtree(base, ignore_errors=True)


def run_file_cases(*, quick: bool = False) -> tuple[Tally, Tally]:
    bad = Tally("bad config, mission and map files")
    special = Tally("special files")
    cases = config_cases() + mission_cases()
    if quick:
        cases = cases[::4]
    tallies = {"config": bad, "mission": bad, "map": bad, "special": special}
    asyncio.run(_file_cases(tallies, cases + special_file_cases(), ctl_fifo=True))
    return bad, special


# -- socket takeover ----------------------------------------------------------------------------


def _forked(who: tuple[int, int] | None, work: Callable[[], str], *, keep: bool = False) -> tuple[int, str]:
    """Run ``work`` in a forked child as user ``who`` (the parent's modules are already
    imported, so the child needs no access to the virtualenv); (its pid, what it said). With
    ``keep`` the child stays (until killed) once it has said something."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child
        code = 0
        try:
            os.close(r)
            if who is not None:
                os.setgroups([])
                os.setgid(who[1])
                os.setuid(who[0])
            said = work()
        except BaseException as e:
            said, code = f"ERROR {e!r}", 1
        os.write(w, (said + "\n").encode()[:4000])
        os.close(w)
        if keep:
            time.sleep(120)
        os._exit(code)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        said = f.readline().decode().strip()
    if not keep:
        os.waitpid(pid, 0)
    return pid, said


def _listen_here(path: Path) -> Callable[[], str]:
    def work() -> str:
        s = socket.socket(socket.AF_UNIX)
        s.bind(str(path))
        s.listen(8)
        _keep.append(s)
        return "LISTENING"

    return work


_keep: list[socket.socket] = []


def _bind_here(path: Path) -> Callable[[], str]:
    def work() -> str:
        from choral_daemon.control import ControlError, ControlServer

        async def main() -> str:
            server = ControlServer(None, path)  # type: ignore[arg-type]  # (no daemon: not served)
            try:
                await server.start()
            except ControlError as e:
                return f"REFUSED {e}"
            await server.stop()
            return "BOUND"

        return asyncio.run(main())

    return work


def _nobody() -> tuple[int, int] | None:
    try:
        entry = pwd.getpwnam("nobody")
    except KeyError:
        return None
    return entry.pw_uid, entry.pw_gid


def _as(uid_gid: tuple[int, int] | None) -> dict[str, Any]:
    if uid_gid is None:
        return {}
    return {"user": uid_gid[0], "group": uid_gid[1], "extra_groups": []}


def run_takeover() -> Tally:
    import choral_daemon.control  # noqa: F401  (imported before the forked children drop privileges)

    tally = Tally("socket takeover")
    nobody = _nobody()
    base = short_dir()
    procs: list[subprocess.Popen[bytes]] = []
    children: list[int] = []
    try:
        base.chmod(0o755)

        def listener(path: Path, who: tuple[int, int] | None) -> None:
            pid, said = _forked(who, _listen_here(path), keep=True)
            children.append(pid)
            assert said == "LISTENING", said

        def bind(path: Path, who: tuple[int, int] | None) -> str:
            return _forked(who, _bind_here(path))[1]

        def reachable(path: Path) -> bool:
            with socket.socket(socket.AF_UNIX) as s:
                s.settimeout(2)
                try:
                    s.connect(str(path))
                except OSError:
                    return False
            return True

        for mode, label in ((0o777, "writable directory"), (0o1777, "sticky directory")):
            d = base / f"d{mode:o}"
            d.mkdir()
            d.chmod(mode)
            if nobody is not None and os.geteuid() == 0:
                # Another user's live listener; the daemon runs as root (it can connect) ...
                path = d / "other.sock"
                listener(path, nobody)
                said = bind(path, None)
                tally.check(said.startswith("REFUSED") and reachable(path), f"{label}, root daemon: {said}")
                # ... and as an unprivileged user that cannot even probe it (EACCES).
                path2 = d / "root.sock"
                listener(path2, None)
                path2.chmod(0o600)
                said = bind(path2, nobody)
                ok = said.startswith("REFUSED") and "cannot tell" in said and reachable(path2)
                tally.check(ok, f"{label}, unprivileged daemon, unprobeable socket: {said}")
                # A stale socket of another user in a sticky directory: named as such.
                if mode & stat.S_ISVTX:
                    stale = d / "stale.sock"

                    def leave_stale(stale: Path = stale) -> str:
                        s = socket.socket(socket.AF_UNIX)
                        s.bind(str(stale))
                        os.chmod(stale, 0o777)
                        s.close()
                        return "LEFT"

                    _forked(nobody, leave_stale)
                    me = pwd.getpwnam("daemon") if _has_user("daemon") else None
                    if me is not None:
                        said = bind(stale, (me.pw_uid, me.pw_gid))
                        ok = said.startswith("REFUSED") and "sticky" in said and stale.exists()
                        tally.check(ok, f"stale socket of another user, sticky: {said}")
            # Our own stale socket: replaced.
            own = d / "own.sock"
            s = socket.socket(socket.AF_UNIX)
            s.bind(str(own))
            s.close()
            said = bind(own, None)
            tally.check(said == "BOUND", f"{label}, own stale socket: {said}")
        # A live daemon of ours: refused, naming its pid; it keeps serving.
        config, sock, _state = write_config(base)
        daemon = start_daemon(config, base / "d.log")
        procs.append(daemon)
        up = wait_for(lambda: request(sock, cmd="status")["ok"], 60, daemon)
        said = bind(sock, None)
        ok = bool(up) and said.startswith("REFUSED") and f"pid {daemon.pid}" in said and reachable(sock)
        tally.check(ok, f"our live daemon's socket: {said}")
    finally:
        for p in procs:
            stop(p)
        for pid in children:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
        shutil.rmtree(base, ignore_errors=True)
    return tally


def _has_user(name: str) -> bool:
    try:
        pwd.getpwnam(name)
    except KeyError:
        return False
    return True


# -- two daemons --------------------------------------------------------------------------------


def run_two_daemons(trials: int = 2) -> Tally:
    tally = Tally("two daemons")
    for trial in range(trials):
        base = short_dir()
        procs: list[subprocess.Popen[bytes]] = []
        try:
            config, sock, state = write_config(base)
            first = start_daemon(config, base / "first.log")
            procs.append(first)
            up = wait_for(lambda sock=sock: request(sock, cmd="status")["ok"], 60, first)
            if trial == 1:
                request(sock, cmd="submit", mission={"name": "m", "scenario": "orchard"})
            # the same state directory, another socket; then the same socket, another state directory
            for label, kwargs in (
                ("same state directory", {"socket_path": base / "other.sock"}),
                ("same socket", {"state_dir": base / "other-state"}),
            ):
                log = base / f"second-{label.replace(' ', '-')}.log"
                second = start_daemon(config, log, **kwargs)
                procs.append(second)
                try:
                    code = second.wait(60)
                except subprocess.TimeoutExpired:
                    code = None
                said = log.read_text()
                ok = bool(up) and code == 3 and f"pid {first.pid}" in said
                ok = ok and first.poll() is None and request(sock, cmd="status")["ok"]
                tally.check(ok, f"{label} (trial {trial}): exit {code}: {said[-300:]}")
            first.send_signal(signal.SIGTERM)
            tally.check(first.wait(30) == 0, "the first daemon stops cleanly")
            events = _journal_types(state / "journal.sqlite3")
            tally.check(events.count("phase:DONE") <= 1, f"DONE twice: {events.count('phase:DONE')}")
        finally:
            for p in procs:
                stop(p)
            shutil.rmtree(base, ignore_errors=True)
    return tally


def _journal_types(path: Path) -> list[str]:
    if not path.exists():
        return []
    db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        rows = db.execute("SELECT type, data FROM events ORDER BY id").fetchall()
    finally:
        db.close()
    return [f"{t}:{json.loads(d).get('phase', '')}" if t == "phase" else t for t, d in rows]


# -- journal corruption -----------------------------------------------------------------------


def _wal(p: Path) -> Path:
    return p.with_name(p.name + "-wal")


def _garbage_wal(p: Path) -> None:
    size = _wal(p).stat().st_size
    with _wal(p).open("r+b") as f:
        f.seek(size // 2)
        f.write(os.urandom(8192))


def _garbage_page(p: Path) -> None:
    db = sqlite3.connect(p)
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    with p.open("r+b") as f:
        f.seek(4096 * 2)
        f.write(os.urandom(4096))


def _garbage_header(p: Path) -> None:
    db = sqlite3.connect(p)
    db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
    db.close()
    with p.open("r+b") as f:
        f.write(os.urandom(100))


CORRUPTIONS: dict[str, Callable[[Path], None]] = {
    "database truncated to zero": lambda p: os.truncate(p, 0),
    "database deleted": lambda p: p.unlink(),
    "WAL deleted": lambda p: _wal(p).unlink(),
    "WAL truncated": lambda p: os.truncate(_wal(p), _wal(p).stat().st_size // 2),
    "WAL garbage": _garbage_wal,
    "garbage page": _garbage_page,
    "garbage header": _garbage_header,
    "commit marker garbage": lambda p: p.with_name(p.name + ".commit").write_bytes(os.urandom(64)),
}


def run_journal_corruption(*, rounds: int = 1, seed: int = 1) -> Tally:
    """Each corruption of a journal a daemon was SIGKILLed over, mid-mission; then an intact one."""
    tally = Tally("journal corruption")
    rng = random.Random(seed)
    kinds = [*CORRUPTIONS, "intact"]
    for _ in range(rounds):
        for kind in kinds:
            base = short_dir()
            procs: list[subprocess.Popen[bytes]] = []
            try:
                config, sock, state = write_config(base)
                first = start_daemon(config, base / "first.log")
                procs.append(first)
                wait_for(lambda sock=sock: request(sock, cmd="status")["ok"], 60, first)
                request(sock, cmd="submit", mission={"name": "m", "scenario": "orchard"})
                wait_for(lambda sock=sock: phase_of(sock) == "MONITOR", 60, first)
                time.sleep(rng.uniform(0.5, 3.0))
                stop(first)  # SIGKILL: the WAL stays as it was
                journal = state / "journal.sqlite3"
                if kind != "intact":
                    CORRUPTIONS[kind](journal)
                log = base / "second.log"
                second = start_daemon(config, log)
                procs.append(second)
                if kind == "intact":
                    resumed = wait_for(lambda sock=sock: phase_of(sock) not in (None, "IDLE"), 60, second)
                    second.send_signal(signal.SIGTERM)
                    ok = bool(resumed) and second.wait(30) == 0
                    tally.check(ok, f"intact journal: resumed {resumed}")
                    continue
                try:
                    code = second.wait(60)
                except subprocess.TimeoutExpired:
                    code = None
                said = log.read_text()
                ok = code == 3 and str(journal) in said and "damaged" in said and "mv " in said
                tally.check(ok, f"{kind}: exit {code}: {said[-400:]}")
            finally:
                for p in procs:
                    stop(p)
                shutil.rmtree(base, ignore_errors=True)
    return tally


def run_journal_corruption_quick() -> Tally:
    """The same corruptions of a journal written by a child process that is then SIGKILLed."""
    from choral_daemon.journal import Journal, JournalDamaged

    child = (
        "import sys, time\nfrom pathlib import Path\nfrom choral_daemon.journal import Journal\n"
        "j = Journal(Path(sys.argv[1])); j.open()\nm = j.create_mission('m', {'name': 'm'}, 'IDLE')\n"
        "for i in range(40):\n"
        "    j.append(m, float(i), ('report', {'i': i, 'pad': 'x' * 200}), [('n', {})])\n"
        "print('ok', flush=True); time.sleep(60)\n"
    )
    tally = Tally("journal corruption")
    base = short_dir()
    try:
        for i, kind in enumerate([*CORRUPTIONS, "intact"]):
            path = base / f"j{i}" / "journal.sqlite3"
            path.parent.mkdir()
            proc = subprocess.Popen(
                [sys.executable, "-c", child, str(path)], stdout=subprocess.PIPE, cwd=ROOT
            )
            assert proc.stdout is not None
            proc.stdout.readline()
            proc.kill()
            proc.wait(10)
            proc.stdout.close()
            if kind != "intact":
                CORRUPTIONS[kind](path)
            journal = Journal(path)
            try:
                journal.open()
                said = f"opened at {journal.last_ids()}"
                journal.close()
                ok = kind == "intact" and said == "opened at (1, 80)"
            except JournalDamaged as e:
                said = str(e)
                ok = kind != "intact" and str(path) in said and "mv " in said
            tally.check(ok, f"{kind}: {said[:300]}")
    finally:
        shutil.rmtree(base, ignore_errors=True)
    return tally


# -- connection flood ----------------------------------------------------------------------------


def run_flood(*, connections: int = 1100, rounds: int = 5) -> Tally:
    from choral_daemon.cli.ctl import ControlClient, CtlError

    tally = Tally("connection flood")
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = min(hard, connections + 256)
    if soft < want:
        resource.setrlimit(resource.RLIMIT_NOFILE, (want, hard))
    base = short_dir()
    daemon: subprocess.Popen[bytes] | None = None
    idle: list[socket.socket] = []
    try:
        config, sock, _state = write_config(base)
        daemon = start_daemon(config, base / "d.log", nofile=1024)
        proc = daemon
        tally.check(bool(wait_for(lambda: request(sock, cmd="status")["ok"], 60, proc)), "the daemon starts")
        for r in range(rounds):
            for _ in range(connections // rounds):
                s = socket.socket(socket.AF_UNIX)
                s.setblocking(False)
                with contextlib.suppress(BlockingIOError, OSError):
                    s.connect(str(sock))
                idle.append(s)
            for _ in range(5):
                t0 = time.monotonic()
                try:  # as choral ctl status asks
                    with ControlClient(sock, timeout_s=2.0) as client:
                        ok = client.request("status")["ok"] is True
                except (OSError, ValueError, CtlError) as e:
                    ok = False
                    print(f"  round {r}: {e!r}", file=sys.stderr)
                took = time.monotonic() - t0
                tally.check(
                    ok and took < 2.0, f"round {r}: status with {len(idle)} idle connections: {took:.2f} s"
                )
        fds = len(os.listdir(f"/proc/{daemon.pid}/fd"))
        tally.check(fds < 1024 - 100, f"the daemon holds {fds} descriptors")
        for s in idle:
            s.close()
        idle.clear()
        daemon.send_signal(signal.SIGTERM)
        tally.check(daemon.wait(30) == 0, "the daemon stops cleanly after the flood")
    finally:
        for s in idle:
            s.close()
        if daemon is not None:
            stop(daemon)
        shutil.rmtree(base, ignore_errors=True)
    return tally


# -- signals per phase --------------------------------------------------------------------------

#: phase -> (mission, the moment to signal): None for "right after the process starts".
PHASES: dict[str, tuple[dict[str, Any] | None, str | float]] = {
    "start 0.3 s": (None, 0.3),
    "start 1 s": (None, 1.0),
    "start 2 s": (None, 2.0),
    "IDLE": (None, "IDLE"),
    "SURVEY": ({"name": "s", "scenario": "orchard", "survey": "simulated"}, "SURVEY"),
    "MAP (end of survey)": ({"name": "s", "scenario": "orchard", "survey": "simulated"}, "MAP"),
    "PLAN": ({"name": "p", "scenario": "orchard", "time_limit_s": 45.0}, "PLAN"),
    "MONITOR": ({"name": "m", "scenario": "orchard"}, "MONITOR"),
    "PAUSED": ({"name": "m", "scenario": "orchard"}, "PAUSED"),
    "DONE": ({"name": "m", "scenario": "orchard", "time_limit_s": 1.0}, "DONE"),
}


#: A repeated stop signal: every this many seconds until the daemon is gone (as an impatient
#: operator's Ctrl-C, or a service manager's stop sent again), through its whole stop and exit.
AGAIN_EVERY_S = 0.02


def _signal_trial(tally: Tally, phase: str, *, again: bool) -> None:
    mission, when = PHASES[phase]
    base = short_dir()
    procs: list[subprocess.Popen[bytes]] = []
    try:
        config, sock, _state = write_config(base, time_scale=50.0 if phase == "DONE" else 20.0)
        daemon = start_daemon(config, base / "d.log")
        procs.append(daemon)
        if isinstance(when, float):
            time.sleep(when)
            reached = True
        else:
            reached = bool(wait_for(lambda: request(sock, cmd="status")["ok"], 60, daemon))
            if mission is not None:
                request(sock, cmd="submit", mission=mission)
                # (MAP lasts well under a second: the moment the survey is over, MAP or PLAN)
                target = {"PAUSED": ("MONITOR",), "MAP": ("MAP", "PLAN")}.get(str(when), (str(when),))
                reached = bool(
                    wait_for(lambda: phase_of(sock) in target, 180 if when == "DONE" else 60, daemon)
                )
                if when == "PAUSED":
                    reached = reached and request(sock, cmd="pause")["ok"]
                if when == "PLAN":
                    time.sleep(1.5)  # into the solve
        kids = children_of(daemon.pid)
        t0 = time.monotonic()
        daemon.send_signal(signal.SIGTERM)
        while again and daemon.poll() is None and time.monotonic() - t0 < 30:
            time.sleep(AGAIN_EVERY_S)
            with contextlib.suppress(ProcessLookupError):
                daemon.send_signal(signal.SIGTERM)
        try:
            code = daemon.wait(30)
        except subprocess.TimeoutExpired:
            code = None
        took = time.monotonic() - t0
        deadline = time.monotonic() + 5
        while any(alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = [k for k in kids if alive(k)]
        ok = reached and code == 0 and took < 5.0 and not left
        tally.check(
            ok,
            f"SIGTERM{' again and again' if again else ''} in {phase}: reached {reached}, exit {code} "
            f"after {took:.2f} s, left {left}",
        )
        if mission is not None and ok and when not in ("DONE",):
            again = start_daemon(config, base / "d2.log")
            procs.append(again)
            resumed = wait_for(lambda: phase_of(sock) not in (None, "IDLE"), 60, again)
            again.send_signal(signal.SIGTERM)
            ok2 = bool(resumed) and again.wait(30) == 0
            tally.check(ok2, f"restart after SIGTERM in {phase}: {resumed}")
    finally:
        for p in procs:
            stop(p)
        shutil.rmtree(base, ignore_errors=True)


def run_signals(
    phases: list[str] | None = None, *, repeats: int = 1, again: tuple[bool, ...] = (False, True)
) -> Tally:
    """SIGTERM in each of ``phases`` (all), once and (``again``) again and again."""
    tally = Tally("signals per phase")
    for _ in range(repeats):
        for phase in phases or list(PHASES):
            for repeated in again:
                _signal_trial(tally, phase, again=repeated)
    return tally


# -- the command line -----------------------------------------------------------------------------

CATEGORIES = ("malformed", "files", "takeover", "two-daemons", "journal", "flood", "signals")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.reliability", description=__doc__.split("\n\n")[0]
    )
    parser.add_argument("--quick", action="store_true", help="a small share of each category")
    parser.add_argument("--only", help=f"comma-separated categories: {', '.join(CATEGORIES)}")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--requests", type=int, default=10_000, help="malformed requests (default 10000)")
    args = parser.parse_args(argv)
    only = set(args.only.split(",")) if args.only else set(CATEGORIES)
    unknown = only - set(CATEGORIES)
    if unknown:
        parser.error(f"unknown categories {sorted(unknown)}")
    from benchmarks.machine import machine_line

    print(machine_line())
    tallies: list[Tally] = []

    def run(name: str, fn: Callable[[], Tally | tuple[Tally, ...]]) -> None:
        if name not in only:
            return
        t0 = time.monotonic()
        result = fn()
        for t in result if isinstance(result, tuple) else (result,):
            tallies.append(t)
            print(f"{t.name}: {t.passed}/{t.tried} in {time.monotonic() - t0:.0f} s", flush=True)
            for f in t.failures:
                print(f"  FAILED {f}", flush=True)

    quick = args.quick
    run("malformed", lambda: run_malformed(300 if quick else args.requests, args.seed))
    run("files", lambda: run_file_cases(quick=quick))
    run("takeover", run_takeover)
    run("two-daemons", lambda: run_two_daemons(1 if quick else 2))
    run("journal", run_journal_corruption_quick if quick else lambda: run_journal_corruption(seed=args.seed))
    run("flood", lambda: run_flood(connections=300 if quick else 1100, rounds=2 if quick else 5))
    run("signals", lambda: run_signals(["start 1 s", "PLAN"] if quick else None))
    print()
    print(table(tallies))
    return 0 if all(t.passed == t.tried for t in tallies) else 1


if __name__ == "__main__":
    sys.exit(main())
