"""The mission monitor: what the policy makes of the state at a moment, as facts to journal.

The fold knows no thresholds: every decision that depends on the daemon's policy (a robot is
lost, late, stalled, low on battery) is taken here and journaled as a fact, so that replaying
the journal gives the same mission whatever the policy is on the next start.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from adapters.types import Telemetry

from . import events as ev
from .phases import MissionPhase
from .policy import ReplanPolicy
from .state import Link, MissionState, RobotState

P = MissionPhase

#: A report is journaled when the robot moved this far, or its charge changed this much,
#: since the last journaled one, or after ``REPORT_EVERY_S`` mission seconds.
REPORT_MOVE_M = 0.5
REPORT_BATTERY = 0.01
REPORT_EVERY_S = 5.0


def watch(
    state: MissionState, now: float, policy: ReplanPolicy, heard: Mapping[str, float] | None = None
) -> list[ev.Fact]:
    """The facts the policy concludes at mission time ``now``; ``heard`` is when each robot's
    telemetry last arrived, journaled or not (by default its last journaled report)."""
    if not state.phase.active:
        return []
    heard = heard or {}
    out: list[ev.Fact] = [
        ev.AreaUnblocked(now, i, "its time ran out")
        for i, b in state.blocks.items()
        if b.until_s is not None and now >= b.until_s
    ]
    for r in state.robots.values():
        fact = _lost(state, r, now, policy, max(r.reported_at, heard.get(r.name, -math.inf)))
        if fact is None and r.link is Link.UP:
            fact = _battery(r, now, policy)
            if fact is None and state.phase is not P.PAUSED:
                fact = _stalled(r, now, policy) or _late(r, now, policy)
        if fact is not None:
            out.append(fact)
    return out


def _lost(
    state: MissionState, r: RobotState, now: float, policy: ReplanPolicy, heard: float
) -> ev.Fact | None:
    if r.link is Link.UNKNOWN and now - state.waiting_since > policy.first_report_s:
        since = "the daemon restarted" if state.restarts else "the mission started"
        return ev.RobotLost(now, r.name, f"no telemetry within {policy.first_report_s:g} s of when {since}")
    if r.link is Link.UP and now - heard > policy.lost_after_s:
        return ev.RobotLost(now, r.name, f"no telemetry for {policy.lost_after_s:g} s")
    return None


def _battery(r: RobotState, now: float, policy: ReplanPolicy) -> ev.Fact | None:
    if r.fault is None and not r.sent_home and r.battery < policy.battery_threshold:
        return ev.BatteryLow(now, r.name, r.battery, policy.battery_threshold)
    return None


def _stalled(r: RobotState, now: float, policy: ReplanPolicy) -> ev.Fact | None:
    if r.following and not r.paused and now - r.still_since > policy.stall_after_s:
        return ev.Stalled(now, r.name, round(now - r.still_since, 1))
    return None


def _late(r: RobotState, now: float, policy: ReplanPolicy) -> ev.Fact | None:
    route = r.route
    if not r.following or route is None or not route.due or r.paused:
        return None
    target, due = min(route.due.items(), key=lambda kv: kv[1])
    margin = max(policy.behind_schedule_s, policy.behind_schedule_ratio * (due - route.accepted_at))
    if now > due + margin:
        return ev.BehindSchedule(now, r.name, target, round(now - due, 1))
    return None


def worth_journaling(last: ev.Reported | None, t: Telemetry, now: float) -> bool:
    """Whether a telemetry message says enough that is new to be journaled as a report."""
    if last is None:
        return True
    return (
        math.hypot(t.x - last.x, t.y - last.y) >= REPORT_MOVE_M
        or abs(t.battery - last.battery) >= REPORT_BATTERY
        or t.moving != last.moving
        or now - last.at_s >= REPORT_EVERY_S
    )
