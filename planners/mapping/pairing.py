"""Pairing a camera's messages into frames as they arrive, in whatever order they arrive.

A frame is a colour image with the depth image, the camera info, the per-pixel semantics (when
the camera sends them) and the camera pose of the same moment. A real camera's topics arrive
separately: the depth image before its colour image or after it, a frame delivered after a
later one, a depth image whose colour image never comes, a pose stream at its own rate. A
:class:`FramePairer` takes each message with its header stamp and hands out complete frames
(:class:`FrameParts`) in stamp order:

- a colour image is paired with the nearest unused message of every other image role within
  ``max_dt_s``; a role is settled for it once that role has a message of the very same stamp,
  or, once ``patience`` newer colour images have arrived, has sent one at least ``max_dt_s``
  newer (nothing nearer is still on its way); or when the colour image has waited ``window_s``
  of newer colour stamps, or the stream ends (:meth:`FramePairer.flush`);
- its pose is the pose of the same stamp, or (settled as above) interpolated between the poses
  on either side of it (linear position, spherical rotation) when they are at most
  ``pose_gap_s`` apart, or the nearest within ``max_dt_s``; the camera info is the nearest one;
- a colour image that cannot be paired is counted with the reason, and so is every other
  message that no frame used.

Frames come out in stamp order: one that completes before an older one waits for it. A colour
image older than one already paired (a frame delivered late) is paired as the others are and
comes out of order; it is counted as late. Buffers are bounded by ``max_pending``
messages per role (the oldest goes first). Offline (a bag) the same pairer runs over the
messages sorted by stamp, so that a survey received live and its recording pair alike.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .errors import MappingError

#: Image roles a frame may need besides its colour image.
PARTNER_ROLES = ("depth", "probs", "embeddings")


@dataclass(frozen=True, slots=True)
class Pose:
    """The camera's optical frame in the world: position (metres) and unit quaternion (x, y, z, w)."""

    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]


@dataclass(frozen=True, slots=True)
class FrameParts:
    """One frame's messages: the colour image, its partners by role, its camera info and pose."""

    stamp_ns: int
    color: Any
    partners: dict[str, Any]
    info: Any
    pose: Pose


@dataclass(slots=True)
class PairingCounts:
    """What the pairer did with the messages it was given."""

    received: dict[str, int] = field(default_factory=dict)
    paired: int = 0
    unpaired: int = 0
    unpaired_why: dict[str, int] = field(default_factory=dict)
    unused: dict[str, int] = field(default_factory=dict)
    late: int = 0

    def copy(self) -> PairingCounts:
        return PairingCounts(
            dict(self.received),
            self.paired,
            self.unpaired,
            dict(self.unpaired_why),
            dict(self.unused),
            self.late,
        )


def _slerp(
    q0: tuple[float, float, float, float], q1: tuple[float, float, float, float], f: float
) -> tuple[float, float, float, float]:
    a, b = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    dot = float(a @ b)
    if dot < 0.0:  # the shorter way round
        b, dot = -b, -dot
    if dot > 0.9995:
        q = a + f * (b - a)
    else:
        theta = math.acos(min(1.0, dot))
        q = (math.sin((1.0 - f) * theta) * a + math.sin(f * theta) * b) / math.sin(theta)
    q /= float(np.linalg.norm(q))
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def interpolate(p0: Pose, p1: Pose, f: float) -> Pose:
    """The pose a fraction ``f`` of the way from ``p0`` to ``p1``."""
    pos = tuple(a + f * (b - a) for a, b in zip(p0.position, p1.position, strict=True))
    return Pose((pos[0], pos[1], pos[2]), _slerp(p0.orientation, p1.orientation, f))


