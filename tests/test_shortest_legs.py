"""Distance-only legs are shortest: no longer than the fine grid's shortest safe path.

Every leg of a distance-only plan is one of the cost model's pair paths, so every pair path
is checked against :mod:`planners.grid_paths`, the shortest path on the 16-connected grid of
the cells that keep the safety distance. That grid path is itself a safe path (its moves
touch only safe cells) and is at most about 2.7% longer than the shortest one, so a shortest
leg scores at most 1 against it; the tolerance only absorbs floating-point sums.
"""

from __future__ import annotations

import numpy as np
import pytest

from planners.costs import Method
from planners.grid import SemanticGrid, make_grid
from planners.grid_paths import grid_paths, swept_cells
from planners.maps import load_map
from planners.planning import CostModel, build_cost_model
from planners.targets import TargetParams, find_targets
from planners.team import Platform, RobotSpec, Team

from .conftest import CLASSES, FREE, OBSTACLE, PAPER_PARAMS, TASK, paper_map

TOLERANCE = 1e-6  # relative: rounding of summed edge lengths, nothing else
#: Pair paths sampled on each paper map: sources (seeded) times every target.
PAPER_SOURCES = 6

ROBOT = RobotSpec("ugv1", Platform.GROUND, 0.5)
TEAM = Team(robots=(ROBOT,))


def distance_only(grid: SemanticGrid, s: float) -> CostModel:
    targets = find_targets(grid, TargetParams(safety_distance=s))
    return build_cost_model(grid, TEAM, targets, method=Method.HOMOGENEOUS, safety_distance=s)


def leg_ratios(model: CostModel, sources: np.ndarray | None = None) -> np.ndarray:
    """(S, T) our pair path length over the fine grid's, for pairs both connect (NaN elsewhere)."""
    rm = model.roadmap
    pts = rm.terminals
    rows = np.arange(len(pts)) if sources is None else sources
    ref = grid_paths(model.grid, rm.params.safety_distance).lengths(pts[rows], pts)
    ours = model.distance[0][rows]
    both = np.isfinite(ref) & np.isfinite(ours) & (ref > 0)
    assert np.array_equal(np.isfinite(ref), np.isfinite(ours)), "the roadmap joins what the grid joins"
    out = np.full(ours.shape, np.nan)
    out[both] = ours[both] / ref[both]
    return out


def assert_shortest(model: CostModel, sources: np.ndarray | None = None) -> None:
    ratio = leg_ratios(model, sources)
    worst = np.nanmax(ratio)
    i, j = np.unravel_index(np.nanargmax(ratio), ratio.shape)
    pts = model.roadmap.terminals
    src = i if sources is None else sources[i]
    assert worst <= 1.0 + TOLERANCE, (
        f"the leg from {pts[src].round(3).tolist()} to {pts[j].round(3).tolist()} is "
        f"{model.distance[0][src, j]:.3f} m, {worst:.4f} times the fine grid's shortest safe path"
    )


# ----------------------------------------------------------------- generated maps


def walled(w: int, h: int) -> np.ndarray:
    lab = np.full((h, w), FREE, dtype=np.uint8)
    lab[0, :] = lab[-1, :] = lab[:, 0] = lab[:, -1] = OBSTACLE
    return lab


def grid_of(lab: np.ndarray, res: float, depot: tuple[float, float], name: str) -> SemanticGrid:
    return make_grid(lab.copy(), CLASSES, resolution=res, depot=depot, source=name)


def corridor_room(entrance_y: float = 8.0) -> SemanticGrid:
    """30 x 16 m at 0.1 m: a walled room in the east reached only through a 0.8 m wide, 4 m
    long corridor whose entrance faces the depot in the west; targets in the room, some
    close to its walls."""
    res = 0.1
    lab = walled(300, 160)
    x0, x1, y0, y1 = 180, 280, 30, 130  # the room's inner box, cells
    lab[y0 - 2 : y1 + 2, x0 - 2 : x0] = OBSTACLE
    lab[y0 - 2 : y1 + 2, x1 : x1 + 2] = OBSTACLE
    lab[y0 - 2 : y0, x0 - 2 : x1 + 2] = OBSTACLE
    lab[y1 : y1 + 2, x0 - 2 : x1 + 2] = OBSTACLE
    cy = round(entrance_y / res)
    lab[cy - 6 : cy + 6, 140:180] = OBSTACLE  # corridor walls, 0.2 m thick ...
    lab[cy - 4 : cy + 4, 140:182] = FREE  # ... around a 0.8 m passage through the room's wall
    for x, y in ((22.0, 12.5), (27.6, 3.4), (18.4, 10.0), (25.0, 6.0), (18.45, 3.45), (10.0, 3.0)):
        lab[round(y / res), round(x / res)] = TASK
    return grid_of(lab, res, (2.0, 12.0), "corridor_room")


