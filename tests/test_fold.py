"""The mission fold on its own: named scenarios, and generated fact sequences with crashes.

The property test drives :func:`apply` the way the runner does (journal a fact, fold it,
keep the commands in flight until a robot answers them), with facts in any order a fleet,
an operator and the monitor can produce, and a crash (commands in flight lost, the journal
replayed) at any point. After every step it checks the mission's invariants, and at the end
it drives the mission to its end and checks that every target ended inspected, removed, or
unserved with a reason.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from dataclasses import dataclass, field

import hypothesis.strategies as st
import pytest
from hypothesis import HealthCheck, given, settings

from choral_daemon.mission import MissionPhase, ReplanPolicy
from choral_daemon.mission import events as ev
from choral_daemon.mission.commands import NO_WAY_HOME, Command, Follow, Hold, Pause, ReturnHome
from choral_daemon.mission.fold import Step, apply, plan_inputs, refusal, replay, wants_plan
from choral_daemon.mission.monitor import watch
from choral_daemon.mission.state import Link, MissionState, TargetStatus
from planners.blocking import BlockedArea

P = MissionPhase
ROBOTS = ("uav1", "ugv1", "ugv2")
TASKS = 6
DEPOT = TASKS  # the depot is a target of its own kind, never to be inspected


def targets(n: int = TASKS) -> tuple[ev.TargetSpec, ...]:
    tasks = tuple(ev.TargetSpec(i, (float(i), 3.0), (float(i), 2.5)) for i in range(n))
    return (*tasks, ev.TargetSpec(n, (0.0, 0.0), (0.0, 0.0), "depot"))


# -- a runner without I/O -------------------------------------------------------------------------


@dataclass
class Sim:
    """Journals facts, folds them, keeps commands in flight, and checks invariants on every step."""

    journal: list[ev.Fact] = field(default_factory=list)
    state: MissionState = field(default_factory=MissionState)
    inflight: list[Command] = field(default_factory=list)
    t: float = 0.0
    inspected: Counter[int] = field(default_factory=Counter)
    reports: dict[str, ev.Reported] = field(default_factory=dict)  # last one since the last restart
    notices: list[ev.Notice] = field(default_factory=list)

    def now(self, dt: float = 0.1) -> float:
        self.t += dt
        return self.t

    def step(self, fact: ev.Fact) -> Step:
        before = self.state
        result = apply(before, fact)
        self.journal.append(fact)
        self.state = result.state
        self.inflight.extend(result.commands)
        self.notices.extend(result.notices)
        check_step(self, before, fact, result)
        if isinstance(fact, ev.Reported) and fact.robot in before.robots:
            self.reports[fact.robot] = fact
        return result

    def crash(self) -> None:
        """The daemon dies: what was in flight is gone; the next one folds the journal."""
        assert replay(self.journal) == self.state, "replaying the journal gives the state it led to"
        self.inflight.clear()
        self.reports.clear()
        self.state = replay(self.journal)
        self.step(ev.Restarted(self.now()))

    @classmethod
    def dispatched(cls) -> Sim:
        """A mission whose first plan every robot has accepted."""
        sim = cls()
        sim.start()
        sim.report_all()
        sim.plan()
        sim.answer_all()
        return sim

    def start(self, n: int = TASKS) -> None:
        self.step(ev.Started(self.now(), ROBOTS))
        self.step(ev.Mapped(self.now(), targets(n)))

    def report_all(self, *, battery: float = 1.0) -> None:
        for i, r in enumerate(ROBOTS):
            pos = self.state.robots[r].position or (0.5 * i, 0.0)
            self.step(ev.Reported(self.now(), r, pos[0], pos[1], battery))

    def plan(
        self, assign: dict[int, str] | None = None, unserved: frozenset[int] = frozenset()
    ) -> ev.Planned:
        """A plan as a solver could make it from :func:`plan_inputs`: ``assign`` maps visits to
        robots (default: round robin over the robots it may use)."""
        inputs = plan_inputs(self.state)
        names = list(inputs.starts)
        seq = self.state.plan_seq + 1
        if assign is None:
            assign = {t: names[i % len(names)] for i, t in enumerate(inputs.visit)} if names else {}
        routes = {}
        for name in names:
            mine = [t for t in inputs.visit if assign.get(t) == name and t not in unserved]
            if not mine:
                continue
            start = inputs.starts[name]
            path = (start, *((float(t), 2.5) for t in mine))
            along = [math.dist(a, b) for a, b in itertools.pairwise(path)]
            eta = tuple(sum(along[: i + 1]) for i in range(len(mine)))
            routes[name] = ev.PlannedRoute(
                f"1.{seq}.{name}", path, tuple(mine), tuple(range(1, len(path))), eta
            )
        left = {
            t: "no robot can reach it"
            for t in inputs.visit
            if all(t not in r.targets for r in routes.values())
        }
        now = self.now()
        fact = ev.Planned(
            now, seq, now, tuple(t.kind for t in self.state.triggers), inputs.starts, routes, left
        )
        self.step(fact)
        return fact

    def answer(self, index: int = 0, *, ok: bool = True) -> None:
        command = self.inflight.pop(index)
        route_id = command.route.id if isinstance(command, Follow) else None
        if ok:
            self.step(ev.Acked(self.now(), command.robot, command.name, route_id))
        else:
            self.step(ev.Refused(self.now(), command.robot, command.name, "refused (test)", route_id))

    def answer_all(self) -> None:
        while self.inflight:
            self.answer()

    def drive(self, name: str) -> bool:
        """The robot does one thing of its route: reaches its next target, or finishes."""
        r = self.state.robots[name]
        if r.route is None or not r.route.accepted or r.route.stopping or r.link is not Link.UP:
            return False
        if r.route.held:  # told to hold: it stands until a plan gives it another route
            return False
        if r.route.targets:
            self.step(ev.Reached(self.now(), name, r.route.route_id, r.route.targets[0]))
        else:
            self.step(ev.RouteDone(self.now(), name, r.route.route_id))
        return True

    def finish(self, rounds: int = 300) -> None:
        """Robots that all answer, report and drive, until the mission ends; while it waits for
        robots taken out of it or areas that lift, the operator enables them and time passes."""
        for _ in range(rounds):
            if self.state.phase.terminal:
                return
            if self.state.phase is P.PAUSED:
                self.step(ev.ResumeRequested(self.now()))
            if self.state.waiting_for():
                lifts = [b.until_s for b in self.state.blocks.values() if b.until_s is not None]
                self.t = max([self.t, *lifts])
                for f in watch(self.state, self.now(), ReplanPolicy(), {}):
                    self.step(f)
                for name in self.state.robots:
                    if refusal(self.state, ev.RobotEnabled(self.t, name)) is None:
                        self.step(ev.RobotEnabled(self.now(), name))
            self.answer_all()
            self.report_all()
            if wants_plan(self.state):
                self.plan()
            self.answer_all()
            for name in ROBOTS:
                self.drive(name)
        raise AssertionError(f"the mission did not end: {self.state.phase}, triggers {self.state.triggers}")


def check_step(sim: Sim, before: MissionState, fact: ev.Fact, result: Step) -> None:
    after = result.state
    # A target is inspected at most once, and stays inspected.
    for n in result.notices:
        if n.kind == "target_inspected":
            sim.inspected[n.data["target"]] += 1
            assert sim.inspected[n.data["target"]] == 1, f"target {n.data['target']} inspected twice"
    for tid, t in before.targets.items():
        if t.status is TargetStatus.INSPECTED:
            assert after.targets[tid].status is TargetStatus.INSPECTED
    # No two robots have the same target ahead; nobody has a closed target ahead.
    ahead = [t for r in after.robots.values() if r.route is not None for t in r.route.targets]
    assert len(ahead) == len(set(ahead)), f"a target on two routes after {fact}"
    assert all(after.targets[t].open for t in ahead)
    # A robot taken out of the mission has no work (at most a route being stopped).
    for r in after.robots.values():
        if r.disabled or r.sent_home or r.fault is not None or r.link is not Link.UP:
            assert r.route is None or r.route.stopping or r.route.survey or not r.route.targets, (r, fact)
    for c in result.commands:
        if isinstance(c, Follow) and c.route.targets:
            r = after.robots[c.robot]
            assert r.available and r.route is not None and r.route.route_id == c.route.id, (r, fact)
            assert set(c.route.targets) <= set(r.route.targets) and all(
                after.targets[t].open for t in c.route.targets
            )
    # A plan starts every robot where it last reported since the last (re)start.
    if isinstance(fact, ev.Planned) and len(after.plans) > len(before.plans):
        for name, start in fact.starts.items():
            assert name in sim.reports, f"{name} planned without a report since the last start"
            last = sim.reports[name]
            assert start == (last.x, last.y), f"{name} planned from {start}, last reported at {last}"
        assert set(fact.routes) <= set(fact.starts)
    # Targets reserved for a robot being stopped are released only once it answered (or is gone).
    for name, r in before.robots.items():
        was = r.route
        now = after.robots[name].route
        if was is not None and was.stopping and was.targets and (now is None or now.route_id != was.route_id):
            answered = (
                isinstance(fact, ev.Acked | ev.Refused)
                and fact.robot == name
                and fact.command in ("hold", "return_home")
            )
            ended = ev.RobotLost | ev.LegFailed | ev.WayBlocked | ev.RouteDone  # it stopped by itself
            gone = isinstance(fact, ended) and fact.robot == name
            assert answered or gone or after.phase.terminal, f"{name}'s targets released by {fact}"
    # Every phase change is a notice, in order.
    phases = [n.data["phase"] for n in result.notices if n.kind == "phase"]
    assert [p.value for p, _ in after.phases[len(before.phases) :]] == phases


def check_end(sim: Sim) -> None:
    s = sim.state
    assert s.phase.terminal
    if s.phase is P.DONE:
        if any(t.status is TargetStatus.UNSERVED for t in s.targets.values()):
            assert not s.awaited(), "done with targets left while a robot or an area could come back"
        for t in s.targets.values():
            if t.kind == "task":
                assert t.status in (TargetStatus.INSPECTED, TargetStatus.REMOVED, TargetStatus.UNSERVED), t
                if t.status is TargetStatus.UNSERVED:
                    assert t.reason, t
                if t.status is TargetStatus.INSPECTED:
                    assert t.by in ROBOTS and sim.inspected[t.id] == 1
    assert replay(sim.journal) == s


# -- named scenarios -------------------------------------------------------------------------------


def test_a_mission_from_start_to_done() -> None:
    sim = Sim()
    sim.start()
    assert sim.state.phase is P.PLAN and not wants_plan(sim.state), "waits for every robot's first report"
    sim.report_all()
    assert wants_plan(sim.state)
    plan = sim.plan()
    assert sim.state.phase is P.DISPATCH
    assert {type(c) for c in sim.inflight} == {Follow} and len(sim.inflight) == len(plan.routes)
    sim.answer_all()
    assert sim.state.phase is P.MONITOR
    sim.finish()
    assert sim.state.phase is P.DONE and sum(sim.inspected.values()) == TASKS
    check_end(sim)


@pytest.mark.parametrize("order", ["old result first", "new goal accepted first"])
def test_a_replaced_route_failing_does_not_fail_the_robot(order: str) -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    old = sim.state.robots["ugv1"].route
    assert old is not None
    sim.step(ev.ReplanRequested(sim.now()))
    sim.plan()
    if order == "new goal accepted first":
        sim.answer_all()
    sim.step(ev.LegFailed(sim.now(), "ugv1", old.route_id, "preempted by a new goal", "ABORTED"))
    sim.step(ev.RouteDone(sim.now(), "ugv1", old.route_id))
    sim.answer_all()
    r = sim.state.robots["ugv1"]
    assert r.fault is None and r.available and r.route is not None and r.route.route_id != old.route_id
    assert sim.state.phase is P.MONITOR


def test_progress_on_a_replaced_route_still_counts_once() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    old = sim.state.robots["ugv1"].route
    assert old is not None and old.targets
    sim.step(ev.ReplanRequested(sim.now()))
    sim.plan({t: "uav1" for t in plan_inputs(sim.state).visit})  # everything to the drone now
    first = old.targets[0]
    sim.step(ev.Reached(sim.now(), "ugv1", old.route_id, first))  # before ugv1 heard of the new plan
    assert sim.state.targets[first].by == "ugv1"
    sim.step(ev.Reached(sim.now(), "uav1", sim.state.robots["uav1"].route.route_id, first))  # type: ignore[union-attr]
    sim.step(ev.Reached(sim.now(), "ugv1", "9.9.ugv1", 0))  # a route never given to it
    assert sim.inspected[first] == 1 and sim.state.targets[first].by == "ugv1"
    assert sim.state.targets[0].status is not TargetStatus.INSPECTED or first == 0


def test_a_stalled_robot_is_held_before_its_targets_go_to_others() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    mine = sim.state.robots["ugv2"].route.targets  # type: ignore[union-attr]
    sim.step(ev.Stalled(sim.now(), "ugv2", 25.0))
    assert sim.inflight == [Hold("ugv2")]
    assert not wants_plan(sim.state) and set(mine) <= sim.state.reserved()
    assert not set(mine) & set(plan_inputs(sim.state).visit), "not planned while it may still move"
    sim.answer()
    assert wants_plan(sim.state) and set(mine) <= set(plan_inputs(sim.state).visit)
    assert "ugv2" not in plan_inputs(sim.state).starts
    assert sim.state.robots["ugv2"].describe().startswith("faulted: no progress for 25 s")
    sim.finish()
    assert all(sim.state.targets[t].by != "ugv2" for t in mine)


def test_a_refused_pause_leaves_the_robot_moving_and_says_so() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    result = sim.step(ev.PauseRequested(sim.now()))
    assert sim.state.phase is P.PAUSED
    assert sorted(c.robot for c in result.commands if isinstance(c, Pause)) == sorted(
        n for n, r in sim.state.robots.items() if r.route is not None
    )
    robot = sim.inflight[0].robot
    sim.answer(0, ok=False)
    sim.answer_all()
    r = sim.state.robots[robot]
    assert r.pause_refused and not r.paused and "refused to pause" in r.describe()
    assert all(
        sim.state.robots[n].paused for n in sim.state.robots if n != robot and sim.state.robots[n].route
    )
    assert sim.drive(robot), "it keeps driving, and its inspections count"


def test_a_restart_keeps_the_operators_decisions() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    for fact in (ev.RobotDisabled(sim.now(), "ugv2"), ev.SentHome(sim.now(), ("uav1",))):
        assert refusal(sim.state, fact) is None
        commands = sim.step(fact).commands
        assert commands in ((Hold("ugv2"),), (ReturnHome("uav1"),))
    sim.answer_all()
    sim.crash()
    assert sim.state.robots["ugv2"].disabled and sim.state.robots["uav1"].sent_home
    assert not wants_plan(sim.state), "a restart waits for fresh reports"
    sim.report_all()
    inputs = plan_inputs(sim.state)
    assert list(inputs.starts) == ["ugv1"]
    sim.finish()
    assert {t.by for t in sim.state.targets.values() if t.by} == {"ugv1"} or not sim.inspected


def test_a_restart_holds_a_robot_that_was_being_stopped() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    sim.step(ev.BehindSchedule(sim.now(), "uav1", 0, 40.0))
    assert sim.inflight == [Hold("uav1")]
    sim.crash()  # the hold never reached the drone
    assert Hold("uav1") in sim.inflight and sim.state.robots["uav1"].route is not None
    assert sim.state.robots["uav1"].route.stopping  # type: ignore[union-attr]


def test_plan_numbers_and_route_ids_continue_across_a_restart() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.crash()
    sim.report_all()
    second = sim.plan()
    assert second.seq == 2 and all(r.route_id.startswith("1.2.") for r in second.routes.values())
    assert "resumed" in second.triggers


def test_a_mission_with_no_robot_left_waits_for_one_instead_of_ending() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    sim.drive("uav1")
    for r in ROBOTS:
        sim.step(ev.RobotLost(sim.now(), r, "no telemetry for 10 s"))
    sim.answer_all()
    assert wants_plan(sim.state)
    sim.plan()  # nobody to plan for: every target left is unserved
    assert sim.state.phase is P.MONITOR, "not done: the targets left wait for a robot"
    assert sim.state.waiting_for() == tuple(f"{r} (lost: no telemetry for 10 s)" for r in ROBOTS)
    sim.step(ev.ReplanRequested(sim.now()))  # the operator asks again: nothing changes
    sim.plan()
    assert sim.state.phase is P.MONITOR
    waits = [n.data for n in sim.notices if n.kind == "waiting"]
    assert waits == [{"waiting_for": list(sim.state.waiting_for())}] * 2, "said after each plan that waits"
    sim.step(ev.Reported(sim.now(), "ugv1", 0.0, 0.0, 1.0))
    assert sim.state.phase is P.REPLAN and [t.kind for t in sim.state.triggers] == ["robot_found"]
    assert list(plan_inputs(sim.state).starts) == ["ugv1"]
    sim.plan()
    sim.answer_all()
    while sim.drive("ugv1"):
        pass
    assert sim.state.phase is P.DONE, "done once every target is inspected, although two are still lost"
    assert all(t.status is TargetStatus.INSPECTED for t in sim.state.targets.values() if t.kind == "task")
    check_end(sim)


def test_the_operator_taking_out_every_robot_leaves_the_mission_waiting_for_one() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    sim.step(ev.RobotDisabled(sim.now(), "uav1"))
    sim.step(ev.SentHome(sim.now(), ("ugv1", "ugv2")))
    sim.answer_all()
    sim.plan()
    sim.answer_all()
    assert sim.state.phase is P.MONITOR
    assert sim.state.waiting_for() == ("uav1 (disabled)", "ugv1 (sent home)", "ugv2 (sent home)")
    assert refusal(sim.state, ev.RobotEnabled(sim.now(), "ugv2")) is None, "the mission still takes commands"
    sim.step(ev.RobotEnabled(sim.now(), "ugv2"))
    sim.report_all()
    sim.plan()
    assert set(sim.state.assigned()) == set(sim.state.open_targets()) and set(
        sim.state.assigned().values()
    ) == {"ugv2"}


@pytest.mark.parametrize("lifts", [True, False])
def test_a_target_behind_an_area_that_lifts_is_inspected_once_it_has(lifts: bool) -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    area = BlockedArea(centre=(0.0, 2.5), radius=0.5)
    until = 40.0 if lifts else None
    sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", until))
    sim.plan(unserved=frozenset({0}))  # the area cuts target 0 off
    sim.answer_all()
    for _ in range(TASKS):
        for name in ROBOTS:
            sim.drive(name)
    assert sim.state.targets[0].status is TargetStatus.UNSERVED
    if not lifts:  # nothing can change by itself: done, the target named unserved
        assert sim.state.phase is P.DONE and sim.state.targets[0].reason
        check_end(sim)
        return
    assert sim.state.phase is P.MONITOR
    assert sim.state.waiting_for() == ("blocked area 1 (lifts at 40 s)",)
    assert watch(sim.state, sim.t + 1.0, ReplanPolicy(), dict.fromkeys(ROBOTS, sim.t)) == []
    (lifted,) = watch(sim.state, 40.0, ReplanPolicy(), dict.fromkeys(ROBOTS, 40.0))
    sim.step(lifted)
    sim.report_all()
    sim.plan()
    assert 0 in sim.state.assigned()
    sim.finish()
    assert sim.state.targets[0].status is TargetStatus.INSPECTED
    check_end(sim)


def test_robots_heading_into_a_new_block_hold_until_the_replan_gives_them_a_way() -> None:
    """The block names the robots that would be in it before the replan reached them: they
    are told to hold at once (paused ones stay paused), keep their targets, are not watched for
    progress meanwhile, and take the next plan's routes; one that refuses to hold is said so."""
    sim = Sim.dispatched()
    routes = {n: sim.state.robots[n].route for n in ROBOTS}
    area = BlockedArea(centre=(1.0, 2.5), radius=0.3)
    result = sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", None, ("ugv1", "ugv2")))
    assert result.commands == (Hold("ugv1"), Hold("ugv2"))
    why = "its way ahead comes into blocked area 1"
    assert [n.data for n in result.notices if n.kind == "robot_held"] == [
        {"robot": r, "reason": why} for r in ("ugv1", "ugv2")
    ]
    for name in ("ugv1", "ugv2"):
        r = sim.state.robots[name]
        assert r.route is not None and r.route.held == why and r.route.targets == routes[name].targets  # type: ignore[union-attr]
        assert not r.following and r.available
        assert r.describe() == f"holding on route {r.route.route_id}: {why}"
    assert sim.state.robots["uav1"].following, "a robot not named goes on"
    # Held for longer than a stall or a lateness allows: the monitor leaves it be.
    policy = ReplanPolicy(stall_after_s=1.0, behind_schedule_s=1.0, behind_schedule_ratio=0.0)
    later = sim.t + 100.0
    facts = watch(sim.state, later, policy, dict.fromkeys(ROBOTS, later))
    assert {getattr(f, "robot", None) for f in facts} <= {"uav1"}
    sim.answer()  # ugv1 holds
    sim.answer(ok=False)  # ugv2 does not confirm: the operator hears it; it waits for the plan
    assert sim.state.robots["ugv1"].route.held == why  # type: ignore[union-attr]
    assert sim.state.robots["ugv2"].route.held == why  # type: ignore[union-attr]
    assert "ugv2 did not confirm it stopped" in sim.notices[-1].data["text"]
    sim.report_all()
    sim.plan()
    assert all(not sim.state.robots[n].route.held for n in ROBOTS if sim.state.robots[n].route)  # type: ignore[union-attr]
    assert any(isinstance(c, Follow) and c.robot == "ugv1" for c in sim.inflight)
    sim.finish()
    check_end(sim)


