"""The mission state machine as an explicit transition table."""

from __future__ import annotations

from enum import StrEnum


class MissionPhase(StrEnum):
    IDLE = "IDLE"
    SURVEY = "SURVEY"
    MAP = "MAP"
    PLAN = "PLAN"
    DISPATCH = "DISPATCH"
    MONITOR = "MONITOR"
    REPLAN = "REPLAN"
    PAUSED = "PAUSED"
    DONE = "DONE"
    ABORTED = "ABORTED"
    FAILED = "FAILED"

    @property
    def terminal(self) -> bool:
        return self in (MissionPhase.DONE, MissionPhase.ABORTED, MissionPhase.FAILED)

    @property
    def active(self) -> bool:
        return not self.terminal and self is not MissionPhase.IDLE


P = MissionPhase
_ACTIVE = (P.SURVEY, P.MAP, P.PLAN, P.DISPATCH, P.MONITOR, P.REPLAN, P.PAUSED)

#: phase -> the phases it may move to.
TRANSITIONS: dict[MissionPhase, frozenset[MissionPhase]] = {
    P.IDLE: frozenset({P.SURVEY, P.FAILED}),
    P.SURVEY: frozenset({P.MAP, P.ABORTED, P.FAILED}),
    P.MAP: frozenset({P.PLAN, P.ABORTED, P.FAILED}),
    P.PLAN: frozenset({P.DISPATCH, P.DONE, P.ABORTED, P.FAILED}),
    P.DISPATCH: frozenset({P.MONITOR, P.REPLAN, P.PAUSED, P.DONE, P.ABORTED, P.FAILED}),
    P.MONITOR: frozenset({P.REPLAN, P.PAUSED, P.DONE, P.ABORTED, P.FAILED}),
    P.REPLAN: frozenset({P.DISPATCH, P.DONE, P.PAUSED, P.ABORTED, P.FAILED}),
    P.PAUSED: frozenset({P.MONITOR, P.REPLAN, P.ABORTED, P.FAILED}),
    P.DONE: frozenset(),
    P.ABORTED: frozenset(),
    P.FAILED: frozenset(),
}
assert set(TRANSITIONS) == set(MissionPhase)
assert all(P.ABORTED in TRANSITIONS[p] for p in _ACTIVE)


class TransitionError(Exception):
    def __init__(self, current: MissionPhase, wanted: MissionPhase) -> None:
        allowed = ", ".join(sorted(TRANSITIONS[current])) or "none (the mission has ended)"
        super().__init__(f"cannot go from {current} to {wanted}; allowed: {allowed}")
        self.current = current
        self.wanted = wanted


def check_transition(current: MissionPhase, wanted: MissionPhase) -> None:
    if wanted not in TRANSITIONS[current]:
        raise TransitionError(current, wanted)
