"""The SURVEY phase's camera: frames taken along the surveyor's reported track and fused."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, replace

import numpy as np

from planners.grid import SemanticGrid
from planners.mapping import SurveyParams, SurveySession

from .spec import MissionSpec


class SurveyError(Exception):
    """The survey could not be flown or was cut short; the mission fails with this reason."""


@dataclass(slots=True)
class CameraTrigger:
    """A camera that shoots every ``spacing`` metres flown, the track known from position
    reports: between two reports the shots lie on the straight line joining them."""

    at: tuple[float, float]
    spacing: float
    to_next: float = 0.0  # metres still to fly before the next shot

    def advance(self, x: float, y: float) -> list[tuple[float, float]]:
        """The shots taken flying from the last reported position to ``(x, y)``."""
        x0, y0 = self.at
        step = math.hypot(x - x0, y - y0)
        out: list[tuple[float, float]] = []
        along = self.to_next
        while along <= step:
            f = along / step if step > 0 else 1.0
            out.append((x0 + f * (x - x0), y0 + f * (y - y0)))
            along += self.spacing
        self.at, self.to_next = (x, y), along - step
        return out


def survey_session(truth: SemanticGrid, spec: MissionSpec) -> SurveySession:
    """The simulated camera's survey of ``truth`` with the mission's survey settings."""
    params = SurveyParams(noise=spec.survey_noise)
    if spec.survey_altitude_m is not None:
        fx = params.camera().intrinsics.fx
        params = replace(params, gsd=spec.survey_altitude_m / (truth.resolution * fx))
    return SurveySession.over(truth, params, np.random.default_rng(spec.survey_seed))


class FrameFuser:
    """Fuses the frames shot along the track, one at a time, off the event loop."""

    def __init__(self, session: SurveySession, start: tuple[float, float]) -> None:
        self.session = session
        self.trigger = CameraTrigger(start, session.plan.frame_spacing)
        self._shots: asyncio.Queue[tuple[float, float] | None] = asyncio.Queue()

    def moved_to(self, x: float, y: float) -> None:
        for xy in self.trigger.advance(x, y):
            self._shots.put_nowait(xy)

    def close(self) -> None:
        self._shots.put_nowait(None)

    async def run(self) -> None:
        """Fuse shots until :meth:`close`."""
        while (xy := await self._shots.get()) is not None:
            await asyncio.to_thread(self.session.observe, *xy)
