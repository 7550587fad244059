"""The live view of a running daemon, and what a slow client or a full disk can do to the mission: nothing."""

from __future__ import annotations

import asyncio
import errno
import socket
import time
from pathlib import Path
from typing import IO

import structlog

from choral_daemon.config import DaemonConfig, RobotConfig, ViewSection
from choral_daemon.daemon import Daemon
from choral_daemon.mission import MissionSpec, ReplanPolicy
from choral_daemon.view import LiveView, MissionFeed, Recorder, view_services
from choral_daemon.view import channels as ch
from choral_daemon.view.replay import Recording
from planners.scenarios import scenario

from .foxglove_client import FoxgloveClient


def config(tmp_path: Path, *, time_scale: float = 30.0, listen: str = "127.0.0.1:0") -> DaemonConfig:
    return DaemonConfig(
        socket=tmp_path / "c.sock",
        state_dir=tmp_path / "state",
        time_scale=time_scale,
        robots=tuple(RobotConfig(r) for r in scenario("orchard").team.robots),
        policy=ReplanPolicy(lost_after_s=5.0, replan_time_limit_s=1.0),
        view=ViewSection(listen=listen, record_flush_s=0.2),
    )


def mission() -> MissionSpec:
    sc = scenario("orchard")
    return MissionSpec(
        name="live", scenario="orchard", safety_distance=sc.safety_distance, time_limit_s=1.0, survey="none"
    )