def test_a_map_update_and_a_way_a_robot_found_blocked_hold_the_robots_they_name() -> None:
    sim = Sim.dispatched()
    result = sim.step(ev.MapUpdated(sim.now(), 1, "update.yaml", 12, "survey", (), (), ("uav1",)))
    assert result.commands == (Hold("uav1"),)
    assert sim.state.robots["uav1"].route.held == (  # type: ignore[union-attr]
        "its way ahead comes near an obstacle found by map update 1 (survey)"
    )
    sim.answer_all()
    failed = sim.state.robots["ugv1"].route
    assert failed is not None
    area = BlockedArea(centre=(3.0, 2.5), radius=0.5)
    way = ev.WayBlocked(
        sim.now(), "ugv1", failed.route_id, "no path", "NO_VALID_PATH", 1, area, None, ("ugv1", "ugv2")
    )
    result = sim.step(way)
    assert result.commands == (Hold("ugv2"),), "the robot that found it has given its route up already"
    assert sim.state.robots["ugv1"].route is None
    assert sim.state.robots["ugv2"].route.held == "its way ahead comes into blocked area 1"  # type: ignore[union-attr]
    sim.finish()
    check_end(sim)


def test_a_hold_not_confirmed_before_a_restart_is_asked_again() -> None:
    sim = Sim.dispatched()
    area = BlockedArea(centre=(1.0, 2.5), radius=0.3)
    sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", None, ("ugv1",)))
    sim.crash()  # before ugv1 answered
    assert Hold("ugv1") in sim.inflight and sim.state.robots["ugv1"].route is None
    sim.finish()
    check_end(sim)


