"""Every mission recorded as MCAP: the view's channels plus the raw robot reports.

A mission's recording is ``mission-ID-PART.mcap`` in the recordings directory. A file is
flushed (its open chunk finished and written out) every ``flush_s`` wall seconds, so a
``kill -9`` of the daemon loses at most that much: the file then lacks its summary, and
readers that stream it (the ``mcap`` reader, ``choral replay``) read it up to its last chunk.
A new part begins when a file passes ``max_file_bytes``, when a restarted daemon resumes the
mission, or after a failure; each part begins with the latest state of the map, the plan, the
targets and the robots, so that it opens on its own. While all recordings together pass
``max_total_bytes`` the oldest files are deleted (never the one being written).

A recording that cannot be written (a full disk, a lost mount) is logged once, closed, and
tried again in a new part every ``retry_s`` seconds; the mission goes on either way.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import foxglove
import structlog
from foxglove.mcap import MCAPCompression, MCAPWriteOptions

from ..service import Service
from .channels import ChannelSet
from .feed import Item, MissionFeed, MissionInfo

log = structlog.get_logger("choral.view")

MB = 1024 * 1024


class RecordingFile:
    """What the MCAP writer writes to: a file that counts its bytes and keeps its first error."""

    def __init__(self, f: IO[bytes]) -> None:
        self.f = f
        self.size = 0
        self.error: OSError | None = None

    def write(self, data: bytes | bytearray) -> int:
        try:
            n = self.f.write(data)
        except OSError as e:
            self.error = self.error or e
            raise
        self.size += n
        return n

    def seek(self, offset: int, whence: int = 0) -> int:
        return self.f.seek(offset, whence)

    def flush(self) -> None:
        try:
            self.f.flush()
        except OSError as e:
            self.error = self.error or e
            raise

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.f.close()


def _open(path: Path) -> IO[bytes]:
    return path.open("wb")


class Recorder(Service):
    """Records each mission the feed sees into MCAP files under ``directory``.

    ``fixed_name`` records every mission to that one file name instead (``choral demo
    --record``: ``mission.mcap``). ``on_file`` hears the file being written, or None.
    """

    name = "view-recorder"

    def __init__(
        self,
        feed: MissionFeed,
        directory: Path,
        *,
        max_file_bytes: int = 512 * MB,
        max_total_bytes: int = 4096 * MB,
        flush_s: float = 1.0,
        fixed_name: str | None = None,
        linger_s: float = 1.0,
        retry_s: float = 10.0,
        chunk_bytes: int = 256 * 1024,
        open_file: Callable[[Path], IO[bytes]] = _open,
        on_file: Callable[[Path | None], None] = lambda path: None,
    ) -> None:
        super().__init__()
        self.feed = feed
        self.directory = directory
        self.max_file_bytes = max_file_bytes
        self.max_total_bytes = max_total_bytes
        self.flush_s = flush_s
        self.fixed_name = fixed_name
        self.linger_s = linger_s
        self.retry_s = retry_s
        self.chunk_bytes = chunk_bytes
        self.open_file = open_file
        self.on_file = on_file
        self.path: Path | None = None  # the file being written
        self.files: list[Path] = []  # every file this recorder has begun
        self._channels = ChannelSet(foxglove.Context())
        self._writer: Any = None
        self._file: RecordingFile | None = None
        self._mission: MissionInfo | None = None
        self._part = 0
        self._flushed = 0.0
        self._ended_at: float | None = None
        self._retry_at: float | None = None

    # -- lifecycle (on the event loop) ------------------------------------------------------

    async def on_start(self) -> None:
        self.directory.mkdir(parents=True, exist_ok=True)
        self.feed.attach(self)

    async def on_stop(self) -> None:
        try:
            await self.feed.drain()
            await self.feed.call(self._close)
        except Exception as e:  # the view's thread is stuck or gone: leave the file to its reader
            log.error("recording_not_closed", path=str(self.path), error=repr(e))
        finally:
            self.feed.detach(self)

    # -- the outlet (on the view's thread) --------------------------------------------------

    def begin(self, mission: MissionInfo) -> None:
        self._close()
        self._mission, self._ended_at, self._retry_at = mission, None, None
        self._part = self._last_part(mission.mission_id)
        self._start([i for i in self.feed.latched() if i[0].startswith("/robots")])

    def write(self, items: Sequence[Item]) -> None:
        if self._writer is None:
            return
        for topic, message, ns in items:
            self._channels.log(topic, message, ns)
        self._check()
        if self._writer is not None and self._file is not None and self._file.size >= self.max_file_bytes:
            log.info("recording_rotated", path=str(self.path), bytes=self._file.size)
            self._close()
            self._start(self.feed.latched())

    def end(self) -> None:
        self._ended_at = time.monotonic()

    def tick(self, now_ns: int) -> None:
        now = time.monotonic()
        if self._writer is not None:
            if self._ended_at is not None and now - self._ended_at >= self.linger_s:
                self._close()
                self._mission = None
            elif now - self._flushed >= self.flush_s:
                self._flushed = now
                with contextlib.suppress(RuntimeError):  # the file's error says what went wrong
                    self._writer.flush()
                self._check()
        elif self._retry_at is not None and now >= self._retry_at and self._mission is not None:
            self._retry_at = None
            self._start(self.feed.latched())

    # -- files ------------------------------------------------------------------------------

    def _last_part(self, mission_id: int) -> int:
        if self.fixed_name is not None:
            return 0
        parts = [0]
        for p in self.directory.glob(f"mission-{mission_id}-*.mcap"):
            tail = p.stem.rsplit("-", 1)[-1]
            if tail.isdigit():
                parts.append(int(tail))
        return max(parts)

    def _name(self) -> str:
        assert self._mission is not None
        if self.fixed_name is not None:
            stem, _, ext = self.fixed_name.rpartition(".")
            return self.fixed_name if self._part == 1 else f"{stem}-{self._part}.{ext}"
        return f"mission-{self._mission.mission_id}-{self._part:03d}.mcap"

    def _start(self, carry: Sequence[Item]) -> None:
        """Open the mission's next part and write ``carry`` (the state so far) first."""
        assert self._mission is not None
        self._part += 1
        path = self.directory / self._name()
        try:
            f = RecordingFile(self.open_file(path))
        except OSError as e:
            self._fail(path, e)
            return
        options = MCAPWriteOptions(
            compression=MCAPCompression.Zstd, chunk_size=self.chunk_bytes, compression_threads=0
        )
        try:
            self._writer = foxglove.open_mcap(f, context=self._channels.context, writer_options=options)
            m = self._mission
            self._writer.write_metadata(
                "choral.mission",
                {
                    "mission": m.name,
                    "mission_id": str(m.mission_id),
                    "part": str(self._part),
                    "resumed": str(m.resumed).lower(),
                    "frame": "map (ENU metres on the mission's map)",
                },
            )
        except RuntimeError as e:
            f.close()
            self._writer = None
            self._fail(path, f.error or OSError(str(e)))
            return
        self._file, self.path = f, path
        self.files.append(path)
        self._flushed = time.monotonic()
        now = time.time_ns()
        for topic, message, _ in carry:
            self._channels.log(topic, message, now)
        log.info("recording_started", path=str(path), mission=m.name, part=self._part)
        self.on_file(path)
        self._prune()

    def _check(self) -> None:
        if self._file is not None and self._file.error is not None:
            path, error = self.path, self._file.error
            self._close(quiet=True)
            assert path is not None
            self._fail(path, error)

    def _fail(self, path: Path, error: OSError) -> None:
        log.error(
            "recording_failed", path=str(path), error=error.strerror or str(error), retry_s=self.retry_s
        )
        self._retry_at = time.monotonic() + self.retry_s

    def _close(self, quiet: bool = False) -> None:
        writer, f, path = self._writer, self._file, self.path
        self._writer = self._file = self.path = None
        if writer is None:
            return
        try:
            writer.close()
        except RuntimeError as e:
            if not quiet:
                log.error("recording_close_failed", path=str(path), error=str(e))
        if f is not None:
            f.close()
        if not quiet:
            log.info("recording_closed", path=str(path), bytes=f.size if f is not None else 0)
        self.on_file(None)

    def _prune(self) -> None:
        """Delete the oldest recordings while all of them take more than ``max_total_bytes``."""
        files = []
        for p in self.directory.glob("*.mcap"):
            with contextlib.suppress(OSError):
                st = p.stat()
                files.append((st.st_mtime, p.name, p, st.st_size))
        files.sort()
        total = sum(f[3] for f in files)
        for _, _, p, size in files:
            if total <= self.max_total_bytes:
                break
            if p == self.path:
                continue
            try:
                os.unlink(p)
            except OSError as e:
                log.warning("recording_not_deleted", path=str(p), error=e.strerror or str(e))
                continue
            total -= size
            log.info("recording_deleted", path=str(p), bytes=size, total=total)
