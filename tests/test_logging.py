"""One logging pipeline: structlog's events and the adapters' stdlib records, as JSON lines."""

from __future__ import annotations

import io
import json
import logging
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import structlog

from choral_daemon.cli.daemon import HANDLER_NAME, configure_logging, remove_logging_handler
from choral_daemon.cli.demo import quiet_logs

ROOT = Path(__file__).resolve().parents[1]
FIELDS = {"event", "level", "logger", "timestamp"}


@pytest.fixture(autouse=True)
def _reset_stdlib_logging() -> Iterator[None]:
    """conftest resets structlog; this takes away the root handler and level configure_logging set."""
    root = logging.getLogger()
    level = root.level
    yield
    remove_logging_handler()
    root.setLevel(level)


def lines(text: str) -> list[dict[str, Any]]:
    out = []
    for line in text.splitlines():
        doc = json.loads(line)
        assert isinstance(doc, dict), line
        assert doc.keys() >= FIELDS, line
        out.append(doc)
    return out


def test_stdlib_and_structlog_lines_are_json_with_the_same_fields() -> None:
    out = io.StringIO()
    configure_logging("info", out)
    logging.getLogger("adapters.zenoh_ground").warning("%s: link lost (no odometry for %.1f s)", "ugv1", 3.0)
    logging.getLogger("adapters.mavsdk_drone").info("mavsdk listening on %s", "udpin://127.0.0.1:14540")
    structlog.get_logger("choral.fleet").info("robot_lost", robot="ugv1", after_s=10.0)

    docs = lines(out.getvalue())
    assert [(d["logger"], d["level"]) for d in docs] == [
        ("adapters.zenoh_ground", "warning"),
        ("adapters.mavsdk_drone", "info"),
        ("choral.fleet", "info"),
    ]
    assert docs[0]["event"] == "ugv1: link lost (no odometry for 3.0 s)"
    assert docs[1]["event"] == "mavsdk listening on udpin://127.0.0.1:14540"
    assert docs[2]["event"] == "robot_lost"
    assert docs[2]["robot"] == "ugv1" and docs[2]["after_s"] == 10.0
    for d in docs:
        assert d["timestamp"].endswith("Z")  # ISO 8601, UTC


def test_structlog_positional_arguments_and_stdlib_extras_are_rendered() -> None:
    out = io.StringIO()
    configure_logging("info", out)
    structlog.get_logger("choral.run").info("plan %d of %s", 2, "m1")
    logging.getLogger("mavsdk").info("%s", "heartbeat lost", extra={"sysid": 1})
    a, b = lines(out.getvalue())
    assert a["event"] == "plan 2 of m1" and "positional_args" not in a
    assert b["event"] == "heartbeat lost" and b["logger"] == "mavsdk" and b["sysid"] == 1


def test_the_level_filters_both_kinds_of_lines() -> None:
    out = io.StringIO()
    configure_logging("warning", out)
    adapter = logging.getLogger("adapters.zenoh_ground")
    daemon = structlog.get_logger("choral.daemon")
    adapter.debug("%s: odometry", "ugv1")
    adapter.info("%s: link up again", "ugv1")
    daemon.debug("tick")
    daemon.info("mission_submitted", name="m1")
    adapter.warning("%s: route %s failed: %s", "ugv1", "r3", "aborted")
    daemon.warning("behind_schedule", robot="ugv2")
    daemon.error("daemon_crashed", service="fleet")
    docs = lines(out.getvalue())
    assert [d["event"] for d in docs] == [
        "ugv1: route r3 failed: aborted",
        "behind_schedule",
        "daemon_crashed",
    ]
    assert [d["level"] for d in docs] == ["warning", "warning", "error"]

    out = io.StringIO()
    configure_logging("debug", out)
    adapter.debug("%s: odometry", "ugv1")
    daemon.debug("tick")
    assert [d["level"] for d in lines(out.getvalue())] == ["debug", "debug"]


def test_exceptions_are_structured_tracebacks() -> None:
    out = io.StringIO()
    configure_logging("info", out)
    try:
        raise ValueError("bad odometry")
    except ValueError:
        logging.getLogger("adapters.zenoh_ground").exception("%s: could not handle %r", "ugv1", b"\x00")
        structlog.get_logger("choral.mission").exception("fold_failed", event_type="leg_done")
    logging.getLogger("adapters.zenoh_ground").error(
        "%s: background task %s failed", "ugv1", "link", exc_info=RuntimeError("gone")
    )
    docs = lines(out.getvalue())
    assert [d["level"] for d in docs] == ["error", "error", "error"]
    assert docs[0]["event"] == "ugv1: could not handle b'\\x00'"
    assert docs[1]["event_type"] == "leg_done"
    for d, (kind, text) in zip(
        docs, [("ValueError", "bad odometry")] * 2 + [("RuntimeError", "gone")], strict=True
    ):
        assert "exc_info" not in d
        (exc,) = d["exception"]
        assert (exc["exc_type"], exc["exc_value"]) == (kind, text)
        assert isinstance(exc["frames"], list)
    assert docs[0]["exception"][0]["frames"][-1]["name"] == "test_exceptions_are_structured_tracebacks"


