"""A planning session: what a mission's plans share, kept from one plan to the next.

A mission plans many times on the same map and targets; from plan to plan mostly the robots'
positions change. :class:`PlanningSession` builds, once per map, set of targets, set of
blocked areas and kinds of robot, the roadmap among the targets' inspection points with every
robot kind's edge weights and its best paths from every target to every node (a *base*);
areas blocked later, and a survey update that only adds obstacles, are applied to it where
they touch it, and a target added or removed builds a new one. A plan then joins each
robot's start to that roadmap — straight edges to the nodes it sees within the roadmap's
reach, checked against the safety distance like every other edge.

A start is a leaf of the graph: no best path between two targets runs through it (a best path
in a graph of obstacle corners bends only at corners), so the targets' paths stay as they are,
and a start's best path to a target is one of its edges and then the target's own best path
to that edge's node, backwards: no search runs from a start.
When a start sees no node at all (it stands in a pocket the roadmap does not reach), the
session says so and the caller builds the cost model in full instead.

On the team's ``normalised`` safety scale, a base with areas blocked on it (or a survey
update's new obstacles) keeps the safety weight (alpha) of the base it came from, so that a
block does not rescale every cost of the mission; a base built afresh (a target added or
removed, a map update that frees cells) normalises again on its own roadmap. (The daemon's
default scale is ``absolute``: alpha is the team's weight, whatever the base.)
"""

from __future__ import annotations

import hashlib
import math
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from .blocking import BlockedArea, block_grid, block_grid_labels
from .costs import Method, search_arc_cost, segment_risk_integrals, terrain_matters
from .grid import CellKind, FloatArray, IntArray, SemanticGrid
from .planning import CostModel, UnservedTarget, _path_key, clearance_rings, safety_normaliser
from .roadmap import (
    _STAIR_RECESS,
    NODE_CLEARANCE,
    NODE_CORNER,
    NODE_TERRAIN,
    PairPaths,
    Roadmap,
    RoadmapParams,
    _box_min,
    _check_segments,
    _components,
    _contours,
    _convex_vertices,
    _corner_stride,
    _Field,
    _jump_offset,
    _make_field,
    _optional_class,
    _outline_corners,
    _redundant,
    _refresh_field,
    _ridges,
    _ring_trace,
    _segments_hit_box,
    _tangent_at_both,
    _to_cells,
    build_roadmap,
    shortest_paths,
)
from .targets import Target, TargetKind, way_out
from .team import RobotSpec, Team
from .tree_repair import Trees, grow, repair

Point = tuple[float, float]

#: Bases kept per session (one per map, blocked areas and team kinds seen lately).
KEEP_BASES = 4


class StartNotJoined(Exception):
    """A point (a start) sees no node of the session's roadmap: build the cost model in full."""


@dataclass(frozen=True, slots=True, eq=False)
class _Kind:
    """Robots that share their best paths: a representative, its per-edge search weights and
    risk integrals, and its best paths between the targets."""

    robot: RobotSpec
    weight: FloatArray
    risk: FloatArray
    trees: Trees  # best-path trees from each target to every node
    pairs: PairPaths  # a pair's path is its first target's, both ways
    distance: FloatArray  # (T, T) along its paths
    cost: FloatArray  # (T, T) arc costs


@dataclass(frozen=True, slots=True, eq=False)
class _Base:
    grid: SemanticGrid
    field: _Field  # the grid's segment-check field at the safety distance
    roadmap: Roadmap
    kinds: Mapping[tuple[object, ...], _Kind]
    alpha: float
    safety_distance: float
    terminal_of_target: Mapping[int, int]
    unserved: tuple[UnservedTarget, ...]
    reach_cells: float | None
    optional_reach_cells: float | None  # of edges with a terrain-corner or clearance-ring end
    build_ms: float
    targets: Mapping[int, tuple[Point | None, str]]  # the targets it was built with


@dataclass(frozen=True, slots=True)
class _Key:
    """What a base depends on: the map, the areas blocked on it, the robot kinds and the
    planning parameters (``rest``: method, safety distance, safety weight and scale)."""

    digest: str
    areas: tuple[tuple[int, BlockedArea], ...]
    kinds: tuple[tuple[object, ...], ...]
    rest: tuple[object, ...]


def _serves(have: _Key, want: _Key) -> bool:
    """Whether a base built for ``have`` serves a team that wants ``want`` (on the same map and
    areas): the same planning parameters, and the robot kinds wanted among its own. Each
    kind's searches are its own, unless safety is normalised over the team's kinds (then a
    team that lost a kind weighs safety otherwise, and gets a base of its own)."""
    if have.rest != want.rest:
        return False
    method, _, weight, scale = have.rest
    own = method is Method.HOMOGENEOUS or scale != "normalised" or weight == 0
    return have.kinds == want.kinds or (own and set(want.kinds) <= set(have.kinds))


def _for_kinds(base: _Base, kinds: tuple[tuple[object, ...], ...]) -> _Base:
    """``base`` with these robot kinds' searches only: what is derived from it for a team that
    lost some kinds repairs no more than they need."""
    if len(kinds) == len(base.kinds):
        return base
    return replace(base, kinds={k: base.kinds[k] for k in kinds})


def _digest(grid: SemanticGrid) -> str:
    h = hashlib.blake2b(grid.labels.tobytes(), digest_size=16)
    h.update(repr((grid.labels.shape, grid.resolution, grid.origin, grid.classes)).encode())
    return h.hexdigest()


def _search_weight(roadmap: Roadmap, weight: FloatArray, use_terrain: bool, use_rings: bool) -> FloatArray:
    """Edges ending at terrain corners serve only robots that mind terrain, clearance rings only
    robots that fear collisions (as :func:`planners.planning.build_cost_model` searches)."""
    kinds = roadmap.node_kind[roadmap.edges]
    skip = np.zeros(len(weight), dtype=bool)
    if not use_terrain:
        skip |= (kinds == NODE_TERRAIN).any(axis=1)
    if not use_rings:
        skip |= (kinds == NODE_CLEARANCE).any(axis=1)
    if not skip.any():
        return weight
    out: FloatArray = np.where(skip, np.inf, weight)
    return out


