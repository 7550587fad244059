"""A recording served again: an MCAP file over the Foxglove WebSocket protocol, with playback control.

:class:`Recording` reads a file as a stream, so that one cut short by a ``kill -9`` (no
summary, a last chunk half written) is read up to its last complete chunk. :class:`Player`
serves it: every channel of the file is advertised at once; playback starts when a client
first subscribes (or is started with :meth:`Player.play`) at the recorded pace times
``speed``; Foxglove's playback controls play, pause, change the speed and seek, and a seek
first sends the last message of every topic before the new time, so the scene shows the
map, the plan and the robots as they were then.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove
import structlog
from foxglove.websocket import (
    Capability,
    ChannelView,
    Client,
    PlaybackCommand,
    PlaybackControlRequest,
    PlaybackState,
    PlaybackStatus,
    ServerListener,
)
from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

log = structlog.get_logger("choral.replay")

MIN_SPEED, MAX_SPEED = 0.01, 1000.0


class RecordingError(Exception):
    """The file is not an MCAP recording that can be played."""


def read_messages(path: Path) -> Iterator[tuple[Channel, Schema | None, Message]]:
    """Every message of the file in file order, up to where it ends or is cut short."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    with path.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    channels[record.id] = record
                elif isinstance(record, Message) and record.channel_id in channels:
                    channel = channels[record.channel_id]
                    yield channel, schemas.get(channel.schema_id), record
        except (McapError, EOFError, struct.error, ValueError):
            return  # cut short: everything before the broken record has been read


@dataclass(slots=True)
class Recording:
    """What a file holds: its channels, its time range, how many messages, whether it is whole."""

    path: Path
    channels: dict[int, tuple[Channel, Schema | None]] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    start_ns: int = 0
    end_ns: int = 0
    complete: bool = False

    @classmethod
    def open(cls, path: Path) -> Recording:
        r = cls(path)
        try:
            with path.open("rb") as f:
                if f.read(8) != b"\x89MCAP0\r\n":
                    raise RecordingError(f"{path}: not an MCAP file")
        except OSError as e:
            raise RecordingError(f"{path}: cannot read: {e.strerror or e}") from None
        start, end = math.inf, -math.inf
        for channel, schema, message in read_messages(path):
            r.channels.setdefault(channel.id, (channel, schema))
            r.counts[channel.topic] = r.counts.get(channel.topic, 0) + 1
            start, end = min(start, message.log_time), max(end, message.log_time)
        if not r.counts:
            raise RecordingError(f"{path}: holds no message")
        r.start_ns, r.end_ns = int(start), int(end)
        r.complete = _has_footer(path)
        return r

    @property
    def messages(self) -> int:
        return sum(self.counts.values())


def _has_footer(path: Path) -> bool:
    with path.open("rb") as f:
        f.seek(0, 2)
        if f.tell() < 16:
            return False
        f.seek(-8, 2)
        return f.read(8) == b"\x89MCAP0\r\n"