class _Stream:
    """One role's messages not used yet, sorted by stamp."""

    __slots__ = ("items", "newest", "seq", "stamps")

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.items: list[tuple[int, int, Any]] = []  # (stamp, arrival, message)
        self.newest = -(2**63)
        self.seq = 0

    def add(self, stamp: int, msg: Any) -> None:
        i = bisect.bisect_right(self.stamps, stamp)
        self.stamps.insert(i, stamp)
        self.items.insert(i, (stamp, self.seq, msg))
        self.seq += 1
        self.newest = max(self.newest, stamp)

    def nearest(self, t: int, tol: int | None) -> int | None:
        """Index of the message nearest to ``t`` (within ``tol`` when given); ties to the older."""
        i = bisect.bisect_left(self.stamps, t)
        best: int | None = None
        for j in (i - 1, i):
            if 0 <= j < len(self.stamps) and (
                best is None or abs(self.stamps[j] - t) < abs(self.stamps[best] - t)
            ):
                best = j
        if best is None or (tol is not None and abs(self.stamps[best] - t) > tol):
            return None
        return best

    def has(self, t: int) -> bool:
        i = bisect.bisect_left(self.stamps, t)
        return i < len(self.stamps) and self.stamps[i] == t

    def pop(self, i: int) -> Any:
        del self.stamps[i]
        return self.items.pop(i)[2]

    def drop_before(self, t: int) -> int:
        i = bisect.bisect_left(self.stamps, t)
        del self.stamps[:i]
        del self.items[:i]
        return i

    def __len__(self) -> int:
        return len(self.stamps)


