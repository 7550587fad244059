"""The mission's report (``choral.report/1``): what ``choral ctl status`` and ``report.json`` show."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from adapters.types import Telemetry
from planners.team import RobotSpec

from .state import MissionState

SCHEMA = "choral.report/1"


def _xy(p: tuple[float, float] | None) -> list[float] | None:
    return None if p is None else [round(p[0], 4), round(p[1], 4)]


def mission_report(
    state: MissionState,
    name: str,
    specs: Mapping[str, RobotSpec],
    latest: Mapping[str, Telemetry],
    at_s: float,
) -> dict[str, Any]:
    """The report of the mission ``name`` in ``state``; ``latest`` is each robot's last telemetry
    (whether it is moving right now), ``at_s`` the mission time of the report."""
    outcome = {"DONE": "done", "ABORTED": "aborted", "FAILED": "failed"}.get(state.phase.value, "running")
    robots = []
    for n, r in state.robots.items():
        now = latest.get(n)
        robots.append(
            {
                "name": n,
                "platform": specs[n].platform.value if n in specs else None,
                "link": r.link.value,
                "position": _xy(r.position),
                "home": _xy(r.home),
                "battery": round(r.battery, 4),
                "moving": bool(now.moving) if now is not None else r.moving,
                "distance_m": round(r.distance_m, 3),
                "targets_inspected": r.inspected,
                "route": None if r.route is None else r.route.route_id,
                "remaining": [] if r.route is None else list(r.route.targets),
                "final_state": r.describe(),
            }
        )
    return {
        "schema": SCHEMA,
        "mission": name,
        "phase": state.phase.value,
        "outcome": outcome,
        "at_s": round(at_s, 3),
        **({"reason": state.failure} if state.failure else {}),
        "waiting_for": list(state.waiting_for()),
        "targets": [
            {
                "id": t.id,
                "xy": _xy(t.xy),
                "status": t.status.value,
                "by": t.by,
                "at_s": None if t.at_s is None else round(t.at_s, 3),
                **({"reason": t.reason} if t.reason else {}),
            }
            for _, t in sorted(state.targets.items())
            if t.kind == "task"
        ],
        "robots": robots,
        "replans": [
            {
                "seq": p.seq,
                "at_s": round(p.at_s, 3),
                "trigger": ",".join(p.triggers),
                "solve_ms": p.solve_ms,
                "warm_start": p.warm_start,
                "starts": {k: _xy(v) for k, v in p.starts.items()},
                "routes": dict(p.routes),
            }
            for p in state.plans
        ],
        "phases": [{"phase": p.value, "at_s": round(at, 3)} for p, at in state.phases],
        "blocks": [
            {
                "id": i,
                "area": b.area.to_dict(),
                "reason": b.reason,
                "since_s": round(b.since_s, 3),
                "until_s": None if b.until_s is None else round(b.until_s, 3),
            }
            for i, b in sorted(state.blocks.items())
        ],
        "survey": None if state.survey_stats is None else dict(state.survey_stats),
        "map_update": None
        if state.map_file is None
        else {"number": state.map_update, "file": state.map_file},
    }