class Player(ServerListener):
    """Serves a :class:`Recording` on ``host:port`` (port 0: any free one)."""

    def __init__(
        self, recording: Recording, host: str = "127.0.0.1", port: int = 8765, *, speed: float = 1.0
    ) -> None:
        self.recording = recording
        self.host = host
        self.requested_port = port
        self.speed = _clamp(speed)
        self.status = PlaybackStatus.Paused
        self.current_ns = recording.start_ns
        self.sent = 0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._context = foxglove.Context()
        self._channels: dict[int, Any] = {}
        self._server: Any = None
        self._iter: Iterator[tuple[Channel, Schema | None, Message]] | None = None
        self._pending: Message | None = None
        self._anchor = (time.monotonic(), recording.start_ns)  # wall time, log time at the last change
        self._started = False

    @property
    def port(self) -> int | None:
        return None if self._server is None else int(self._server.port)

    def start(self) -> None:
        """Advertise every channel of the file and listen."""
        for cid, (channel, schema) in self.recording.channels.items():
            sdk_schema = (
                None
                if schema is None
                else foxglove.Schema(name=schema.name, encoding=schema.encoding, data=schema.data)
            )
            self._channels[cid] = foxglove.Channel(
                channel.topic,
                message_encoding=channel.message_encoding,
                schema=sdk_schema,
                context=self._context,
            )
        self._server = foxglove.start_server(
            name=f"choral replay {self.recording.path.name}",
            host=self.host,
            port=self.requested_port,
            context=self._context,
            server_listener=self,
            capabilities=[Capability.PlaybackControl, Capability.Time],
            playback_time_range=(self.recording.start_ns, self.recording.end_ns),
        )
        self._seek(self.recording.start_ns, backfill=False)

    def stop(self) -> None:
        self._stopping.set()
        self._wake.set()
        server, self._server = self._server, None
        if server is not None:
            server.stop()

    # -- the server's callbacks (on its threads) ------------------------------------------

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            first, self._started = not self._started, True
        if first:
            self.play()

    def on_playback_control_request(self, request: PlaybackControlRequest) -> PlaybackState:
        with self._lock:
            self._started = True
            did_seek = request.seek_time is not None
            if request.seek_time is not None:
                self._seek(request.seek_time)
            self._set_speed(request.playback_speed)
            if request.playback_command == PlaybackCommand.Play and self.status != PlaybackStatus.Ended:
                self._resume()
            elif request.playback_command == PlaybackCommand.Pause and self.status != PlaybackStatus.Ended:
                self._pause()
            state = self._state(did_seek, request.request_id)
        self._wake.set()
        return state

    # -- playback -------------------------------------------------------------------------

    def play(self) -> None:
        with self._lock:
            self._started = True
            if self.status == PlaybackStatus.Ended:
                self._seek(self.recording.start_ns)
            self._resume()
            state = self._state(False, None)
        self._broadcast(state)
        self._wake.set()

    def run(self, *, until_end: bool = False, loop: bool = False) -> None:
        """Play until :meth:`stop` (or, with ``until_end``, until the last message is sent)."""
        last_time = 0.0
        while not self._stopping.is_set():
            with self._lock:
                wait = self._step()
                ended = self.status == PlaybackStatus.Ended
                now_ns = self.current_ns
            if ended:
                self._broadcast(self._state(False, None))
                if until_end:
                    return
                if loop:
                    self.play()
                    continue
                self._wake.wait()
                self._wake.clear()
                continue
            if time.monotonic() - last_time > 1 / 30 and self._server is not None:
                last_time = time.monotonic()
                self._server.broadcast_time(now_ns)
            if wait is not None:
                self._wake.wait(min(wait, 0.1))
                self._wake.clear()

    def _step(self) -> float | None:
        """Send the next message if its time has come (lock held); else how long to wait."""
        if self.status != PlaybackStatus.Playing:
            return 0.1
        message = self._pending or self._next()
        self._pending = None
        if message is None:
            self.status = PlaybackStatus.Ended
            self.current_ns = self.recording.end_ns
            return None
        wall, at = self._anchor
        due = wall + (message.log_time - at) / 1e9 / self.speed
        wait = due - time.monotonic()
        if wait > 0:
            self._pending = message
            return wait
        self._send(message)
        self.current_ns = max(self.current_ns, message.log_time)
        return None

    def _next(self) -> Message | None:
        assert self._iter is not None
        item = next(self._iter, None)
        return None if item is None else item[2]

    def _send(self, message: Message) -> None:
        channel = self._channels.get(message.channel_id)
        if channel is not None:
            channel.log(message.data, log_time=message.log_time)
            self.sent += 1

    def _seek(self, at_ns: int, *, backfill: bool = True) -> None:
        at_ns = max(self.recording.start_ns, min(at_ns, self.recording.end_ns))
        latest: dict[int, Message] = {}
        self._iter = read_messages(self.recording.path)
        self._pending = None
        for _, _, message in self._iter:
            if message.log_time >= at_ns:
                self._pending = message
                break
            latest[message.channel_id] = message
        if backfill:
            for message in sorted(latest.values(), key=lambda m: m.log_time):
                self._send(message)
        self.current_ns = at_ns
        self._anchor = (time.monotonic(), at_ns)
        if self.status == PlaybackStatus.Ended:
            self.status = PlaybackStatus.Paused

    def _resume(self) -> None:
        self._anchor = (time.monotonic(), self.current_ns)
        self.status = PlaybackStatus.Playing

    def _pause(self) -> None:
        self.status = PlaybackStatus.Paused

    def _set_speed(self, speed: float) -> None:
        self._anchor = (time.monotonic(), self.current_ns)
        self.speed = _clamp(speed)

    def _state(self, did_seek: bool, request_id: str | None) -> PlaybackState:
        return PlaybackState(
            status=self.status,
            current_time=self.current_ns,
            playback_speed=self.speed,
            did_seek=did_seek,
            request_id=request_id,
        )

    def _broadcast(self, state: PlaybackState) -> None:
        if self._server is not None:
            self._server.broadcast_playback_state(state)


def _clamp(speed: float) -> float:
    if not math.isfinite(speed) or speed <= 0:
        return MAX_SPEED if speed == math.inf else MIN_SPEED
    return min(max(speed, MIN_SPEED), MAX_SPEED)