def test_configuring_twice_does_not_stack_handlers() -> None:
    first, second = io.StringIO(), io.StringIO()
    configure_logging("info", first)
    configure_logging("info", second)
    assert [h.get_name() for h in logging.getLogger().handlers].count(HANDLER_NAME) == 1
    logging.getLogger("adapters.sim").info("%s: once", "uav1")
    structlog.get_logger("choral").info("once")
    assert first.getvalue() == ""
    assert [d["event"] for d in lines(second.getvalue())] == ["uav1: once", "once"]


def test_the_demo_logs_only_warnings_to_stderr(capsys: pytest.CaptureFixture[str]) -> None:
    quiet_logs()
    logging.getLogger("adapters.zenoh_ground").info("%s: link up again", "ugv1")
    structlog.get_logger("choral.daemon").info("mission_submitted")
    logging.getLogger("adapters.zenoh_ground").warning("%s: link lost (no odometry for %.1f s)", "ugv1", 3.0)
    structlog.get_logger("choral.fleet").warning("robot_lost", robot="ugv1")
    captured = capsys.readouterr()
    assert captured.out == ""
    docs = lines(captured.err)
    assert [(d["logger"], d["event"]) for d in docs] == [
        ("adapters.zenoh_ground", "ugv1: link lost (no odometry for 3.0 s)"),
        ("choral.fleet", "robot_lost"),
    ]


def test_the_standard_stream_is_the_one_current_at_each_line(monkeypatch: pytest.MonkeyPatch) -> None:
    """pytest swaps sys.stdout per test: a handler installed earlier must not keep the old one."""
    configure_logging("info")
    later = io.StringIO()
    monkeypatch.setattr(sys, "stdout", later)
    logging.getLogger("adapters.sim").info("%s: after the swap", "uav1")
    assert [d["event"] for d in lines(later.getvalue())] == ["uav1: after the swap"]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


UNREACHABLE = """\
[daemon]
socket = "{base}/c.sock"
state_dir = "{base}/state"
time_scale = 10.0

[[robots]]
name = "uav1"
platform = "aerial"
speed = 1.0
start = [1.5, 1.5]
terrain_rates = {{ default = 0.0 }}
collision = {{ beta = 10.0, d_half = 0.25 }}
adapter = "sim"

[[robots]]
name = "ugv1"
platform = "ground"
speed = 0.5
terrain_rates = {{ default = 1e-5, rough = 0.05 }}
adapter = "zenoh"
[robots.zenoh]
namespace = "ugv1"
connect = ["tcp/127.0.0.1:{port}"]   # nobody listens there
connect_timeout_s = 0.3
link_timeout_s = 0.3
"""


def wait_for_line(path: Path, predicate: Any, timeout_s: float, proc: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        complete = path.read_text().split("\n")[:-1]  # the last one may be half-written
        if any(predicate(json.loads(line)) for line in complete):
            return
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise AssertionError(f"no such line in {timeout_s} s (exit {proc.poll()}):\n{path.read_text()}")


@pytest.mark.skipif(not hasattr(socket, "AF_UNIX"), reason="needs Unix sockets")
@pytest.mark.timeout(90)
def test_the_daemon_process_writes_only_json_lines_on_stdout() -> None:
    """A real ``choral daemon`` whose Zenoh robot never answers: the adapter's warning is JSON too."""
    base = Path(tempfile.mkdtemp(prefix="choral-log-", dir="/tmp"))  # AF_UNIX paths are short
    try:
        check_daemon_log(base)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def check_daemon_log(base: Path) -> None:
    config = base / "choral.toml"
    config.write_text(UNREACHABLE.format(base=base, port=free_tcp_port()))
    stdout, stderr = base / "stdout", base / "stderr"
    cmd = [sys.executable, "-m", "choral_daemon.cli", "daemon", "--config", str(config)]
    cmd += ["--log-level", "debug"]
    with stdout.open("wb") as out, stderr.open("wb") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, cwd=ROOT)
    try:
        wait_for_line(stdout, lambda d: d["event"] == "daemon_ready", 45, proc)
        wait_for_line(stdout, lambda d: d["logger"] == "adapters.zenoh_ground", 15, proc)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    docs = lines(stdout.read_text())
    assert stderr.read_text() == ""
    by_logger = {d["logger"]: d for d in docs}
    lost = by_logger["adapters.zenoh_ground"]
    assert lost["level"] == "warning" and lost["event"].startswith("ugv1: ")
    assert by_logger["asyncio"]["level"] == "debug"  # a third-party stdlib line at --log-level debug
    assert docs[-1]["event"] == "daemon_stopped"
    assert {"choral.run", "choral"} <= by_logger.keys()
