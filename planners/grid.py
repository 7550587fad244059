"""The 2D semantic grid the planners work on, and its Euclidean distance field.

Cells are indexed ``[iy, ix]`` with ``iy = 0`` the southernmost row, so that a
cell's centre in the world frame is ``origin + (index + 0.5) * resolution``.
Images (PGM, PNG) store their top row first; loaders flip them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt
from scipy import ndimage

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.intp]

#: The class of the cells of a blocked area (:mod:`planners.blocking`) when the map has no class
#: of that name: obstacles to the planner, open ground to the robots.
BLOCKED_CLASS = "blocked"


class CellKind(StrEnum):
    """What a class of cells means to the planner."""

    FREE = "free"
    OBSTACLE = "obstacle"
    TASK = "task"
    TERRAIN = "terrain"


@dataclass(frozen=True, slots=True)
class GridClass:
    """One entry of a map's class table: a pixel value, a name and its kind."""

    value: int
    name: str
    kind: CellKind


@dataclass(frozen=True, slots=True, eq=False)
class SemanticGrid:
    """A 2D grid of semantic classes with its distance field to obstacles.

    ``labels[iy, ix]`` indexes ``classes``; ``distance[iy, ix]`` is the exact
    Euclidean distance in metres from the cell centre to the nearest obstacle
    cell centre (0 on obstacles). Build one with :func:`make_grid`.
    """

    labels: npt.NDArray[np.uint8]
    classes: tuple[GridClass, ...]
    resolution: float
    origin: tuple[float, float]
    distance: npt.NDArray[np.float64]
    depot: tuple[float, float] | None = None
    source: str = "<memory>"

    @property
    def height(self) -> int:
        return int(self.labels.shape[0])

    @property
    def width(self) -> int:
        return int(self.labels.shape[1])

    @property
    def size_m(self) -> tuple[float, float]:
        return self.width * self.resolution, self.height * self.resolution

    def class_index(self, name: str) -> int:
        for i, c in enumerate(self.classes):
            if c.name == name:
                return i
        raise KeyError(name)

    def kind_mask(self, kind: CellKind) -> npt.NDArray[np.bool_]:
        """Cells whose class is of ``kind``."""
        wanted = np.array([c.kind == kind for c in self.classes], dtype=bool)
        return wanted[self.labels]

    @property
    def obstacle_mask(self) -> npt.NDArray[np.bool_]:
        return self.kind_mask(CellKind.OBSTACLE)

    def cells_of(self, xy: npt.ArrayLike) -> tuple[IntArray, IntArray, npt.NDArray[np.bool_]]:
        """The cell ``(ix, iy)`` holding each point, and whether it is inside the grid."""
        p = np.asarray(xy, dtype=np.float64)
        ix = np.floor((p[..., 0] - self.origin[0]) / self.resolution).astype(np.intp)
        iy = np.floor((p[..., 1] - self.origin[1]) / self.resolution).astype(np.intp)
        inside = (ix >= 0) & (ix < self.width) & (iy >= 0) & (iy < self.height)
        return np.clip(ix, 0, self.width - 1), np.clip(iy, 0, self.height - 1), inside

    def centres(self, ix: npt.ArrayLike, iy: npt.ArrayLike) -> FloatArray:
        """World coordinates of cell centres, shape ``(..., 2)``."""
        x = self.origin[0] + (np.asarray(ix, dtype=np.float64) + 0.5) * self.resolution
        y = self.origin[1] + (np.asarray(iy, dtype=np.float64) + 0.5) * self.resolution
        return np.stack([x, y], axis=-1)

    def distance_at(self, xy: npt.ArrayLike) -> FloatArray:
        """Distance to the nearest obstacle at each point (0 outside the grid)."""
        ix, iy, inside = self.cells_of(xy)
        return np.where(inside, self.distance[iy, ix], 0.0)

    def labels_at(self, xy: npt.ArrayLike) -> npt.NDArray[np.intp]:
        """Class index at each point, or -1 outside the grid."""
        ix, iy, inside = self.cells_of(xy)
        return np.where(inside, self.labels[iy, ix].astype(np.intp), -1)

    def with_labels(self, labels: npt.NDArray[np.uint8]) -> SemanticGrid:
        """The same map with new labels (and a recomputed distance field)."""
        return make_grid(
            labels,
            self.classes,
            resolution=self.resolution,
            origin=self.origin,
            depot=self.depot,
            source=self.source,
        )


def distance_field(obstacles: npt.NDArray[np.bool_], resolution: float) -> FloatArray:
    """Exact Euclidean distance (metres) from each cell centre to the nearest obstacle centre.

    Everything beyond the map's border counts as obstacle: a robot never plans off the map.
    """
    free = np.pad(~obstacles, 1, constant_values=False)
    edf: FloatArray = np.asarray(ndimage.distance_transform_edt(free), dtype=np.float64)
    return edf[1:-1, 1:-1] * resolution


def make_grid(
    labels: npt.NDArray[np.uint8],
    classes: Sequence[GridClass],
    *,
    resolution: float,
    origin: tuple[float, float] = (0.0, 0.0),
    depot: tuple[float, float] | None = None,
    source: str = "<memory>",
) -> SemanticGrid:
    """Validate a label raster and class table and compute the distance field."""
    from .errors import MapError

    if labels.ndim != 2 or labels.size == 0:
        raise MapError(f"{source}: expected a non-empty 2D label raster, got shape {labels.shape}")
    if not (np.isfinite(resolution) and resolution > 0):
        raise MapError(f"{source}: resolution must be a positive number of metres, got {resolution}")
    classes = tuple(classes)
    if not classes:
        raise MapError(f"{source}: the class table is empty")
    if len(classes) > 255:
        raise MapError(f"{source}: at most 255 classes are supported, got {len(classes)}")
    names = [c.name for c in classes]
    if len(set(names)) != len(names):
        raise MapError(f"{source}: class names must be unique, got {names}")
    if int(labels.max()) >= len(classes):
        raise MapError(f"{source}: label {int(labels.max())} has no class")
    labels = np.ascontiguousarray(labels, dtype=np.uint8)
    labels.setflags(write=False)
    obstacles = np.array([c.kind == CellKind.OBSTACLE for c in classes])[labels]
    edf = distance_field(obstacles, resolution)
    edf.setflags(write=False)
    return SemanticGrid(
        labels=labels,
        classes=classes,
        resolution=float(resolution),
        origin=(float(origin[0]), float(origin[1])),
        distance=edf,
        depot=depot,
        source=source,
    )
