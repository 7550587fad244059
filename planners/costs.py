"""Per-robot risk rates, route metrics and the heterogeneous cost matrices.

For robot k, a path p costs ``d(p) / v_k + alpha * (1 - exp(-integral over p of lambda_k ds))``
with ``lambda_k = lambda_trav,k(terrain class) + lambda_coll,k(distance to obstacle)`` and
``lambda_coll(d) = 1 / (1 + exp(beta * (d - d_half)))``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt
from scipy.special import expit

from . import compiled_paths
from .geometry import sample_segments
from .grid import SemanticGrid
from .team import RobotSpec

FloatArray = npt.NDArray[np.float64]


class Method(StrEnum):
    """``het``: traversal-aware per-robot costs; ``hom``: distance only, all robots alike."""

    HETEROGENEOUS = "het"
    HOMOGENEOUS = "hom"


def terrain_rates(grid: SemanticGrid, robot: RobotSpec) -> FloatArray:
    """Accidents per metre for ``robot`` on each of the grid's classes, by class index."""
    return np.array([robot.terrain_rate(c.name) for c in grid.classes], dtype=np.float64)


def rates_at(grid: SemanticGrid, robot: RobotSpec, points: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Traversability and collision accident rates (per metre) at each point.

    Off the map, the terrain rate is the robot's default and the clearance is zero.
    """
    labels = grid.labels_at(points)
    by_class = np.append(terrain_rates(grid, robot), robot.terrain_rate("default"))
    terrain = by_class[labels]  # label -1 (off the map) picks the appended default
    if robot.collision is None:
        collision = np.zeros(len(points))
    else:
        c = robot.collision
        collision = expit(-c.beta * (grid.distance_at(points) - c.d_half))
    return terrain, collision


def terrain_matters(grid: SemanticGrid, robot: RobotSpec) -> bool:
    """Whether ``robot``'s terrain rate differs between the grid's classes (or off the map)."""
    rates = np.append(terrain_rates(grid, robot), robot.terrain_rate("default"))
    return bool(np.ptp(rates) > 0)


def edge_risk_integrals(
    grid: SemanticGrid,
    robots: Sequence[RobotSpec],
    points: FloatArray,
    edge_of_point: npt.NDArray[np.intp],
    ds: FloatArray,
    n_edges: int,
) -> FloatArray:
    """(E, K): for each edge and robot, the integral of ``lambda_trav + lambda_coll`` along it.

    ``points``, ``edge_of_point`` and ``ds`` are midpoint-rule samples of the edges (as from
    ``planners.roadmap.sample_edges``); each sample's cell is looked up once for all robots,
    and the rates are those of :func:`rates_at`.
    """
    ix, iy, inside = grid.cells_of(points)
    flat = iy * grid.width + ix
    everywhere = bool(inside.all())
    labels = grid.labels.ravel()[flat].astype(np.intp)
    if not everywhere:
        labels[~inside] = -1
    dist: FloatArray | None = None
    out = np.zeros((n_edges, len(robots)), dtype=np.float64)
    for k, robot in enumerate(robots):
        by_class = np.append(terrain_rates(grid, robot), robot.terrain_rate("default"))
        lam = by_class[labels] if np.ptp(by_class) > 0 else np.full(labels.size, by_class[0])
        if robot.collision is not None:
            if dist is None:
                dist = grid.distance.ravel()[flat]
                if not everywhere:
                    dist[~inside] = 0.0
            c = robot.collision
            lam = lam + expit(-c.beta * (dist - c.d_half))
        out[:, k] = np.bincount(edge_of_point, lam * ds, minlength=n_edges)
    return out


def rate_map(grid: SemanticGrid, robot: RobotSpec) -> FloatArray:
    """(H * W + 1,) ``lambda_trav + lambda_coll`` of ``robot`` in each cell (row-major), and
    off the map last: the rates of :func:`rates_at`, cell by cell."""
    by_class = np.append(terrain_rates(grid, robot), robot.terrain_rate("default"))
    out = np.empty(grid.height * grid.width + 1, dtype=np.float64)
    if np.ptp(by_class[:-1]) > 0:
        out[:-1] = by_class[grid.labels.ravel()]
    else:
        out[:-1] = by_class[0]
    out[-1] = by_class[-1]
    if robot.collision is not None:
        c = robot.collision
        out[:-1] += expit(-c.beta * (grid.distance.ravel() - c.d_half))
        out[-1] += expit(c.beta * c.d_half)
    return out


def segment_risk_integrals(
    grid: SemanticGrid, robots: Sequence[RobotSpec], a: FloatArray, b: FloatArray, step: float
) -> FloatArray:
    """(E, K): for each segment ``a[e] -> b[e]`` (world xy) and robot, the integral of
    ``lambda_trav + lambda_coll`` along it by the midpoint rule over equal pieces no longer
    than ``step`` (the pieces of :func:`planners.geometry.sample_segments`), with each piece's
    rate that of its cell in :func:`rate_map` (computed in the sampled cells only, compiled:
    :func:`planners.compiled_paths.risk_integrals`)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 2)
    if not compiled_paths.COMPILED:
        return _segment_risk_integrals_numpy(grid, robots, a, b, step)
    k = len(robots)
    n_classes = len(grid.classes)
    class_rate = np.empty((k, 256), dtype=np.float64)
    off_rate = np.empty(k, dtype=np.float64)
    beta = np.full(k, np.nan)
    d_half = np.zeros(k)
    for j, robot in enumerate(robots):
        by_class = np.append(terrain_rates(grid, robot), robot.terrain_rate("default"))
        class_rate[j] = by_class[-1]  # a label past the classes reads the default, as rate_map's does
        class_rate[j, :n_classes] = by_class[:-1] if np.ptp(by_class[:-1]) > 0 else by_class[0]
        off_rate[j] = by_class[-1]
        if robot.collision is not None:
            c = robot.collision
            beta[j] = c.beta
            d_half[j] = c.d_half
            off_rate[j] += expit(c.beta * c.d_half)
    return compiled_paths.risk_integrals(
        a,
        b,
        float(step),
        origin=(float(grid.origin[0]), float(grid.origin[1])),
        resolution=float(grid.resolution),
        labels=grid.labels,
        distance=grid.distance,
        class_rate=class_rate,
        off_rate=off_rate,
        beta=beta,
        d_half=d_half,
    )