def rooms_with_one_door(seed: int) -> SemanticGrid:
    """14 x 9 m at 0.05 m: two rows of four 3 x 3.5 m rooms either side of a 1.2 m hall, each
    room entered by one door (0.7 to 1.2 m, anywhere along its hall wall) and holding a
    target, about half of them close to a wall."""
    rng = np.random.default_rng(seed)
    res = 0.05
    lab = walled(280, 180)
    room_w, room_h, wall = 60, 70, 2
    hall = (80, 104)  # the hall's rows, between the two rows of rooms
    lab[hall[0] - wall : hall[0], 20:260] = OBSTACLE
    lab[hall[1] : hall[1] + wall, 20:260] = OBSTACLE
    for k in range(5):
        x = 20 + k * room_w
        lab[hall[0] - room_h : hall[0], x : x + wall] = OBSTACLE
        lab[hall[1] : hall[1] + room_h, x : x + wall] = OBSTACLE
    lab[hall[0] - room_h - wall : hall[0] - room_h, 20:262] = OBSTACLE
    lab[hall[1] + room_h : hall[1] + room_h + wall, 20:262] = OBSTACLE
    for k in range(4):
        x = 20 + k * room_w + wall
        for south in (True, False):
            door = int(rng.integers(14, 25))
            at = x + int(rng.integers(2, room_w - wall - door - 2))
            rows = slice(hall[0] - wall, hall[0]) if south else slice(hall[1], hall[1] + wall)
            lab[rows, at : at + door] = FREE
            y0 = hall[0] - room_h if south else hall[1] + wall
            near_wall = rng.random() < 0.5
            tx = x + (8 if near_wall else int(rng.integers(12, room_w - 14)))
            ty = y0 + int(rng.integers(12, room_h - 14))
            lab[ty, tx] = TASK
    return grid_of(lab, res, (0.5, 4.6), f"rooms_{seed}")


def targets_near_walls(seed: int) -> SemanticGrid:
    """10 x 8 m at 0.05 m: random walls and pillars, targets just beyond the safety distance."""
    rng = np.random.default_rng(seed)
    res = 0.05
    lab = walled(200, 160)
    for _ in range(10):
        x, y = int(rng.integers(10, 180)), int(rng.integers(10, 140))
        if rng.random() < 0.5:
            lab[y : y + 3, x : x + int(rng.integers(20, 80))] = OBSTACLE
        else:
            r = int(rng.integers(3, 10))
            yy, xx = np.ogrid[:160, :200]
            lab[(yy - y) ** 2 + (xx - x) ** 2 <= r * r] = OBSTACLE
    d = grid_of(lab, res, (0.5, 0.5), f"near_walls_{seed}").distance
    iy, ix = np.nonzero((d >= 0.3 + res) & (d <= 0.3 + 3 * res))
    pick = rng.choice(iy.size, 12, replace=False)
    lab[iy[pick], ix[pick]] = TASK
    return grid_of(lab, res, (0.5, 0.5), f"near_walls_{seed}")


def test_grid_moves_touch_the_cells_their_segment_crosses() -> None:
    assert set(swept_cells(1, 0)) == {(0, 0), (1, 0)}
    assert set(swept_cells(1, 1)) == {(0, 0), (1, 0), (0, 1), (1, 1)}
    assert set(swept_cells(2, 1)) == {(0, 0), (1, 0), (1, 1), (2, 1)}
    assert set(swept_cells(1, -2)) == {(0, 0), (0, -1), (1, -1), (1, -2)}


def test_grid_reference_is_exact_in_open_space_along_grid_directions() -> None:
    grid = grid_of(walled(100, 60), 0.1, (1.0, 1.0), "open")
    ref = grid_paths(grid, 0.3).lengths([[1.05, 1.05]], [[8.05, 1.05], [5.05, 5.05], [5.05, 3.05]])
    assert ref[0] == pytest.approx([7.0, 4.0 * np.sqrt(2.0), 2.0 * np.sqrt(5.0)])


def test_legs_through_a_narrow_corridor_are_shortest() -> None:
    assert_shortest(distance_only(corridor_room(), 0.3))


@pytest.mark.parametrize("entrance_y", [4.5, 11.5])
def test_legs_through_an_offset_corridor_are_shortest(entrance_y: float) -> None:
    assert_shortest(distance_only(corridor_room(entrance_y), 0.3))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_legs_between_rooms_with_one_door_are_shortest(seed: int) -> None:
    assert_shortest(distance_only(rooms_with_one_door(seed), 0.3))


@pytest.mark.parametrize("seed", range(6))
def test_legs_to_targets_close_to_walls_are_shortest(seed: int) -> None:
    assert_shortest(distance_only(targets_near_walls(seed), 0.3))


# ----------------------------------------------------------------- paper maps


@pytest.mark.paper
@pytest.mark.parametrize("name", sorted(PAPER_PARAMS))
def test_legs_on_the_paper_maps_are_shortest(name: str) -> None:
    res, s = PAPER_PARAMS[name]
    grid = load_map(paper_map(name), resolution=res)
    model = distance_only(grid, s)
    rng = np.random.default_rng(13)
    n = model.roadmap.n_terminals
    assert_shortest(model, rng.choice(n, min(PAPER_SOURCES, n), replace=False))