def test_a_paused_robot_heading_into_a_new_block_is_not_resumed_into_it() -> None:
    sim = Sim.dispatched()
    sim.step(ev.PauseRequested(sim.now()))
    sim.answer_all()
    assert sim.state.robots["ugv1"].paused
    area = BlockedArea(centre=(1.0, 2.5), radius=0.3)
    result = sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", None, ("ugv1",)))
    assert result.commands == (), "paused already: it stands"
    result = sim.step(ev.ResumeRequested(sim.now()))
    resumed = {c.robot for c in result.commands if c.name == "resume"}
    assert resumed == {"uav1", "ugv2"}, "the held robot waits for its new route"
    sim.answer_all()
    sim.report_all()
    sim.plan()
    assert any(isinstance(c, Follow) and c.robot == "ugv1" for c in sim.inflight)
    sim.finish()
    check_end(sim)


def test_a_robot_the_plan_strands_says_why_until_a_plan_gives_it_work() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    inputs = plan_inputs(sim.state)
    why = "no target to visit is reached from (0.00, 0.00) keeping the safety distance"
    routes = {
        "ugv1": ev.PlannedRoute("1.1.ugv1", ((0.5, 0.0), (1.0, 2.5)), (1,), (1,), (2.5,)),
    }
    fact = ev.Planned(sim.now(), 1, sim.t, ("mapped",), inputs.starts, routes, {}, stranded={"uav1": why})
    result = sim.step(fact)
    assert [n.data for n in result.notices if n.kind == "robot_stranded"] == [
        {"robot": "uav1", "reason": why}
    ]
    assert sim.state.robots["uav1"].describe() == f"idle: {why}"
    assert sim.state.robots["ugv2"].describe() == "idle"
    sim.answer_all()
    sim.step(ev.ReplanRequested(sim.now()))
    sim.plan()  # round robin: every robot gets work
    assert sim.state.robots["uav1"].stranded is None and sim.state.robots["uav1"].route is not None


