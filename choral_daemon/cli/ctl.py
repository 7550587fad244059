"""``choral ctl``: the operator's command-line client for the daemon's command socket.

Standard library only (and ``planners.files``, which is) and synchronous, so it starts fast
and works from any shell script. ``submit`` reads the mission file here and sends it inline.
Exit status: 0 when the daemon did it, 1 when the daemon refused or the mission file cannot
be read (the message goes to stderr), 3 when the socket cannot be reached; argparse's usage
errors are 2.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import socket
import sys
import time
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any, Self, TextIO

from planners.files import FileProblem, read_text

#: Where the systemd unit's daemon listens (RuntimeDirectory=choral).
DEFAULT_SOCKET = Path("/run/choral/choral.sock")
REFUSED, UNREACHABLE = 1, 3


class CtlError(Exception):
    """The daemon refused a command, or cannot be reached; ``code`` is the exit status."""

    def __init__(self, message: str, code: int = REFUSED) -> None:
        super().__init__(message)
        self.code = code


class ControlClient:
    """One connection to the command socket; ``request`` sends a command and returns its reply."""

    def __init__(self, path: Path, *, timeout_s: float | None = 60.0) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buffer = b""

    def connect(self) -> None:
        # A Unix socket whose accept queue is full refuses at once (EAGAIN) rather than
        # waiting: try again for a while, as a TCP client's connect would wait.
        deadline = time.monotonic() + min(self.timeout_s or 10.0, 10.0)
        while True:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(self.timeout_s)
            try:
                sock.connect(os.fspath(self.path))
            except BlockingIOError:
                sock.close()
                if time.monotonic() < deadline:
                    time.sleep(0.05)
                    continue
                raise CtlError(
                    f"cannot reach the daemon at {self.path}: it is not accepting", UNREACHABLE
                ) from None
            except OSError as e:
                sock.close()
                why = e.strerror or str(e)
                raise CtlError(f"cannot reach the daemon at {self.path}: {why}", UNREACHABLE) from None
            self._sock = sock
            return

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> Self:
        self.connect()
        return self

    def __exit__(
        self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def _send(self, request: Mapping[str, Any]) -> None:
        if self._sock is None:
            self.connect()
        assert self._sock is not None
        try:
            self._sock.sendall((json.dumps(request) + "\n").encode())
        except OSError as e:
            # A daemon that refuses a peer says why and hangs up, maybe before the request
            # is sent: its reason is still there to be read.
            refusal = None
            with contextlib.suppress(CtlError):
                last = self._line()
                if last is not None and last.get("ok") is False:
                    refusal = str(last.get("error"))
            if refusal is not None:
                raise CtlError(refusal) from None
            raise CtlError(f"lost the connection to {self.path}: {e.strerror or e}", UNREACHABLE) from None

    def _line(self) -> dict[str, Any] | None:
        assert self._sock is not None
        while b"\n" not in self._buffer:
            try:
                chunk = self._sock.recv(65536)
            except TimeoutError:
                raise CtlError(f"no reply from {self.path} within {self.timeout_s} s", UNREACHABLE) from None
            except OSError as e:
                raise CtlError(
                    f"lost the connection to {self.path}: {e.strerror or e}", UNREACHABLE
                ) from None
            if not chunk:
                return None
            self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        try:
            doc = json.loads(line)
        except ValueError:
            raise CtlError(f"{self.path} sent a line that is not JSON: {line[:80]!r}") from None
        if not isinstance(doc, dict):
            raise CtlError(f"{self.path} sent a line that is not a JSON object: {line[:80]!r}")
        return doc

    def _reply(self) -> dict[str, Any]:
        reply = self._line()
        if reply is None:
            raise CtlError(f"{self.path} closed the connection without replying", UNREACHABLE)
        if not reply.get("ok"):
            raise CtlError(str(reply.get("error", "the daemon refused the command")))
        return reply

    def request(self, cmd: str, **args: Any) -> dict[str, Any]:
        """Send one command; its reply, or :class:`CtlError` with the daemon's message."""
        self._send({"cmd": cmd, **args})
        return self._reply()

    def follow(self, after: int = 0) -> Iterator[dict[str, Any]]:
        """Events after ``after``, then live ones as they happen, until the daemon stops."""
        self._send({"cmd": "events", "after": after, "follow": True})
        self._reply()
        assert self._sock is not None
        self._sock.settimeout(None)
        while True:
            event = self._line()
            if event is None:
                return
            if event.get("ok") is False:
                raise CtlError(str(event.get("error")))
            yield event


