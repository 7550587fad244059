"""Collapse a voxel map's columns into the 2D semantic grid the planners use.

Per column (cell), by precedence:

1. an occupied voxel higher than ``height_threshold`` above the ground: obstacle;
2. otherwise the classes of the column's occupied voxels, ranked obstacle classes (something
   the segmenter calls an obstacle, however low), then task classes, then terrain classes,
   then free classes (ties: the class listed first). Only voxels whose fused label has at
   least ``min_confidence`` probability vote (a voxel seen once or twice by a noisy segmenter
   is not evidence enough); a column with occupied voxels but no confident one takes the most
   probable class summed over them, but never a task class. Task labels must reach the higher
   ``min_task_confidence``: a spurious target sends a robot on a useless trip, and the default
   (0.97) takes about four more agreeing views than disagreeing ones;
3. a column with no occupied voxel was never seen to have ground: unknown, which the planner
   must treat as an obstacle.

Task cells in 8-connected groups smaller than ``min_task_cells`` fall back to the column's
next class (isolated misclassifications are not targets). The distance field comes from
:func:`planners.grid.make_grid`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from ..grid import CellKind, GridClass, SemanticGrid, make_grid
from .errors import MappingError
from .voxels import VoxelMap, VoxelSnapshot, label_embeddings

_RANK = {CellKind.FREE: 1, CellKind.TERRAIN: 2, CellKind.TASK: 3, CellKind.OBSTACLE: 4}


@dataclass(frozen=True, slots=True)
class CollapseParams:
    """Heights in metres (world z); ``min_task_cells`` as above."""

    height_threshold: float = 0.5
    ground_z: float = 0.0
    min_task_cells: int = 1
    min_confidence: float = 0.75
    min_task_confidence: float = 0.97

    def __post_init__(self) -> None:
        for name in ("min_confidence", "min_task_confidence"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0.0 <= v <= 1.0):
                raise MappingError(f"{name} must lie in [0, 1], got {v}")
        if not (math.isfinite(self.height_threshold) and self.height_threshold > 0):
            raise MappingError(
                f"height_threshold must be a positive number of metres, got {self.height_threshold}"
            )
        if not math.isfinite(self.ground_z):
            raise MappingError(f"ground_z must be finite, got {self.ground_z}")
        if self.min_task_cells < 1:
            raise MappingError(f"min_task_cells must be >= 1, got {self.min_task_cells}")


@dataclass(frozen=True, slots=True)
class GridExtent:
    """Which cells to produce: the south-west corner (metres) and the size in cells."""

    origin: tuple[float, float]
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise MappingError(f"grid extent must be at least 1 x 1 cells, got {self.width} x {self.height}")

    @classmethod
    def of(cls, grid: SemanticGrid) -> GridExtent:
        return cls(grid.origin, grid.width, grid.height)

    @classmethod
    def around(cls, vmap: VoxelMap) -> GridExtent:
        """The smallest extent holding every occupied voxel's column."""
        keys = vmap.snapshot(occupied_only=True).keys
        if keys.shape[0] == 0:
            raise MappingError("the voxel map has no occupied voxel to make a grid of")
        lo, hi = keys[:, :2].min(axis=0), keys[:, :2].max(axis=0)
        res = vmap.resolution
        return cls((float(lo[0] * res), float(lo[1] * res)), int(hi[0] - lo[0] + 1), int(hi[1] - lo[1] + 1))