def _kind(
    robot: RobotSpec,
    roadmap: Roadmap,
    weight: FloatArray,
    risk: FloatArray,
    trees: Trees,
    alpha: float | None,
) -> _Kind:
    """A kind's paths between the targets from its trees (``alpha`` None: distances only), each
    pair's from the tree of its first target, so that both ways are the same path."""
    terminals = roadmap.terminal_nodes
    w = np.triu(trees.cost[:, terminals], 1)
    w += w.T
    d = np.triu(trees.length[:, terminals], 1)
    d += d.T
    c = d.copy() if alpha is None else search_arc_cost(w, d, speed=robot.speed, safety_weight=alpha)
    return _assembled(robot, roadmap, weight, risk, trees, w, d, c)


def _assembled(
    robot: RobotSpec,
    roadmap: Roadmap,
    weight: FloatArray,
    risk: FloatArray,
    trees: Trees,
    w: FloatArray,
    d: FloatArray,
    c: FloatArray,
) -> _Kind:
    w.setflags(write=False)
    ro = weight.copy()
    ro.setflags(write=False)
    pairs = PairPaths(
        weight=w,
        roadmap=roadmap,
        edge_weight=ro,
        active=np.arange(roadmap.nodes.shape[0], dtype=np.intp),
        source=np.asarray(roadmap.terminal_nodes, dtype=np.intp),
        predecessors=trees.parent,
    )
    return _Kind(robot, weight, risk, trees, pairs, d, c)


def _kind_repaired(
    kind: _Kind,
    roadmap: Roadmap,
    weight: FloatArray,
    risk: FloatArray,
    trees: Trees,
    alpha: float | None,
    searched: npt.NDArray[np.bool_],
) -> _Kind:
    """:func:`_kind` on repaired ``trees``, from ``kind`` (the trees before) where the repair
    did not search again: ``searched[i, j]`` says whether row ``i`` did for target ``j``'s node,
    and pair ``i < j`` is row ``i``'s."""
    i, j = np.nonzero(np.triu(searched, 1))
    at = roadmap.terminal_nodes[j]
    w = kind.pairs.weight.copy()
    d = kind.distance.copy()
    c = kind.cost.copy()
    w[i, j] = w[j, i] = trees.cost[i, at]
    d[i, j] = d[j, i] = trees.length[i, at]
    if alpha is None:
        c[i, j] = c[j, i] = d[i, j]
    else:
        c[i, j] = c[j, i] = search_arc_cost(w[i, j], d[i, j], speed=kind.robot.speed, safety_weight=alpha)
    return _assembled(kind.robot, roadmap, weight, risk, trees, w, d, c)


class PlanningSession:
    """Cost models for a mission's plans, reusing what the previous plans built.

    Not thread-safe; one per planning worker. :meth:`cost_model` is a drop-in for
    :func:`planners.planning.build_cost_model` (HETEROGENEOUS and HOMOGENEOUS methods, the
    corner graph), with blocked areas as in :func:`planners.blocking.blocked_cost_model`.
    """

    def __init__(self, keep: int = KEEP_BASES) -> None:
        self._bases: OrderedDict[_Key, _Base] = OrderedDict()
        self._keep = keep
        self.builds = 0  # bases built from scratch
        self.updates = 0  # bases derived from another by blocking areas on it

    def cost_model(
        self,
        grid: SemanticGrid,
        team: Team,
        targets: Sequence[Target],
        *,
        method: Method = Method.HETEROGENEOUS,
        safety_distance: float,
        starts: Sequence[Point],
        blocks: Mapping[int, BlockedArea] | None = None,
    ) -> CostModel:
        """The cost model of ``team`` starting at ``starts``; raises :class:`StartNotJoined`."""
        t0 = time.perf_counter()
        blocks = dict(blocks or {})
        groups: dict[tuple[int, ...], list[int]] = {}
        for k, robot in enumerate(team.robots):
            key = tuple(sorted(i for i, a in blocks.items() if a.applies_to(robot.platform)))
            groups.setdefault(key, []).append(k)
        digest = _digest(grid)
        models: dict[tuple[int, ...], CostModel] = {}
        built = 0.0
        for key in groups:
            areas = tuple((i, blocks[i]) for i in key)
            before = self.builds + self.updates
            base = self._base(grid, digest, areas, targets, team, method, safety_distance)
            if self.builds + self.updates > before:
                built += base.build_ms
            models[key] = _with_leaves(base, grid, team, targets, method, tuple(starts))
        first = next(iter(models.values()))
        if len(models) > 1:
            distance, cost, paths = first.distance.copy(), first.cost.copy(), list(first.paths)
            for key, members in groups.items():
                for k in members:
                    distance[k], cost[k], paths[k] = (
                        models[key].distance[k],
                        models[key].cost[k],
                        models[key].paths[k],
                    )
            common = set.intersection(*({u.id for u in m.unserved} for m in models.values()))
            first = replace(
                first,
                distance=distance,
                cost=cost,
                paths=tuple(paths),
                unserved=tuple(u for u in first.unserved if u.id in common),
            )
        total = (time.perf_counter() - t0) * 1000.0
        return replace(first, timings_ms={"session_base": built, "session_starts": total - built})

    # -- bases ----------------------------------------------------------------------------

    def _base(
        self,
        grid: SemanticGrid,
        digest: str,
        areas: tuple[tuple[int, BlockedArea], ...],
        targets: Sequence[Target],
        team: Team,
        method: Method,
        safety_distance: float,
    ) -> _Base:
        """The base for these robots on this map: the last one built, if it was built with these
        targets; otherwise a new one. (A target added is a terminal of the roadmap it is built
        with: joined to a roadmap built without it, as a start is, its paths can miss the
        corners a roadmap traces near its terminals, up to many times dearer.)"""
        kinds = tuple(sorted({_path_key(r) for r in team.robots}, key=repr))
        key = _Key(digest, areas, kinds, (method, safety_distance, team.safety_weight, team.safety_scale))
        now = {t.id: (t.inspect_xy, t.kind.value) for t in targets}

        def usable(b: _Base) -> bool:
            return b.targets == now

        serving = [k for k, b in self._bases.items() if k.digest == digest and k.areas == areas
                   and _serves(k, key) and usable(b)]  # fmt: skip
        if serving:  # this team's own, or one with more robot kinds (a team that lost some)
            found = key if key in serving else serving[-1]
            self._bases.move_to_end(found)
            return self._bases[found]
        # A base with some of these areas blocked already: block the others on it, locally.
        wanted = dict(areas)
        fewer = [
            (k, b)
            for k, b in self._bases.items()
            if k.digest == digest
            and _serves(k, key)
            and set(dict(k.areas)) < set(wanted)
            and all(wanted[i] == a for i, a in k.areas)
            and usable(b)
        ]
        t0 = time.perf_counter()
        if fewer:
            k, older = max(fewer, key=lambda kb: len(kb[0].areas))
            added = [a for i, a in areas if i not in dict(k.areas)]
            base = _with_blocks(_for_kinds(older, key.kinds), added, team, method)
            self.updates += 1
        elif (updated := self._on_updated_map(grid, digest, key, usable, team, method)) is not None:
            base = updated
            self.updates += 1
        else:
            base = _build_base(
                block_grid(grid, [a for _, a in areas]), targets, team, method, safety_distance
            )
            self.builds += 1
        base = replace(base, build_ms=(time.perf_counter() - t0) * 1000.0)  # the blocked map's too
        self._bases[key] = base
        self._bases.move_to_end(key)
        while len(self._bases) > self._keep:
            self._bases.popitem(last=False)
        return base

    def _on_updated_map(
        self,
        grid: SemanticGrid,
        digest: str,
        key: _Key,
        usable: Callable[[_Base], bool],
        team: Team,
        method: Method,
    ) -> _Base | None:
        """The latest base with these areas and robots on another map, when ``grid`` only adds
        obstacles to that map (a survey update that found some): with them blocked on it as
        areas are. None otherwise."""
        older = [
            b
            for k, b in self._bases.items()
            if k.digest != digest and k.areas == key.areas and _serves(k, key)
        ]
        if not older or not usable(older[-1]):
            return None
        labelled = block_grid_labels(grid, [a for _, a in key.areas])
        cuts = _map_cuts(older[-1].grid, labelled)
        if cuts is None:
            return None
        return _with_obstacles(_for_kinds(older[-1], key.kinds), labelled, cuts, team, method)