# -- output ----------------------------------------------------------------------------------


def _table(rows: list[list[str]]) -> list[str]:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows]


def format_status(report: Mapping[str, Any]) -> str:
    """A short human summary of a ``choral.report/1`` document."""
    targets = report.get("targets") or []
    counts: dict[str, int] = {}
    for t in targets:
        counts[t.get("status", "?")] = counts.get(t.get("status", "?"), 0) + 1
    removed = counts.pop("removed", 0)
    total = len(targets) - removed
    mission = report.get("mission")
    head = f"mission {mission!r}" if mission else "no mission"
    head += f"  phase {report.get('phase')}"
    if report.get("at_s") is not None:
        head += f"  at {report['at_s']:.1f} s"
    lines = [head]
    if mission:
        others = [f"{n} {s}" for s, n in sorted(counts.items()) if s != "inspected"]
        others += [f"{removed} removed"] if removed else []
        extra = f" ({', '.join(others)})" if others else ""
        lines.append(f"targets {counts.get('inspected', 0)}/{total} inspected{extra}")
    if report.get("waiting_for"):
        lines.append(f"waiting for {', '.join(report['waiting_for'])}")
    if report.get("recording"):
        lines.append(f"recording {report['recording']}")
    update = report.get("map_update")
    if update:
        lines.append(f"map update {update.get('number')} ({update.get('file')})")
    for b in report.get("blocks") or []:
        area = b.get("area", {})
        where = (
            f"within {area['radius']:g} m of ({area['centre'][0]:g}, {area['centre'][1]:g})"
            if "centre" in area
            else f"a polygon of {len(area.get('polygon', []))} vertices"
        )
        who = f" for {area['platform']} robots" if area.get("platform") else ""
        until = "" if b.get("until_s") is None else f" until {b['until_s']:.0f} s"
        lines.append(f"blocked area {b.get('id')}: {where}{who}{until} ({b.get('reason')})")
    rows = [["robot", "platform", "state", "moving", "inspected", "battery"]]
    for r in report.get("robots") or []:
        battery = r.get("battery")
        moving = r.get("moving")
        rows.append(
            [
                str(r.get("name")),
                str(r.get("platform", "")),
                str(r.get("final_state", "")),
                "-" if moving is None else ("yes" if moving else "no"),
                str(r.get("targets_inspected", "-")),
                "-" if battery is None else f"{battery:.0%}",
            ]
        )
    return "\n".join([*lines, *_table(rows)])


def _holding(reply: Mapping[str, Any], why: str) -> str:
    held = ", ".join(reply.get("held") or [])
    home = ", ".join(reply.get("home") or [])
    return (f"; holding {held} until the replan: {why}" if held else "") + (
        f"; sending {home} home again by a way that knows it" if home else ""
    )


def _say(reply: Mapping[str, Any], command: str) -> str:
    phase = f" (phase {reply['phase']})" if "phase" in reply else ""
    match command:
        case "submit":
            return f"submitted mission {reply.get('mission')!r} (id {reply.get('mission_id')})"
        case "pause":
            return "paused" + phase
        case "resume":
            return "resumed" + phase
        case "abort":
            return "aborted" + phase
        case "replan":
            return "replan requested" + phase
        case "add-target":
            note = f"; {reply['note']}" if reply.get("note") else ""
            return f"added target {reply.get('target')}{note}"
        case "remove-target":
            return f"removed target {reply.get('target')}"
        case "disable-robot":
            return f"disabled {reply.get('robot')}"
        case "enable-robot":
            return f"enabled {reply.get('robot')}"
        case "return-home":
            return "returning home: " + ", ".join(reply.get("robots") or [])
        case "block":
            held = _holding(reply, "the way ahead comes into it")
            rerouted = ", ".join(reply.get("rerouted") or [])
            around = f"; the survey flight of {rerouted} goes around it" if rerouted else ""
            return f"blocked area {reply.get('area')}{held}{around}" + phase
        case "unblock":
            return f"unblocked area {reply.get('area')}" + phase
        case "map":
            held = _holding(reply, "the way ahead comes near an obstacle it adds")
            return f"map update {reply.get('update')}: {reply.get('changed')} cells changed{held}" + phase
    return "ok"