def _segment_risk_integrals_numpy(
    grid: SemanticGrid, robots: Sequence[RobotSpec], a: FloatArray, b: FloatArray, step: float
) -> FloatArray:
    """:func:`segment_risk_integrals` without the kernel: each piece's cell read from per-cell
    rate maps (:func:`rate_map`)."""
    res = grid.resolution
    origin = np.asarray(grid.origin, dtype=np.float64)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    pieces = np.where(length > 0, np.ceil(length / step), 0).astype(np.intp)
    some = np.nonzero(pieces)[0]
    out = np.zeros((a.shape[0], len(robots)), dtype=np.float64)
    if some.size == 0:
        return out
    cnt = pieces[some]
    starts = np.cumsum(cnt) - cnt
    total = int(cnt.sum())
    k = np.arange(total, dtype=np.float64) - np.repeat(starts, cnt)
    frac = (k + 0.5) / np.repeat(cnt, cnt)
    # The pieces' midpoints in world coordinates first, as sample_segments and cells_of
    # compute them, so that a midpoint on a cell boundary falls in the same cell.
    x = np.repeat(a[some, 0], cnt) + frac * np.repeat(d[some, 0], cnt)
    y = np.repeat(a[some, 1], cnt) + frac * np.repeat(d[some, 1], cnt)
    ix = np.floor((x - origin[0]) / res).astype(np.intp)
    iy = np.floor((y - origin[1]) / res).astype(np.intp)
    inside = (ix >= 0) & (ix < grid.width) & (iy >= 0) & (iy < grid.height)
    flat = np.where(inside, iy * grid.width + ix, grid.height * grid.width)
    ds = length[some] / cnt
    for j, robot in enumerate(robots):
        lam = rate_map(grid, robot)[flat]
        out[some, j] = np.add.reduceat(lam, starts) * ds
    return out


@dataclass(frozen=True, slots=True)
class RouteMetrics:
    """What a route costs in the evaluation's terms; risks are accident probabilities."""

    distance_m: float
    time_s: float
    traversability_risk: float
    collision_risk: float

    @staticmethod
    def worst(metrics: list[RouteMetrics]) -> RouteMetrics:
        """Each figure's worst value over a team (zeros for an empty team)."""
        if not metrics:
            return RouteMetrics(0.0, 0.0, 0.0, 0.0)
        return RouteMetrics(
            distance_m=max(m.distance_m for m in metrics),
            time_s=max(m.time_s for m in metrics),
            traversability_risk=max(m.traversability_risk for m in metrics),
            collision_risk=max(m.collision_risk for m in metrics),
        )


def route_metrics(grid: SemanticGrid, robot: RobotSpec, path: npt.ArrayLike) -> RouteMetrics:
    """Distance, time and accident probabilities of ``robot`` following the polyline ``path``.

    Rates are integrated by the midpoint rule at steps no longer than the grid resolution;
    the same function scores plans of every method.
    """
    p = np.asarray(path, dtype=np.float64).reshape(-1, 2)
    if len(p) < 2:
        return RouteMetrics(0.0, 0.0, 0.0, 0.0)
    points, _, ds = sample_segments(p[:-1], p[1:], grid.resolution)
    terrain, collision = rates_at(grid, robot, points)
    distance = float(ds.sum())
    return RouteMetrics(
        distance_m=distance,
        time_s=distance / robot.speed,
        traversability_risk=float(-np.expm1(-(terrain * ds).sum())),
        collision_risk=float(-np.expm1(-(collision * ds).sum())),
    )


def safety_cost(risk_integral: npt.ArrayLike) -> FloatArray:
    """Accident probability ``1 - exp(-integral)`` of a path whose rates integrate to ``risk_integral``."""
    return np.asarray(-np.expm1(-np.asarray(risk_integral, dtype=np.float64)), dtype=np.float64)


def arc_cost(
    distance: npt.ArrayLike, risk_integral: npt.ArrayLike, *, speed: float, safety_weight: float
) -> FloatArray:
    """Time plus weighted safety cost: ``d / v + alpha * (1 - exp(-integral))``."""
    d = np.asarray(distance, dtype=np.float64)
    return np.asarray(d / speed + safety_weight * safety_cost(risk_integral), dtype=np.float64)


def search_arc_cost(
    weight: npt.ArrayLike, distance: npt.ArrayLike, *, speed: float, safety_weight: float
) -> FloatArray:
    """Arc costs of best paths found on edge weights ``d / v + alpha * risk integral``: the risk
    integral is what the path's summed ``weight`` holds beyond its travel time (so the search's
    own sums give it); ``inf`` where ``distance`` is (no path)."""
    w = np.asarray(weight, dtype=np.float64)
    d = np.asarray(distance, dtype=np.float64)
    reached = np.isfinite(d)
    risk = np.full_like(d, np.inf)
    if safety_weight > 0:
        risk[reached] = np.maximum((w[reached] - d[reached] / speed) / safety_weight, 0.0)
    else:
        risk[reached] = 0.0
    return arc_cost(d, risk, speed=speed, safety_weight=safety_weight)