def test_a_robot_that_never_reports_is_lost_and_planned_without() -> None:
    sim = Sim()
    sim.start()
    policy = ReplanPolicy(first_report_s=15.0, lost_after_s=100.0)
    for r in ("uav1", "ugv1"):
        sim.step(ev.Reported(sim.now(), r, 0.0, 0.0, 1.0))
    assert not wants_plan(sim.state)
    assert watch(sim.state, sim.state.waiting_since + 14.0, policy) == []
    (lost,) = watch(sim.state, sim.state.waiting_since + 16.0, policy)
    assert isinstance(lost, ev.RobotLost) and lost.robot == "ugv2" and "within 15 s" in lost.reason
    sim.step(lost)
    assert wants_plan(sim.state) and list(plan_inputs(sim.state).starts) == ["uav1", "ugv1"]


def test_the_monitor_decides_from_the_policy() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    policy = ReplanPolicy(lost_after_s=10.0, stall_after_s=20.0, battery_threshold=0.2, behind_schedule_s=1e9)
    t = sim.t
    heard = dict.fromkeys(ROBOTS, t + 15.0)
    assert watch(sim.state, t + 19.0, policy, heard) == [], "heard recently, moved recently"
    stalled = watch(sim.state, t + 21.0, policy, heard)
    assert {type(f) for f in stalled} == {ev.Stalled}
    assert {f.robot for f in stalled} == {n for n, r in sim.state.robots.items() if r.following}
    lost = watch(sim.state, t + 26.0, policy, heard)
    assert {type(f) for f in lost} == {ev.RobotLost} and len(lost) == len(ROBOTS)
    sim.step(ev.Reported(sim.now(), "ugv1", 0.0, 0.0, 0.1))
    (low,) = [f for f in watch(sim.state, sim.t, policy, dict.fromkeys(ROBOTS, sim.t)) if f.robot == "ugv1"]
    assert isinstance(low, ev.BatteryLow)
    assert sim.step(low).commands == (ReturnHome("ugv1"),)