# -- the command line ------------------------------------------------------------------------


def number(text: str) -> float:
    """A finite number on the command line (``nan`` and ``inf`` are no coordinates)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of ``choral ctl`` (its subcommands included)."""
    default = os.environ.get("CHORAL_SOCKET", str(DEFAULT_SOCKET))
    parser.add_argument(
        "--socket", type=Path, default=Path(default), help=f"the daemon's command socket (default: {default})"
    )
    parser.add_argument(
        "--timeout", type=number, default=60.0, help="seconds to wait for a reply (default: 60)"
    )
    sub = parser.add_subparsers(dest="ctl_command", required=True, metavar="COMMAND")
    p = sub.add_parser("status", help="the mission's phase, targets and robots")
    p.add_argument("--json", action="store_true", help="print the full report as JSON")
    p = sub.add_parser("submit", help="start a mission from a mission file (TOML)")
    p.add_argument("file", type=Path, help="mission file; read here and sent to the daemon whole")
    sub.add_parser("pause", help="hold every robot and stop replanning")
    sub.add_parser("resume", help="continue a paused mission")
    sub.add_parser("abort", help="cancel every route and end the mission")
    sub.add_parser("replan", help="plan again from where the robots are now")
    p = sub.add_parser("add-target", help="add an inspection target at X Y (metres, map frame)")
    p.add_argument("x", type=number)
    p.add_argument("y", type=number)
    p = sub.add_parser("remove-target", help="drop a target that is not inspected yet")
    p.add_argument("id", type=int)
    p = sub.add_parser("disable-robot", help="stop using a robot and replan without it")
    p.add_argument("name")
    p = sub.add_parser("enable-robot", help="use a disabled or faulted robot again")
    p.add_argument("name")
    p = sub.add_parser("return-home", help="send a robot (or all) home and stop using it")
    p.add_argument("name", metavar="NAME|all")
    p = sub.add_parser(
        "block",
        help="keep robots out of the circle of RADIUS metres around X Y (map frame) and replan; "
        "robots about to enter it hold until the replan",
    )
    p.add_argument("x", type=number)
    p.add_argument("y", type=number)
    p.add_argument("radius", type=number)
    p.add_argument("--for", dest="platform", choices=["ground", "aerial"], help="only robots of this kind")
    p.add_argument("--for-s", type=number, metavar="SECONDS", help="lift the block after this long")
    p = sub.add_parser("unblock", help="lift blocked area ID (as block or status named it) and replan")
    p.add_argument("id", type=int)
    p = sub.add_parser(
        "map",
        help="plan on an updated map from now (a survey update of all or part of the mission's map)",
    )
    p.add_argument(
        "file", type=Path, help="map file (.yaml with its class table, or a paper .pgm); read here"
    )
    p.add_argument("--resolution", type=number, help="metres per pixel of a .pgm map")
    p = sub.add_parser("events", help="the mission's events, one JSON object per line")
    p.add_argument("--after", type=int, default=0, help="only events with an id greater than this")
    p.add_argument("--follow", "-f", action="store_true", help="keep printing events as they happen")


