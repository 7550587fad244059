"""A simulated survey: fly a coverage pattern over a 3D world made from a semantic grid.

The world is a height field over the grid: obstacle cells are tall columns, task cells small
objects standing on the ground, everything else (terrain, free) flat ground, coloured by class.
A nadir RGB-D pinhole camera ray-marches the height field; a :class:`NoisySegmenter` reads the
colours back as classes and confuses some. Frames are fused into a :class:`VoxelMap`, which
collapses back to a grid that :func:`evaluate` scores against the truth.

Heights and the flight default to multiples of the grid's resolution (voxels are cubes of that
size), so a paper map at 2.5 cm and one at 30 cm give surveys of the same shape and cost.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ..grid import CellKind, SemanticGrid
from ..targets import TargetKind, TargetParams, find_targets
from .collapse import CollapseParams, GridExtent, collapse, observed_columns
from .coverage import CoveragePlan, coverage_path, frame_positions, rectangle
from .errors import MappingError
from .frames import Frame, PinholeCamera, nadir_pose
from .segmenters import NoisySegmenter, Segmenter, confusion_matrix
from .voxels import OccupancyParams, SemanticParams, VoxelMap

FloatArray = npt.NDArray[np.float64]

#: Colours of the classes by kind (the segmenter reads them back); repeated kinds get shades.
_KIND_COLOURS = {
    CellKind.FREE: (110, 170, 80),
    CellKind.OBSTACLE: (90, 60, 40),
    CellKind.TERRAIN: (150, 120, 60),
    CellKind.TASK: (230, 40, 40),
}


def palette(grid: SemanticGrid) -> npt.NDArray[np.uint8]:
    """A distinct colour per class of ``grid``."""
    out = np.zeros((len(grid.classes), 3), dtype=np.int32)
    seen: dict[CellKind, int] = {}
    for i, c in enumerate(grid.classes):
        k = seen.get(c.kind, 0)
        seen[c.kind] = k + 1
        out[i] = np.asarray(_KIND_COLOURS[c.kind]) + 25 * k * np.array([1, -1, 1])
    return np.clip(out, 0, 255).astype(np.uint8)


@dataclass(frozen=True, slots=True, eq=False)
class SimWorld:
    """A height field (metres, ``[iy, ix]`` like the grid) with a class per cell.

    Outside the grid the world is flat ground of the first free class. The ground is at
    ``ground_z``; objects stand on it.
    """

    grid: SemanticGrid
    height: FloatArray
    colours: npt.NDArray[np.uint8]
    ground_z: float = 0.0

    @classmethod
    def from_grid(
        cls, grid: SemanticGrid, *, obstacle_height: float, task_height: float, ground_z: float = 0.0
    ) -> SimWorld:
        if not (0 < task_height < obstacle_height):
            raise MappingError(
                f"expected 0 < task_height < obstacle_height, got {task_height} and {obstacle_height}"
            )
        h = np.full(grid.labels.shape, ground_z)
        h[grid.kind_mask(CellKind.OBSTACLE)] += obstacle_height
        h[grid.kind_mask(CellKind.TASK)] += task_height
        h.setflags(write=False)
        return cls(grid=grid, height=h, colours=palette(grid), ground_z=ground_z)

    @property
    def max_height(self) -> float:
        return float(self.height.max())

    def _cells(
        self, x: FloatArray, y: FloatArray
    ) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
        g = self.grid
        ix = np.floor((x - g.origin[0]) / g.resolution).astype(np.intp)
        iy = np.floor((y - g.origin[1]) / g.resolution).astype(np.intp)
        inside = (ix >= 0) & (ix < g.width) & (iy >= 0) & (iy < g.height)
        return np.clip(ix, 0, g.width - 1), np.clip(iy, 0, g.height - 1), inside

    def height_at(self, x: FloatArray, y: FloatArray) -> FloatArray:
        ix, iy, inside = self._cells(x, y)
        return np.where(inside, self.height[iy, ix], self.ground_z)

    def class_at(self, x: FloatArray, y: FloatArray) -> npt.NDArray[np.intp]:
        ix, iy, inside = self._cells(x, y)
        free = next(i for i, c in enumerate(self.grid.classes) if c.kind == CellKind.FREE)
        return np.where(inside, self.grid.labels[iy, ix].astype(np.intp), free)


@dataclass(frozen=True, slots=True, eq=False)
class SimulatedCamera:
    """A nadir RGB-D camera over a :class:`SimWorld`, with a segmenter and depth noise (metres, 1 sigma)."""

    world: SimWorld
    camera: PinholeCamera
    segmenter: Segmenter
    rng: np.random.Generator
    depth_noise: float = 0.0
    _rays: FloatArray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # World directions of the pixels (optical z = 1 maps to world z = -1).
        r = self.camera.rays().reshape(-1, 3)
        object.__setattr__(self, "_rays", np.stack([r[:, 0], -r[:, 1], -r[:, 2]], axis=1))

    def render(self, x: float, y: float, altitude: float) -> tuple[npt.NDArray[np.uint8], FloatArray]:
        """RGB and depth of the view from ``(x, y, altitude)``: a ray march over the height field."""
        top = self.world.max_height
        if not altitude > top:
            raise MappingError(f"altitude {altitude} m must be above the tallest object ({top} m)")
        res = self.world.grid.resolution
        d = self._rays
        dxy = np.hypot(d[:, 0], d[:, 1])
        # Depth t along the optical axis: z = altitude - t. March from the tallest object's top
        # (t0) down to the ground (t = altitude) in steps of half a cell horizontally.
        t0 = altitude - top
        dt = 0.5 * res / max(float(dxy.max()), 1e-9)
        n_steps = max(1, math.ceil((altitude - t0) / dt))
        ts = np.minimum(t0 + dt * np.arange(n_steps + 1), altitude)
        n = d.shape[0]
        ground_t = altitude - self.world.ground_z
        ts = np.minimum(ts, ground_t)
        hit_t = np.full(n, ground_t)
        pending = np.arange(n)
        prev = np.full(n, t0)
        chunk = 16
        for start in range(0, ts.size, chunk):
            if pending.size == 0:
                break
            tt = ts[start : start + chunk]
            px = x + tt[None, :] * d[pending, 0:1]
            py = y + tt[None, :] * d[pending, 1:2]
            inside = altitude - tt[None, :] <= self.world.height_at(px, py)
            got = inside.any(axis=1)
            first = np.argmax(inside, axis=1)[got]
            rays = pending[got]
            t_in = np.where(first > 0, tt[np.maximum(first - 1, 0)], prev[rays])
            t_cell = tt[first]
            hx, hy = x + t_cell * d[rays, 0], y + t_cell * d[rays, 1]
            # Top face at the cell's height, or its side where the ray entered the cell.
            t_top = altitude - self.world.height_at(hx, hy)
            t_side = self._entry(x, y, d[rays], t_in, t_cell)
            hit_t[rays] = np.clip(np.maximum(t_top, t_side), t_in, t_cell)
            prev[pending] = tt[-1]  # the last sample before the next chunk
            pending = pending[~got]
        px, py = x + hit_t * d[:, 0], y + hit_t * d[:, 1]
        cls = self.world.class_at(px, py)
        rgb = self.world.colours[cls].reshape(self.camera.height, self.camera.width, 3)
        depth = hit_t
        if self.depth_noise > 0:
            depth = depth + self.rng.normal(0.0, self.depth_noise, size=depth.shape)
        return rgb, depth.reshape(self.camera.height, self.camera.width)

    def _entry(self, x: float, y: float, d: FloatArray, t_in: FloatArray, t_cell: FloatArray) -> FloatArray:
        """Where each ray enters the cell it is in at ``t_cell`` (it was elsewhere at ``t_in``)."""
        res = self.world.grid.resolution
        ox, oy = self.world.grid.origin
        out = t_in.copy()
        for axis, (o, c0) in enumerate(((x, ox), (y, oy))):
            da = d[:, axis]
            a_in, a_cell = o + t_in * da, o + t_cell * da
            i_in, i_cell = np.floor((a_in - c0) / res), np.floor((a_cell - c0) / res)
            moved = (i_in != i_cell) & (np.abs(da) > 1e-12)
            # The boundary of the target cell facing the ray's origin.
            boundary = c0 + np.where(da > 0, i_cell, i_cell + 1) * res
            with np.errstate(divide="ignore", invalid="ignore"):
                t_b = (boundary - o) / da
            out = np.where(moved, np.maximum(out, t_b), out)
        # A hair inside the cell, so the return lands in it, even after the depth has gone
        # through a 32-bit float (a depth image's), which is exact to about 1e-7 of the range.
        return out + 1e-3 * res

    def capture(self, x: float, y: float, altitude: float, *, stamp_ns: int = 0) -> Frame:
        """One frame from a nadir camera at ``(x, y, altitude)``, segmented."""
        rgb, depth = self.render(x, y, altitude)
        return Frame(
            rgb=rgb,
            depth=depth,
            intrinsics=self.camera.intrinsics,
            pose=nadir_pose(x, y, altitude),
            probabilities=self.segmenter.segment(rgb),
            stamp_ns=stamp_ns,
        )


@dataclass(frozen=True, slots=True)
class SurveyParams:
    """The simulated survey. Lengths in voxels (= grid cells) unless they say metres.

    ``noise`` is the fraction of pixels the segmenter reports as another class (uniformly);
    ``gsd`` the ground size of a pixel in cells; the image is ``image_width`` pixels wide with
    a 4:3 aspect, and the altitude follows from the ground sample distance and the field of view.
    """

    noise: float = 0.1
    confidence: float = 0.7
    obstacle_height: float = 24.0
    task_height: float = 6.0
    height_threshold: float = 12.0
    image_width: int = 96
    hfov_deg: float = 60.0
    gsd: float = 0.8
    side_overlap: float = 0.5
    forward_overlap: float = 0.7
    depth_noise: float = 0.0
    min_task_cells: int = 1
    alpha: float = 0.3
    max_frames: int = 20000

    def __post_init__(self) -> None:
        if not (0 < self.task_height < self.height_threshold < self.obstacle_height):
            raise MappingError(
                "expected 0 < task_height < height_threshold < obstacle_height, got "
                f"{self.task_height}, {self.height_threshold}, {self.obstacle_height}"
            )
        if self.image_width < 8:
            raise MappingError(f"image_width must be >= 8 pixels, got {self.image_width}")
        if not (math.isfinite(self.gsd) and self.gsd > 0):
            raise MappingError(f"gsd must be a positive number of cells, got {self.gsd}")
        if not (math.isfinite(self.depth_noise) and self.depth_noise >= 0):
            raise MappingError(f"depth_noise must be >= 0 voxels, got {self.depth_noise}")

    def camera(self) -> PinholeCamera:
        return PinholeCamera.from_fov(
            self.image_width, max(1, round(self.image_width * 3 / 4)), self.hfov_deg
        )

    def altitude(self, resolution: float) -> float:
        """Metres: where a pixel covers ``gsd`` cells at the ground."""
        cam = self.camera()
        return self.gsd * resolution * cam.intrinsics.fx


@dataclass(frozen=True, slots=True)
class MapAccuracy:
    """A surveyed grid against the truth.

    ``iou`` per cell kind; targets are :func:`planners.targets.find_targets`' task targets; a
    true target is recovered when a surveyed one lies within ``match_radius``; a surveyed target
    with no true one that near is spurious.
    """

    iou: dict[str, float]
    unknown_fraction: float
    true_targets: int
    surveyed_targets: int
    recovered: int
    spurious: int
    match_radius: float

    @property
    def recovery(self) -> float:
        return self.recovered / self.true_targets if self.true_targets else 1.0

    @property
    def spurious_fraction(self) -> float:
        return self.spurious / self.surveyed_targets if self.surveyed_targets else 0.0


def _task_points(grid: SemanticGrid) -> FloatArray:
    ts = find_targets(grid, TargetParams(safety_distance=0.0))
    pts = [t.xy for t in ts if t.kind is TargetKind.TASK]
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def evaluate(
    truth: SemanticGrid,
    surveyed: SemanticGrid,
    *,
    match_radius: float = 0.5,
    observed: npt.NDArray[np.bool_] | None = None,
) -> MapAccuracy:
    """Score ``surveyed`` against ``truth`` (same extent and resolution); ``observed`` marks seen cells."""
    if truth.labels.shape != surveyed.labels.shape or not math.isclose(truth.resolution, surveyed.resolution):
        raise MappingError(
            f"grids differ: {truth.labels.shape} at {truth.resolution} m vs "
            f"{surveyed.labels.shape} at {surveyed.resolution} m"
        )
    iou: dict[str, float] = {}
    for kind in CellKind:
        a, b = truth.kind_mask(kind), surveyed.kind_mask(kind)
        union = int((a | b).sum())
        if union:
            iou[kind.value] = int((a & b).sum()) / union
    t, s = _task_points(truth), _task_points(surveyed)
    if t.size and s.size:
        d = np.hypot(t[:, None, 0] - s[None, :, 0], t[:, None, 1] - s[None, :, 1])
        recovered = int((d.min(axis=1) <= match_radius).sum())
        spurious = int((d.min(axis=0) > match_radius).sum())
    else:
        recovered, spurious = 0, int(s.shape[0])
    return MapAccuracy(
        iou=iou,
        unknown_fraction=0.0 if observed is None else float(1.0 - observed.mean()),
        true_targets=int(t.shape[0]),
        surveyed_targets=int(s.shape[0]),
        recovered=recovered,
        spurious=spurious,
        match_radius=match_radius,
    )


@dataclass(frozen=True, slots=True)
class SurveyStats:
    """What a simulated survey did and how good its map is."""

    frames: int
    rays: int
    voxel_blocks: int
    voxel_bytes: int
    altitude: float
    image_size: tuple[int, int]
    path_length: float
    accuracy: MapAccuracy


def survey_world(truth: SemanticGrid, params: SurveyParams) -> SimWorld:
    """The simulated survey's world of ``truth``: its heights are ``params``' in cells, and the
    ground sits mid-voxel (surfaces on voxel faces would split every cell's returns between
    two voxels)."""
    res = truth.resolution
    return SimWorld.from_grid(
        truth,
        obstacle_height=params.obstacle_height * res,
        task_height=params.task_height * res,
        ground_z=0.5 * res,
    )


def survey_camera(truth: SemanticGrid, params: SurveyParams, rng: np.random.Generator) -> SimulatedCamera:
    """The simulated survey's camera over :func:`survey_world`, with its noisy segmenter."""
    world = survey_world(truth, params)
    segmenter = NoisySegmenter(
        palette=world.colours,
        confusion=confusion_matrix(len(truth.classes), params.noise),
        rng=rng,
        confidence=params.confidence,
    )
    return SimulatedCamera(
        world, params.camera(), segmenter, rng, depth_noise=params.depth_noise * truth.resolution
    )


