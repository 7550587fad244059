"""``choral daemon`` as a real process, killed with SIGKILL mid-mission and restarted."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
MISSION = ROOT / "config" / "mission.example.toml"
CONFIG = ROOT / "config" / "choral.example.toml"  # simulated orchard team, ten times real time


def request(sock_path: Path, **req: Any) -> dict[str, Any]:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(10)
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


def start_daemon(config: Path, sock: Path, state: Path, log: Path) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "choral_daemon.cli", "daemon", "--config", str(config)]
    cmd += ["--socket", str(sock), "--state-dir", str(state)]
    with log.open("ab") as out:  # the child keeps its own copy of the descriptor
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)


def wait_for(predicate: Any, timeout_s: float, what: str) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            value = predicate()
        except (OSError, ValueError):
            value = None
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def report_if(sock: Path, condition: Any) -> dict[str, Any] | None:
    report: dict[str, Any] = request(sock, cmd="status")["report"]
    return report if condition(report) else None


def inspected(report: dict[str, Any]) -> set[int]:
    return {t["id"] for t in report["targets"] if t["status"] == "inspected"}


@pytest.mark.skipif(not hasattr(socket, "AF_UNIX"), reason="needs Unix sockets")
def test_sigkill_mid_mission_then_restart_loses_and_repeats_nothing() -> None:
    base = Path(tempfile.mkdtemp(prefix="choral-kill-", dir="/tmp"))
    try:
        check_kill_and_resume(base)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def check_kill_and_resume(base: Path) -> None:
    sock, state, log = base / "c.sock", base / "state", base / "daemon.log"
    config = CONFIG
    first = start_daemon(config, sock, state, log)
    try:
        wait_for(lambda: request(sock, cmd="status")["ok"], 30, "the daemon's socket")
        assert request(sock, cmd="submit", path=str(MISSION))["ok"]
        before = wait_for(lambda: report_if(sock, lambda r: len(inspected(r)) >= 6), 60, "six inspections")
        first.send_signal(signal.SIGKILL)
        first.wait(10)
    finally:
        if first.poll() is None:
            first.kill()
    done_before = inspected(before)
    second = start_daemon(config, sock, state, log)
    try:
        report = wait_for(
            lambda: report_if(sock, lambda r: r["outcome"] == "done"), 90, "the resumed mission"
        )
        events = request(sock, cmd="events")
        second.send_signal(signal.SIGTERM)
        assert second.wait(20) == 0
    finally:
        if second.poll() is None:
            second.kill()
    assert done_before <= inspected(report), "an inspected target was lost"
    assert inspected(report) == {t["id"] for t in report["targets"]}
    seen = [e for e in events["events"] if e["type"] == "target_inspected"]
    ids = [e["target"] for e in seen]
    assert sorted(ids) == sorted(set(ids)), "a target was inspected twice"
    resumed = [e for e in events["events"] if e["type"] == "plan" and "resumed" in e["triggers"]]
    assert resumed, "the restarted daemon replanned from the journal"
    sent_again = {t for r in resumed[0]["routes"].values() for t in r["targets"]} & done_before
    assert not sent_again, f"targets {sorted(sent_again)} were sent again"