def _voxel_labels(
    snap: VoxelSnapshot,
    n_classes: int,
    class_embeddings: npt.ArrayLike | None,
    min_confidence: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """Each voxel's class and whether it is confident (embeddings: always)."""
    if snap.probabilities is not None:
        if snap.probabilities.shape[1] != n_classes:
            raise MappingError(
                f"the voxel map has {snap.probabilities.shape[1]} classes, the class table {n_classes}"
            )
        labels = np.asarray(np.argmax(snap.probabilities, axis=1), dtype=np.intp)
        confident = snap.probabilities[np.arange(labels.size), labels] >= min_confidence[labels]
        return labels, np.asarray(confident)
    if snap.embeddings is not None:
        if class_embeddings is None:
            raise MappingError("an embedding map needs class_embeddings (one text embedding per class)")
        t = np.asarray(class_embeddings, dtype=np.float64)
        if t.shape[0] != n_classes:
            raise MappingError(f"class_embeddings has {t.shape[0]} rows, the class table {n_classes} classes")
        labels = label_embeddings(snap.embeddings, t)
        return labels, np.ones(labels.size, dtype=bool)
    raise MappingError("the voxel map holds no semantics to collapse")


def collapse(
    vmap: VoxelMap,
    classes: Sequence[GridClass],
    extent: GridExtent,
    *,
    params: CollapseParams | None = None,
    class_embeddings: npt.ArrayLike | None = None,
    depot: tuple[float, float] | None = None,
    source: str = "<survey>",
) -> SemanticGrid:
    """The 2D semantic grid of ``vmap`` over ``extent``, at the voxel map's resolution.

    ``classes[i]`` is the map's class ``i``; the table must hold an obstacle and a free class.
    """
    params = params or CollapseParams()
    classes = tuple(classes)
    kinds = [c.kind for c in classes]
    if CellKind.OBSTACLE not in kinds or CellKind.FREE not in kinds:
        raise MappingError("the class table needs at least one obstacle class and one free class")
    obstacle = kinds.index(CellKind.OBSTACLE)
    snap = vmap.snapshot(occupied_only=True)
    thresholds = np.array(
        [params.min_task_confidence if k == CellKind.TASK else params.min_confidence for k in kinds]
    )
    labels_v, confident = _voxel_labels(snap, len(classes), class_embeddings, thresholds)
    res = vmap.resolution
    ox = round(extent.origin[0] / res)
    oy = round(extent.origin[1] / res)
    if not (
        math.isclose(ox * res, extent.origin[0], abs_tol=1e-6 * max(1.0, res))
        and math.isclose(oy * res, extent.origin[1], abs_tol=1e-6 * max(1.0, res))
    ):
        raise MappingError(f"grid origin {extent.origin} must lie on the voxel lattice ({res} m)")
    h, w = extent.height, extent.width
    ix = snap.keys[:, 0] - ox
    iy = snap.keys[:, 1] - oy
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    ix, iy, labels_v, confident = ix[inside], iy[inside], labels_v[inside], confident[inside]
    z_bottom = snap.keys[inside, 2] * res
    tall = z_bottom >= params.ground_z + params.height_threshold
    low = ~tall
    cell = iy * w + ix
    n_cls = len(classes)
    # rank * 256 + (255 - class): the largest code is the winning class, ties to the one listed first.
    rank = np.array([_RANK[k] for k in kinds], dtype=np.int64)
    is_task_class = rank == _RANK[CellKind.TASK]
    code = rank[labels_v] * 256 + (255 - labels_v)
    vote = low & confident
    best = np.zeros(h * w, dtype=np.int64)
    np.maximum.at(best, cell[vote], code[vote])
    second = np.zeros(h * w, dtype=np.int64)
    vote_other = vote & ~is_task_class[labels_v]
    np.maximum.at(second, cell[vote_other], code[vote_other])
    # Columns seen but with no confident voxel: the most probable ground class over the column.
    # Not a task, and not an obstacle: flat ground seen a few times, with the noisy labels
    # tied, must not become a speck of obstacle (anything standing there returns above the
    # height threshold and is an obstacle by geometry).
    if snap.probabilities is not None:
        probs = snap.probabilities[inside][low]
    else:
        probs = np.eye(n_cls, dtype=np.float32)[labels_v[low]]
    summed = np.stack(
        [np.bincount(cell[low], weights=probs[:, c], minlength=h * w) for c in range(n_cls)], axis=1
    )
    summed[:, is_task_class | (rank == _RANK[CellKind.OBSTACLE])] = -1.0
    fallback = np.argmax(summed, axis=1)
    seen = np.bincount(cell[low], minlength=h * w) > 0
    out = np.where(best > 0, 255 - (best % 256), np.where(seen, fallback, obstacle))
    is_task = (best // 256) == _RANK[CellKind.TASK]
    if params.min_task_cells > 1 and is_task.any():
        comp, _ = ndimage.label(is_task.reshape(h, w), structure=np.ones((3, 3), dtype=bool))
        sizes = np.bincount(comp.ravel())
        small = (sizes < params.min_task_cells)[comp.ravel()] & is_task
        out = np.where(small, np.where(second > 0, 255 - (second % 256), fallback), out)
    tall_cells = np.zeros(h * w, dtype=bool)
    tall_cells[cell[tall]] = True
    out[tall_cells] = obstacle
    return make_grid(
        out.reshape(h, w).astype(np.uint8),
        classes,
        resolution=res,
        origin=(ox * res, oy * res),
        depot=depot,
        source=source,
    )


def observed_columns(vmap: VoxelMap, extent: GridExtent) -> npt.NDArray[np.bool_]:
    """Cells ``[iy, ix]`` of ``extent`` whose column holds an occupied voxel (the rest are unknown)."""
    snap = vmap.snapshot(occupied_only=True)
    res = vmap.resolution
    ix = snap.keys[:, 0] - round(extent.origin[0] / res)
    iy = snap.keys[:, 1] - round(extent.origin[1] / res)
    inside = (ix >= 0) & (ix < extent.width) & (iy >= 0) & (iy < extent.height)
    out = np.zeros((extent.height, extent.width), dtype=bool)
    out[iy[inside], ix[inside]] = True
    return out