class CameraScene:
    """What the simulated survey camera sees from anywhere above its world, for a camera process
    (``choral sim camera``): colour, depth and its segmenter's class probabilities."""

    def __init__(self, camera: SimulatedCamera) -> None:
        self.camera = camera

    @classmethod
    def of(cls, truth: SemanticGrid, params: SurveyParams, rng: np.random.Generator) -> CameraScene:
        return cls(survey_camera(truth, params, rng))

    @property
    def width(self) -> int:
        return self.camera.camera.width

    @property
    def height(self) -> int:
        return self.camera.camera.height

    @property
    def intrinsics(self) -> tuple[float, float, float, float]:
        k = self.camera.camera.intrinsics
        return k.fx, k.fy, k.cx, k.cy

    @property
    def min_altitude(self) -> float:
        """Metres: it sees from above the tallest object and a cell."""
        return self.camera.world.max_height + self.camera.world.grid.resolution

    def view(
        self, x: float, y: float, z: float
    ) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], npt.NDArray[np.float32]] | None:
        """RGB, depth (metres) and probabilities of a nadir view from ``(x, y, z)``; None below
        :attr:`min_altitude` or off the finite numbers."""
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)) or z <= self.min_altitude:
            return None
        rgb, depth = self.camera.render(x, y, z)
        probs = self.camera.segmenter.segment(rgb)
        return rgb, depth.astype(np.float32), np.asarray(probs, dtype=np.float32)


