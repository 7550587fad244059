"""A sparse, hashed metric-semantic voxel map in blocks of 8 x 8 x 8 voxels.

The layout follows Bonxai: a hash map from a block's integer coordinates to a dense block of
512 voxels. Here the blocks live in pooled numpy arrays (one row of 512 voxels per block) and
the hash map gives each block its row, so every update is a handful of vectorised operations
per frame plus one dictionary look-up per touched block.

Each voxel holds

- an occupancy log-odds, updated as OctoMap does (``insertPointCloud``): per frame, the voxels
  the rays traverse before their end points are "free" (miss), the end points' voxels are
  "occupied" (hit), a voxel is updated at most once per frame and per kind, and a voxel that is
  both is only occupied; values are clamped;
- and either a categorical distribution over the map's classes, fused by the regularised
  Bayesian update ``p <- p * ((1 - a) * o + a / C)``, renormalised, clamped below by
  ``p_min`` and renormalised, where ``o`` is the mean of the frame's observations of that voxel;
- or the running mean of the embeddings observed in it, labelled later by the largest cosine
  similarity to each class's text embedding.

Voxel ``(ix, iy, iz)`` spans ``[ix, ix + 1) * resolution`` and so on: the map's origin is the
world origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .errors import FrameError, MappingError
from .frames import Frame

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

BLOCK = 8
BLOCK_VOXELS = BLOCK**3
_BITS = 18  # per block coordinate in a packed key
_OFFSET = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1
#: Voxel indices must lie in this range on every axis (block coordinates in 18 signed bits).
VOXEL_LIMIT = _OFFSET * BLOCK
#: Frames whose block-aligned bounding box is at most this many voxels are de-duplicated in a
#: dense scratch array; larger ones by sorting.
_SCRATCH_LIMIT = 1 << 25


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass(frozen=True, slots=True)
class OccupancyParams:
    """OctoMap's sensor model: hit and miss probabilities, clamping thresholds, range limit.

    The defaults are OctoMap's (0.7, 0.4, 0.1192, 0.971). ``max_range`` (metres) truncates longer
    rays as OctoMap does: they clear space up to the range and mark nothing occupied.
    """

    prob_hit: float = 0.7
    prob_miss: float = 0.4
    clamp_min: float = 0.1192
    clamp_max: float = 0.971
    max_range: float | None = None

    def __post_init__(self) -> None:
        for name in ("prob_hit", "prob_miss", "clamp_min", "clamp_max"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 < v < 1.0):
                raise MappingError(f"occupancy.{name} must lie in (0, 1), got {v!r}")
        if not self.prob_hit > 0.5:
            raise MappingError(f"occupancy.prob_hit must exceed 0.5, got {self.prob_hit}")
        if not self.prob_miss < 0.5:
            raise MappingError(f"occupancy.prob_miss must be below 0.5, got {self.prob_miss}")
        if not self.clamp_min < 0.5 < self.clamp_max:
            raise MappingError(
                f"occupancy clamps must satisfy clamp_min < 0.5 < clamp_max, got {self.clamp_min}, "
                f"{self.clamp_max}"
            )
        if self.max_range is not None and not (math.isfinite(self.max_range) and self.max_range > 0):
            raise MappingError(
                f"occupancy.max_range must be a positive number of metres, got {self.max_range}"
            )

    @property
    def log_hit(self) -> float:
        return _logit(self.prob_hit)

    @property
    def log_miss(self) -> float:
        return _logit(self.prob_miss)

    @property
    def log_min(self) -> float:
        return _logit(self.clamp_min)

    @property
    def log_max(self) -> float:
        return _logit(self.clamp_max)


@dataclass(frozen=True, slots=True)
class SemanticParams:
    """The regularised categorical update: mixing weight ``alpha`` of the uniform, floor ``p_min``."""

    alpha: float = 0.3
    p_min: float = 1e-3

    def __post_init__(self) -> None:
        if not (math.isfinite(self.alpha) and 0.0 <= self.alpha < 1.0):
            raise MappingError(f"semantics.alpha must lie in [0, 1), got {self.alpha!r}")
        if not (math.isfinite(self.p_min) and 0.0 <= self.p_min < 1.0):
            raise MappingError(f"semantics.p_min must lie in [0, 1), got {self.p_min!r}")


@dataclass(frozen=True, slots=True)
class IntegrationStats:
    """What one frame did: rays cast, rays truncated by the range, voxels updated free and occupied."""

    rays: int
    truncated: int
    free_voxels: int
    occupied_voxels: int


@dataclass(frozen=True, slots=True, eq=False)
class VoxelSnapshot:
    """A copy of some of a map's voxels: integer keys ``(N, 3)`` and their contents."""

    resolution: float
    keys: IntArray
    logodds: npt.NDArray[np.float32]
    probabilities: npt.NDArray[np.float32] | None
    embeddings: npt.NDArray[np.float32] | None
    counts: npt.NDArray[np.float32] | None

    @property
    def centres(self) -> FloatArray:
        return (self.keys.astype(np.float64) + 0.5) * self.resolution

    @property
    def occupied(self) -> npt.NDArray[np.bool_]:
        return np.asarray(self.logodds > 0.0)