def test_operator_requests_that_do_not_fit_are_refused_and_change_nothing() -> None:
    sim = Sim()
    assert refusal(sim.state, ev.PauseRequested(0.0)) == "pause: no mission is running (phase IDLE)"
    sim.start()
    assert "nothing to pause yet" in (refusal(sim.state, ev.PauseRequested(0.0)) or "")
    assert "not paused" in (refusal(sim.state, ev.ResumeRequested(0.0)) or "")
    assert "unknown robot 'x'" in (refusal(sim.state, ev.RobotDisabled(0.0, "x")) or "")
    assert "already enabled" in (refusal(sim.state, ev.RobotEnabled(0.0, "ugv1")) or "")
    assert "no target 99" in (refusal(sim.state, ev.TargetRemoved(0.0, 99)) or "")
    assert "no target" in (refusal(sim.state, ev.TargetRemoved(0.0, DEPOT)) or "")


def test_facts_round_trip_through_the_journal_encoding() -> None:
    sim = Sim()
    sim.start()
    sim.report_all()
    sim.plan()
    sim.answer_all()
    sim.step(ev.PauseRequested(sim.now()))
    sim.step(ev.HomeKnown(sim.now(), "ugv1", 1.5, 1.5))
    sim.step(ev.Acked(sim.now(), "ugv1", "return_home", None, ((4.0, 2.0), (3.0, 1.5), (1.5, 1.5))))
    import json

    for fact in sim.journal:
        data = json.loads(json.dumps(ev.encode(fact)))
        assert ev.decode(fact.kind, fact.at_s, data) == fact
    with pytest.raises(ev.EventDecodeError, match="report event: x"):
        ev.decode("report", 0.0, {"robot": "a", "y": 1.0, "battery": 1.0})
    with pytest.raises(ev.EventDecodeError, match="unknown fact kind"):
        ev.decode("telepathy", 0.0, {})


