"""Whole missions with simulated robots, and each injected fault."""

from __future__ import annotations

import asyncio
import itertools
from pathlib import Path

import numpy as np
import pytest

from adapters.sim import SimulatedRobot
from choral_daemon.config import DaemonConfig, RobotConfig, parse_fault
from choral_daemon.daemon import Daemon
from choral_daemon.journal import EventRecord
from choral_daemon.mission import (
    TRANSITIONS,
    CommandError,
    MissionPhase,
    MissionSpec,
    ReplanPolicy,
    TransitionError,
    check_transition,
)
from planners.scenarios import orchard_team
from tests.test_daemon_supervision import until

DEPOT = (1.5, 1.5)  # the built-in orchard's depot
P = MissionPhase


def make_daemon(state_dir: Path, faults: dict[str, list[str]] | None = None, scale: float = 15.0) -> Daemon:
    faults = faults or {}
    robots = tuple(
        RobotConfig(r, "sim", tuple(parse_fault(f) for f in faults.get(r.name, [])))
        for r in orchard_team().robots
    )
    config = DaemonConfig(
        socket=state_dir / "choral.sock",
        state_dir=state_dir,
        time_scale=scale,
        robots=robots,
        policy=ReplanPolicy(lost_after_s=8.0, replan_time_limit_s=0.5),
    )
    return Daemon(config, default_start=DEPOT)


async def run_mission(daemon: Daemon, timeout_s: float = 60.0) -> tuple[dict[str, object], list[EventRecord]]:
    events: list[EventRecord] = []
    daemon.subscribe(events.append)
    await daemon.submit(MissionSpec(name="test", scenario="orchard", time_limit_s=1.0))
    runner = daemon.running("test")
    await asyncio.wait_for(runner.finished.wait(), timeout_s)
    return daemon.status(), events


def inspected_by(events: list[EventRecord]) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    for e in events:
        if e.type == "target_inspected":
            out.setdefault(e.data["target"], []).append(e.data["robot"])
    return out


def test_transition_table() -> None:
    happy = [P.IDLE, P.SURVEY, P.MAP, P.PLAN, P.DISPATCH, P.MONITOR, P.REPLAN, P.DISPATCH, P.MONITOR, P.DONE]
    for a, b in itertools.pairwise(happy):
        check_transition(a, b)
    for phase in (P.SURVEY, P.MAP, P.PLAN, P.DISPATCH, P.MONITOR, P.REPLAN, P.PAUSED):
        check_transition(phase, P.ABORTED)
        check_transition(phase, P.FAILED)
    for phase in (P.DONE, P.ABORTED, P.FAILED):
        assert not TRANSITIONS[phase]
    with pytest.raises(TransitionError, match="cannot go from IDLE to MONITOR"):
        check_transition(P.IDLE, P.MONITOR)
    with pytest.raises(TransitionError, match="the mission has ended"):
        check_transition(P.DONE, P.PLAN)


async def test_full_mission_inspects_every_target_once(tmp_path: Path) -> None:
    daemon = make_daemon(tmp_path)
    async with daemon:
        report, events = await run_mission(daemon)
        tasks = {t.id for t in daemon.running("t").world.targets if t.kind.value == "task"}  # type: ignore[union-attr]
    assert report["outcome"] == "done"
    by = inspected_by(events)
    assert set(by) == tasks and all(len(v) == 1 for v in by.values())
    statuses = {t["id"]: (t["status"], t["by"]) for t in report["targets"]}  # type: ignore[attr-defined]
    assert statuses == {t: ("inspected", by[t][0]) for t in tasks}
    phases = [p["phase"] for p in report["phases"]]  # type: ignore[attr-defined]
    assert phases[:5] == ["SURVEY", "MAP", "PLAN", "DISPATCH", "MONITOR"]
    assert phases[-1] == "DONE"
    # Nothing of the daemon is left running.
    assert not [t for t in asyncio.all_tasks() if t is not asyncio.current_task() and not t.done()]


@pytest.mark.parametrize(
    ("fault", "trigger"),
    [
        ("link_loss:50", "robot_lost"),
        ("failed_leg:50", "leg_failed"),
        ("flat_battery:50", "leg_failed"),
        ("stuck:50", "stalled"),
    ],
)
async def test_fault_ends_with_every_target_inspected_once_by_the_others(
    tmp_path: Path, fault: str, trigger: str
) -> None:
    daemon = make_daemon(tmp_path, {"ugv1": [fault]})
    async with daemon:
        report, events = await run_mission(daemon, timeout_s=90.0)
    assert report["outcome"] == "done"
    by = inspected_by(events)
    targets = {t["id"] for t in report["targets"]}  # type: ignore[attr-defined]
    assert set(by) == targets, "every target inspected"
    assert all(len(v) == 1 for v in by.values()), "none inspected twice"
    kinds = [e.type for e in events]
    assert trigger in kinds or (trigger == "leg_failed" and "battery_low" in kinds)
    fault_at = next(
        e.at_s for e in events if e.type in (trigger, "battery_low") and e.data.get("robot") == "ugv1"
    )
    late = [e for e in events if e.type == "target_inspected" and e.at_s > fault_at]
    assert late and all(e.data["robot"] != "ugv1" for e in late), "after its fault, only the others inspect"
    replans = report["replans"]  # type: ignore[index]
    assert len(replans) >= 2  # type: ignore[arg-type]
    assert any(trigger in r["trigger"] or "battery" in r["trigger"] for r in replans)  # type: ignore[attr-defined]