def read_mission_file(path: Path) -> dict[str, Any]:
    """A mission file, read here and sent inline: the daemon need not be able to read it, and
    never opens what the operator names (a FIFO, a device). Only a regular UTF-8 TOML file of
    at most 1 MiB; a relative ``map`` is made absolute against the file's directory."""
    try:
        doc = tomllib.loads(read_text(path))
    except FileProblem as e:
        raise CtlError(str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise CtlError(f"{path}: not valid TOML: {e}") from None
    except RecursionError:
        raise CtlError(f"{path}: not valid TOML: nested too deeply") from None
    bad = _not_finite(doc)
    if bad is not None:  # JSON has no NaN or infinity: say so here, where the file is known
        raise CtlError(f"{path}: {bad[0]}: expected a finite number, got {bad[1]}")
    where = doc.get("map")
    if isinstance(where, str) and where and "\0" not in where and not Path(where).is_absolute():
        doc["map"] = str(path.parent / where)
    return doc


def read_map_file(path: Path, resolution: float | None) -> dict[str, Any]:
    """A map file, read here and sent whole (labels compressed): the daemon need not be able
    to read it."""
    from planners.errors import MapError
    from planners.maps import load_map, map_payload

    from ..control import MAX_LINE

    try:
        payload = map_payload(load_map(path, resolution=resolution))
    except MapError as e:
        raise CtlError(str(e)) from None
    size = len(payload["labels"])
    if size > MAX_LINE - 64 * 1024:  # room for the rest of the request
        raise CtlError(
            f"{path}: {size} bytes compressed, more than a request to the daemon may carry "
            f"({MAX_LINE} bytes): send the part of the map that changed"
        )
    return payload


def _not_finite(value: Any, where: str = "") -> tuple[str, float] | None:
    """The key path and value of the first NaN or infinity in a parsed TOML document."""
    items: Any = (
        value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    )
    if isinstance(value, float) and not math.isfinite(value):
        return where, value
    for key, item in items:
        path = f"{where}[{key}]" if isinstance(key, int) else f"{where}.{key}" if where else str(key)
        found = _not_finite(item, path)
        if found is not None:
            return found
    return None


def _request_args(args: argparse.Namespace) -> dict[str, Any]:
    match args.ctl_command:
        case "submit":
            path = Path(args.file).absolute()
            return {"mission": read_mission_file(path), "source": str(path)}
        case "add-target":
            return {"x": args.x, "y": args.y}
        case "remove-target":
            return {"id": args.id}
        case "disable-robot" | "enable-robot" | "return-home":
            return {"name": args.name}
        case "block":
            out: dict[str, Any] = {"x": args.x, "y": args.y, "radius": args.radius}
            if args.platform is not None:
                out["platform"] = args.platform
            if args.for_s is not None:
                out["for_s"] = args.for_s
            return out
        case "unblock":
            return {"id": args.id}
        case "map":
            path = Path(args.file).absolute()
            return {"map": read_map_file(path, args.resolution), "source": str(path)}
        case "events":
            return {"after": args.after}
    return {}


def run(args: argparse.Namespace, out: TextIO | None = None, err: TextIO | None = None) -> int:
    """Carry out ``choral ctl``; returns the exit status."""
    out = out or sys.stdout
    err = err or sys.stderr
    command: str = args.ctl_command
    try:
        request_args = _request_args(args)  # a mission file is read before anything is sent
        with ControlClient(args.socket, timeout_s=args.timeout) as client:
            if command == "events" and args.follow:
                for event in client.follow(args.after):
                    print(json.dumps(event), file=out, flush=True)
                return 0
            reply = client.request(command, **request_args)
    except CtlError as e:
        print(f"choral ctl {command}: error: {e}", file=err)
        return e.code
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # stdout closed early, as by `| head`
        return _stdout_closed(out)
    try:
        if command == "status":
            report = reply.get("report", {})
            print(json.dumps(report, indent=2) if args.json else format_status(report), file=out)
        elif command == "events":
            for event in reply.get("events", []):
                print(json.dumps(event), file=out)
        else:
            print(_say(reply, command), file=out)
        out.flush()
    except BrokenPipeError:
        return _stdout_closed(out)
    return 0


def _stdout_closed(out: TextIO) -> int:
    """The reader of our output went away (``| head``): exit quietly, as ``cat`` would.

    Python would report the pipe again when it flushes stdout at exit; pointing stdout at
    /dev/null first keeps that traceback away.
    """
    if out is sys.stdout:
        with contextlib.suppress(OSError, ValueError):
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
    return 0
