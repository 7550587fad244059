"""A planning session: what a mission's plans share, kept from one plan to the next.

A mission plans many times on the same map and targets; from plan to plan mostly the robots'
positions change. :class:`PlanningSession` builds, once per map, set of targets, set of
blocked areas and kinds of robot, the roadmap among the targets' inspection points with every
robot kind's edge weights and its best paths between every pair of targets (a *base*). A plan
then joins each robot's start to that roadmap — straight edges to the nodes it sees within
the roadmap's reach, checked against the safety distance like every other edge — and searches
from the starts alone.

A start is a leaf of the graph: no best path between two targets runs through it (a best path
in a graph of obstacle corners bends only at corners), so the targets' paths stay as they are.
When a start sees no node at all (it stands in a pocket the roadmap does not reach), the
session says so and the caller builds the cost model in full instead.
"""

from __future__ import annotations

import hashlib
import math
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
from scipy import sparse
from scipy.sparse import csgraph

from .blocking import BlockedArea, block_grid
from .costs import Method, edge_risk_integrals, safety_cost, search_arc_cost, terrain_matters
from .geometry import sample_segments
from .grid import FloatArray, IntArray, SemanticGrid
from .planning import CostModel, UnservedTarget, _path_key, clearance_rings
from .roadmap import (
    NODE_CLEARANCE,
    NODE_TERRAIN,
    PairPaths,
    Roadmap,
    RoadmapParams,
    _box_min,
    _check_segments,
    _make_field,
    _to_cells,
    build_roadmap,
    sample_edges,
    shortest_paths,
)
from .targets import Target, TargetKind, inspection_point
from .team import RobotSpec, Team

Point = tuple[float, float]

#: Bases kept per session (one per map, blocked areas and team kinds seen lately).
KEEP_BASES = 4
#: Targets added since a base was built that join it as leaves (beyond 10% of its targets,
#: whichever is more, the base is built again with them).
MAX_LEAF_TARGETS = 16


class StartNotJoined(Exception):
    """A start sees no node of the session's roadmap: build the cost model in full."""


@dataclass(frozen=True, slots=True, eq=False)
class _Kind:
    """Robots that share their best paths: a representative, its per-edge search weights and
    risk integrals, and its best paths between the targets."""

    robot: RobotSpec
    weight: FloatArray
    risk: FloatArray
    pairs: PairPaths
    distance: FloatArray  # (T, T) along its paths
    cost: FloatArray  # (T, T) arc costs
    graph: sparse.csr_array  # the roadmap with this kind's finite weights, symmetric


@dataclass(frozen=True, slots=True, eq=False)
class _Base:
    grid: SemanticGrid
    roadmap: Roadmap
    kinds: Mapping[tuple[object, ...], _Kind]
    alpha: float
    safety_distance: float
    terminal_of_target: Mapping[int, int]
    unserved: tuple[UnservedTarget, ...]
    reach_cells: float | None
    build_ms: float
    targets: Mapping[int, tuple[Point | None, str]]  # the targets it was built with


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


def _graph(roadmap: Roadmap, weight: FloatArray) -> sparse.csr_array:
    ok = np.isfinite(weight)
    e = roadmap.edges[ok]
    n = roadmap.nodes.shape[0]
    w = weight[ok]
    return sparse.csr_array(
        (np.concatenate([w, w]), (np.concatenate([e[:, 0], e[:, 1]]), np.concatenate([e[:, 1], e[:, 0]]))),
        shape=(n, n),
    )