def _pack_blocks(b: IntArray) -> IntArray:
    """Packed 54-bit keys of block coordinates ``(M, 3)``."""
    u = b + _OFFSET
    return (u[:, 0] << (2 * _BITS)) | (u[:, 1] << _BITS) | u[:, 2]


def _unpack_blocks(packed: IntArray) -> IntArray:
    return (
        np.stack([(packed >> (2 * _BITS)) & _MASK, (packed >> _BITS) & _MASK, packed & _MASK], axis=1)
        - _OFFSET
    )


def _local(keys: IntArray) -> IntArray:
    r = keys & (BLOCK - 1)
    return (r[:, 0] << 6) | (r[:, 1] << 3) | r[:, 2]


def _codes(keys: IntArray) -> IntArray:
    """Block-major voxel codes: sorting them groups voxels by block."""
    return (_pack_blocks(keys >> 3) << 9) | _local(keys)


def _keys_of_codes(codes: IntArray) -> IntArray:
    b = _unpack_blocks(codes >> 9) * BLOCK
    loc = codes & (BLOCK_VOXELS - 1)
    return b + np.stack([loc >> 6, (loc >> 3) & 7, loc & 7], axis=1)


def _crossings(
    o: FloatArray,
    e: FloatArray,
    s: IntArray,
    f: IntArray,
    axis: int,
    dims: IntArray,
    strides: IntArray,
    *,
    rays: bool,
) -> tuple[npt.NDArray[np.integer], IntArray | None] | None:
    """Flat indices of the voxels entered where the rays cross ``axis``' boundary planes, and their rays.

    Coordinates are relative to the corner of the frame's bounding box (so non-negative) and in
    voxel units; ``strides`` turn voxel coordinates into flat indices of that box. Each ray's
    crossings of this axis are at distances ``u0, u0 + 1, ...`` along the axis from the origin;
    there the other coordinates are ``o_b + u * d_b / |d_a|``.
    """
    delta = f[:, axis] - s[axis]
    n = np.abs(delta)
    total = int(n.sum())
    if total == 0:
        return None
    idx = np.int32 if int(strides[0]) * int(f[:, 0].max() + 1) < 2**31 else np.int64
    rays_with = np.flatnonzero(n)
    n = n[rays_with]
    forward = delta[rays_with] > 0
    da = np.abs(e[rays_with, axis] - o[axis])
    u0 = np.where(forward, s[axis] + 1 - o[axis], o[axis] - s[axis]).astype(np.float32)
    j = np.arange(total, dtype=idx) - np.repeat((np.cumsum(n) - n).astype(idx), n)
    sgn = np.where(forward, strides[axis], -strides[axis]).astype(idx)
    flat = np.repeat((s[axis] * strides[axis] + sgn).astype(idx), n) + np.repeat(sgn, n) * j
    u = np.repeat(u0, n) + j.astype(np.float32)
    for b in range(3):
        if b == axis:
            continue
        slope = ((e[rays_with, b] - o[b]) / da).astype(np.float32)
        coord = u * np.repeat(slope, n)
        coord += np.float32(o[b])
        # Stay inside the box where rounding puts a coordinate a hair across its faces.
        np.clip(coord, 0.0, float(dims[b] - 1), out=coord)
        flat += coord.astype(idx) * int(strides[b])
    return flat, (np.repeat(rays_with, n) if rays else None)


