"""When the monitor steps in: orchestration policy as data, read from the daemon's config."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class ReplanPolicy:
    """Thresholds of the mission monitor, in mission seconds unless named otherwise.

    ``lost_after_s``: no telemetry for this long and the robot is lost. ``battery_threshold``:
    under this state of charge the robot is sent home and planned around. A robot is behind
    schedule when later than ``behind_schedule_s`` or ``behind_schedule_ratio`` of its leg,
    whichever is more. ``stall_after_s``: a robot following a route that has not moved
    (further than the mission's stall radius) for this long has stalled. ``first_report_s``:
    how long the mission waits for each robot's first telemetry before the first plan (and
    after a restart) before it plans without it. ``replan_time_limit_s``: the solver's limit
    for replans. ``reconnect_s``: wall seconds between attempts to reach a robot that could
    not be connected.
    """

    lost_after_s: float = 10.0
    battery_threshold: float = 0.2
    behind_schedule_s: float = 30.0
    behind_schedule_ratio: float = 0.5
    stall_after_s: float = 20.0
    first_report_s: float = 15.0
    replan_time_limit_s: float = 1.0
    reconnect_s: float = 5.0
