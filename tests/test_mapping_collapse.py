"""Collapsing voxel columns to a semantic grid, writing it as a map, and coverage paths."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from planners.grid import CellKind
from planners.mapping.collapse import CollapseParams, GridExtent, collapse
from planners.mapping.coverage import coverage_path, frame_positions, rectangle
from planners.mapping.errors import MappingError
from planners.mapping.frames import PinholeCamera
from planners.mapping.voxels import VoxelMap
from planners.maps import load_map, save_map

from .conftest import CLASSES, FREE, OBSTACLE, ROUGH, TASK

RES = 0.1
EXTENT = GridExtent((0.0, 0.0), 6, 2)


def observe(m: VoxelMap, ix: int, iy: int, z: float, cls: int, times: int = 3) -> None:
    """A return from straight above at height ``z`` in column (ix, iy), labelled ``cls``."""
    x, y = (ix + 0.5) * RES, (iy + 0.5) * RES
    onehot = np.eye(len(CLASSES))[[cls]]
    for _ in range(times):
        m.integrate_points([x, y, 3.05], [[x, y, z]], values=onehot)


@pytest.fixture
def columns() -> VoxelMap:
    """Six columns in a row (iy = 0), and one on the second row."""
    m = VoxelMap(RES, n_classes=len(CLASSES))
    observe(m, 0, 0, 0.95, FREE)  # something tall, even if the segmenter says free: obstacle
    observe(m, 0, 0, 0.05, FREE)
    observe(m, 1, 0, 0.25, TASK)  # a task object standing on rough ground: task
    observe(m, 1, 0, 0.05, ROUGH)
    observe(m, 2, 0, 0.15, ROUGH)  # rough beats free
    observe(m, 2, 0, 0.05, FREE)
    observe(m, 3, 0, 0.05, FREE)  # free ground
    # column 4: never seen: unknown, an obstacle to the planner
    observe(m, 5, 0, 0.05, OBSTACLE)  # a low thing called an obstacle
    observe(m, 3, 1, 0.05, TASK, times=1)  # one weak task observation: not evidence enough
    return m


def test_columns_collapse_by_precedence(columns: VoxelMap) -> None:
    grid = collapse(columns, CLASSES, EXTENT, params=CollapseParams(height_threshold=0.5))
    assert grid.labels[0].tolist() == [OBSTACLE, TASK, ROUGH, FREE, OBSTACLE, OBSTACLE]
    assert grid.labels[1, 3] == FREE
    assert grid.distance[0, 3] == pytest.approx(RES)  # the distance field is there
    low = collapse(columns, CLASSES, EXTENT, params=CollapseParams(height_threshold=1.5))
    assert low.labels[0, 0] == FREE


def test_small_task_groups_fall_back_to_the_next_class(columns: VoxelMap) -> None:
    grid = collapse(columns, CLASSES, EXTENT, params=CollapseParams(min_task_cells=2))
    assert grid.labels[0, 1] == ROUGH


def test_extent_around_the_occupied_voxels(columns: VoxelMap) -> None:
    ext = GridExtent.around(columns)
    assert (ext.origin, ext.width, ext.height) == (pytest.approx((0.0, 0.0)), 6, 2)
    with pytest.raises(MappingError, match="no occupied voxel"):
        GridExtent.around(VoxelMap(RES, n_classes=4))


def test_collapse_needs_matching_classes(columns: VoxelMap) -> None:
    with pytest.raises(MappingError, match="4 classes, the class table 3"):
        collapse(columns, CLASSES[:3], EXTENT)
    with pytest.raises(MappingError, match="origin"):
        collapse(columns, CLASSES, GridExtent((0.05, 0.0), 2, 2))


def test_collapsed_grid_round_trips_through_the_map_format(columns: VoxelMap, tmp_path: Path) -> None:
    grid = collapse(columns, CLASSES, GridExtent((-0.2, -0.1), 9, 4), depot=(0.35, 0.05))
    path = save_map(grid, tmp_path / "out")
    back = load_map(path)
    assert np.array_equal(back.labels, grid.labels)
    assert back.classes == grid.classes
    assert back.origin == pytest.approx(grid.origin) and back.resolution == pytest.approx(RES)
    assert back.depot == pytest.approx((0.35, 0.05))
    assert np.allclose(back.distance, grid.distance)


CAMERA = PinholeCamera.from_fov(80, 60, 60.0)


def test_lawn_mower_spacing_follows_the_footprint_and_overlap() -> None:
    plan = coverage_path(rectangle(0, 0, 20, 10), CAMERA, altitude=5.0, side_overlap=0.5, forward_overlap=0.6)
    across, along = CAMERA.footprint(5.0)
    assert across == pytest.approx(2 * 5.0 * np.tan(np.radians(30)))
    assert plan.line_spacing <= along * 0.5 + 1e-9
    wp = np.asarray(plan.waypoints)
    ys = np.unique(wp[:, 1])
    assert np.diff(ys) == pytest.approx(np.full(ys.size - 1, plan.line_spacing))
    assert ys[0] - along / 2 <= 1e-9 and ys[-1] + along / 2 >= 10 - 1e-9  # every row is covered
    assert (wp[:, 0] >= 0).all() and (wp[:, 0] <= 20).all()
    # Boustrophedon: consecutive lines run in opposite directions.
    assert wp[0, 0] < wp[1, 0] and wp[2, 0] > wp[3, 0]
    shots = frame_positions(plan.waypoints, plan.frame_spacing)
    steps = np.linalg.norm(np.diff(shots, axis=0), axis=1)
    assert steps.max() <= plan.frame_spacing + 1e-9
    assert plan.frame_spacing == pytest.approx(across * 0.4)


def test_convex_polygon_lines_are_clipped_to_it() -> None:
    tri = ((0.0, 0.0), (20.0, 0.0), (10.0, 10.0))
    wp = np.asarray(coverage_path(tri, CAMERA, altitude=3.0).waypoints)
    y = wp[:, 1]
    half_width = 10.0 * (1.0 - y / 10.0)  # the triangle's half-width at height y
    assert np.abs(wp[:, 0] - 10.0) == pytest.approx(half_width, abs=1e-9)


def test_coverage_rejects_bad_polygons() -> None:
    with pytest.raises(MappingError, match="convex"):
        coverage_path(((0, 0), (4, 0), (1, 1), (0, 4)), CAMERA, altitude=3.0)
    with pytest.raises(MappingError, match="no area"):
        coverage_path(((0, 0), (1, 1), (2, 2)), CAMERA, altitude=3.0)
    with pytest.raises(MappingError, match="side_overlap"):
        coverage_path(rectangle(0, 0, 1, 1), CAMERA, altitude=3.0, side_overlap=1.0)


def test_kinds_are_kept_in_the_written_class_table(tmp_path: Path) -> None:
    m = VoxelMap(RES, n_classes=4)
    observe(m, 0, 0, 0.05, TASK)
    grid = collapse(m, CLASSES, GridExtent((0.0, 0.0), 1, 1))
    assert grid.kind_mask(CellKind.TASK).all()
    assert load_map(save_map(grid, tmp_path)).kind_mask(CellKind.TASK).all()


def test_ground_seen_without_confidence_is_never_an_obstacle_speck() -> None:
    """Flat ground seen leaning to obstacle, short of the confidence, collapses to the ground
    class: only geometry (a return above the threshold) or a confident label makes an obstacle."""
    classes = (CLASSES[OBSTACLE], CLASSES[FREE], CLASSES[ROUGH], CLASSES[TASK])  # obstacle first
    m = VoxelMap(RES, n_classes=len(classes))
    x, y = 0.5 * RES, 0.5 * RES
    unsure = [[0.55, 0.45, 0.0, 0.0]]  # one view: obstacle rather than free, but unsure
    m.integrate_points([x, y, 3.05], [[x, y, 0.05]], values=np.array(unsure))
    for _ in range(4):  # confidently an obstacle lying on the ground
        m.integrate_points([x + RES, y, 3.05], [[x + RES, y, 0.05]], values=np.eye(len(classes))[[0]])
    grid = collapse(m, classes, GridExtent((0.0, 0.0), 2, 1), params=CollapseParams(height_threshold=0.5))
    assert grid.labels[0].tolist() == [1, 0]  # free, obstacle