def _box(s: IntArray, f: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    lo = np.minimum(f.min(axis=0), s) if f.size else s.copy()
    dims = (np.maximum(f.max(axis=0), s) if f.size else s) - lo + 1
    strides = np.array([dims[1] * dims[2], dims[2], 1], dtype=np.int64)
    return lo, dims, strides


def _unflatten(flat: IntArray, lo: IntArray, dims: IntArray, strides: IntArray) -> IntArray:
    cells: IntArray = np.stack([flat // strides[0], (flat // strides[1]) % dims[1], flat % dims[2]], axis=1)
    return cells + lo


def trace_rays(origin: FloatArray, ends: FloatArray) -> tuple[IntArray, IntArray]:
    """The voxels each ray traverses from ``origin`` to (but excluding) the voxel of its end.

    Coordinates are in voxel units (world / resolution). Returns the voxel keys ``(T, 3)`` and the
    ray each belongs to ``(T,)``; the origin's voxel is listed once (ray -1) when any ray leaves
    it. The set is exact (one entry per voxel boundary crossed, as a 3D DDA visits them), found
    without a loop: the voxel entered at each crossing of an axis' boundary planes.
    """
    o = np.asarray(origin, dtype=np.float64)
    e = np.asarray(ends, dtype=np.float64).reshape(-1, 3)
    s = np.floor(o).astype(np.int64)
    f = np.floor(e).astype(np.int64)
    lo, dims, strides = _box(s, f)
    parts = [
        c for a in range(3) if (c := _crossings(o - lo, e - lo, s - lo, f - lo, a, dims, strides, rays=True))
    ]
    if not parts:
        return np.empty((0, 3), dtype=np.int64), np.empty(0, dtype=np.int64)
    flat = np.concatenate([c[0] for c in parts]).astype(np.int64)
    rays = np.concatenate([c[1] for c in parts if c[1] is not None])
    keep = flat != ((f - lo) @ strides)[rays]
    keys = _unflatten(flat[keep], lo, dims, strides)
    rays = rays[keep]
    if (f != s).any(axis=1).any():
        keys = np.concatenate([s[None, :], keys])
        rays = np.concatenate([np.array([-1], dtype=np.int64), rays])
    return keys, rays


def _free_and_hit(
    o: FloatArray, e: FloatArray, hit: npt.NDArray[np.bool_]
) -> tuple[IntArray, IntArray, IntArray]:
    """Sorted unique codes of the voxels cleared (and not hit) and hit by one frame's rays.

    ``o`` and ``e`` are in voxel units; rays with ``hit`` False clear space but mark nothing.
    Also returns the hit rays' end voxel codes (one per hit ray, in order).
    """
    s = np.floor(o).astype(np.int64)
    f = np.floor(e).astype(np.int64)
    lo, dims, strides = _box(s, f)
    size = int(np.prod(dims))
    end_flat = (f - lo) @ strides
    hit_flat = end_flat[hit]
    truncated = not hit.all()
    pieces: list[npt.NDArray[np.integer]] = []
    if (f != s).any():
        pieces.append(np.array([(s - lo) @ strides], dtype=np.int64))
    for a in range(3):
        c = _crossings(o - lo, e - lo, s - lo, f - lo, a, dims, strides, rays=truncated)
        if c is None:
            continue
        flat, rays = c
        if rays is not None:
            flat = flat[flat != end_flat[rays]]
        pieces.append(flat)
    if size <= _SCRATCH_LIMIT:
        scratch = np.zeros(size, dtype=np.uint8)
        for flat in pieces:
            scratch[flat] = 1
        scratch[hit_flat] = 2
        free_flat = np.flatnonzero(scratch == 1)
        occ_flat = np.flatnonzero(scratch == 2)
    else:
        occ_flat = np.unique(hit_flat)
        free_flat = np.unique(np.concatenate(pieces)) if pieces else np.empty(0, dtype=np.int64)
        free_flat = free_flat[~np.isin(free_flat, occ_flat, assume_unique=True)]

    def codes(flat: IntArray) -> IntArray:
        return np.sort(_codes(_unflatten(flat, lo, dims, strides)))

    return codes(free_flat), codes(occ_flat), _codes(f[hit])


class VoxelMap:
    """The metric-semantic voxel map. Mutable; :meth:`integrate` adds one frame.

    Give ``n_classes`` for categorical semantics or ``embedding_dim`` for embeddings (or
    neither, for occupancy only). Nothing is allocated until the first frame arrives.
    """

    def __init__(
        self,
        resolution: float,
        *,
        n_classes: int | None = None,
        embedding_dim: int | None = None,
        occupancy: OccupancyParams | None = None,
        semantics: SemanticParams | None = None,
    ) -> None:
        if not (math.isfinite(resolution) and resolution > 0):
            raise MappingError(f"resolution must be a positive number of metres, got {resolution!r}")
        if n_classes is not None and embedding_dim is not None:
            raise MappingError("a voxel map holds either class probabilities or embeddings, not both")
        for name, v in (("n_classes", n_classes), ("embedding_dim", embedding_dim)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int) or v < 1):
                raise MappingError(f"{name} must be a positive integer, got {v!r}")
        self.resolution = float(resolution)
        self.n_classes = n_classes
        self.embedding_dim = embedding_dim
        self.occupancy = occupancy or OccupancyParams()
        self.semantics = semantics or SemanticParams()
        self._slots: dict[int, int] = {}
        self._n = 0
        self._block_keys = np.empty(0, dtype=np.int64)
        self._logodds = np.zeros((0, BLOCK_VOXELS), dtype=np.float32)
        self._known = np.zeros((0, BLOCK_VOXELS), dtype=bool)
        self._sem_slot = np.empty(0, dtype=np.int64)
        self._n_sem = 0
        channels = n_classes or embedding_dim or 0
        self._sem = np.zeros((0, BLOCK_VOXELS, channels), dtype=np.float32)
        self._counts = np.zeros((0, BLOCK_VOXELS), dtype=np.float32)
        self.frames = 0

    # -- storage -------------------------------------------------------------------------------

    @property
    def n_blocks(self) -> int:
        return self._n

    @property
    def n_known(self) -> int:
        """Voxels observed at least once (free or occupied)."""
        return int(self._known[: self._n].sum())

    @property
    def nbytes(self) -> int:
        return int(
            self._logodds[: self._n].nbytes
            + self._known[: self._n].nbytes
            + self._sem[: self._n_sem].nbytes
            + self._counts[: self._n_sem].nbytes
        )

    def _grow(self, needed: int) -> None:
        cap = self._logodds.shape[0]
        if needed <= cap:
            return
        new = max(needed, 2 * cap, 64)
        self._block_keys = np.resize(self._block_keys, new)
        for name in ("_logodds", "_known"):
            old = getattr(self, name)
            grown = np.zeros((new, BLOCK_VOXELS), dtype=old.dtype)
            grown[:cap] = old
            setattr(self, name, grown)
        sem_slot = np.full(new, -1, dtype=np.int64)
        sem_slot[:cap] = self._sem_slot
        self._sem_slot = sem_slot

    def _grow_sem(self, needed: int) -> None:
        cap = self._sem.shape[0]
        if needed <= cap:
            return
        new = max(needed, 2 * cap, 64)
        sem = np.empty((new, BLOCK_VOXELS, self._sem.shape[2]), dtype=np.float32)
        sem[:cap] = self._sem
        sem[cap:] = 1.0 / self.n_classes if self.n_classes else 0.0
        self._sem = sem
        counts = np.zeros((new, BLOCK_VOXELS), dtype=np.float32)
        counts[:cap] = self._counts
        self._counts = counts

    def _block_slots(self, packed: IntArray, *, create: bool) -> IntArray:
        """The row of each (unique) packed block key; new rows when ``create``, else -1 when absent."""
        get = self._slots.get
        slots = np.fromiter((get(k, -1) for k in packed.tolist()), dtype=np.int64, count=packed.size)
        missing = slots < 0
        if create and missing.any():
            new_keys = packed[missing]
            first = self._n
            self._grow(first + new_keys.size)
            ids = np.arange(first, first + new_keys.size, dtype=np.int64)
            self._block_keys[first : first + new_keys.size] = new_keys
            self._slots.update(zip(new_keys.tolist(), ids.tolist(), strict=True))
            self._n += new_keys.size
            slots[missing] = ids
        return slots

    def _rows(self, codes: IntArray, *, create: bool) -> tuple[IntArray, IntArray]:
        """Block row and local index of each sorted voxel code."""
        blocks = codes >> 9
        if blocks.size == 0:
            return np.empty(0, dtype=np.int64), np.empty(0, dtype=np.int64)
        starts = np.flatnonzero(np.concatenate([[True], blocks[1:] != blocks[:-1]]))
        runs = np.diff(np.append(starts, blocks.size))
        slots = self._block_slots(blocks[starts], create=create)
        return np.repeat(slots, runs), codes & (BLOCK_VOXELS - 1)

    def _sem_rows(self, rows: IntArray) -> IntArray:
        """Semantic rows of the given block rows, allocating the missing ones."""
        uniq = np.unique(rows)
        missing = uniq[self._sem_slot[uniq] < 0]
        if missing.size:
            first = self._n_sem
            self._grow_sem(first + missing.size)
            self._sem_slot[missing] = np.arange(first, first + missing.size)
            self._n_sem += missing.size
        return self._sem_slot[rows]

    # -- updates -------------------------------------------------------------------------------

    def _check_channels(self, frame: Frame) -> None:
        if self.n_classes is not None:
            if frame.probabilities is None:
                raise FrameError(
                    f"this map fuses {self.n_classes} class probabilities; the frame has embeddings"
                )
            if frame.n_channels != self.n_classes:
                raise FrameError(
                    f"probabilities has {frame.n_channels} classes, the map has {self.n_classes}"
                )
        elif self.embedding_dim is not None:
            if frame.embeddings is None:
                raise FrameError(
                    f"this map fuses {self.embedding_dim}-d embeddings; the frame has probabilities"
                )
            if frame.n_channels != self.embedding_dim:
                raise FrameError(
                    f"embeddings has {frame.n_channels} dimensions, the map has {self.embedding_dim}"
                )

    def integrate(self, frame: Frame) -> IntegrationStats:
        """Fuse one frame: ray-cast free space, mark the returns occupied, fuse their semantics.

        A frame that does not fit the map raises :class:`FrameError` before anything changes.
        """
        self._check_channels(frame)
        points, valid = frame.points()
        sem = frame.probabilities if frame.probabilities is not None else frame.embeddings
        values = None
        if self.n_classes is not None or self.embedding_dim is not None:
            assert sem is not None
            values = np.asarray(sem, dtype=np.float32)[valid]
        return self.integrate_points(frame.origin, points, values=values)

    def integrate_points(
        self, origin: npt.ArrayLike, points: npt.ArrayLike, *, values: npt.ArrayLike | None = None
    ) -> IntegrationStats:
        """Fuse a point cloud seen from ``origin`` (world metres); ``values`` are per-point semantics."""
        o = np.asarray(origin, dtype=np.float64)
        p = np.asarray(points, dtype=np.float64)
        if o.shape != (3,) or not np.isfinite(o).all():
            raise FrameError(f"origin must be 3 finite numbers, got shape {o.shape}")
        if p.ndim != 2 or p.shape[1] != 3:
            raise FrameError(f"points must be an N x 3 array, got shape {p.shape}")
        if not np.isfinite(p).all():
            raise FrameError("points must be finite")
        channels = self.n_classes or self.embedding_dim
        v: npt.NDArray[np.float32] | None = None
        if channels is not None:
            if values is None:
                raise FrameError(f"this map needs per-point semantics with {channels} channels")
            v = np.asarray(values, dtype=np.float32)
            if v.shape != (p.shape[0], channels):
                raise FrameError(f"values must be {p.shape[0]} x {channels}, got shape {v.shape}")
            if not np.isfinite(v).all():
                raise FrameError("values must be finite")
            if self.n_classes is not None:
                sums = v.sum(axis=1)
                if (v < 0).any() or not (sums > 0).all():
                    raise FrameError("class probabilities must be >= 0 with a positive sum per point")
                v = v / sums[:, None]
        res = self.resolution
        lo_hi = np.concatenate([p, o[None]]) / res
        if lo_hi.size and (np.abs(lo_hi).max() >= VOXEL_LIMIT - 1):
            raise FrameError(f"points must lie within {VOXEL_LIMIT * res:.0f} m of the world origin")
        # Rays longer than the range are cut there and mark nothing occupied.
        ends = p
        hit = np.ones(p.shape[0], dtype=bool)
        max_range = self.occupancy.max_range
        if max_range is not None and p.shape[0]:
            dist = np.linalg.norm(p - o, axis=1)
            hit = dist <= max_range
            if not hit.all():
                ends = p.copy()
                far = ~hit
                ends[far] = o + (p[far] - o) * (max_range / dist[far])[:, None]
        if p.shape[0] == 0:
            raise FrameError("the point cloud is empty")
        free_codes, hit_codes, point_codes = _free_and_hit(o / res, ends / res, hit)
        # Everything validated: mutate.
        occ = self.occupancy
        rows, local = self._rows(free_codes, create=True)
        self._update_logodds(rows, local, occ.log_miss)
        hit_rows, hit_local = self._rows(hit_codes, create=True)
        self._update_logodds(hit_rows, hit_local, occ.log_hit)
        if v is not None and hit_codes.size:
            inverse = np.searchsorted(hit_codes, point_codes)
            self._fuse(hit_rows, hit_local, inverse, v[hit])
        self.frames += 1
        return IntegrationStats(
            rays=int(p.shape[0]),
            truncated=int((~hit).sum()),
            free_voxels=int(free_codes.size),
            occupied_voxels=int(hit_codes.size),
        )

    def _update_logodds(self, rows: IntArray, local: IntArray, delta: float) -> None:
        if rows.size == 0:
            return
        flat = rows * BLOCK_VOXELS + local
        lo = self._logodds.reshape(-1)
        lo[flat] = np.clip(lo[flat] + np.float32(delta), self.occupancy.log_min, self.occupancy.log_max)
        self._known.reshape(-1)[flat] = True

    def _fuse(
        self, rows: IntArray, local: IntArray, inverse: IntArray, values: npt.NDArray[np.float32]
    ) -> None:
        """Fuse per-point semantics into the hit voxels (``inverse`` maps points to voxels)."""
        order = np.argsort(inverse, kind="stable")
        counts = np.bincount(inverse, minlength=rows.size).astype(np.float32)
        starts = np.concatenate([[0], np.cumsum(counts[:-1], dtype=np.int64)])
        sums = np.add.reduceat(values[order], starts, axis=0)
        srows = self._sem_rows(rows)
        channels = self._sem.shape[2]
        flat = srows * BLOCK_VOXELS + local
        sem = self._sem.reshape(-1, channels)
        if self.n_classes is not None:
            a = self.semantics.alpha
            obs = sums / counts[:, None]
            q = sem[flat] * ((1.0 - a) * obs + a / channels)
            q /= q.sum(axis=1, keepdims=True)
            np.maximum(q, self.semantics.p_min, out=q)
            q /= q.sum(axis=1, keepdims=True)
            sem[flat] = q
        else:
            cnt = self._counts.reshape(-1)
            n_old = cnt[flat]
            n_new = n_old + counts
            mean = sem[flat]
            sem[flat] = mean + (sums - counts[:, None] * mean) / n_new[:, None]
            cnt[flat] = n_new

    # -- queries -------------------------------------------------------------------------------

    def _lookup(self, points: npt.ArrayLike) -> tuple[IntArray, IntArray, npt.NDArray[np.bool_]]:
        keys = np.floor(np.asarray(points, dtype=np.float64).reshape(-1, 3) / self.resolution).astype(
            np.int64
        )
        packed = _pack_blocks(keys >> 3)
        uniq, inv = np.unique(packed, return_inverse=True)
        rows = self._block_slots(uniq, create=False)[inv]
        found = rows >= 0
        return np.where(found, rows, 0), _local(keys), found

    def logodds_at(self, points: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Occupancy log-odds of the voxels holding ``points`` (0 where never observed)."""
        rows, local, found = self._lookup(points)
        if self._n == 0:
            return np.zeros(found.shape, dtype=np.float32)
        return np.where(found, self._logodds[rows, local], np.float32(0.0)).astype(np.float32)

    def known_at(self, points: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        rows, local, found = self._lookup(points)
        if self._n == 0:
            return found
        return found & self._known[rows, local]

    def semantics_at(self, points: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """Class distribution (uniform where never hit) or mean embedding (0) at ``points``, ``(N, C)``."""
        channels = self._sem.shape[2]
        if channels == 0:
            raise MappingError("this map holds no semantics")
        rows, local, found = self._lookup(points)
        default = 1.0 / channels if self.n_classes else 0.0
        out = np.full((found.size, channels), default, dtype=np.float32)
        if self._n == 0:
            return out
        srow = np.where(found, self._sem_slot[rows], -1)
        has = srow >= 0
        out[has] = self._sem[srow[has], local[has]]
        return out

    def snapshot(self, *, occupied_only: bool = True) -> VoxelSnapshot:
        """A copy of the occupied (or all observed) voxels, with their semantics."""
        n = self._n
        lo = self._logodds[:n]
        mask = lo > 0.0 if occupied_only else self._known[:n]
        rows, local = np.nonzero(mask)
        rows = rows.astype(np.int64)
        local = local.astype(np.int64)
        base = _unpack_blocks(self._block_keys[rows]) * BLOCK
        keys = base + np.stack([local >> 6, (local >> 3) & 7, local & 7], axis=1)
        probs = emb = counts = None
        channels = self._sem.shape[2]
        if channels:
            srow = self._sem_slot[rows]
            has = srow >= 0
            values = np.full(
                (rows.size, channels), 1.0 / channels if self.n_classes else 0.0, dtype=np.float32
            )
            values[has] = self._sem[srow[has], local[has]]
            if self.n_classes:
                probs = values
            else:
                emb = values
                counts = np.zeros(rows.size, dtype=np.float32)
                counts[has] = self._counts[srow[has], local[has]]
        return VoxelSnapshot(
            resolution=self.resolution,
            keys=keys,
            logodds=lo[rows, local].copy(),
            probabilities=probs,
            embeddings=emb,
            counts=counts,
        )


def label_embeddings(embeddings: npt.ArrayLike, class_embeddings: npt.ArrayLike) -> npt.NDArray[np.intp]:
    """The class whose text embedding has the largest cosine similarity to each embedding."""
    e = np.asarray(embeddings, dtype=np.float64)
    t = np.asarray(class_embeddings, dtype=np.float64)
    if t.ndim != 2 or e.ndim != 2 or t.shape[1] != e.shape[1]:
        raise MappingError(
            f"class embeddings must be C x {e.shape[-1] if e.ndim == 2 else 'D'}, got shape {t.shape}"
        )
    tn = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    en = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-12)
    return np.asarray(np.argmax(en @ tn.T, axis=1), dtype=np.intp)