def _with_leaves(
    base: _Base,
    grid: SemanticGrid,
    team: Team,
    targets: Sequence[Target],
    method: Method,
    starts: tuple[Point, ...],
) -> CostModel:
    """The cost model over the base's targets and the robots' starts (leaves)."""
    rm = base.roadmap
    n_base = rm.n_terminals
    safety = base.safety_distance
    # The terminal each robot starts from: the depot's own, or a leaf of its own.
    depot = next((t for t in targets if t.kind is TargetKind.DEPOT and t.id in base.terminal_of_target), None)
    start_terminals: list[int] = []
    leaves: list[Point] = []
    for s in starts:
        if depot is not None and s == depot.xy:
            start_terminals.append(base.terminal_of_target[depot.id])
            continue
        p = s
        if bool(base.grid.cells_of(s)[2]) and float(base.grid.distance_at(s)) < safety:
            safe = way_out(base.grid, s, safety)
            p = safe if safe is not None else s
        if p not in leaves:
            leaves.append(p)
        start_terminals.append(n_base + leaves.index(p))
    reach = _join_reach(base)
    joins = [_join(base, p, reach) for p in leaves]  # (a start that cannot join raises)
    n = n_base + len(leaves)
    distance = np.full((len(team.robots), n, n), np.inf)
    cost = np.full((len(team.robots), n, n), np.inf)
    paths: list[_SessionPaths] = []
    by_kind: dict[tuple[object, ...], tuple[FloatArray, FloatArray, _SessionPaths]] = {}
    for k, robot in enumerate(team.robots):
        kkey = _path_key(robot)
        if kkey not in by_kind:
            kind = base.kinds[kkey]
            d = np.full((n, n), np.inf)
            c = np.full((n, n), np.inf)
            d[:n_base, :n_base] = kind.distance
            c[:n_base, :n_base] = kind.cost
            via = None
            if leaves:  # starts are never reached, from targets or from each other
                d[n_base:, :n_base], c[n_base:, :n_base], via = _rows_from_starts(base, kind, joins, method)
            np.fill_diagonal(d, 0.0)
            np.fill_diagonal(c, 0.0)
            starts_xy = np.asarray(leaves, dtype=np.float64).reshape(-1, 2)
            by_kind[kkey] = (d, c, _SessionPaths(kind.pairs, n_base, starts_xy, via))
        d, c, sp = by_kind[kkey]
        distance[k], cost[k] = d, c
        paths.append(sp)
    nodes = np.concatenate([rm.nodes, np.asarray(leaves, dtype=np.float64).reshape(-1, 2)])
    terminal_nodes = np.concatenate(
        [rm.terminal_nodes, rm.nodes.shape[0] + np.arange(len(leaves), dtype=np.intp)]
    )
    return CostModel(
        grid=grid,
        team=team,
        method=method,
        targets=tuple(targets),
        starts=starts,
        terminal_of_target=dict(base.terminal_of_target),
        start_terminals=tuple(start_terminals),
        roadmap=replace(rm, nodes=nodes, terminal_nodes=terminal_nodes),
        paths=tuple(paths),  # type: ignore[arg-type]
        distance=distance,
        cost=cost,
        unserved=base.unserved,
        timings_ms={},
    )


def _no_point(t: Target, safety: float) -> str:
    return f"no point within reach of ({t.xy[0]:.2f}, {t.xy[1]:.2f}) keeps the safety distance {safety:.2f} m"


@dataclass(frozen=True, slots=True, eq=False)
class _Join:
    """A leaf's straight edges to the roadmap nodes it sees."""

    point: Point
    nodes: IntArray
    length: FloatArray


def _join_reach(base: _Base) -> FloatArray:
    """How far (cells) each roadmap node joins a leaf, as a fresh roadmap would join a terminal:
    less far for the nodes only some searches use, and not at all (-1) where the base's field
    leaves a node no clearance. The same for every leaf of one cost model."""
    rm = base.roadmap
    cells = rm.node_cells
    optional = _optional_class(rm.node_kind) > 0
    reach = np.where(optional, base.optional_reach_cells or np.inf, base.reach_cells or np.inf)
    out: FloatArray = np.where(_box_min(base.field, cells[:, 0], cells[:, 1]) >= 0, reach, -1.0)
    return out