# -- generated sequences -------------------------------------------------------------------------

ACTIONS = (
    "report",
    "report",
    "report",
    "reach",
    "reach",
    "done",
    "fail",
    "lost",
    "stalled",
    "late",
    "battery",
    "plan",
    "plan",
    "plan",
    "answer",
    "answer",
    "answer",
    "answer",
    "pause",
    "resume",
    "replan",
    "add",
    "remove",
    "disable",
    "enable",
    "home",
    "crash",
    "monitor",
    "block",
    "unblock",
    "way",
    "abort",
)


def _route_id(data: st.DataObject, sim: Sim, robot: str) -> str:
    r = sim.state.robots[robot]
    choices = [*sorted(r.routes), "7.7.bogus"]
    if r.route is not None:
        choices += [r.route.route_id] * 3
    return data.draw(st.sampled_from(choices))


def act(sim: Sim, data: st.DataObject, action: str) -> None:
    robot = data.draw(st.sampled_from(ROBOTS))
    now = sim.now(data.draw(st.sampled_from([0.1, 1.0, 7.0])))
    tid = data.draw(st.integers(0, TASKS + 2))
    fact: ev.Fact | None = None
    match action:
        case "report":
            x, y = data.draw(st.sampled_from([(0.0, 0.0), (1.0, 2.0), (3.0, 2.5)]))
            fact = ev.Reported(now, robot, x, y, data.draw(st.sampled_from([1.0, 0.6, 0.1])))
        case "reach":
            fact = ev.Reached(now, robot, _route_id(data, sim, robot), tid)
        case "done":
            fact = ev.RouteDone(now, robot, _route_id(data, sim, robot))
        case "fail":
            fact = ev.LegFailed(now, robot, _route_id(data, sim, robot), "aborted", "ABORTED")
        case "lost":
            fact = ev.RobotLost(now, robot, "link lost")
        case "stalled":
            fact = ev.Stalled(now, robot, 30.0)
        case "late":
            fact = ev.BehindSchedule(now, robot, tid, 40.0)
        case "battery":
            fact = ev.BatteryLow(now, robot, 0.1, 0.2)
        case "plan":
            if wants_plan(sim.state):
                inputs = plan_inputs(sim.state)
                names = list(inputs.starts)
                assign = {t: data.draw(st.sampled_from(names)) for t in inputs.visit} if names else {}
                drop = (
                    frozenset(data.draw(st.sets(st.sampled_from(inputs.visit))))
                    if inputs.visit
                    else frozenset()
                )
                sim.plan(assign, drop)
            return
        case "answer":
            if sim.inflight:
                sim.answer(data.draw(st.integers(0, len(sim.inflight) - 1)), ok=data.draw(st.booleans()))
            return
        case "pause":
            fact = ev.PauseRequested(now)
        case "resume":
            fact = ev.ResumeRequested(now)
        case "replan":
            fact = ev.ReplanRequested(now)
        case "add":
            new = max(sim.state.targets, default=-1) + 1
            fact = ev.TargetAdded(now, new, (float(new), 4.0), (float(new), 3.5))
        case "remove":
            fact = ev.TargetRemoved(now, tid)
        case "disable":
            fact = ev.RobotDisabled(now, robot)
        case "enable":
            fact = ev.RobotEnabled(now, robot)
        case "home":
            fact = ev.SentHome(now, (robot,))
        case "crash":
            sim.crash()
            return
        case "block":
            area = BlockedArea(centre=(float(tid), 2.5), radius=0.5)
            held = tuple(data.draw(st.sets(st.sampled_from(ROBOTS), max_size=2)))  # heading into it
            fact = ev.AreaBlocked(now, sim.state.last_area_id + 1, area, "test", now + 20.0, held)
        case "unblock":
            fact = ev.AreaUnblocked(now, data.draw(st.integers(0, sim.state.last_area_id + 1)))
        case "way":
            area = BlockedArea(centre=(float(tid), 2.5), radius=0.5)
            route_id = _route_id(data, sim, robot)
            held = tuple(data.draw(st.sets(st.sampled_from(ROBOTS), max_size=2)))
            fact = ev.WayBlocked(
                now, robot, route_id, "no path", "NO_VALID_PATH", sim.state.last_area_id + 1, area, None, held
            )
        case "monitor":
            for f in watch(sim.state, now, ReplanPolicy(), {}):
                sim.step(f)
            return
        case "abort":
            if data.draw(st.integers(0, 9)) == 0:  # now and then
                fact = ev.AbortRequested(now)
    if fact is None:
        return
    operator = isinstance(
        fact,
        ev.PauseRequested
        | ev.ResumeRequested
        | ev.ReplanRequested
        | ev.TargetAdded
        | ev.TargetRemoved
        | ev.RobotDisabled
        | ev.RobotEnabled
        | ev.SentHome
        | ev.AreaBlocked
        | ev.AreaUnblocked
        | ev.AbortRequested,
    )
    if operator and refusal(sim.state, fact) is not None:
        return  # refused: the runner journals nothing
    sim.step(fact)


@settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_generated_missions_with_crashes_keep_every_invariant(data: st.DataObject) -> None:
    sim = Sim()
    sim.start()
    for _ in range(data.draw(st.integers(0, 80))):
        act(sim, data, data.draw(st.sampled_from(ACTIONS)))
    sim.finish()
    check_end(sim)


def test_a_robot_sent_home_is_sent_again_when_an_area_is_blocked_on_its_way_or_one_lifts() -> None:
    sim = Sim.dispatched()
    sim.step(ev.SentHome(sim.now(), ("ugv1",)))
    sim.inflight.clear()
    no_way = f"ugv1: {NO_WAY_HOME}: closed in; it holds where it is"
    sim.step(ev.Refused(sim.now(), "ugv1", "return_home", no_way))
    r = sim.state.robots["ugv1"]
    assert r.not_going_home == no_way and r.describe() == f"sent home, not going: {no_way}"
    assert r.home_pending == 0
    area = BlockedArea(centre=(0.0, 2.5), radius=0.5)
    step = sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", None, ("ugv1",)))
    assert step.commands == (ReturnHome("ugv1"),), "the runner named it: on its way home, sent again"
    assert any("ugv1 is sent home again" in n.data.get("text", "") for n in step.notices)
    assert sim.state.robots["ugv1"].home_pending == 1
    sim.inflight.clear()
    sim.crash()  # the answer is lost with the daemon: it is asked again
    assert ReturnHome("ugv1") in sim.inflight and sim.state.robots["ugv1"].home_pending == 1
    sim.inflight.clear()
    sim.step(ev.Refused(sim.now(), "ugv1", "return_home", no_way))
    step = sim.step(ev.AreaUnblocked(sim.now(), 1, "the operator unblocked it"))
    assert ReturnHome("ugv1") in step.commands, "it may have a way home now"
    sim.inflight.clear()
    sim.step(ev.Acked(sim.now(), "ugv1", "return_home"))
    r = sim.state.robots["ugv1"]
    assert r.sent_home and r.not_going_home is None and r.home_pending == 0 and r.describe() == "sent home"
    assert replay(sim.journal) == sim.state
    sim.crash()  # answered: not asked again
    assert ReturnHome("ugv1") not in sim.inflight
    # Going home, another area comes and goes: it is not sent again (it had a way).
    sim.step(ev.AreaBlocked(sim.now(), 2, area, "the operator blocked it", None, ()))
    assert ReturnHome("ugv1") not in sim.step(ev.AreaUnblocked(sim.now(), 2, "lifted")).commands


def test_a_return_not_going_home_for_a_lost_link_is_not_taken_for_no_way_home() -> None:
    sim = Sim.dispatched()
    sim.step(ev.SentHome(sim.now(), ("ugv1",)))
    sim.inflight.clear()
    sim.step(ev.Refused(sim.now(), "ugv1", "return_home", "ugv1: return_home rejected (no_link)"))
    r = sim.state.robots["ugv1"]
    assert r.not_going_home is None and r.home_pending == 0 and r.describe() == "sent home"


