"""The reliability suite's fast cases (``python -m benchmarks.reliability`` runs them all, and more).

Each category runs a small share of its cases: generated malformed requests against a paused
mission, special files, every bad config/mission/map file, socket takeover, two daemons on one
state directory, each journal corruption, a connection flood, and SIGTERM during a long solve.
"""

from __future__ import annotations

import asyncio
import os
import socket
import sys
import time
from pathlib import Path

import pytest

from benchmarks import reliability as rel
from choral_daemon.config import DaemonConfig, RobotConfig
from choral_daemon.control import MAX_CONNECTIONS, ControlServer
from choral_daemon.daemon import Daemon
from choral_daemon.locks import LockError, PidLock
from choral_daemon.service import Supervisor
from planners.scenarios import orchard_team

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="Linux: /proc, flock, AF_UNIX")


def _all_held(tally: rel.Tally) -> None:
    assert tally.tried > 0
    assert tally.passed == tally.tried, "\n".join(tally.failures)


@pytest.mark.timeout(240)
def test_generated_malformed_requests_are_refused_plainly_and_change_nothing() -> None:
    tally = rel.run_malformed(400, seed=7)
    assert tally.tried >= 400
    _all_held(tally)


@pytest.mark.timeout(240)
def test_bad_and_special_files_are_refused_naming_the_file_and_field() -> None:
    bad, special = rel.run_file_cases()
    assert bad.tried >= 80
    _all_held(bad)
    _all_held(special)


def test_the_generator_makes_every_kind_of_bad_line() -> None:
    import random

    lines = list(rel.malformed_requests(random.Random(3), 2000))
    assert len(lines) == 2000 and all(line.strip() and b"\n" not in line for line in lines)
    assert any(len(line) > 1 << 20 for line in lines)  # an overlong line
    assert any(line.startswith(b"[[[[") for line in lines)  # deep nesting
    assert any(b"9" * 400 in line for line in lines)  # a 400-digit number


@pytest.mark.timeout(240)
def test_socket_takeover_is_refused() -> None:
    _all_held(rel.run_takeover())


@pytest.mark.timeout(240)
def test_a_second_daemon_on_the_same_state_directory_or_socket_exits_3_naming_the_first() -> None:
    _all_held(rel.run_two_daemons(1))


def test_each_journal_corruption_refuses_the_start() -> None:
    tally = rel.run_journal_corruption_quick()
    assert tally.tried == len(rel.CORRUPTIONS) + 1
    _all_held(tally)


@pytest.mark.timeout(240)
def test_status_answers_under_a_connection_flood() -> None:
    _all_held(rel.run_flood(connections=MAX_CONNECTIONS + 200, rounds=2))


@pytest.mark.timeout(300)
def test_sigterm_early_and_during_a_long_solve_exits_0_and_leaves_nothing() -> None:
    # (each phase with the other way of signalling: `python -m benchmarks.reliability` runs both)
    _all_held(rel.run_signals(["start 1 s"], again=(False,)))
    _all_held(rel.run_signals(["PLAN"], again=(True,)))


def test_pid_lock(tmp_path: Path) -> None:
    path = tmp_path / "d" / "daemon.lock"
    with PidLock(path, "state directory d"):
        assert path.read_text().strip() == str(os.getpid())
        with pytest.raises(LockError, match=rf"in use by another choral daemon \(pid {os.getpid()}"):
            PidLock(path, "state directory d").acquire()
    with PidLock(path, "state directory d"):  # released: taken again
        pass
    link = tmp_path / "link.lock"
    link.symlink_to(tmp_path / "victim")
    with pytest.raises(LockError, match="cannot open"):
        PidLock(link, "x").acquire()  # a planted symlink is not followed
    assert not (tmp_path / "victim").exists()


async def test_idle_connections_make_room_and_time_out(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import choral_daemon.control as control

    monkeypatch.setattr(control, "MAX_CONNECTIONS", 8)
    monkeypatch.setattr(control, "IDLE_TIMEOUT_S", 0.5)
    base = rel.short_dir()
    try:
        config = DaemonConfig(
            socket=base / "c.sock", state_dir=base / "state", robots=(RobotConfig(orchard_team().robots[0]),)
        )
        daemon = Daemon(config)
        async with asyncio.timeout(30), Supervisor([daemon, ControlServer(daemon, config.socket)]):
            idle = [await asyncio.open_unix_connection(str(config.socket)) for _ in range(20)]
            await asyncio.sleep(0.1)
            reader, writer = await asyncio.open_unix_connection(str(config.socket))
            writer.write(b'{"cmd": "status"}\n')
            assert b'"ok":true' in await asyncio.wait_for(reader.readline(), 5)
            # the oldest idle ones were closed to make room
            assert await asyncio.wait_for(idle[0][0].read(), 5) == b""
            t0 = time.monotonic()
            line = await asyncio.wait_for(reader.readline(), 5)  # and an idle one times out
            assert b"no request in 0.5 s" in line and time.monotonic() - t0 < 3
            for _, w in [*idle, (reader, writer)]:
                w.close()
    finally:
        import shutil

        shutil.rmtree(base, ignore_errors=True)


def test_ctl_submit_of_a_fifo_returns_at_once(tmp_path: Path) -> None:
    import subprocess

    fifo = tmp_path / "m.fifo"
    os.mkfifo(fifo)
    argv = ["ctl", "--socket", str(tmp_path / "x.sock"), "submit", str(fifo)]
    out = subprocess.run(
        [sys.executable, "-m", "choral_daemon.cli", *argv],
        capture_output=True,
        text=True,
        timeout=30,
        cwd=rel.ROOT,
    )
    assert out.returncode == 1 and "a FIFO, not a regular file" in out.stderr


def test_ctl_events_into_a_closed_pipe_exits_quietly(tmp_path: Path) -> None:
    """``choral ctl events | head -1``: no BrokenPipeError traceback."""
    import subprocess
    import threading

    path = tmp_path / "s.sock"
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(path))
    server.listen(1)

    def answer() -> None:
        conn, _ = server.accept()
        with conn:
            conn.recv(65536)
            events = ",".join(f'{{"id": {i}, "type": "x", "at_s": 0}}' for i in range(20_000))
            conn.sendall(f'{{"ok": true, "events": [{events}]}}\n'.encode())

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    script = (
        f"{sys.executable} -m choral_daemon.cli ctl --socket {path} events | head -1 >/dev/null; "
        "echo status ${PIPESTATUS[0]}"
    )
    out = subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60, cwd=rel.ROOT)
    thread.join(10)
    server.close()
    assert "Traceback" not in out.stderr and "BrokenPipe" not in out.stderr, out.stderr
    assert out.stdout.strip() == "status 0"