def _join(base: _Base, p: Point, reach: FloatArray) -> _Join:
    """Edges from ``p`` to the nodes it sees on the base's field, within each node's ``reach``
    (:func:`_join_reach`) and at a corner only along its outline's tangent."""
    rm = base.roadmap
    grid = base.grid
    f = base.field
    pu = _to_cells(grid, np.asarray([p], dtype=np.float64))
    cells = rm.node_cells
    near = np.hypot(*(cells - pu).T)
    candidates = np.nonzero((near > 0) & (near <= reach))[0]
    if candidates.size == 0 or _box_min(f, pu[:, 0], pu[:, 1])[0] < 0:
        raise StartNotJoined(f"({p[0]:.2f}, {p[1]:.2f}) keeps no safety distance on the roadmap")
    k = candidates.size
    ends = np.concatenate([cells[candidates], pu])
    sides = np.concatenate([rm.node_sides[candidates], np.full((1, 2, 2), np.nan)])
    tangent = _tangent_at_both(ends, sides[:, 0], sides[:, 1], np.arange(k), np.full(k, k))
    candidates = candidates[tangent]
    ok = _check_segments(f, np.repeat(pu, candidates.size, axis=0), cells[candidates])
    if not ok.any():
        raise StartNotJoined(f"({p[0]:.2f}, {p[1]:.2f}) sees no node of the roadmap")
    seen = candidates[ok]
    return _Join(p, seen.astype(np.intp), near[candidates][ok] * grid.resolution)


def _join_weights(base: _Base, kind: _Kind, joins: Sequence[_Join], method: Method) -> FloatArray:
    """The kind's search weights of the leaves' edges to the roadmap, leaf after leaf."""
    rm = base.roadmap
    ends = np.concatenate([j.nodes for j in joins])
    length = np.concatenate([j.length for j in joins])
    if method is Method.HOMOGENEOUS:
        return length
    robot = kind.robot
    points = np.repeat(np.asarray([j.point for j in joins], dtype=np.float64).reshape(-1, 2),
                       [len(j.nodes) for j in joins], axis=0)  # fmt: skip
    risk = segment_risk_integrals(base.grid, [robot], points, rm.nodes[ends], base.grid.resolution)[:, 0]
    weight: FloatArray = length / robot.speed + base.alpha * risk
    kinds = rm.node_kind[ends]
    if not terrain_matters(base.grid, robot):
        weight = np.where(kinds == NODE_TERRAIN, np.inf, weight)
    if robot.collision is None:
        weight = np.where(kinds == NODE_CLEARANCE, np.inf, weight)
    return weight


def _arc_costs(kind: _Kind, base: _Base, w: FloatArray, d: FloatArray, method: Method) -> FloatArray:
    if method is Method.HOMOGENEOUS:
        return w
    return search_arc_cost(w, d, speed=kind.robot.speed, safety_weight=base.alpha)


def _rows_from_starts(
    base: _Base, kind: _Kind, joins: Sequence[_Join], method: Method
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int32]]:
    """Distances and arc costs from each start to every target, with no search: a start is a
    leaf, so its best path to a target is one of its edges to a node ``j`` the start sees and
    then the target's own best path to ``j`` (in the kind's trees, every target's best paths to
    every node), backwards. Also the node ``j`` each path joins the roadmap at (-1: none)."""
    n_base = base.roadmap.n_terminals
    weight = _join_weights(base, kind, joins, method)
    rows_d = np.full((len(joins), n_base), np.inf)
    rows_w = np.full_like(rows_d, np.inf)
    via = np.full(rows_d.shape, -1, dtype=np.int32)
    cost, length = kind.trees.cost, kind.trees.length
    rows = np.arange(n_base)
    at = 0
    for s, join in enumerate(joins):
        w = weight[at : at + len(join.nodes)]
        at += len(join.nodes)
        total = cost[:, join.nodes] + w[None, :]
        best = np.argmin(total, axis=1)
        rows_w[s] = total[rows, best]
        reached = np.isfinite(rows_w[s])
        rows_d[s] = np.where(reached, length[rows, join.nodes[best]] + join.length[best], np.inf)
        via[s] = np.where(reached, join.nodes[best], -1)
    return rows_d, _arc_costs(kind, base, rows_w, rows_d, method), via


@dataclass(frozen=True, slots=True, eq=False)
class _SessionPaths:
    """Polylines between terminals: the targets' pairs from the base's trees, and a start's by
    its edge to the roadmap node ``via`` names and the target's path to that node, backwards."""

    pairs: PairPaths  # its predecessors: the kind's trees, (targets, roadmap nodes)
    n_base: int
    starts: FloatArray  # (S, 2): the starts joined as leaves
    via: npt.NDArray[np.int32] | None  # (S, targets)

    def polyline(self, i: int, j: int) -> FloatArray:
        if j >= self.n_base:
            raise ValueError(f"terminal {j} is a start: no path leads to one")
        if i < self.n_base:  # the base holds each pair's path from its first
            return self.pairs.polyline(i, j) if i < j else self.pairs.polyline(j, i)[::-1]
        assert self.via is not None
        node = int(self.via[i - self.n_base, j])
        if node < 0:
            raise ValueError(f"terminal {j} is not reached from terminal {i}")
        rm = self.pairs.roadmap
        back = _follow(self.pairs.predecessors[j], int(rm.terminal_nodes[j]), node, rm.nodes, j, i)
        out: FloatArray = np.concatenate([self.starts[i - self.n_base][None, :], back])
        return out


def _follow(
    predecessors: npt.NDArray[np.int32], root: int, node: int, xy: FloatArray, i: int, j: int
) -> FloatArray:
    """The points from ``node`` up a search tree to its ``root`` (terminal ``i``'s; ``j`` names
    the other end, for the error)."""
    out = [node]
    for _ in range(predecessors.shape[0]):
        if node == root:
            break
        node = int(predecessors[node])
        if node < 0:
            raise ValueError(f"terminal {j} is not reached from terminal {i}")
        out.append(node)
    result: FloatArray = xy[np.asarray(out, dtype=np.intp)]
    return result


#: Collision rates fall under about 3e-4 per metre this many d_half + 8 / beta metres from an
#: obstacle: farther, a change of the distance field changes no edge's risk.
def _risk_reach(team: Team) -> float:
    return max((r.collision.d_half + 8.0 / r.collision.beta for r in team.robots if r.collision), default=0.0)


