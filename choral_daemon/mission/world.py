"""The mission's world: the map it plans on and the targets found on it."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from planners.grid import SemanticGrid
from planners.maps import load_map
from planners.scenarios import scenario
from planners.targets import Target, TargetKind, TargetParams, find_targets, inspection_point

from .events import TargetSpec
from .spec import MissionSpec
from .state import TargetState


@dataclass(frozen=True, slots=True)
class World:
    """The mission's map and targets (ids equal positions in ``targets``)."""

    grid: SemanticGrid
    targets: tuple[Target, ...]


def load_grid(spec: MissionSpec) -> SemanticGrid:
    """The mission's map file or built-in scenario."""
    if spec.scenario is not None:
        return scenario(spec.scenario).grid
    assert spec.map is not None
    return load_map(spec.map, resolution=spec.resolution)


def load_world(spec: MissionSpec) -> World:
    """The mission's map as given, and its targets."""
    return world_on(load_grid(spec), spec)


def world_on(grid: SemanticGrid, spec: MissionSpec) -> World:
    """The targets the mission finds on ``grid``, and the operator's extra ones."""
    params = TargetParams(
        safety_distance=spec.safety_distance,
        eps=spec.eps,
        min_samples=spec.min_samples,
        standoff=spec.standoff,
    )
    targets = list(find_targets(grid, params))
    for x, y in spec.extra_targets:
        targets.append(new_target(grid, spec, len(targets), (x, y)))
    return World(grid, tuple(targets))


def new_target(grid: SemanticGrid, spec: MissionSpec, tid: int, xy: tuple[float, float]) -> Target:
    point = inspection_point(
        grid, xy, standoff=spec.standoff, safety_distance=spec.safety_distance, search_radius=2.0
    )
    return Target(id=tid, xy=xy, inspect_xy=point, kind=TargetKind.TASK)


def target_specs(world: World) -> tuple[TargetSpec, ...]:
    """The world's targets as the journal keeps them."""
    return tuple(TargetSpec(t.id, t.xy, t.inspect_xy, t.kind.value) for t in world.targets)


def world_of(grid: SemanticGrid, targets: Mapping[int, TargetState]) -> World:
    """The world the mission's journal describes: its map and every target it knows, by id."""
    return World(
        grid,
        tuple(Target(t.id, t.xy, t.inspect_xy, TargetKind(t.kind)) for _, t in sorted(targets.items())),
    )
