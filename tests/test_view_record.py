"""Recordings of ``choral daemon`` as a real process: a ``kill -9`` keeps what was flushed, and
the resumed mission is recorded on in a new file that opens on its own."""

from __future__ import annotations

import json
import shutil
import signal
import socket
import tempfile
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from choral_daemon.view import channels as ch
from choral_daemon.view.replay import Recording, read_messages

from .test_daemon_process import CONFIG, MISSION, inspected, report_if, request, start_daemon, wait_for

FLUSH_S = 0.2


@pytest.mark.skipif(not hasattr(socket, "AF_UNIX"), reason="needs Unix sockets")
def test_a_killed_daemon_keeps_its_recording_and_the_resumed_mission_goes_on_in_a_new_file() -> None:
    base = Path(tempfile.mkdtemp(prefix="choral-rec-", dir="/tmp"))
    try:
        check_kill_and_resume(base)
    finally:
        shutil.rmtree(base, ignore_errors=True)


def check_kill_and_resume(base: Path) -> None:
    config = base / "choral.toml"
    config.write_text(CONFIG.read_text() + f'\n[view]\nlisten = ""\nrecord_flush_s = {FLUSH_S}\n')
    sock, state, log = base / "c.sock", base / "state", base / "daemon.log"
    first_file = state / "recordings" / "mission-1-001.mcap"
    first = start_daemon(config, sock, state, log)
    try:
        wait_for(lambda: request(sock, cmd="status")["ok"], 30, "the daemon's socket")
        assert request(sock, cmd="submit", path=str(MISSION))["ok"]
        before = wait_for(lambda: report_if(sock, lambda r: len(inspected(r)) >= 4), 60, "four inspections")
        assert before["recording"] == str(first_file)
        time.sleep(3 * FLUSH_S)
        killed_ns = time.time_ns()
        first.send_signal(signal.SIGKILL)
        first.wait(10)
    finally:
        if first.poll() is None:
            first.kill()
    # The killed file has no summary; what was flushed reads back, up to a flush before the kill.
    cut = Recording.open(first_file)
    assert not cut.complete and cut.counts[ch.GRID] == 1 and cut.counts[ch.PLAN_ROUTES] >= 1
    assert cut.end_ns >= killed_ns - int((FLUSH_S + 1.5) * 1e9)
    inspected_then = {
        m["target"]
        for c, _, msg in read_messages(first_file)
        if c.topic == ch.TARGET_STATUS
        for m in [json.loads(msg.data)]
        if m["status"] == "inspected"
    }
    assert len(inspected_then) >= 3

    second = start_daemon(config, sock, state, log)
    try:
        report = wait_for(
            lambda: report_if(sock, lambda r: r["outcome"] == "done"), 90, "the resumed mission"
        )
        second.send_signal(signal.SIGTERM)
        assert second.wait(20) == 0
    finally:
        if second.poll() is None:
            second.kill()
    assert inspected(report) == {t["id"] for t in report["targets"]}
    files = sorted((state / "recordings").glob("*.mcap"))
    assert [f.name for f in files] == ["mission-1-001.mcap", "mission-1-002.mcap"]
    resumed = files[1]
    with resumed.open("rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        counts = Counter(channel.topic for _, channel, _ in reader.iter_messages())
    assert meta["choral.mission"]["resumed"] == "true" and meta["choral.mission"]["part"] == "2"
    # It opens on its own: the map, the plan so far, the targets, then the rest of the mission.
    assert counts[ch.GRID] == 1 and counts[ch.PLAN_ROUTES] >= 1 and counts[ch.TARGETS] >= 1
    final = {}
    with resumed.open("rb") as f:
        for _, _, msg in make_reader(f).iter_messages(topics=[ch.TARGET_STATUS]):
            m = json.loads(msg.data)
            final[m["target"]] = m["status"]
    assert set(final.values()) == {"inspected"} and len(final) == len(report["targets"])