Cuts = list[tuple[int, int, npt.NDArray[np.bool_]]]  # (row, column, mask) of new obstacle cells


def _area_cuts(grid: SemanticGrid, areas: Sequence[BlockedArea]) -> tuple[SemanticGrid, Cuts]:
    """``grid``'s labels with ``areas`` blocked (:func:`planners.blocking.block_grid_labels`) and
    the cells each area turns into obstacles."""
    obstacle = np.array([c.kind is CellKind.OBSTACLE for c in grid.classes], dtype=bool)
    cuts = []
    for area in areas:
        (by, bx), box = area.cells_in_box(grid)
        h, w = box.shape
        cut = box & ~obstacle[grid.labels[by : by + h, bx : bx + w]]
        if cut.any():
            cuts.append((by, bx, cut))
    return block_grid_labels(grid, areas), cuts


def _map_cuts(old: SemanticGrid, new: SemanticGrid) -> Cuts | None:
    """The cells ``new`` (the same map's layout) turns into obstacles, grouped in connected
    pieces; None when it changes any other cell (frees one, or changes its terrain): that
    takes a full build."""
    if new.labels.shape != old.labels.shape or new.classes != old.classes:
        return None
    diff = new.labels != old.labels
    obstacle = np.array([c.kind is CellKind.OBSTACLE for c in old.classes], dtype=bool)
    if not obstacle[new.labels[diff]].all():
        return None
    cut_all = diff & ~obstacle[old.labels]
    pieces, _ = ndimage.label(cut_all, structure=np.ones((3, 3), dtype=bool))
    return [
        (rows.start, cols.start, pieces[rows, cols] == k)
        for k, (rows, cols) in enumerate(ndimage.find_objects(pieces), start=1)
    ]


def _distance_near(
    old: SemanticGrid, new: SemanticGrid, cuts: Cuts, window: float
) -> tuple[SemanticGrid, tuple[slice, slice]]:
    """``new`` (``old``'s labels with the ``cuts`` made obstacles) with ``old``'s distance field
    updated only within ``window`` metres of the cuts (the distance to the new obstacle cells,
    where it is the smaller): exact wherever the new distance is under ``window``; farther away,
    where no safety or risk can change, it keeps the old values. Also the rows and columns of
    the cells that may have changed."""
    if not cuts:
        return replace(new, distance=old.distance), (slice(0, 0), slice(0, 0))
    pad = math.ceil(window / old.resolution) + 1
    y0 = max(min(by for by, _, _ in cuts) - pad, 0)
    y1 = min(max(by + c.shape[0] for by, _, c in cuts) + pad, old.height)
    x0 = max(min(bx for _, bx, _ in cuts) - pad, 0)
    x1 = min(max(bx + c.shape[1] for _, bx, c in cuts) + pad, old.width)
    mask = np.zeros((y1 - y0, x1 - x0), dtype=bool)
    for by, bx, cut in cuts:
        mask[by - y0 : by - y0 + cut.shape[0], bx - x0 : bx - x0 + cut.shape[1]] |= cut
    local = ndimage.distance_transform_edt(~mask) * old.resolution
    distance = old.distance.copy()
    distance[y0:y1, x0:x1] = np.minimum(distance[y0:y1, x0:x1], local)
    distance.setflags(write=False)
    return replace(new, distance=distance), (slice(y0, y1), slice(x0, x1))


def _capped_field(f: _Field, grid: SemanticGrid, safety: float, cuts: Cuts) -> _Field:
    """``f`` (``grid``'s field, exact only near the cuts) with no jump beyond that reaching the
    cuts: there the distances are the old ones, which can be farther than the new obstacles,
    and a segment check jumping that far could pass over them. Each jump is capped at the
    distance to the cuts' bounding box (changed in place, for cells its largest jump reaches)."""
    if not cuts:
        return f
    res = grid.resolution
    offset = _jump_offset(safety, res)
    reach = math.ceil(float(f.jump.max()) + offset / res) + 1  # in cells
    y0 = min(by for by, _, _ in cuts)
    y1 = max(by + c.shape[0] for by, _, c in cuts) - 1
    x0 = min(bx for _, bx, _ in cuts)
    x1 = max(bx + c.shape[1] for _, bx, c in cuts) - 1
    rows = np.arange(max(y0 - reach, 0), min(y1 + reach, grid.height - 1) + 1)
    cols = np.arange(max(x0 - reach, 0), min(x1 + reach, grid.width - 1) + 1)
    dy = np.maximum(np.maximum(y0 - rows, rows - y1), 0).astype(np.float64)
    dx = np.maximum(np.maximum(x0 - cols, cols - x1), 0).astype(np.float64)
    cap = ((np.hypot(dy[:, None], dx[None, :]) * res - offset) / res).astype(np.float32)
    window = f.jump[rows[0] + 1 : rows[-1] + 2, cols[0] + 1 : cols[-1] + 2]
    np.minimum(window, np.maximum(cap, 0.0), out=window, where=window >= 0)
    return f


def _with_blocks(base: _Base, areas: Sequence[BlockedArea], team: Team, method: Method) -> _Base:
    """``base`` with more areas blocked (:func:`_with_obstacles`)."""
    labelled, cuts = _area_cuts(base.grid, areas)
    return _with_obstacles(base, labelled, cuts, team, method)


