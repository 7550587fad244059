"""A survey mapped as its frames arrive: pairing on the receiving threads, fusion on a worker.

:class:`LiveMapper` takes the camera's messages from whatever threads receive them
(:meth:`~LiveMapper.offer`, :meth:`~LiveMapper.offer_pose`), pairs them (a
:class:`~.pairing.FramePairer`) and queues the complete frames in a bounded queue. A worker
thread (:meth:`~LiveMapper.run`) decodes, segments and fuses them into the voxel map one at a
time, in the order they were paired. When the queue is full the receiving thread waits up to
``block_s`` for room, which holds back the transport behind it (back-pressure); a frame that
still finds no room is dropped and counted. Frames that cannot be built (an undecodable image,
a malformed camera info) are counted as failed with the first error kept.

The map is the worker's until it has ended (:meth:`~LiveMapper.finish` then the end of
:meth:`~LiveMapper.run`, or :meth:`~LiveMapper.stop`); read it afterwards.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .errors import MappingError
from .frames import Frame
from .pairing import FramePairer, FrameParts, PairingCounts, Pose
from .voxels import VoxelMap

_END = object()


@dataclass(frozen=True, slots=True)
class LiveStats:
    """What a live survey received and made of it.

    ``received`` counts the colour images received (``messages`` every role's messages);
    ``paired`` those paired into frames, ``unpaired`` those that could not be (``unpaired_why``
    by reason; ``unused`` other roles' messages no frame used); ``dropped`` frames found the queue
    full; ``fused`` frames were fused and ``failed`` could not be built (``error`` the first
    reason). ``busy_s`` is the worker's time spent on frames, ``fused_per_s`` the frames it fuses
    per second of that time; ``first_s`` and ``last_s`` the clock's time of the first and last
    colour image received (None before one).
    """

    received: int
    paired: int
    unpaired: int
    dropped: int
    fused: int
    failed: int
    late: int
    rays: int
    busy_s: float
    queued: int
    messages: dict[str, int] = field(default_factory=dict)
    unpaired_why: dict[str, int] = field(default_factory=dict)
    unused: dict[str, int] = field(default_factory=dict)
    error: str = ""
    first_s: float | None = None
    last_s: float | None = None

    @property
    def fused_per_s(self) -> float:
        return self.fused / self.busy_s if self.busy_s > 0 else 0.0


class LiveMapper:
    """Pairs a camera's messages, queues the frames (at most ``queue_frames``) and fuses them
    into ``vmap`` on the thread that calls :meth:`run`; ``build`` turns a frame's messages into a
    :class:`~.frames.Frame` (decode, segment)."""

    def __init__(
        self,
        vmap: VoxelMap,
        pairer: FramePairer,
        build: Callable[[FrameParts], Frame],
        *,
        queue_frames: int = 8,
        block_s: float = 0.25,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if queue_frames < 1:
            raise MappingError(f"queue_frames must be >= 1, got {queue_frames}")
        if not block_s >= 0:
            raise MappingError(f"block_s must be >= 0 seconds, got {block_s}")
        self.vmap = vmap
        self.pairer = pairer
        self.build = build
        self.block_s = block_s
        self.clock = clock
        self._queue: queue.Queue[Any] = queue.Queue(maxsize=queue_frames)
        # Producers take _put_lock, then _lock to pair, and wait for room in the queue with
        # _put_lock alone (frames queued in the order they were paired); readers take _lock
        # only, so that reading the counts never waits for room in the queue.
        self._put_lock = threading.Lock()
        self._lock = threading.Lock()  # the pairer and the producers' counts
        self._stats_lock = threading.Lock()  # the worker's counts
        self._stopped = threading.Event()
        self._finished = False
        self._dropped = 0
        self._fused = 0
        self._failed = 0
        self._rays = 0
        self._busy = 0.0
        self._error = ""
        self._first: float | None = None
        self._last: float | None = None
        self._last_message: float | None = None

    # -- producers (receiving threads) ----------------------------------------------------------

    def offer(self, role: str, stamp_ns: int, msg: Any) -> None:
        """A message of ``role`` (color, depth, info, probs, embeddings) stamped ``stamp_ns``."""
        with self._put_lock:
            with self._lock:
                if self._finished:
                    return
                now = self.clock()
                self._last_message = now
                if role == "color":
                    self._first = now if self._first is None else self._first
                    self._last = now
                frames = self.pairer.add(role, stamp_ns, msg)
            self._enqueue(frames)

    def offer_pose(self, stamp_ns: int, pose: Pose) -> None:
        with self._put_lock:
            with self._lock:
                if self._finished:
                    return
                self._last_message = self.clock()
                frames = self.pairer.add_pose(stamp_ns, pose)
            self._enqueue(frames)

    def _enqueue(self, frames: list[FrameParts]) -> None:
        """Queue complete frames (``_put_lock`` held): wait up to ``block_s`` for room, then drop."""
        for parts in frames:
            if self._stopped.is_set():
                return
            try:
                if self.block_s > 0:
                    self._queue.put(parts, timeout=self.block_s)
                else:
                    self._queue.put_nowait(parts)
            except queue.Full:
                with self._lock:
                    self._dropped += 1

    def finish(self) -> None:
        """No more messages: pair what is left, and let :meth:`run` end once it has fused it all."""
        with self._put_lock:
            with self._lock:
                if self._finished:
                    return
                frames = self.pairer.flush()
                self._finished = True
            self._enqueue(frames)
        while not self._stopped.is_set():
            try:
                self._queue.put(_END, timeout=0.1)
                return
            except queue.Full:
                continue

    def stop(self) -> None:
        """Abandon the survey: :meth:`run` ends after the frame it is fusing."""
        self._stopped.set()
        with self._lock:
            self._finished = True
        with contextlib.suppress(queue.Full):  # a full queue: run() sees the flag after its frame
            self._queue.put_nowait(_END)

    # -- the worker ---------------------------------------------------------------------------

    def run(self) -> None:
        """Fuse queued frames until :meth:`finish` (once the queue is empty) or :meth:`stop`."""
        while not self._stopped.is_set():
            item = self._queue.get()
            if item is _END:
                return
            start = self.clock()
            try:
                frame = self.build(item)
                rays = self.vmap.integrate(frame).rays
            except (MappingError, ValueError) as e:
                with self._stats_lock:
                    self._failed += 1
                    self._busy += self.clock() - start
                    self._error = self._error or str(e)
                continue
            with self._stats_lock:
                self._fused += 1
                self._rays += rays
                self._busy += self.clock() - start

    # -- reading --------------------------------------------------------------------------------

    @property
    def quiet_s(self) -> float | None:
        """Clock seconds since the last message of any role (None before one)."""
        last = self._last_message
        return None if last is None else self.clock() - last

    @property
    def idle(self) -> bool:
        """Nothing is queued or waiting for partners."""
        return self._queue.empty() and self.pairer.pending == 0

    def stats(self) -> LiveStats:
        with self._lock:
            counts: PairingCounts = self.pairer.counts.copy()
            dropped, first, last = self._dropped, self._first, self._last
        with self._stats_lock:
            fused, failed, rays, busy, error = self._fused, self._failed, self._rays, self._busy, self._error
        return LiveStats(
            received=counts.received.get("color", 0),
            paired=counts.paired,
            unpaired=counts.unpaired,
            dropped=dropped,
            fused=fused,
            failed=failed,
            late=counts.late,
            rays=rays,
            busy_s=busy,
            queued=self._queue.qsize(),
            messages=dict(counts.received),
            unpaired_why=dict(counts.unpaired_why),
            unused=dict(counts.unused),
            error=error,
            first_s=first,
            last_s=last,
        )