async def test_a_client_subscribed_to_the_robots_gets_a_pose_within_a_second(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    depot = scenario("orchard").grid.depot or (0.0, 0.0)
    daemon = Daemon(cfg, default_start=depot)
    services = view_services(daemon)
    live = next(s for s in services if isinstance(s, LiveView))
    async with daemon:
        for s in services:
            await s.start()
        try:
            assert live.url is not None and live.url.startswith("ws://127.0.0.1:")
            async with FoxgloveClient(live.url) as client:
                pose = ch.robot_topic("ugv1", "pose")
                await client.until_advertised([ch.ROBOTS, pose], 5)
                await client.subscribe([ch.ROBOTS, pose])
                subscribed = time.monotonic()
                seen: dict[str, float] = {}
                while len(seen) < 2:
                    topic, _, payload = await client.next_message(1.0)
                    seen.setdefault(topic, time.monotonic() - subscribed)
                    if topic == ch.ROBOTS:
                        update = client.decode(topic, payload)
                        assert {e.id for e in update.entities} == {"uav1", "ugv1", "ugv2"}
                        assert all(e.cubes and e.texts for e in update.entities)
                assert max(seen.values()) < 1.0, seen
                # A client that subscribes to the map after it was made is sent it at once.
                await daemon.submit(mission())
                await client.until_advertised([ch.GRID], 10)
                await asyncio.sleep(0.5)
                await client.subscribe([ch.GRID])
                while True:
                    topic, _, payload = await client.next_message(1.0)
                    if topic == ch.GRID:
                        assert client.decode(topic, payload).column_count == 360
                        break
        finally:
            for s in reversed(services):
                await s.stop()


def stalled_client(port: int, channel_ids: list[int]) -> socket.socket:
    """A client that shakes hands, subscribes to these channels, then never reads again."""
    import base64
    import json
    import os

    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET / HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
            "Sec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n"
        ).encode()
    )
    assert b"101" in s.recv(4096).split(b"\r\n", 1)[0]
    subs = [{"id": i + 1, "channelId": c} for i, c in enumerate(channel_ids)]
    payload = json.dumps({"op": "subscribe", "subscriptions": subs}).encode()
    mask = os.urandom(4)
    header = bytes([0x81, 0xFE]) + len(payload).to_bytes(2, "big") + mask
    s.sendall(header + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
    return s


async def test_a_stalled_client_and_a_full_disk_do_not_hold_the_mission(tmp_path: Path) -> None:
    cfg = config(tmp_path, time_scale=40.0)
    depot = scenario("orchard").grid.depot or (0.0, 0.0)
    daemon = Daemon(cfg, default_start=depot)
    feed = MissionFeed(daemon)
    live = LiveView(feed, "127.0.0.1", 0)
    opened: list[Path] = []

    class FullDisk:
        """The disk fills up after 50 kB of the first file; later files have room."""

        def __init__(self, f: IO[bytes], room: int | None) -> None:
            self.f, self.room = f, room

        def write(self, data: bytes) -> int:
            if self.room is not None and len(data) > self.room:
                raise OSError(errno.ENOSPC, "No space left on device")
            if self.room is not None:
                self.room -= len(data)
            return self.f.write(data)

        def __getattr__(self, name: str) -> object:
            return getattr(self.f, name)

    def open_file(path: Path) -> IO[bytes]:
        opened.append(path)
        return FullDisk(path.open("wb"), 50_000 if len(opened) == 1 else None)  # type: ignore[return-value]

    def on_file(path: Path | None) -> None:
        daemon.recording = None if path is None else str(path)

    recorder = Recorder(
        feed, cfg.recordings, flush_s=0.1, retry_s=0.5, chunk_bytes=8192, open_file=open_file, on_file=on_file
    )
    with structlog.testing.capture_logs() as logs:
        async with daemon, feed, live, recorder:
            assert live.port is not None and live.url is not None
            busy = [
                ch.ROBOTS,
                *(ch.robot_topic(r, w) for r in ("uav1", "ugv1", "ugv2") for w in ("pose", "status")),
            ]
            async with FoxgloveClient(live.url) as first:
                await first.until_advertised(busy, 10)
                ids = [first.channels[t]["id"] for t in busy]
            stuck = stalled_client(live.port, ids)
            try:
                t0 = time.monotonic()
                await daemon.submit(mission())
                runner = daemon.running("test")
                await asyncio.wait_for(runner.finished.wait(), 120)
                wall = time.monotonic() - t0
                status = daemon.status()
                # A client that reads still gets the view.
                assert live.url is not None
                async with FoxgloveClient(live.url) as client:
                    await client.until_advertised([ch.MISSION_STATUS], 5)
                    await client.subscribe([ch.MISSION_STATUS])
                    topic, _, payload = await client.next_message(2)
                    assert client.decode(topic, payload)["phase"] == "DONE"
            finally:
                stuck.close()
    assert status["outcome"] == "done" and {t["status"] for t in status["targets"]} == {"inspected"}
    assert wall < 60
    failed = [e for e in logs if e["event"] == "recording_failed"]
    assert len(failed) == 1 and "No space left" in failed[0]["error"]
    assert len(opened) >= 2 and opened[1].name == "mission-1-002.mcap", "recording went on in a new part"
    assert status["recording"] == str(opened[-1])
    assert daemon.recording is None, "closed once the mission ended"


async def test_recordings_rotate_each_part_on_its_own_and_stay_within_their_bound(tmp_path: Path) -> None:
    cfg = config(tmp_path, time_scale=40.0, listen="")
    daemon = Daemon(cfg, default_start=scenario("orchard").grid.depot or (0.0, 0.0))
    feed = MissionFeed(daemon)
    old = cfg.recordings / "mission-0-001.mcap"  # an older mission's recording, to be pruned first
    old.parent.mkdir(parents=True)
    old.write_bytes(b"\x89MCAP0\r\n" + bytes(100_000))
    recorder = Recorder(
        feed, cfg.recordings, max_file_bytes=60_000, max_total_bytes=240_000, flush_s=0.1, chunk_bytes=8192
    )
    async with daemon, feed, recorder:
        await daemon.submit(mission())
        await asyncio.wait_for(daemon.running("test").finished.wait(), 120)
    parts = sorted(cfg.recordings.glob("mission-1-*.mcap"))
    assert len(recorder.files) >= 3 and not old.exists()
    assert sum(p.stat().st_size for p in cfg.recordings.glob("*.mcap")) <= 240_000 + 60_000
    for part in parts[1:]:
        counts = Recording.open(part).counts
        assert counts[ch.GRID] == 1 and counts[ch.TARGETS] >= 1 and counts[ch.MISSION_STATUS] >= 1, part.name