def _new_corners(
    f: _Field, window: tuple[slice, slice], terminals_u: FloatArray, known_u: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The corners of the safe cells' outline (:func:`planners.roadmap._outline_corners`, cell
    coordinates, with their neighbours along it) within ``window``, where ``f`` was made again,
    that are not among ``known_u``. The outline is traced on the window alone, beyond it
    unsafe: the corners at its edge are left out."""
    empty = np.zeros((0, 2))
    wy, wx = window
    h, w = wy.stop - wy.start, wx.stop - wx.start
    if h <= 0 or w <= 0:
        return empty, empty, empty
    jump = np.full((h + 2, w + 2), -1.0, dtype=np.float32)
    jump[1:-1, 1:-1] = f.jump[wy.start + 1 : wy.stop + 1, wx.start + 1 : wx.stop + 1]
    local = _Field(jump, jump.ravel(), w, h, int(np.count_nonzero(jump >= 0)))
    shift = np.array([wx.start, wy.start], dtype=np.float64)
    node, side_p, side_n = _outline_corners(local, terminals_u - shift, _STAIR_RECESS)
    node, side_p, side_n = node + shift, side_p + shift, side_n + shift
    ok = _inside(node, window, _EDGE_CELLS, (f.height, f.width)) & ~_among(node, known_u)
    return node[ok], side_p[ok], side_n[ok]


#: Cells from the edge of a traced window within which corners are left out (the window's own).
_EDGE_CELLS = 3


def _new_ring_corners(
    grid: SemanticGrid,
    known_u: FloatArray,
    box: tuple[slice, slice],
    safety: float,
    ring_margin: float,
    stride: int,
    tol: float,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A clearance ring's corners near the cells ``box`` (as
    :func:`planners.roadmap._obstacle_corners` traces them on the whole map: the distance
    sampled every ``stride`` cells, its iso-line ``ring_margin`` cells beyond ``safety``,
    simplified to ``tol`` cells) not within two ``tol`` of one the roadmap has (``known_u``).
    The ring is traced on a window around ``box`` alone, whose edge it takes as an obstacle's:
    the corners that edge gives lie a ring's width inside it, and are left out."""
    empty = np.zeros((0, 2))
    o = stride // 2
    width = math.ceil(safety / grid.resolution + ring_margin) + stride + _EDGE_CELLS
    wy, wx = _grown(box, 2 * width, grid.labels.shape)
    ky0, kx0 = -(-(wy.start - o) // stride), -(-(wx.start - o) // stride)  # the first samples inside
    ky1, kx1 = (wy.stop - 1 - o) // stride + 1, (wx.stop - 1 - o) // stride + 1
    if ky1 - ky0 < 2 or kx1 - kx0 < 2:
        return empty, empty, empty
    rows = slice(o + ky0 * stride, o + (ky1 - 1) * stride + 1, stride)
    cols = slice(o + kx0 * stride, o + (kx1 - 1) * stride + 1, stride)
    loops = _contours(grid.distance[rows, cols], safety + ring_margin * grid.resolution, stride, 0.0)
    node, side_p, side_n = _convex_vertices(loops, tol)
    shift = np.array([kx0 * stride, ky0 * stride], dtype=np.float64)
    node, side_p, side_n = node + shift, side_p + shift, side_n + shift
    ok = _inside(node, (wy, wx), width, grid.labels.shape)
    node, side_p, side_n = node[ok], side_p[ok], side_n[ok]
    # The ring's unchanged stretches give corners the roadmap has already (near enough: the
    # simplification of a loop depends on all of it).
    if len(node) and len(known_u):
        near = np.hypot(node[:, None, 0] - known_u[None, :, 0], node[:, None, 1] - known_u[None, :, 1])
        new = near.min(axis=1) > 2.0 * tol
        node, side_p, side_n = node[new], side_p[new], side_n[new]
    return node, side_p, side_n


def _grown(box: tuple[slice, slice], cells: int, shape: tuple[int, int]) -> tuple[slice, slice]:
    """The rows and columns ``box`` spans, ``cells`` more on every side, within a grid of
    ``shape`` (rows, columns)."""
    wy, wx = box
    return (
        slice(max(wy.start - cells, 0), min(wy.stop + cells, shape[0])),
        slice(max(wx.start - cells, 0), min(wx.stop + cells, shape[1])),
    )


def _inside(
    pts: FloatArray, window: tuple[slice, slice], edge: float, shape: tuple[int, int]
) -> npt.NDArray[np.bool_]:
    """Points (cell coordinates) farther than ``edge`` cells inside ``window``'s edges, where
    those are not the edges of the grid (of ``shape``, rows and columns)."""
    wy, wx = window
    lo_x = wx.start + edge if wx.start > 0 else -np.inf
    hi_x = wx.stop - edge if wx.stop < shape[1] else np.inf
    lo_y = wy.start + edge if wy.start > 0 else -np.inf
    hi_y = wy.stop - edge if wy.stop < shape[0] else np.inf
    x, y = pts[:, 0], pts[:, 1]
    out: npt.NDArray[np.bool_] = (x >= lo_x) & (x < hi_x) & (y >= lo_y) & (y < hi_y)
    return out


def _among(pts: FloatArray, known: FloatArray) -> npt.NDArray[np.bool_]:
    """Which points are exactly points of ``known``."""
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    known = known[((known >= lo) & (known <= hi)).all(axis=1)]
    out: npt.NDArray[np.bool_] = np.isin(pts[:, 0] + 1j * pts[:, 1], known[:, 0] + 1j * known[:, 1])
    return out


def _new_gap_points(
    grid: SemanticGrid, known_u: FloatArray, box: tuple[slice, slice], safety: float, ring: float, block: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """A clearance ring's gap points near the cells ``box`` (:func:`planners.roadmap._gap_points`:
    medial-axis cells within ``ring`` metres beyond ``safety``, one per ``block`` x ``block``
    cells, blocks as on the whole map) not among ``known_u``; any direction (NaN sides). Found
    on a window around ``box``, whose edge counts as an obstacle's: the ridges within reach of
    it are left out."""
    reach = math.ceil(ring / grid.resolution) + 2  # the cells a ridge is judged over, and one
    wy, wx = _grown(box, math.ceil((safety + ring) / grid.resolution) + 2 * reach + block, grid.labels.shape)
    y0, x0 = wy.start - wy.start % block, wx.start - wx.start % block  # blocks as the map's
    d = np.ascontiguousarray(grid.distance[y0 : wy.stop, x0 : wx.stop])
    pts = _ridges(d, grid.resolution, safety, ring / grid.resolution, block) + np.array(
        [x0, y0], dtype=np.float64
    )
    pts = pts[
        _inside(pts, (slice(y0, wy.stop), slice(x0, wx.stop)), reach, grid.labels.shape)
        & ~_among(pts, known_u)
    ]
    nan = np.full_like(pts, np.nan)
    return pts, nan, nan.copy()


def _with_obstacles(base: _Base, labelled: SemanticGrid, cuts: Cuts, team: Team, method: Method) -> _Base:
    """``base`` on ``labelled`` (its map with the ``cuts`` made obstacles), changing only what
    they touch: the edges that cross them are dropped, the edges whose risk the new obstacles
    change are weighed again, the nodes a fresh roadmap would have near them (the corners
    they give the safe outline and the clearance rings, the gaps they narrow) join the roadmap
    along their tangents, and each kind's trees are searched again only below the edges that
    changed, and wherever the new nodes and edges make a path cheaper
    (:func:`planners.tree_repair.repair`)."""
    if not cuts:  # no cell turns into an obstacle (an area on obstacles alone): nothing moves
        # (``labelled``'s own field may not know the areas: a map update's is its own map's)
        return replace(base, grid=replace(labelled, distance=base.grid.distance))
    old = base.grid
    s = base.safety_distance
    rm = base.roadmap
    res = old.resolution
    reach = _risk_reach(team)
    # The clearance rings the roadmap traces for robots that fear collisions, with the tracing
    # stride and margin of each, in cells.
    rings = clearance_rings(team, s) if method is Method.HETEROGENEOUS else ()
    params = RoadmapParams(safety_distance=s, clearance_rings=rings)
    margin = _corner_stride(old, params)[0]
    traces = [_ring_trace(old, params, margin, ring) for ring in rings]
    grid, (wy, wx) = _distance_near(old, labelled, cuts, max(s, reach) + 2.0 * res)
    f = _capped_field(_refresh_field(base.field, grid, s, wy, wx), grid, s, cuts)
    # Cells whose safety or whose risk can have changed.
    now, before = grid.distance[wy, wx], old.distance[wy, wx]
    ys, xs = np.nonzero((now != before) & ((now < max(reach, s)) | (before >= s)))
    ys, xs = ys + (wy.start or 0), xs + (wx.start or 0)
    edges = rm.edges
    p, q = rm.node_cells[edges[:, 0]], rm.node_cells[edges[:, 1]]
    if ys.size:
        near = _segments_hit_box(
            p, q, float(xs.min()) - 1, float(xs.max()) + 2, float(ys.min()) - 1, float(ys.max()) + 2
        )
    else:
        near = np.zeros(len(edges), dtype=bool)
    recheck = np.nonzero(near)[0]
    valid = np.ones(len(edges), dtype=bool)
    valid[recheck] = _check_segments(f, p[recheck], q[recheck])
    # New bend points, as a fresh roadmap traces them: the corners the new obstacles give the
    # safe cells' outline, and for each clearance ring its corners and the gaps it narrows.
    parts = [(*_new_corners(f, (wy, wx), rm.node_cells[rm.terminal_nodes], rm.node_cells), NODE_CORNER)]
    known = rm.node_cells[rm.node_kind == NODE_CLEARANCE]
    box = (
        slice(min(by for by, _, _ in cuts), max(by + c.shape[0] for by, _, c in cuts)),
        slice(min(bx for _, bx, _ in cuts), max(bx + c.shape[1] for _, bx, c in cuts)),
    )
    for ring, (ring_margin, stride) in zip(rings, traces, strict=True):  # and the clearance rings'
        corners = _new_ring_corners(grid, known, box, s, ring_margin, stride, margin)
        gaps = _new_gap_points(grid, known, box, s + margin * res, ring, 2 * stride)
        parts += [(*corners, NODE_CLEARANCE), (*gaps, NODE_CLEARANCE)]
    bend_u = np.concatenate([p[0] for p in parts])
    n_old = rm.nodes.shape[0]
    node_cells = np.concatenate([rm.node_cells, bend_u])
    nodes = np.concatenate([rm.nodes, np.asarray(grid.origin) + bend_u * res])
    node_kind = np.concatenate([rm.node_kind, *(np.full(len(p[0]), p[3], np.uint8) for p in parts)])
    clear = _box_min(f, node_cells[:, 0], node_cells[:, 1]) >= 0
    # Sides at every node for the tangent test (NaN: any direction), as a fresh roadmap has them.
    new_sides = np.stack([np.concatenate([p[1] for p in parts]), np.concatenate([p[2] for p in parts])], 1)
    sides = np.concatenate([rm.node_sides, new_sides])
    side_p, side_n = sides[:, 0], sides[:, 1]
    # Each bend point with every clear node before it within reach.
    bend = n_old + np.arange(len(bend_u), dtype=np.intp)
    dist = np.hypot(node_cells[None, :, 0] - bend_u[:, None, 0], node_cells[None, :, 1] - bend_u[:, None, 1])
    near_bend = clear[None, :] & (np.arange(len(node_cells))[None, :] < bend[:, None])
    # Edges with an end that only some robots' searches use reach less far (as the roadmap's).
    optional_class = _optional_class(node_kind)
    optional = optional_class > 0
    far = np.where(optional[bend][:, None] | optional[None, :], base.optional_reach_cells or np.inf, np.inf)
    near_bend &= (dist > 0) & (dist <= np.minimum(far, base.reach_cells or np.inf))
    k, others = np.nonzero(near_bend)
    cand = np.stack([others, bend[k]], axis=1).astype(np.intp)
    if len(cand):  # a best path bends at a corner only along a tangent of its outline
        cand = cand[_tangent_at_both(node_cells, side_p, side_n, cand[:, 0], cand[:, 1])]
    ok = (
        _check_segments(f, node_cells[cand[:, 0]], node_cells[cand[:, 1]]) if len(cand) else np.zeros(0, bool)
    )
    added = cand[ok].astype(np.intp)
    added_length = np.hypot(*(node_cells[added[:, 1]] - node_cells[added[:, 0]]).T) * res
    kept = np.nonzero(valid)[0]
    if len(added):
        # A new edge that two shorter ones through another node replace (within the roadmap's
        # prune tolerances) is left out, as a fresh roadmap leaves it out. Those two edges meet
        # its ends: the graph of the edges at the new edges' ends is enough to tell.
        at_end = np.zeros(len(nodes), dtype=bool)
        at_end[added.ravel()] = True
        local = kept[at_end[edges[kept, 0]] | at_end[edges[kept, 1]]]
        star = np.concatenate([edges[local], added])
        star_length = np.concatenate([rm.edge_length[local], added_length])
        everywhere = np.ones(len(star), dtype=bool)
        replaced = _redundant(len(nodes), star, star_length, everywhere, rm.params, optional_class)
        fresh = ~replaced[len(local) :]
        added, added_length = added[fresh], added_length[fresh]
    edges2 = np.concatenate([edges[kept], added])
    length2 = np.concatenate([rm.edge_length[kept], added_length])
    m = len(edges2)
    rm2 = replace(
        rm,
        nodes=nodes,
        node_cells=node_cells,
        node_kind=node_kind,
        edges=edges2,
        edge_length=length2,
        component=_components(len(nodes), edges2),
        grid=grid,
        candidates=edges2,
        candidate_kind=np.zeros(m, np.uint8),
        candidate_length=length2,
        candidate_valid=np.ones(m, bool),
        edge_candidate=np.arange(m, dtype=np.intp),
        candidate_redundant=np.zeros(m, bool),
        node_sides=sides,
    )
    # Edges to weigh again: those near the change among the kept ones, and the new ones.
    new_index = np.full(len(edges), -1, dtype=np.intp)
    new_index[kept] = np.arange(len(kept), dtype=np.intp)
    redo = np.nonzero(near[kept])[0].tolist() + list(range(len(kept), m))
    redo_idx = np.asarray(redo, dtype=np.intp)
    kinds: dict[tuple[object, ...], _Kind] = {}
    robots = [k.robot for k in base.kinds.values()]
    if method is Method.HOMOGENEOUS:
        lam_redo = np.zeros((len(redo_idx), len(robots)))
    else:
        a, b = nodes[edges2[redo_idx, 0]], nodes[edges2[redo_idx, 1]]
        lam_redo = segment_risk_integrals(grid, robots, a, b, res)
    for col, (key, kind) in enumerate(base.kinds.items()):
        robot = kind.robot
        lam = np.zeros(m)
        lam[: len(kept)] = kind.risk[kept]
        lam[redo_idx] = lam_redo[:, col]
        if method is Method.HOMOGENEOUS:
            weight = length2.copy()
        else:
            weight = length2 / robot.speed + base.alpha * lam
            weight = _search_weight(rm2, weight, terrain_matters(grid, robot), robot.collision is not None)
        # Edges whose weight changed (or that are new, or gone): the trees are searched again
        # below them.
        old_w = kind.weight[kept]
        changed = np.ones(m, dtype=bool)
        changed[: len(kept)] = ~np.isclose(weight[: len(kept)], old_w, rtol=0, atol=1e-12) & (
            np.isfinite(weight[: len(kept)]) | np.isfinite(old_w)
        )
        # Full rows: a start joins the targets' trees at whichever node it sees.
        trees, searched = repair(
            kind.trees, len(nodes), edges2, weight, length2, edges, new_index, changed,
            watch=rm.terminal_nodes,
        )  # fmt: skip
        alpha = None if method is Method.HOMOGENEOUS else base.alpha
        kinds[key] = _kind_repaired(kind, rm2, weight, lam, trees, alpha, searched)
    return replace(base, grid=grid, field=f, roadmap=rm2, kinds=kinds)


def _build_base(
    grid: SemanticGrid, targets: Sequence[Target], team: Team, method: Method, safety_distance: float
) -> _Base:
    unserved: list[UnservedTarget] = []
    points: list[Point] = []
    terminal_of_target: dict[int, int] = {}
    for t in targets:
        if t.inspect_xy is None:
            if t.kind is TargetKind.TASK:
                unserved.append(UnservedTarget(t.id, _no_point(t, safety_distance)))
            continue
        terminal_of_target[t.id] = len(points)
        points.append(t.inspect_xy)
    rings = clearance_rings(team, safety_distance) if method is Method.HETEROGENEOUS else ()
    params = RoadmapParams(safety_distance=safety_distance, clearance_rings=rings)
    # Every target anchors: the roadmap joins them all (robots join it at each plan).
    roadmap = build_roadmap(grid, np.asarray(points), params, anchors=range(len(points)))
    length = roadmap.edge_length
    reps: dict[tuple[object, ...], RobotSpec] = {}
    for robot in team.robots:
        reps.setdefault(_path_key(robot), robot)
    kinds: dict[tuple[object, ...], _Kind] = {}
    alpha = team.safety_weight
    if method is Method.HOMOGENEOUS:
        trees = grow(len(roadmap.nodes), roadmap.edges, length, length, roadmap.terminal_nodes)
        for key, robot in reps.items():
            kinds[key] = _kind(robot, roadmap, length, np.zeros_like(length), trees, None)
    else:
        tips = roadmap.nodes[roadmap.edges]
        robots = list(reps.values())
        lam = segment_risk_integrals(grid, robots, tips[:, 0], tips[:, 1], grid.resolution)
        if team.safety_scale == "normalised" and alpha > 0:
            shortest = shortest_paths(roadmap, _search_weight(roadmap, length, True, False))
            alpha *= safety_normaliser(shortest, lam)
        for col, (key, robot) in enumerate(reps.items()):
            weight = length / robot.speed + alpha * lam[:, col]
            search = _search_weight(
                roadmap, weight, terrain_matters(grid, robot), robot.collision is not None
            )
            trees = grow(len(roadmap.nodes), roadmap.edges, search, length, roadmap.terminal_nodes)
            kinds[key] = _kind(robot, roadmap, search, lam[:, col], trees, alpha)
    area = float(np.count_nonzero(grid.distance >= safety_distance))
    spacing = math.sqrt(area / max(int(roadmap.nodes.shape[0]), 1))
    reach = None if params.edge_reach is None else params.edge_reach * spacing
    reach_opt = None if params.optional_reach is None else params.optional_reach * spacing
    for u in roadmap.unconnected:
        tid = next((tid for tid, term in terminal_of_target.items() if term == u.terminal), None)
        if tid is not None and targets[tid].kind is TargetKind.TASK:
            unserved.append(UnservedTarget(tid, u.reason))
    return _Base(
        grid=grid,
        field=_make_field(grid, safety_distance),
        roadmap=roadmap,
        kinds=kinds,
        alpha=alpha,
        safety_distance=safety_distance,
        terminal_of_target=terminal_of_target,
        unserved=tuple(unserved),
        reach_cells=reach,
        optional_reach_cells=reach_opt,
        build_ms=0.0,  # timed by the session, the blocked map included
        targets={t.id: (t.inspect_xy, t.kind.value) for t in targets},
    )
