"""The SURVEY phase's camera: frames fused into a voxel map while the surveyor flies its pattern.

Two cameras share one shape (:class:`SurveyCamera`), which the runner's survey drives:

- :class:`SimulatedSurvey` (``survey = "simulated"``): the daemon's own simulated camera shoots
  every frame spacing along the survey route as the surveyor's reports pass it
  (:class:`CameraTrigger`), and the frames are rendered and fused off the event loop, one at a
  time (:class:`FrameFuser`);
- :class:`CameraSurvey` (``survey = "camera"``): a real camera's ROS 2 topics over Zenoh
  (:class:`adapters.zenoh_camera.CameraSubscription`), paired and fused as they arrive by a
  :class:`planners.mapping.live.LiveMapper` on a worker thread; the pose from the camera's pose
  topic or from the surveyor's telemetry through the camera mount. It says when the camera is
  lost (:meth:`CameraSurvey.lost`): no frame within ``first_frame_s`` of the start, or none for
  ``silence_s`` since the last.

Either gives the map over the mission map's extent and what the survey did
(:class:`SurveyOutcome`); with a truth to compare against, its accuracy.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from adapters.types import Telemetry
from adapters.zenoh_camera import DEFAULT_TOPICS, CameraStreamError, CameraSubscription, topic_name
from planners.grid import SemanticGrid
from planners.mapping import SurveyParams, SurveySession
from planners.mapping.bag import frame_of, message_types, pose_of, stamp_ns
from planners.mapping.collapse import CollapseParams, GridExtent, collapse, observed_columns
from planners.mapping.coverage import CoveragePlan, coverage_path, frame_positions, rectangle
from planners.mapping.errors import MappingError
from planners.mapping.frames import PinholeCamera
from planners.mapping.live import LiveMapper, LiveStats
from planners.mapping.pairing import FramePairer, Pose
from planners.mapping.segmenters import Segmenter, onnx_segmenter
from planners.mapping.simulate import MapAccuracy, evaluate
from planners.mapping.voxels import OccupancyParams, SemanticParams, VoxelMap

from .spec import MissionSpec


class SurveyError(Exception):
    """The survey could not be flown or was cut short; the mission fails with this reason."""


class RouteProgress:
    """How far along a route a robot is, from its reported positions in turn.

    The track's progress is its nearest point on the route's legs from the current leg on (the
    earliest leg within ``tolerance`` metres of the nearest, so that a track at a corner or at
    home, where legs meet, stays on the leg it is flying)."""

    def __init__(self, route: Sequence[tuple[float, float]], tolerance: float) -> None:
        w = np.asarray(route, dtype=np.float64).reshape(-1, 2)
        self._points = w
        self._from = w[:-1]
        self._step = w[1:] - w[:-1]
        self._len = np.hypot(self._step[:, 0], self._step[:, 1])
        self._at = np.concatenate([[0.0], np.cumsum(self._len)])  # arc length at each leg start
        self._tolerance = tolerance
        self.leg = 0
        self.here: tuple[float, float] = (float(w[0, 0]), float(w[0, 1]))

    @classmethod
    def shooting(cls, route: Sequence[tuple[float, float]], spacing: float) -> RouteProgress:
        """The progress a camera shooting every ``spacing`` metres follows: within a quarter of
        the shortest leg or the spacing. (Legs under a quarter of the spacing do not count: a
        route bent around an area has some of millimetres where it meets the outline, and a
        tolerance that small lets a report's noise jump the progress to a later pass.)"""
        legs = np.hypot(*np.diff(np.asarray(route, dtype=np.float64).reshape(-1, 2), axis=0).T)
        moves = legs[legs >= 0.25 * spacing]
        return cls(route, 0.25 * min(spacing, float(moves.min()) if moves.size else spacing))

    def advance(self, x: float, y: float) -> float:
        """The metres flown along the route, the robot now at ``(x, y)``."""
        self.here = (x, y)
        if self.leg >= self._len.size:  # a one-point route
            return 0.0
        a, d, length = self._from[self.leg :], self._step[self.leg :], self._len[self.leg :]
        along = ((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / np.maximum(length, 1e-12) ** 2
        t = np.clip(along, 0.0, 1.0)
        miss = np.hypot(a[:, 0] + t * d[:, 0] - x, a[:, 1] + t * d[:, 1] - y)
        j = int(np.argmax(miss <= miss.min() + self._tolerance))
        self.leg += j
        return float(self._at[self.leg] + t[j] * length[j])

    def ahead(self) -> tuple[tuple[float, float], ...]:
        """The route still to fly: from the last reported position, the current leg's end on."""
        rest = self._points[self.leg + 1 :]
        return (self.here, *((float(x), float(y)) for x, y in rest))


class CameraTrigger:
    """A camera that shoots every ``spacing`` metres along the planned route (each leg split
    evenly, as :func:`planners.mapping.coverage.frame_positions` does), a shot once the
    surveyor's reported track has passed it (its :class:`RouteProgress`, within a quarter of
    the shortest leg or spacing). The shots are fixed points, so a thinner stream of reports (a
    loaded ground station) takes the same frames, not chords across the pattern's corners.
    """

    def __init__(self, route: Sequence[tuple[float, float]], spacing: float) -> None:
        self.shots = frame_positions(route, spacing)  # every waypoint among them
        gaps = np.diff(self.shots, axis=0)
        self._shot_at = np.concatenate([[0.0], np.cumsum(np.hypot(gaps[:, 0], gaps[:, 1]))])
        self.progress = RouteProgress.shooting(route, spacing)
        self.taken = 0  # shots taken so far

    def advance(self, x: float, y: float) -> list[tuple[float, float]]:
        """The shots passed flying from the last reported position to ``(x, y)``."""
        progress = self.progress.advance(x, y)
        end = int(np.searchsorted(self._shot_at, progress + 1e-6, side="right"))
        out = [(float(px), float(py)) for px, py in self.shots[self.taken : end]]
        self.taken = max(self.taken, end)
        return out

    def rest(self) -> list[tuple[float, float]]:
        """The shots not yet taken, all at once (the route is flown to its end)."""
        out = [(float(px), float(py)) for px, py in self.shots[self.taken :]]
        self.taken = len(self.shots)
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

    def __init__(self, session: SurveySession, route: Sequence[tuple[float, float]]) -> None:
        self.session = session
        self.trigger = CameraTrigger(route, session.plan.frame_spacing)
        self.busy_s = 0.0
        self._shots: asyncio.Queue[tuple[float, float] | None] = asyncio.Queue()

    def moved_to(self, x: float, y: float) -> None:
        for xy in self.trigger.advance(x, y):
            self._shots.put_nowait(xy)

    def reroute(self, route: Sequence[tuple[float, float]]) -> None:
        """The rest of the flight goes along ``route`` (from where the surveyor is) instead."""
        self.trigger = CameraTrigger(route, self.session.plan.frame_spacing)

    def finish(self) -> None:
        """The route is flown: the shots not yet taken are taken."""
        for xy in self.trigger.rest():
            self._shots.put_nowait(xy)

    def close(self) -> None:
        self._shots.put_nowait(None)

    def _observe(self, x: float, y: float) -> None:
        start = time.perf_counter()
        self.session.observe(x, y)
        self.busy_s += time.perf_counter() - start

    async def run(self) -> None:
        """Fuse shots until :meth:`close`."""
        while (xy := await self._shots.get()) is not None:
            await asyncio.to_thread(self._observe, *xy)


@dataclass(frozen=True, slots=True)
class SurveyOutcome:
    """What a survey did: frames received, fused, dropped (queue full) and unpaired; rays cast,
    voxel blocks; fusion speed; its map's accuracy against the truth (None: not scored)."""

    source: str
    received: int
    fused: int
    dropped: int
    unpaired: int
    rays: int
    voxel_blocks: int
    fused_per_s: float
    accuracy: MapAccuracy | None
    error: str = ""


class SurveyCamera(Protocol):
    """The survey's camera as the runner drives it."""

    source: str
    plan: CoveragePlan

    async def start(self, route: Sequence[tuple[float, float]]) -> None:
        """The flight begins along ``route`` (from the surveyor's home, back to it)."""

    def reroute(self, route: Sequence[tuple[float, float]]) -> None:
        """The rest of the flight goes along ``route`` (from where the surveyor is) instead."""

    def on_telemetry(self, t: Telemetry) -> None: ...

    def lost(self, *, final: bool = False) -> str | None: ...

    async def run(self) -> None: ...

    async def drain(self, *, flown: bool) -> None:
        """The flight is over (``flown``: the surveyor completed the route; else it was cut)."""
        ...

    async def close(self, *, abandon: bool = False) -> None: ...

    def result(self) -> tuple[SemanticGrid, SurveyOutcome]: ...


class SimulatedSurvey:
    """``survey = "simulated"``: the daemon's own camera over the mission's map."""

    source = "simulated"

    def __init__(self, truth: SemanticGrid, spec: MissionSpec) -> None:
        self.session = survey_session(truth, spec)
        self.plan = self.session.plan
        self._fuser: FrameFuser | None = None

    @property
    def fuser(self) -> FrameFuser:
        if self._fuser is None:
            raise RuntimeError("the simulated survey is not started: call start() first")
        return self._fuser

    async def start(self, route: Sequence[tuple[float, float]]) -> None:
        self._fuser = FrameFuser(self.session, route)

    def reroute(self, route: Sequence[tuple[float, float]]) -> None:
        self.fuser.reroute(route)

    def on_telemetry(self, t: Telemetry) -> None:
        self.fuser.moved_to(t.x, t.y)

    def lost(self, *, final: bool = False) -> str | None:
        return None  # it cannot stop

    async def run(self) -> None:
        await self.fuser.run()

    async def drain(self, *, flown: bool) -> None:
        if flown:  # the surveyor's last reports may come after its word that the route is done
            self.fuser.finish()

    async def close(self, *, abandon: bool = False) -> None:
        self.fuser.close()

    def result(self) -> tuple[SemanticGrid, SurveyOutcome]:
        grid, stats = self.session.result()
        busy = self.fuser.busy_s
        outcome = SurveyOutcome(
            source=self.source,
            received=stats.frames,
            fused=stats.frames,
            dropped=0,
            unpaired=0,
            rays=stats.rays,
            voxel_blocks=stats.voxel_blocks,
            fused_per_s=stats.frames / busy if busy > 0 else 0.0,
            accuracy=stats.accuracy,
        )
        return grid, outcome


def camera_altitude(truth: SemanticGrid, spec: MissionSpec, camera: PinholeCamera) -> float:
    """The survey's altitude: the mission's, or where a pixel covers the simulated survey's
    ground sample distance (0.8 cells)."""
    if spec.survey_altitude_m is not None:
        return spec.survey_altitude_m
    return SurveyParams().gsd * truth.resolution * camera.intrinsics.fx


@dataclass(slots=True)
class _Clock:
    """Wall time (monotonic seconds) of the survey's start and of the flight's end."""

    started: float | None = None
    flown: float | None = None


class CameraSurvey:
    """``survey = "camera"``: a camera's topics over Zenoh, fused as they arrive.

    Constructing it plans the pattern and loads the segmenter (no network); :meth:`start`
    opens the subscription (off the event loop); :meth:`run` fuses until :meth:`close`.
    """

    source = "zenoh"

    def __init__(self, truth: SemanticGrid, spec: MissionSpec, robot: str) -> None:
        self.truth = truth
        self.spec = spec
        self.robot = robot
        cam, seg = spec.camera, spec.segmentation
        self.settings = cam
        try:
            self.camera = PinholeCamera.from_fov(cam.width, cam.height, cam.hfov_deg)
            self.altitude = camera_altitude(truth, spec, self.camera)
            x0, y0 = truth.origin
            w, h = truth.size_m
            self.plan = coverage_path(
                rectangle(x0, y0, x0 + w, y0 + h),
                self.camera,
                altitude=self.altitude,
                side_overlap=SurveyParams().side_overlap,
                forward_overlap=SurveyParams().forward_overlap,
                extend_edges=True,
            )
        except MappingError as e:
            raise SurveyError(f"survey: the camera's coverage pattern cannot be planned: {e}") from None
        names = [c.name for c in truth.classes]
        self.embeddings = seg.semantics == "embeddings"
        self.class_embeddings: np.ndarray[Any, np.dtype[np.float64]] | None = None
        if self.embeddings:
            missing = [n for n in names if n not in seg.class_embeddings]
            unknown = sorted(set(seg.class_embeddings) - set(names))
            dims = {len(v) for v in seg.class_embeddings.values()}
            if missing or unknown or len(dims) != 1:
                raise SurveyError(
                    "segmentation.class_embeddings: expected one embedding of one length for each of "
                    f"the map's classes ({', '.join(names)}); missing {missing or 'none'}, "
                    f"unknown {unknown or 'none'}"
                )
            self.class_embeddings = np.asarray([seg.class_embeddings[n] for n in names], dtype=np.float64)
        self.segmenter: Segmenter | None = None
        if seg.source == "onnx":
            assert seg.model is not None
            try:
                self.segmenter = onnx_segmenter(
                    seg.model,
                    names,
                    mean=seg.mean,
                    std=seg.std,
                    output=seg.output,
                    model_classes=seg.model_classes,
                    class_map=seg.class_map,
                    embedding_dim=None if self.class_embeddings is None else self.class_embeddings.shape[1],
                    threads=seg.threads,
                )
            except MappingError as e:
                raise SurveyError(f"segmentation: {e}") from None
        ns = robot if cam.namespace is None else cam.namespace
        color = cam.color or DEFAULT_TOPICS["compressed" if cam.compressed else "color"]
        self.topics = {
            "color": topic_name(ns, color),
            "depth": topic_name(ns, cam.depth),
            "info": topic_name(ns, cam.info),
        }
        if cam.pose_source == "topic":
            self.topics["pose"] = topic_name(ns, cam.pose)
        semantic = None if self.segmenter is not None else ("embeddings" if self.embeddings else "probs")
        if semantic is not None:
            self.topics[semantic] = topic_name(ns, seg.topic)
        self.vmap = VoxelMap(
            truth.resolution,
            n_classes=None if self.embeddings else len(names),
            embedding_dim=None if self.class_embeddings is None else int(self.class_embeddings.shape[1]),
            occupancy=OccupancyParams(max_range=cam.max_range_m),
            semantics=SemanticParams(alpha=SurveyParams().alpha),
        )
        pairer = FramePairer(
            ("depth",) if semantic is None else ("depth", semantic),
            max_dt_s=cam.max_dt_s,
            pose_gap_s=cam.pose_gap_s,
        )
        where = f"{self.topics['color']} on {', '.join([*cam.connect, *cam.listen])}"
        self.where = where
        self.mapper = LiveMapper(
            self.vmap,
            pairer,
            lambda parts: frame_of(
                parts, self.topics, segmenter=self.segmenter, embeddings=self.embeddings, source=where
            ),
            queue_frames=cam.queue_frames,
            block_s=cam.block_s,
        )
        types = message_types(compressed=cam.compressed)
        self.subscription = CameraSubscription(
            self.topics, types, self._on_message, connect=cam.connect, listen=cam.listen
        )
        self._clock = _Clock()
        self._poses: ThreadPoolExecutor | None = None
        self._closed = False
        self._lock = threading.Lock()

    # -- receiving --------------------------------------------------------------------------

    def _on_message(self, role: str, msg: Any) -> None:
        """A decoded message, on a Zenoh thread (it may block: back-pressure)."""
        if role == "pose":
            self.mapper.offer_pose(stamp_ns(msg), pose_of(msg))
        else:
            self.mapper.offer(role, stamp_ns(msg), msg)

    def on_telemetry(self, t: Telemetry) -> None:
        """The surveyor's report, on the event loop: the camera's pose when it comes from telemetry."""
        if self.settings.pose_source != "telemetry" or self._poses is None:
            return
        dx, dy, dz = self.settings.mount.offset_m
        pose = Pose((t.x + dx, t.y + dy, self.altitude + dz), self.settings.mount.quaternion)
        # Wall clock, as the camera's stamps; offered on a thread of its own (it may block).
        self._poses.submit(self.mapper.offer_pose, time.time_ns(), pose)

    async def start(self, route: Sequence[tuple[float, float]]) -> None:
        """Subscribe to the camera's topics; :class:`SurveyError` when the session cannot open."""
        if self.settings.pose_source == "telemetry":
            self._poses = ThreadPoolExecutor(max_workers=1, thread_name_prefix="survey-pose")
        try:
            await asyncio.to_thread(self.subscription.open)
        except CameraStreamError as e:
            raise SurveyError(f"survey: the camera ({self.where}): {e}") from None
        self._clock.started = time.monotonic()

    def reroute(self, route: Sequence[tuple[float, float]]) -> None:
        pass  # the camera streams on its own, wherever the surveyor flies

    def lost(self, *, final: bool = False) -> str | None:
        """Why the camera counts as lost now, or None; ``final``: once the flight is over and
        the frames on their way are in, whether it stopped before the flight's end."""
        started = self._clock.started
        if started is None or (self._clock.flown is not None) != final:
            return None
        now = time.monotonic() if self._clock.flown is None else self._clock.flown
        s = self.mapper.stats()
        if final and s.received == 0:
            return f"the camera sent no frame during the survey flight ({self.where}){self._why_not(s)}"
        if final and s.last_s is not None and now - s.last_s > self.settings.silence_s:
            return (
                f"the camera stopped {now - s.last_s:.0f} s before the survey flight ended, after "
                f"{s.received} frames ({self.where}){self._why_not(s)}"
            )
        if s.received == 0:
            if now - started > self.settings.first_frame_s:
                return (
                    f"the camera sent no frame within {self.settings.first_frame_s:g} s of the survey's "
                    f"start ({self.where}){self._why_not(s)}"
                )
            return None
        if s.last_s is not None and now - s.last_s > self.settings.silence_s:
            return (
                f"the camera stopped: no frame for {self.settings.silence_s:g} s after "
                f"{s.received} frames ({self.where}){self._why_not(s)}"
            )
        if s.fused == 0 and s.failed >= 10:
            return f"the camera's frames cannot be used ({self.where}): {s.error}"
        return None

    def _why_not(self, s: LiveStats) -> str:
        err = self.subscription.error or s.error
        return f"; {err}" if err else ""

    async def run(self) -> None:
        """Fuse frames on a worker thread until :meth:`close`."""
        try:
            await asyncio.to_thread(self.mapper.run)
        except asyncio.CancelledError:
            self.mapper.stop()  # the thread ends after its frame
            raise

    async def drain(self, *, flown: bool) -> None:
        """The flight is over: take the frames still on their way for ``settle_s`` (those
        queued are fused before the map is made)."""
        self._clock.flown = time.monotonic()
        await asyncio.sleep(self.settings.settle_s)

    async def close(self, *, abandon: bool = False) -> None:
        """Unsubscribe, then let the worker fuse what it has (or, ``abandon``, stop it)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if abandon:
            self.mapper.stop()
        await asyncio.to_thread(self.subscription.close)
        if self._poses is not None:
            self._poses.shutdown(wait=True, cancel_futures=True)
        await asyncio.to_thread(self.mapper.finish)

    def result(self) -> tuple[SemanticGrid, SurveyOutcome]:
        """The map over the mission map's extent (after :meth:`run` has ended) and the outcome."""
        cam = self.settings
        extent = GridExtent.of(self.truth)
        s = self.mapper.stats()
        if s.fused == 0:
            grid = self.truth  # never used: nothing was mapped
            accuracy = None
        else:
            grid = collapse(
                self.vmap,
                self.truth.classes,
                extent,
                params=CollapseParams(height_threshold=cam.height_threshold_m, ground_z=cam.ground_z_m),
                class_embeddings=self.class_embeddings,
                depot=self.truth.depot,
                source=f"survey:{self.where}",
            )
            accuracy = (
                evaluate(self.truth, grid, observed=observed_columns(self.vmap, extent))
                if cam.score
                else None
            )
        error = self.subscription.error or s.error
        outcome = SurveyOutcome(
            source=self.source,
            received=s.received,
            fused=s.fused,
            dropped=s.dropped,
            unpaired=s.unpaired,
            rays=s.rays,
            voxel_blocks=self.vmap.n_blocks,
            fused_per_s=s.fused_per_s,
            accuracy=accuracy,
            error=error,
        )
        return grid, outcome


def survey_camera(truth: SemanticGrid, spec: MissionSpec, robot: str) -> SurveyCamera:
    """The mission's survey camera (``simulated`` or ``camera``) for the surveyor ``robot``."""
    if spec.survey == "camera":
        return CameraSurvey(truth, spec, robot)
    return SimulatedSurvey(truth, spec)