class PlanningSession:
    """Cost models for a mission's plans, reusing what the previous plans built.

    Not thread-safe; one per planning worker. :meth:`cost_model` is a drop-in for
    :func:`planners.planning.build_cost_model` (HETEROGENEOUS and HOMOGENEOUS methods, the
    corner graph), with blocked areas as in :func:`planners.blocking.blocked_cost_model`.
    """

    def __init__(self, keep: int = KEEP_BASES) -> None:
        self._bases: OrderedDict[tuple[object, ...], _Base] = OrderedDict()
        self._keep = keep
        self.builds = 0  # bases built (the rest of the calls reused one)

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
        import time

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
            before = self.builds
            base = self._base(grid, digest, areas, targets, team, method, safety_distance)
            if self.builds > before:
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
        """The base for these robots on this map: the last one built, if the targets it was
        built with are still there unchanged and few have been added since (they join it as
        leaves); otherwise a new one with every target."""
        kinds = tuple(sorted({_path_key(r) for r in team.robots}, key=repr))
        key = (digest, areas, kinds, method, safety_distance, team.safety_weight, team.safety_scale)
        base = self._bases.get(key)
        now = {t.id: (t.inspect_xy, t.kind.value) for t in targets}
        if base is not None:
            kept = all(now.get(i) == v for i, v in base.targets.items())
            added = len(now) - len(base.targets)
            if kept and added <= max(MAX_LEAF_TARGETS, len(base.targets) // 10):
                self._bases.move_to_end(key)
                return base
        base = _build_base(block_grid(grid, [a for _, a in areas]), targets, team, method, safety_distance)
        self.builds += 1
        self._bases[key] = base
        self._bases.move_to_end(key)
        while len(self._bases) > self._keep:
            self._bases.popitem(last=False)
        return base


def _with_leaves(
    base: _Base,
    grid: SemanticGrid,
    team: Team,
    targets: Sequence[Target],
    method: Method,
    starts: tuple[Point, ...],
) -> CostModel:
    """The cost model over the base's targets, the targets added since (leaves) and the
    robots' starts (leaves)."""
    rm = base.roadmap
    n_base = rm.n_terminals
    safety = base.safety_distance
    terminal_of_target = dict(base.terminal_of_target)
    unserved = list(base.unserved)
    leaves: list[Point] = []
    for t in targets:
        if t.id in base.targets:
            continue
        if t.inspect_xy is None:
            if t.kind is TargetKind.TASK:
                unserved.append(UnservedTarget(t.id, _no_point(t, safety)))
            continue
        terminal_of_target[t.id] = n_base + len(leaves)
        leaves.append(t.inspect_xy)
    n_targets = n_base + len(leaves)
    # The terminal each robot starts from: the depot's own, or a leaf of its own.
    depot = next((t for t in targets if t.kind is TargetKind.DEPOT and t.id in base.terminal_of_target), None)
    start_terminals: list[int] = []
    start_leaves: list[Point] = []
    for s in starts:
        if depot is not None and s == depot.xy:
            start_terminals.append(base.terminal_of_target[depot.id])
            continue
        p = s
        if bool(base.grid.cells_of(s)[2]) and float(base.grid.distance_at(s)) < safety:
            safe = inspection_point(base.grid, s, standoff=0.0, safety_distance=safety, search_radius=2.0)
            p = safe if safe is not None else s
        if p not in start_leaves:
            start_leaves.append(p)
        start_terminals.append(n_targets + start_leaves.index(p))
    leaves += start_leaves
    joins = [_join(base, p) for p in leaves]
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
            if joins:
                rows_d, rows_c, trees = _search_from_leaves(base, kind, joins, method)
                d[n_base:, :] = rows_d
                c[n_base:, :] = rows_c
                # Best paths are undirected: a target joined as a leaf is reached from the others
                # by its own paths backwards (starts are never reached).
                d[:n_targets, n_base:n_targets] = rows_d[: n_targets - n_base, :n_targets].T
                c[:n_targets, n_base:n_targets] = rows_c[: n_targets - n_base, :n_targets].T
            else:
                trees = None
            np.fill_diagonal(d, 0.0)
            np.fill_diagonal(c, 0.0)
            by_kind[kkey] = (d, c, _SessionPaths(kind.pairs, n_base, n_targets, trees))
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
        terminal_of_target=terminal_of_target,
        start_terminals=tuple(start_terminals),
        roadmap=replace(rm, nodes=nodes, terminal_nodes=terminal_nodes),
        paths=tuple(paths),  # type: ignore[arg-type]
        distance=distance,
        cost=cost,
        unserved=tuple(unserved),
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


@dataclass(frozen=True, slots=True, eq=False)
class _Tree:
    """Best paths from one leaf over a kind's graph: predecessors over nodes plus the leaf."""

    point: Point
    predecessors: npt.NDArray[np.int32]
    leaf: int  # the leaf's index in the search graph (the roadmap's node count)


def _join(base: _Base, p: Point) -> _Join:
    rm = base.roadmap
    grid = base.grid
    f = _make_field(grid, base.safety_distance)
    pu = _to_cells(grid, np.asarray([p], dtype=np.float64))
    cells = rm.node_cells
    clear = _box_min(f, cells[:, 0], cells[:, 1]) >= 0
    near = np.hypot(*(cells - pu).T)
    candidates = np.nonzero(clear & (near > 0) & (near <= (base.reach_cells or np.inf)))[0]
    if candidates.size == 0 or _box_min(f, pu[:, 0], pu[:, 1])[0] < 0:
        raise StartNotJoined(f"the start ({p[0]:.2f}, {p[1]:.2f}) keeps no safety distance on the roadmap")
    ok = _check_segments(f, np.repeat(pu, candidates.size, axis=0), cells[candidates])
    if not ok.any():
        raise StartNotJoined(f"the start ({p[0]:.2f}, {p[1]:.2f}) sees no node of the roadmap")
    seen = candidates[ok]
    return _Join(p, seen.astype(np.intp), near[candidates][ok] * grid.resolution)


@dataclass(frozen=True, slots=True, eq=False)
class _Trees:
    """Best paths from every leaf over one kind's graph (the roadmap's nodes, then the leaves)."""

    nodes: FloatArray  # (N + L, 2)
    predecessors: npt.NDArray[np.int32]  # (L, N + L)
    n_nodes: int


def _search_from_leaves(
    base: _Base, kind: _Kind, joins: Sequence[_Join], method: Method
) -> tuple[FloatArray, FloatArray, _Trees]:
    """Distances and arc costs from each leaf to every terminal (base targets, then leaves), and
    the leaves' search trees. The search graph holds every leaf with its edges."""
    rm = base.roadmap
    n = rm.nodes.shape[0]
    n_leaves = len(joins)
    robot = kind.robot
    rows, cols, weights = [], [], []
    for u, join in enumerate(joins):
        if method is Method.HOMOGENEOUS:
            w = join.length
        else:
            a = np.repeat(np.asarray([join.point]), len(join.nodes), axis=0)
            pts, seg, ds = sample_segments(a, rm.nodes[join.nodes], base.grid.resolution)
            risk = edge_risk_integrals(base.grid, [robot], pts, seg, ds, len(join.nodes))[:, 0]
            w = join.length / robot.speed + base.alpha * risk
            kinds = rm.node_kind[join.nodes]
            if not terrain_matters(base.grid, robot):
                w = np.where(kinds == NODE_TERRAIN, np.inf, w)
            if robot.collision is None:
                w = np.where(kinds == NODE_CLEARANCE, np.inf, w)
        ok = np.isfinite(w)
        leaf = np.full(int(ok.sum()), n + u)
        rows += [join.nodes[ok], leaf]
        cols += [leaf, join.nodes[ok]]
        weights += [w[ok], w[ok]]
    size = n + n_leaves
    g = kind.graph
    coo = g.tocoo()
    graph = sparse.csr_array(
        (
            np.concatenate([coo.data, *weights]),
            (np.concatenate([coo.row, *rows]), np.concatenate([coo.col, *cols])),
        ),
        shape=(size, size),
    )
    dist, pred = csgraph.dijkstra(graph, directed=True, indices=np.arange(n, size), return_predecessors=True)
    dist = np.asarray(dist, dtype=np.float64).reshape(n_leaves, size)
    pred = np.asarray(pred, dtype=np.int32).reshape(n_leaves, size)
    xy = np.concatenate([rm.nodes, np.asarray([j.point for j in joins], dtype=np.float64)])
    length = _tree_lengths(pred, dist, xy)
    terminals = np.concatenate([rm.terminal_nodes, np.arange(n, size)])
    d = length[:, terminals]
    w = dist[:, terminals]
    if method is Method.HOMOGENEOUS:
        c = w
    else:
        c = search_arc_cost(w, d, speed=robot.speed, safety_weight=base.alpha)
    return d, c, _Trees(xy, pred, n)


def _tree_lengths(pred: npt.NDArray[np.int32], dist: FloatArray, xy: FloatArray) -> FloatArray:
    """(L, M) metres along each search tree from its root to every node (inf where unreached),
    by pointer jumping: each round adds the length up to the ancestor twice as far up."""
    m = pred.shape[1]
    own = np.arange(m)
    parent = np.where(pred >= 0, pred, own[None, :]).astype(np.intp)
    step = xy[own][None, :, :] - xy[parent]
    acc = np.where(pred >= 0, np.hypot(step[..., 0], step[..., 1]), 0.0)
    rows = np.arange(pred.shape[0])[:, None]
    for _ in range(64):
        up = parent[rows, parent]
        if np.array_equal(up, parent):
            break
        acc = acc + acc[rows, parent]
        parent = up
    acc[~np.isfinite(dist)] = np.inf
    out: FloatArray = acc
    return out


@dataclass(frozen=True, slots=True, eq=False)
class _SessionPaths:
    """Polylines between terminals: the base targets' pairs from the base, everything that
    involves a leaf (a target added since, a start) from the leaves' search trees."""

    pairs: PairPaths
    n_base: int
    n_targets: int
    trees: _Trees | None

    def polyline(self, i: int, j: int) -> FloatArray:
        if i < self.n_base and j < self.n_base:
            return self.pairs.polyline(i, j)
        assert self.trees is not None
        if i < self.n_base:  # to a target joined as a leaf: its own path backwards
            return self.polyline(j, i)[::-1]
        trees = self.trees
        u = i - self.n_base
        node = self._node(j)
        out = [node]
        root = trees.n_nodes + u
        for _ in range(trees.predecessors.shape[1]):
            if node == root:
                break
            node = int(trees.predecessors[u, node])
            if node < 0:
                raise ValueError(f"terminal {j} is not reached from terminal {i}")
            out.append(node)
        result: FloatArray = trees.nodes[np.asarray(out[::-1], dtype=np.intp)]
        return result

    def _node(self, terminal: int) -> int:
        if terminal < self.n_base:
            return int(self.pairs.roadmap.terminal_nodes[terminal])
        assert self.trees is not None
        return self.trees.n_nodes + terminal - self.n_base


def _build_base(
    grid: SemanticGrid, targets: Sequence[Target], team: Team, method: Method, safety_distance: float
) -> _Base:
    import time

    t0 = time.perf_counter()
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
        pairs = shortest_paths(roadmap, length)
        graph = _graph(roadmap, length)
        for key, robot in reps.items():
            kinds[key] = _Kind(robot, length, np.zeros_like(length), pairs, pairs.weight, pairs.weight, graph)
    else:
        samples, edge_of, ds = sample_edges(roadmap, grid.resolution)
        robots = list(reps.values())
        lam = edge_risk_integrals(grid, robots, samples, edge_of, ds, len(length))
        if team.safety_scale == "normalised" and alpha > 0:
            shortest = shortest_paths(roadmap, _search_weight(roadmap, length, True, False))
            d = shortest.accumulate(length)
            risk = shortest.accumulate(lam).reshape(d.shape[0], d.shape[1], -1)
            finite = np.isfinite(d)
            if finite.any():
                riskiest = float(safety_cost(risk[finite]).max())
                alpha *= float(d[finite].max()) / riskiest if riskiest > 0 else 1.0
        for col, (key, robot) in enumerate(reps.items()):
            weight = length / robot.speed + alpha * lam[:, col]
            search = _search_weight(
                roadmap, weight, terrain_matters(grid, robot), robot.collision is not None
            )
            pairs = shortest_paths(roadmap, search)
            d = pairs.accumulate(length)
            c = search_arc_cost(pairs.weight, d, speed=robot.speed, safety_weight=alpha)
            kinds[key] = _Kind(robot, search, lam[:, col], pairs, d, c, _graph(roadmap, search))
    area = float(np.count_nonzero(grid.distance >= safety_distance))
    reach = None
    if params.edge_reach is not None:
        reach = params.edge_reach * math.sqrt(area / max(int(roadmap.nodes.shape[0]), 1))
    for u in roadmap.unconnected:
        tid = next((tid for tid, term in terminal_of_target.items() if term == u.terminal), None)
        if tid is not None and targets[tid].kind is TargetKind.TASK:
            unserved.append(UnservedTarget(tid, u.reason))
    return _Base(
        grid=grid,
        roadmap=roadmap,
        kinds=kinds,
        alpha=alpha,
        safety_distance=safety_distance,
        terminal_of_target=terminal_of_target,
        unserved=tuple(unserved),
        reach_cells=reach,
        build_ms=(time.perf_counter() - t0) * 1000.0,
        targets={t.id: (t.inspect_xy, t.kind.value) for t in targets},
    )