class FramePairer:
    """Colour images paired with their partners (``needs``: roles among depth, probs and
    embeddings), a camera info and a pose; see the module's description. Not thread-safe."""

    def __init__(
        self,
        needs: Sequence[str] = ("depth",),
        *,
        max_dt_s: float = 0.05,
        pose_gap_s: float = 0.5,
        window_s: float = 1.0,
        max_pending: int = 64,
        patience: int = 2,
    ) -> None:
        unknown = [r for r in needs if r not in PARTNER_ROLES]
        if unknown:
            raise MappingError(f"unknown partner role(s) {unknown}; roles: {', '.join(PARTNER_ROLES)}")
        for name, v in (("max_dt_s", max_dt_s), ("pose_gap_s", pose_gap_s), ("window_s", window_s)):
            if not (math.isfinite(v) and v > 0):
                raise MappingError(f"{name} must be a positive number of seconds, got {v!r}")
        if max_pending < 1:
            raise MappingError(f"max_pending must be >= 1, got {max_pending}")
        self.needs = tuple(needs)
        self.tol = round(max_dt_s * 1e9)
        self.pose_gap = round(pose_gap_s * 1e9)
        self.window = round(window_s * 1e9)
        self.max_pending = max_pending
        self.patience = patience
        self.counts = PairingCounts(received={r: 0 for r in ("color", *self.needs, "info", "pose")})
        self._color = _Stream()
        self._partners = {r: _Stream() for r in self.needs}
        self._info = _Stream()
        self._poses: list[tuple[int, Pose]] = []
        self._pose_stamps: list[int] = []
        self._newest_pose = -(2**63)
        self._emitted = -(2**63)  # the newest stamp handed out or given up

    # -- input -----------------------------------------------------------------------------

    def add(self, role: str, stamp_ns: int, msg: Any) -> list[FrameParts]:
        """Take a message of ``role`` (color, info or one of the needs); the frames now complete."""
        if role == "color":
            late = stamp_ns <= self._emitted
            self._color.add(stamp_ns, msg)
            if late:
                self.counts.late += 1
        elif role == "info":
            self._info.add(stamp_ns, msg)
            if len(self._info) > 8:
                self._info.pop(0)
        elif role in self._partners:
            stream = self._partners[role]
            stream.add(stamp_ns, msg)
            if len(stream) > self.max_pending:
                stream.pop(0)
                self._unused(role)
        else:
            raise MappingError(f"unexpected role {role!r}; this pairer takes color, info, {self.needs}")
        self.counts.received[role] = self.counts.received.get(role, 0) + 1
        return self._drain(final=False)

    def add_pose(self, stamp_ns: int, pose: Pose) -> list[FrameParts]:
        """Take the camera's pose at ``stamp_ns``; the frames now complete."""
        i = bisect.bisect_right(self._pose_stamps, stamp_ns)
        self._pose_stamps.insert(i, stamp_ns)
        self._poses.insert(i, (stamp_ns, pose))
        self._newest_pose = max(self._newest_pose, stamp_ns)
        if len(self._poses) > 16 * self.max_pending:
            del self._poses[0], self._pose_stamps[0]
        self.counts.received["pose"] = self.counts.received.get("pose", 0) + 1
        return self._drain(final=False)

    def flush(self) -> list[FrameParts]:
        """The stream has ended: pair what can be paired, count the rest."""
        out = self._drain(final=True)
        for role, stream in self._partners.items():
            for _ in range(len(stream)):
                self._unused(role)
            stream.drop_before(2**63 - 1)
        return out

    @property
    def pending(self) -> int:
        """Colour images waiting for partners."""
        return len(self._color)

    # -- pairing ---------------------------------------------------------------------------

    def _unused(self, role: str) -> None:
        self.counts.unused[role] = self.counts.unused.get(role, 0) + 1

    def _unpaired(self, why: str) -> None:
        self.counts.unpaired += 1
        self.counts.unpaired_why[why] = self.counts.unpaired_why.get(why, 0) + 1

    def _drain(self, *, final: bool) -> list[FrameParts]:
        out: list[FrameParts] = []
        while len(self._color):
            t = self._color.stamps[0]
            expired = final or self._color.newest - t > self.window or len(self._color) > self.max_pending
            since = self._color.seq - self._color.items[0][1] - 1  # colour images arrived after it
            if not (expired or self._settled(t, since >= self.patience)):
                break
            color = self._color.pop(0)
            parts = self._pair(t, color)
            if parts is not None:
                out.append(parts)
            self._emitted = max(self._emitted, t)
        self._forget()
        return out

    def _settled(self, t: int, waited: bool) -> bool:
        for stream in self._partners.values():
            if not (stream.has(t) or (waited and stream.newest >= t + self.tol)):
                return False
        if not (self._info.has(t) or (waited and len(self._info))):
            return False
        i = bisect.bisect_left(self._pose_stamps, t)
        exact = i < len(self._pose_stamps) and self._pose_stamps[i] == t
        return exact or (waited and self._newest_pose >= t)

    def _pose_at(self, t: int) -> Pose | None:
        stamps = self._pose_stamps
        i = bisect.bisect_left(stamps, t)
        if i < len(stamps) and stamps[i] == t:
            return self._poses[i][1]
        if 0 < i < len(stamps) and stamps[i] - stamps[i - 1] <= self.pose_gap:
            (t0, p0), (t1, p1) = self._poses[i - 1], self._poses[i]
            return interpolate(p0, p1, (t - t0) / (t1 - t0))
        near = [j for j in (i - 1, i) if 0 <= j < len(stamps) and abs(stamps[j] - t) <= self.tol]
        if not near:
            return None
        return self._poses[min(near, key=lambda j: abs(stamps[j] - t))][1]

    def _pair(self, t: int, color: Any) -> FrameParts | None:
        picks: dict[str, int] = {}
        for role, stream in self._partners.items():
            j = stream.nearest(t, self.tol)
            if j is None:
                self._unpaired(f"no {role}")
                return None
            picks[role] = j
        k = self._info.nearest(t, None)
        if k is None:
            self._unpaired("no camera info")
            return None
        pose = self._pose_at(t)
        if pose is None:
            self._unpaired("no pose")
            return None
        partners = {role: self._partners[role].pop(j) for role, j in picks.items()}
        self.counts.paired += 1
        return FrameParts(t, color, partners, self._info.items[k][2], pose)

    def _forget(self) -> None:
        """Drop what no colour image can use any more: partners older than the window behind
        the last frame handed out, and poses older than that and a pose gap."""
        if self._emitted == -(2**63):
            return
        horizon = self._emitted - self.window
        for role, stream in self._partners.items():
            for _ in range(stream.drop_before(horizon)):
                self._unused(role)
        i = bisect.bisect_left(self._pose_stamps, horizon - self.pose_gap)
        keep = max(0, i - 1)  # keep one pose before the horizon for interpolation
        if keep:
            del self._poses[:keep], self._pose_stamps[:keep]