async def test_restart_resumes_without_losing_or_repeating_a_target(tmp_path: Path) -> None:
    first = make_daemon(tmp_path)
    events: list[EventRecord] = []
    async with first:
        first.subscribe(events.append)
        await first.submit(MissionSpec(name="resume", scenario="orchard", time_limit_s=1.0))
        for _ in range(600):
            if sum(e.type == "target_inspected" for e in events) >= 8:
                break
            await asyncio.sleep(0.05)
    done_before = set(inspected_by(events))
    assert len(done_before) >= 8
    second = make_daemon(tmp_path)
    async with second:
        runner = second.running("test")
        assert runner.resumed
        await asyncio.wait_for(runner.finished.wait(), 60)
        report = second.status()
        all_events = second.journal.events(runner.mission_id)
    assert report["outcome"] == "done"
    by = inspected_by(all_events)
    assert set(by) == {t["id"] for t in report["targets"]}  # type: ignore[attr-defined]
    assert all(len(v) == 1 for v in by.values()), "no target inspected twice across the restart"
    resumed = [e for e in all_events if e.type == "plan" and "resumed" in e.data["triggers"]]
    assert resumed
    reassigned = {t for route in resumed[0].data["routes"].values() for t in route["targets"]}
    assert reassigned and not reassigned & done_before, "an inspected target was sent again"


async def test_a_pause_does_not_make_robots_late(tmp_path: Path) -> None:
    daemon = make_daemon(tmp_path)
    events: list[EventRecord] = []
    async with daemon:
        daemon.subscribe(events.append)
        await daemon.submit(MissionSpec(name="pause", scenario="orchard", time_limit_s=1.0))
        runner = daemon.running("test")
        for _ in range(600):
            if any(e.type == "target_inspected" for e in events):
                break
            await asyncio.sleep(0.05)
        await runner.pause()
        await asyncio.sleep(4.0)  # 60 mission seconds: longer than the lateness margin
        await runner.resume_mission()
        await asyncio.wait_for(runner.finished.wait(), 60)
        report = daemon.status()
    assert report["outcome"] == "done"
    assert not [e for e in events if e.type in ("behind_schedule", "robot_lost")]
    assert {t["status"] for t in report["targets"]} == {"inspected"}  # type: ignore[attr-defined]


def test_camera_trigger_shoots_the_routes_points_as_the_track_passes_them() -> None:
    from choral_daemon.mission.survey import CameraTrigger

    # Out along y = 0, up to y = 1, back along y = 1 to x = 0.
    route = [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (0.0, 1.0)]
    trigger = CameraTrigger(route, spacing=1.0)
    assert trigger.advance(0.0, 0.0) == [(0.0, 0.0)]
    assert trigger.advance(1.5, 0.0) == [(1.0, 0.0)]
    # A report past the corner takes the corner's shot, not a chord's.
    assert trigger.advance(2.0, 0.6) == [(2.0, 0.0)]
    assert trigger.advance(2.0, 0.6) == []  # standing still takes no frames
    # The back leg runs 1 m from the out leg: a report on it is not taken for the out leg.
    assert trigger.advance(0.9, 1.0) == [(2.0, 1.0), (1.0, 1.0)]
    assert trigger.advance(0.0, 1.0) == [(0.0, 1.0)]
    assert trigger.taken == len(trigger.shots) == 6
    assert trigger.rest() == []
    # A route flown to its end before its last reports came: the rest is taken at once.
    early = CameraTrigger(route, spacing=1.0)
    assert early.advance(1.2, 0.0) == [(0.0, 0.0), (1.0, 0.0)]
    assert early.rest() == [(2.0, 0.0), (2.0, 1.0), (1.0, 1.0), (0.0, 1.0)]


