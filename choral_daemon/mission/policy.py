"""When the monitor steps in: orchestration policy as data, read from the daemon's config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from pydantic import Field

from planners.schema import FILE_CONFIG

#: A day: no threshold of the monitor is sensibly longer.
MAX_SECONDS = 86_400.0
Seconds = Annotated[float, Field(gt=0, le=MAX_SECONDS, description="a number of seconds in (0, 86400]")]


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
    not be connected. ``block_codes``, ``block_radius_m``, ``block_ttl_s``: a robot whose route
    fails with one of these codes (its own planner found no way) blocks a circle of that radius
    just ahead of it, for robots of its platform, for that many seconds, and is replanned.

    Its fields' annotations are the schema of the daemon config's ``[policy]`` table.
    """

    __pydantic_config__ = FILE_CONFIG

    lost_after_s: Seconds = 10.0
    battery_threshold: Annotated[float, Field(ge=0, le=1, description="a state of charge in 0..1")] = 0.2
    behind_schedule_s: Seconds = 30.0
    behind_schedule_ratio: Annotated[float, Field(ge=0, le=100)] = 0.5
    stall_after_s: Seconds = 20.0
    first_report_s: Annotated[float, Field(ge=0, le=MAX_SECONDS)] = 15.0
    replan_time_limit_s: Annotated[
        float, Field(gt=0, le=3600, description="a number of seconds in (0, 3600]")
    ] = 1.0
    reconnect_s: Seconds = 5.0
    # A ground robot whose own planner finds no path (Nav2's NO_VALID_PATH) blocks the way ahead
    # of it for robots of its kind: a circle of block_radius_m, for block_ttl_s.
    block_codes: tuple[str, ...] = ("NO_VALID_PATH",)
    block_radius_m: Annotated[float, Field(gt=0, le=100, description="metres in (0, 100]")] = 1.0
    block_ttl_s: Annotated[float, Field(gt=0, le=604_800, description="seconds in (0, 604800]")] = 600.0
