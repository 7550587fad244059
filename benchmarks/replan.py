"""Replanning on the paper's maps: how long from an event to new routes, and how good they are.

For each map (park: 94 targets, cave: 266 by default), a team of one drone and two ground
robots (the paper's robots and parameters) plans its mission from the depot, then lives
through ``--events`` random events: the robots drive their routes for a while (20-60 s, at
most 15% of the longest route left, so that every kind of event still finds a mission going;
inspecting what they pass), then a robot is lost (it comes back at the next event), a target is added at
a random free place, an open target is removed, or an area of 1 m radius is blocked on a
ground robot's current route (for ground robots). After each event the daemon's own planning
call (:func:`choral_daemon.planning_worker.compute_plan_in_worker`, with the request pickled
as it is sent to the planning worker, and its partner solve on the other core) replans from
where the robots are, warm-started from their current routes, within the daemon's replan
budget; the latency is that call's wall time. The same situation is then solved cold for
``--cold-s`` seconds by the same call, and the replan's objective is compared with it.

    python -m benchmarks.replan [--maps park,cave] [--events 20] [--cold-s 10] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import math
import pickle
import random
import statistics
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.machine import machine_line
from benchmarks.paper_data import MAPS, paper_team
from choral_daemon.mission.planning import PlanRequest
from choral_daemon.mission.spec import MissionSpec
from choral_daemon.mission.world import World, new_target
from choral_daemon.planning_worker import compute_plan_in_worker, keep_freed_memory, warm_up
from planners.blocking import BlockedArea
from planners.costs import Method
from planners.maps import load_map
from planners.planning import Plan
from planners.targets import TargetKind, TargetParams, find_targets
from planners.team import Platform, Team

EVENTS = ("robot_lost", "target_added", "target_removed", "area_blocked")
#: The maps and number of events of ``choral bench --tables replan``.
REPLAN_MAPS = ("park", "cave")
EVENT_COUNT = 20
DRIVE_S = (20.0, 60.0)  # mission seconds the robots drive between two events,
DRIVE_SHARE = 0.15  # and at most this share of the longest route left: the mission goes on to the last event


@dataclass
class Situation:
    """The mission as the planner sees it: the world, who is where, what is left and the routes."""

    world: World
    team: Team
    positions: dict[str, tuple[float, float]]
    routes: dict[str, list[int]]
    paths: dict[str, list[tuple[float, float]]]
    open: set[int]
    lost: set[str] = field(default_factory=set)
    blocks: dict[int, BlockedArea] = field(default_factory=dict)

    def request(self, *, safety: float, time_limit_s: float, warm: bool) -> PlanRequest:
        robots = tuple(
            replace(r, start=self.positions[r.name]) for r in self.team.robots if r.name not in self.lost
        )
        team = replace(self.team, robots=robots)
        warm_start = {r.name: [t for t in self.routes.get(r.name, []) if t in self.open] for r in robots}
        return PlanRequest(
            world=self.world,
            team=team,
            starts=tuple(r.start for r in robots if r.start is not None),
            visit=tuple(sorted(self.open)),
            warm_start=warm_start if warm and any(warm_start.values()) else None,
            method=Method.HETEROGENEOUS,
            safety_distance=safety,
            time_limit_s=time_limit_s,
            blocks=dict(self.blocks),
        )

    def adopt(self, plan: Plan) -> None:
        self.routes = {r.robot.name: list(r.targets) for r in plan.robots}
        self.paths = {r.robot.name: list(r.path) for r in plan.robots}

    def time_left(self) -> float:
        """Mission seconds until the last robot ends its route."""
        speeds = {r.name: r.speed for r in self.team.robots}
        return max(
            (sum(map(math.dist, path, path[1:])) / speeds[name] for name, path in self.paths.items()),
            default=0.0,
        )

    def drive(self, seconds: float) -> None:
        """Every robot follows its path for ``seconds``; targets it passes are inspected."""
        speeds = {r.name: r.speed for r in self.team.robots}
        for name, path in self.paths.items():
            if name in self.lost or len(path) < 2:
                continue
            plan = next(r for r in self.team.robots if r.name == name)
            left = seconds * speeds[plan.name]
            here = np.asarray(path[0], dtype=float)
            targets = list(self.routes.get(name, []))
            points = {t: self.world.targets[t].inspect_xy for t in targets}
            for nxt in path[1:]:
                step = math.dist(here, nxt)
                if step > left:
                    here = here + (np.asarray(nxt) - here) * (left / step)
                    break
                left -= step
                here = np.asarray(nxt, dtype=float)
                while targets and _at(here, points[targets[0]]):
                    self.open.discard(targets.pop(0))
            self.positions[name] = (float(here[0]), float(here[1]))


def _at(here: Any, point: tuple[float, float] | None) -> bool:
    return point is not None and math.dist(here, point) < 1e-6


def _cost(plan: Plan) -> float:
    return float(plan.objective)


def event(sit: Situation, kind: str, rng: random.Random, spec: MissionSpec) -> str:
    """Apply one event to the situation; a description of what happened."""
    grid = sit.world.grid
    if sit.lost:  # a robot lost at the last event is found again
        sit.lost.clear()
    if kind == "robot_lost":
        name = rng.choice([r.name for r in sit.team.robots])
        sit.lost.add(name)
        return f"{name} lost"
    if kind == "target_removed" and sit.open:
        tid = rng.choice(sorted(sit.open))
        sit.open.discard(tid)
        return f"target {tid} removed"
    if kind == "area_blocked":
        ground = [
            r.name
            for r in sit.team.robots
            if r.platform is Platform.GROUND and len(sit.paths.get(r.name, [])) > 1
        ]
        if ground:
            name = rng.choice(ground)
            path = sit.paths[name]
            from choral_daemon.mission.planning import way_ahead

            centre = way_ahead(path, sit.positions[name], 5.0)
            area_id = len(sit.blocks) + 1
            sit.blocks[area_id] = BlockedArea(centre=centre, radius=1.0, platform=Platform.GROUND)
            return f"area {area_id} blocked on {name}'s route at ({centre[0]:.1f}, {centre[1]:.1f})"
    # target added (also when nothing else applies)
    free = np.argwhere(grid.distance >= spec.safety_distance + 0.5)
    for _ in range(100):
        iy, ix = free[rng.randrange(len(free))]
        xy = tuple(float(v) for v in grid.centres(ix, iy))
        target = new_target(grid, spec, len(sit.world.targets), xy)  # type: ignore[arg-type]
        if target.inspect_xy is not None:
            sit.world = World(grid, (*sit.world.targets, target))
            sit.open.add(target.id)
            return f"target {target.id} added at ({xy[0]:.1f}, {xy[1]:.1f})"
    return "nothing"


def run_map(
    name: str, maps_dir: Path, *, events: int, cold_s: float, replan_s: float, seed: int
) -> dict[str, Any]:
    # As the daemon's planning worker does before its first plan: no event's latency is the
    # time numba takes to compile a kernel or load it from its cache, and freed memory is kept.
    keep_freed_memory()
    warm_up()
    pmap = MAPS[name]
    grid = load_map(maps_dir / f"{name}.pgm", resolution=pmap.resolution)
    base = paper_team("ga", pmap)
    uav = base.robots[0]
    ugv = base.robots[1]
    team = replace(base, robots=(uav, ugv, replace(ugv, name="ugv2")))
    spec = MissionSpec(name=name, map=str(maps_dir / f"{name}.pgm"), safety_distance=pmap.safety_distance)
    targets = find_targets(grid, TargetParams(safety_distance=pmap.safety_distance))
    depot = grid.depot or (0.0, 0.0)
    tasks = {t.id for t in targets if t.kind is TargetKind.TASK}
    sit = Situation(
        World(grid, tuple(targets)), team, {r.name: depot for r in team.robots}, {}, {}, set(tasks)
    )
    rng = random.Random(seed)
    first = compute_plan_in_worker(
        sit.request(safety=pmap.safety_distance, time_limit_s=10.0, warm=False)
    )
    sit.adopt(first)
    rows: list[dict[str, Any]] = []
    lat: list[float] = []
    gaps: list[float] = []
    for i in range(events):
        sit.drive(min(rng.uniform(*DRIVE_S), DRIVE_SHARE * sit.time_left()))
        kind = EVENTS[i % len(EVENTS)]
        what = event(sit, kind, rng, spec)
        request = sit.request(safety=pmap.safety_distance, time_limit_s=replan_s, warm=True)
        t0 = time.perf_counter()
        plan = compute_plan_in_worker(pickle.loads(pickle.dumps(request)))  # as the worker receives it
        latency_ms = (time.perf_counter() - t0) * 1000.0
        cold = compute_plan_in_worker(replace(request, warm_start=None, time_limit_s=cold_s))
        gap = _cost(plan) / _cost(cold) - 1.0 if _cost(cold) > 0 else 0.0
        rows.append({"event": kind, "what": what, "latency_ms": latency_ms, "objective_gap": gap,
                     "timings_ms": dict(plan.timings_ms)})  # fmt: skip
        lat.append(latency_ms)
        gaps.append(gap)
        print(f"  {name} {i + 1:>2}: {what:<48} {latency_ms:7.0f} ms  gap {gap:+.1%}", flush=True)
        sit.adopt(plan)
    ratios, kept_only = incremental_ratios(sit, spec, rng)
    return {
        "latency_ms": {"median": statistics.median(lat), "p95": float(np.percentile(lat, 95))},
        "objective_gap": {"median": statistics.median(gaps), "max": max(gaps)},
        "incremental_ratio": statistics.median(ratios),
        "incremental_ratios": ratios,
        "roadmap_update_ratio": statistics.median(kept_only),
        "events": rows,
    }


def incremental_ratios(
    sit: Situation, spec: MissionSpec, rng: random.Random, places: int = 5
) -> tuple[list[float], list[float]]:
    """For a 1 m radius block at ``places`` random free places: the planning call with the
    session's roadmap and paths kept and updated locally, over the same call building them
    afresh on the blocked map (both join the robots' starts); and the update of the kept
    roadmap and paths alone over their fresh build (the session's ``session_base`` timings)."""
    from planners.session import PlanningSession

    grid = sit.world.grid
    targets = sit.world.targets
    starts = [sit.positions[r.name] for r in sit.team.robots]
    free = np.argwhere(grid.distance >= spec.safety_distance + 1.5)
    out = []
    kept_only = []
    for _ in range(places):
        iy, ix = free[rng.randrange(len(free))]
        x, y = (float(v) for v in grid.centres(ix, iy))
        area = {1: BlockedArea(centre=(x, y), radius=1.0)}
        kept = PlanningSession()
        kept.cost_model(grid, sit.team, targets, safety_distance=spec.safety_distance, starts=starts)
        t0 = time.perf_counter()
        updated = kept.cost_model(
            grid, sit.team, targets, safety_distance=spec.safety_distance, starts=starts, blocks=area
        )
        local = time.perf_counter() - t0
        t0 = time.perf_counter()
        built = PlanningSession().cost_model(
            grid, sit.team, targets, safety_distance=spec.safety_distance, starts=starts, blocks=area
        )
        fresh = time.perf_counter() - t0
        out.append(local / fresh)
        kept_only.append(updated.timings_ms["session_base"] / built.timings_ms["session_base"])
    return out, kept_only


def table_text(results: dict[str, dict[str, Any]]) -> str:
    """The replan table: latency from an event to new routes, the objective against a cold
    solve, and the roadmap's local update for a block against a fresh build."""
    lines = [
        "Replanning: from an event to new routes (the daemon's planning call, 1 s budget), the replan's "
        "objective against a cold solve of the same situation, and a 1 m block applied to the kept roadmap "
        "against a fresh build",
        "| map | events | latency median ms | latency p95 ms | objective gap median | gap max "
        "| block update / fresh build | kept roadmap's update / its fresh build |",
        "|-----|-------:|------------------:|---------------:|---------------------:|--------:"
        "|--------------------------:|----------------------------------------:|",
    ]
    for name, r in results.items():
        lat, gap = r["latency_ms"], r["objective_gap"]
        lines.append(
            f"| {name} | {len(r['events'])} | {lat['median']:.0f} | {lat['p95']:.0f} | "
            f"{gap['median']:+.1%} | {gap['max']:+.1%} | {r['incremental_ratio']:.2f} | "
            f"{r['roadmap_update_ratio']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--maps-dir", type=Path, default=Path(__file__).resolve().parents[2] / "shared/maps/paper"
    )
    parser.add_argument("--maps", default="park,cave")
    parser.add_argument("--events", type=int, default=20)
    parser.add_argument("--cold-s", type=float, default=10.0)
    parser.add_argument("--replan-s", type=float, default=1.0, help="the daemon's replan budget")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    print(machine_line(("numpy", "scipy", "ortools", "pyvrp")))
    out: dict[str, Any] = {}
    for name in args.maps.split(","):
        out[name] = run_map(
            name,
            args.maps_dir,
            events=args.events,
            cold_s=args.cold_s,
            replan_s=args.replan_s,
            seed=args.seed,
        )
    print()
    print(table_text(out))
    if args.json:
        args.json.write_text(json.dumps({"replan": out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