def test_camera_trigger_takes_the_same_shots_from_sparse_or_dense_reports() -> None:
    from choral_daemon.mission.survey import CameraTrigger
    from planners.mapping.coverage import frame_positions

    route = [(0.0, 0.0), (10.0, 0.0), (10.0, 3.0), (0.0, 3.0), (0.0, 6.0), (10.0, 6.0), (0.0, 0.0)]
    track = frame_positions(route, 0.05)
    rng = np.random.default_rng(3)
    for every in (1, 7, 40, 150):
        trigger = CameraTrigger(route, spacing=0.8)
        keep = sorted({0, len(track) - 1, *rng.choice(len(track), len(track) // every).tolist()})
        shots = [xy for i in keep for xy in trigger.advance(*track[i])]
        assert np.allclose(shots, frame_positions(route, 0.8)), every


async def test_survey_maps_the_orchard_and_the_mission_plans_on_that_map(tmp_path: Path) -> None:
    daemon = make_daemon(tmp_path, scale=40.0)
    events: list[EventRecord] = []
    async with daemon:
        daemon.subscribe(events.append)
        spec = MissionSpec(
            name="s", scenario="orchard", time_limit_s=0.5, survey="simulated", survey_speed=4.0
        )
        await daemon.submit(spec)
        runner = daemon.running("s")
        await asyncio.sleep(0.3)
        assert runner.phase is P.SURVEY
        with pytest.raises(CommandError, match="pause: nothing to pause yet"):
            await runner.pause()
        with pytest.raises(CommandError, match="add-target: the map is not made yet"):
            await runner.add_target(10.0, 10.0)
        await asyncio.wait_for(runner.finished.wait(), 60.0)
        report = daemon.status()
    assert report["outcome"] == "done"
    (started,) = [e for e in events if e.type == "survey_started"]
    (survey,) = [e for e in events if e.type == "survey"]
    assert started.data["robot"] == survey.data["robot"] == "uav1"
    assert survey.data["recovered"] == survey.data["true_targets"] and survey.data["spurious"] == 0
    # Every frame of the route, whatever the rate of the surveyor's reports.
    from choral_daemon.mission.survey import CameraTrigger, survey_session
    from choral_daemon.mission.world import load_grid

    route = (DEPOT, *(tuple(p) for p in started.data["waypoints"]))
    spacing = survey_session(load_grid(spec), spec).plan.frame_spacing
    assert survey.data["frames"] == len(CameraTrigger(route, spacing).shots)
    saved = tmp_path / "surveys" / f"mission-{runner.mission_id}" / "map.yaml"
    from planners.maps import load_map

    grid = load_map(saved)
    assert (
        grid.depot == DEPOT
        and runner.world is not None
        and runner.world.grid.labels.shape == grid.labels.shape
    )
    by = inspected_by(events)
    assert len(by) == survey.data["surveyed_targets"] and all(len(v) == 1 for v in by.values())


async def test_abort_during_the_survey_stops_the_surveyor(tmp_path: Path) -> None:
    daemon = make_daemon(tmp_path, scale=20.0)
    async with daemon:
        await daemon.submit(MissionSpec(name="a", scenario="orchard", survey="simulated"))
        runner = daemon.running("a")
        drone = daemon.fleet.adapter("uav1")
        assert isinstance(drone, SimulatedRobot)
        await asyncio.sleep(0.5)
        assert runner.phase is P.SURVEY
        assert drone.position != DEPOT  # flying its survey
        await runner.abort()
        await asyncio.wait_for(runner.finished.wait(), 10.0)
        at = drone.position
        await asyncio.sleep(0.5)  # 10 mission seconds: a drone still flying would have moved
        assert runner.phase is P.ABORTED and runner.world is None
        assert drone.position == at


async def test_a_replan_that_fails_keeps_the_routes_and_is_asked_again(tmp_path: Path) -> None:
    """A plan call that raises (a planning bug, its worker lost) is not the mission's end: the
    robots keep their routes, the operator hears it, and the plan is asked again."""
    from choral_daemon.mission.planning import PlanRequest
    from choral_daemon.mission.runner import PLAN_ATTEMPTS
    from planners.planning import Plan

    daemon = make_daemon(tmp_path, scale=40.0)
    compute = daemon.planner.compute
    calls: list[tuple[str, ...]] = []

    async def fails_once(request: PlanRequest) -> Plan:
        calls.append(tuple(request.triggers))
        if len(calls) == 2:  # the operator's replan
            raise RuntimeError("the solver broke")
        return await compute(request)

    daemon.planner.compute = fails_once  # type: ignore[method-assign]
    events: list[EventRecord] = []
    async with daemon:
        daemon.subscribe(events.append)
        await daemon.submit(MissionSpec(name="f", scenario="orchard", time_limit_s=0.5))
        runner = daemon.running("f")
        await until(lambda: runner.phase is P.MONITOR, 30, "the first plan is dispatched")
        before = {r: runner.state.robots[r].route for r in runner.state.robots}
        await runner.replan()
        await until(lambda: any(e.type == "plan_failed" for e in events), 30, "the failure is told")
        # The routes stand while the plan is asked again.
        assert {r: runner.state.robots[r].route for r in runner.state.robots} == before
        await asyncio.wait_for(runner.finished.wait(), 60)
        report = daemon.status()
    (failed,) = [e for e in events if e.type == "plan_failed"]
    assert failed.data["attempt"] == 1 and failed.data["attempts"] == PLAN_ATTEMPTS
    assert "the solver broke" in failed.data["error"] and failed.data["retry_s"] > 0
    assert len(calls) >= 3 and "operator" in calls[2], "asked again, for the same trigger"
    assert report["outcome"] == "done"
    by = inspected_by(events)
    assert all(len(v) == 1 for v in by.values()) and len(by) == len(report["targets"])  # type: ignore[arg-type]