def test_a_block_while_a_return_home_is_in_flight_sends_it_again_after_it() -> None:
    sim = Sim.dispatched()
    sim.step(ev.SentHome(sim.now(), ("ugv1",)))  # not answered yet: its route is stopping
    area = BlockedArea(centre=(0.0, 2.5), radius=0.5)
    step = sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", None, ("ugv1",)))
    assert step.commands == (ReturnHome("ugv1"),) and sim.state.robots["ugv1"].home_pending == 2
    sim.step(ev.Acked(sim.now(), "ugv1", "return_home"))
    assert sim.state.robots["ugv1"].home_pending == 1
    sim.crash()
    assert ReturnHome("ugv1") in sim.inflight, "the second is asked again"


def test_a_robot_going_home_on_a_low_battery_is_asked_again_after_a_restart_and_when_an_area_lifts() -> None:
    sim = Sim.dispatched()
    assert sim.step(ev.BatteryLow(sim.now(), "ugv1", 0.1, 0.2)).commands == (ReturnHome("ugv1"),)
    sim.inflight.clear()
    sim.crash()  # before it answered: it is told to go home again, not to hold
    assert ReturnHome("ugv1") in sim.inflight and Hold("ugv1") not in sim.inflight
    sim.inflight.clear()
    sim.report_all(battery=0.1)
    no_way = f"ugv1: {NO_WAY_HOME}: closed in; it holds where it is"
    sim.step(ev.Refused(sim.now(), "ugv1", "return_home", no_way))
    assert sim.state.robots["ugv1"].describe() == f"faulted: battery 10% under 20%; not going home: {no_way}"
    area = BlockedArea(centre=(0.0, 2.5), radius=0.5)
    sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", None, ()))
    assert ReturnHome("ugv1") in sim.step(ev.AreaUnblocked(sim.now(), 1, "lifted")).commands


def test_a_robots_home_and_the_way_it_was_sent_home_by_are_kept_until_it_is_enabled() -> None:
    sim = Sim.dispatched()
    sim.step(ev.HomeKnown(sim.now(), "ugv1", 1.5, 1.5))
    sim.step(ev.SentHome(sim.now(), ("ugv1",)))
    sim.inflight.clear()
    way = ((6.0, 2.5), (3.0, 4.0), (1.5, 1.5))
    sim.step(ev.Acked(sim.now(), "ugv1", "return_home", None, way))
    sim.crash()
    r = sim.state.robots["ugv1"]
    assert r.home == (1.5, 1.5) and r.home_path == way, "both survive a restart"
    sim.step(ev.RobotEnabled(sim.now(), "ugv1"))
    r = sim.state.robots["ugv1"]
    assert r.home_path == () and r.home == (1.5, 1.5), "enabled: no way home, the same home"


def test_a_robot_whose_way_home_fails_is_named_not_going_home_and_not_sent_again_by_itself() -> None:
    sim = Sim.dispatched()
    sim.step(ev.SentHome(sim.now(), ("ugv1",)))
    sim.inflight.clear()
    sim.step(ev.Acked(sim.now(), "ugv1", "return_home"))
    late = sim.step(ev.LegFailed(sim.now(), "ugv2", "ugv2:home", "not sent home", "aborted"))
    assert not late.notices and sim.state.robots["ugv2"].not_going_home is None, "only a robot sent home"
    step = sim.step(ev.LegFailed(sim.now(), "ugv1", "ugv1:home", "the goal was aborted", "ABORTED"))
    why = "it stopped on its way home: the goal was aborted (ABORTED)"
    assert [n.data["text"] for n in step.notices if n.kind == "note"] == [f"ugv1: {why}"]
    r = sim.state.robots["ugv1"]
    assert r.describe() == f"sent home, not going: {why}" and r.fault is None
    area = BlockedArea(centre=(0.0, 2.5), radius=0.5)
    sim.step(ev.AreaBlocked(sim.now(), 1, area, "the operator blocked it", None, ()))
    lifted = sim.step(ev.AreaUnblocked(sim.now(), 1, "lifted"))
    assert ReturnHome("ugv1") not in lifted.commands, "(it may be its own failsafe: a battery landing)"
    sim.step(ev.SentHome(sim.now(), ("ugv1",)))  # the operator sends it again
    sim.step(ev.Acked(sim.now(), "ugv1", "return_home"))
    assert sim.state.robots["ugv1"].describe() == "sent home", "going again"


def test_a_way_home_found_blocked_is_blocked_and_the_robot_sent_home_again() -> None:
    sim = Sim.dispatched()
    sim.step(ev.SentHome(sim.now(), ("ugv1",)))
    sim.inflight.clear()
    sim.step(ev.Acked(sim.now(), "ugv1", "return_home", None, ((4.0, 4.0), (1.5, 1.5))))
    area = BlockedArea(centre=(3.0, 3.0), radius=0.5)
    step = sim.step(ev.WayBlocked(sim.now(), "ugv1", "ugv1:home", "no path", "NO_VALID_PATH", 1, area))
    assert step.commands == (ReturnHome("ugv1"),) and 1 in sim.state.blocks
    assert any("its way home was blocked" in n.data.get("text", "") for n in step.notices)
    other = sim.step(ev.WayBlocked(sim.now(), "ugv2", "ugv2:home", "no path", "NO_VALID_PATH", 2, area))
    assert ReturnHome("ugv2") not in other.commands, "not sent home: not sent again"