class SurveySession:
    """A simulated survey one frame at a time, for a drone that really flies the pattern.

    :meth:`over` plans the coverage flight over the truth grid's rectangle; :meth:`observe`
    takes a frame wherever the drone is and fuses it; :meth:`result` collapses the map so far
    and scores it against the truth. Not thread-safe: one caller at a time.
    """

    def __init__(
        self,
        truth: SemanticGrid,
        params: SurveyParams,
        camera: SimulatedCamera,
        plan: CoveragePlan,
        vmap: VoxelMap,
        ground_z: float,
    ) -> None:
        self.truth = truth
        self.params = params
        self.camera = camera
        self.plan = plan
        self.vmap = vmap
        self.ground_z = ground_z
        self.frames = 0
        self.rays = 0

    @classmethod
    def over(cls, truth: SemanticGrid, params: SurveyParams, rng: np.random.Generator) -> SurveySession:
        res = truth.resolution
        sim = survey_camera(truth, params, rng)
        world, cam, ground = sim.world, sim.camera, sim.world.ground_z
        altitude = params.altitude(res)
        if altitude <= world.max_height + res:
            raise MappingError(
                f"the camera altitude {altitude:.2f} m does not clear the obstacles "
                f"({world.max_height:.2f} m); raise gsd or image_width"
            )
        x0, y0 = truth.origin
        w, h = truth.size_m
        plan = coverage_path(
            rectangle(x0, y0, x0 + w, y0 + h),
            cam,
            altitude=altitude,
            side_overlap=params.side_overlap,
            forward_overlap=params.forward_overlap,
            extend_edges=True,
        )
        vmap = VoxelMap(
            res,
            n_classes=len(truth.classes),
            occupancy=OccupancyParams(),
            semantics=SemanticParams(alpha=params.alpha),
        )
        return cls(truth, params, sim, plan, vmap, ground)

    @property
    def altitude(self) -> float:
        return self.plan.altitude

    def shots(self) -> FloatArray:
        """Where to take frames along the planned pattern, (N, 2)."""
        shots = frame_positions(self.plan.waypoints, self.plan.frame_spacing)
        if shots.shape[0] > self.params.max_frames:
            raise MappingError(
                f"the survey needs {shots.shape[0]} frames, more than max_frames={self.params.max_frames}; "
                "use a larger gsd or image, or less overlap"
            )
        return shots

    def observe(self, x: float, y: float) -> None:
        """A frame from ``(x, y)`` at the survey altitude, fused into the map."""
        frame = self.camera.capture(x, y, self.altitude, stamp_ns=self.frames)
        self.rays += self.vmap.integrate(frame).rays
        self.frames += 1

    def result(self) -> tuple[SemanticGrid, SurveyStats]:
        """The surveyed grid (same extent as the truth) and how good it is."""
        grid = self.truth
        extent = GridExtent.of(grid)
        surveyed = collapse(
            self.vmap,
            grid.classes,
            extent,
            params=CollapseParams(
                height_threshold=self.params.height_threshold * grid.resolution,
                ground_z=self.ground_z,
                min_task_cells=self.params.min_task_cells,
            ),
            depot=grid.depot,
            source=f"survey:{grid.source}",
        )
        acc = evaluate(grid, surveyed, observed=observed_columns(self.vmap, extent))
        cam = self.camera.camera
        stats = SurveyStats(
            frames=self.frames,
            rays=self.rays,
            voxel_blocks=self.vmap.n_blocks,
            voxel_bytes=self.vmap.nbytes,
            altitude=self.altitude,
            image_size=(cam.width, cam.height),
            path_length=self.plan.length,
            accuracy=acc,
        )
        return surveyed, stats


def simulate_survey(
    grid: SemanticGrid,
    params: SurveyParams,
    rng: np.random.Generator,
    *,
    on_frame: Callable[[int, int], None] | None = None,
) -> tuple[SemanticGrid, SurveyStats]:
    """Survey ``grid``'s world with a simulated drone and return the mapped grid and its stats.

    The drone flies a lawn-mower pattern over the grid's rectangle, taking the planned frames;
    ``on_frame(i, n)`` is called after each fused frame.
    """
    session = SurveySession.over(grid, params, rng)
    shots = session.shots()
    for i, (sx, sy) in enumerate(shots):
        session.observe(float(sx), float(sy))
        if on_frame is not None:
            on_frame(i + 1, shots.shape[0])
    return session.result()
