"""``choral demo``: the daemon in-process on a built-in scenario with simulated robots."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import math
import socket
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from adapters.geo import GeoOrigin
from adapters.sim import Fault
from adapters.types import RobotUpdate, Telemetry
from planners.grid import CellKind
from planners.scenarios import scenario

from ..config import ConfigError, DaemonConfig, parse_fault
from ..daemon import Daemon
from ..journal import EventRecord
from ..mission import MissionPhase, MissionRunner, MissionSpec, ReplanPolicy
from ..mission.spec import CameraSettings
from ..sitl_fleet import DEMO_ORIGIN, SitlCamera, sitl_fleet
from ..view.channels import STATUS_COLOURS, describe, lighter
from .daemon import configure_logging

#: m/s: the demo's survey flight is faster than its inspection flights.
DEMO_SURVEY_SPEED = 4.0
#: Mission seconds the demo lets a mission wait for a robot or an area to come back.
DEMO_WAIT_S = 120.0
#: Camera faults ``--inject`` takes (``camera_stop:uav1:60``): the drone's camera stops.
CAMERA_FAULTS = {"camera_stop": "stop", "camera_no_depth": "no_depth"}
#: The demo camera's frames per metre of the coverage pattern's frame spacing (above 1: overlap).
CAMERA_OVERSAMPLING = 1.2
SURVEYS = ("camera", "simulated", "none")


def parse_injection(text: str, robots: Sequence[str]) -> tuple[str, str]:
    """``KIND:ROBOT:SECONDS[:DURATION]`` -> (robot, fault text for :func:`parse_fault`); camera
    faults (``camera_stop``) come back as ``camera:stop:SECONDS``."""
    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise ConfigError(
            f"--inject {text!r}: expected KIND:ROBOT:SECONDS[:DURATION], e.g. link_loss:ugv1:20"
        )
    kind, robot, *rest = parts
    if robot not in robots:
        raise ConfigError(f"--inject {text!r}: unknown robot {robot!r}; robots: {', '.join(robots)}")
    if kind in CAMERA_FAULTS:
        try:
            seconds = [float(v) for v in rest]
        except ValueError:
            seconds = [-1.0]
        if not all(math.isfinite(v) and v >= 0 for v in seconds):
            raise ConfigError(f"--inject {text!r}: SECONDS[:DURATION] must be numbers >= 0")
        return robot, ":".join(["camera", CAMERA_FAULTS[kind], *rest])
    fault = ":".join([kind, *rest])
    parse_fault(fault)
    return robot, fault


def demo_camera(
    scenario_name: str, endpoint: str, faults: Sequence[str]
) -> tuple[SitlCamera, CameraSettings]:
    """The demo's fake camera and the mission's settings that reach it: the simulated survey's
    camera (96 x 72 px, 60 degrees) at its rate for the survey speed, its colour as JPEG."""
    from planners.mapping.simulate import SurveyParams, SurveySession

    sc = scenario(scenario_name)
    params = SurveyParams()
    session = SurveySession.over(sc.grid, params, np.random.default_rng(0))
    rate = CAMERA_OVERSAMPLING * DEMO_SURVEY_SPEED / session.plan.frame_spacing
    cam = params.camera()
    sim = SitlCamera(
        endpoint=endpoint, world=scenario_name, rate=round(rate, 2), color="jpeg", faults=tuple(faults)
    )
    settings = CameraSettings(
        connect=(endpoint,),
        compressed=True,
        width=cam.width,
        height=cam.height,
        hfov_deg=params.hfov_deg,
        height_threshold_m=params.height_threshold * sc.grid.resolution,
        silence_s=2.0,
        settle_s=0.3,
        score=True,
    )
    return sim, settings


#: Events about one robot that the progress lines show.
_ROBOT_EVENTS = ("robot_lost", "robot_found", "leg_failed", "battery_low", "behind_schedule", "stalled")


class Progress:
    """One terminal line per event that matters, plus a running count."""

    def __init__(self, total: int, out: TextIO) -> None:
        self.total = total
        self.done = 0
        self.out = out

    def __call__(self, e: EventRecord) -> None:
        d = e.data
        if e.type == "target_inspected":
            self.done += 1
            line = f"target {d['target']:>3} inspected by {d['robot']}  [{self.done}/{self.total}]"
        elif e.type == "target_unserved":
            line = f"target {d['target']:>3} unserved: {d['reason']}"
        elif e.type in ("robot_stranded", "robot_held", "survey_started"):
            line = describe(e.type, e.at_s, d)
        elif e.type == "waiting":
            line = f"waiting for {', '.join(d['waiting_for'])}"
        elif e.type == "phase":
            line = f"phase {d['phase']}"
        elif e.type == "survey":
            iou = ", ".join(f"{k} {v:.3f}" for k, v in d["iou"].items())
            via = ""
            if d.get("source") == "zenoh":
                via = (
                    f" from the camera over Zenoh ({d['frames_received']} received, {d['frames_dropped']} "
                    f"dropped, {d['frames_unpaired']} unpaired; {d['fused_per_s']:.0f} fused/s)"
                )
            short = f" (cut short: {d['reason']})" if d.get("reason") else ""
            line = (
                f"survey: {d['frames']} frames fused{via}; IoU {iou}; targets {d['surveyed_targets']} found, "
                f"{d['recovered']}/{d['true_targets']} true ones recovered, {d['spurious']} spurious{short}"
            )
        elif e.type == "camera_lost":
            then = "plans on what was mapped" if d.get("plan") else "fails"
            line = f"camera lost: {d['robot']}: {d['reason']}; the mission {then}"
        elif e.type == "failed":
            line = f"mission failed: {d['reason']}"
        elif e.type == "plan_failed":
            again = "the routes stand" if d.get("retry_s") is not None else "the last attempt"
            line = f"no plan (attempt {d['attempt']} of {d['attempts']}; {again}): {d['error']}"
        elif e.type == "plan":
            n = {r: len(route["targets"]) for r, route in d["routes"].items()}
            line = f"plan #{d['seq']} ({','.join(d['triggers'])}): {n}, solve {d['solve_ms']:.0f} ms"
        elif e.type in (
            "robot_lost",
            "robot_found",
            "leg_failed",
            "battery_low",
            "behind_schedule",
            "stalled",
        ):
            line = f"{e.type.replace('_', ' ')}: {d.get('robot')} {d.get('reason', '')}".rstrip()
        else:
            return
        print(f"[{e.at_s:7.1f} s] {line}", file=self.out, flush=True)


def render_mission(
    report: dict[str, Any],
    plans: list[dict[str, Any]],
    tracks: dict[str, list[tuple[float, float]]],
    replans: list[tuple[float, dict[str, tuple[float, float]]]],
    grid_name: str,
    path: Path,
    *,
    survey: Survey | None = None,
) -> None:
    """Routes as planned (dashed, first plan), as driven (solid), replans marked; the survey's
    coverage path (dotted) and the track flown along it (thin) lighter than the inspection
    routes, and its distance apart from theirs in the legend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    grid = scenario(grid_name).grid
    kinds = np.zeros(grid.labels.shape, dtype=np.uint8)
    kinds[grid.kind_mask(CellKind.TERRAIN)] = 1
    kinds[grid.kind_mask(CellKind.OBSTACLE)] = 2
    w, h = grid.size_m
    fig, ax = plt.subplots(figsize=(10, 8), dpi=110)
    ax.imshow(
        kinds,
        origin="lower",
        extent=(0, w, 0, h),
        cmap=ListedColormap(["#ffffff", "#d9c8a0", "#404040"]),
        vmin=0,
        vmax=2,
        interpolation="nearest",
    )
    colours = plt.get_cmap("tab10")
    names = [r["name"] for r in report["robots"]]
    for i, name in enumerate(names):
        c = colours(i % 10)
        if plans:
            planned = plans[0]["routes"].get(name)
            if planned and planned["path"]:
                p = np.array(planned["path"])
                ax.plot(p[:, 0], p[:, 1], "--", color=c, lw=1.0, alpha=0.6)
        track = np.array(tracks.get(name, [])).reshape(-1, 2)
        robot = next(r for r in report["robots"] if r["name"] == name)
        flown = survey is not None and survey.robot == name and len(survey.track) > 1
        surveyed_m = _length(survey.track) if survey is not None and flown else 0.0
        if flown and survey is not None:
            light = lighter(c, 0.5)
            if len(survey.waypoints) > 1:
                pattern = np.array(survey.waypoints)
                ax.plot(pattern[:, 0], pattern[:, 1], ":", color=light, lw=0.7)
            along = np.array(survey.track)
            ax.plot(
                along[:, 0],
                along[:, 1],
                "-",
                color=light,
                lw=0.8,
                label=f"{name}: survey, {surveyed_m:.0f} m",
            )
        if len(track):
            ax.plot(
                track[:, 0],
                track[:, 1],
                "-",
                color=c,
                lw=1.8,
                label=f"{name}: {robot['targets_inspected']} targets, "
                f"{max(0.0, robot['distance_m'] - surveyed_m):.0f} m ({robot['final_state']})",
            )
    for at_s, positions in replans:
        for x, y in positions.values():
            ax.plot(x, y, marker="*", ms=12, color="red", mec="black")
        ax.annotate(f"replan {at_s:.0f} s", next(iter(positions.values()), (0, 0)), fontsize=7)
    for t in report["targets"]:
        ax.plot(*t["xy"], "o", ms=4, color=STATUS_COLOURS.get(t["status"], STATUS_COLOURS["pending"]))
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_title(
        f"CHORAL mission {report['mission']}: {report['outcome']}  (dashed: first plan; solid: driven; "
        f"light: survey; stars: replans)",
        fontsize=9,
    )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.06), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


@dataclass(slots=True)
class Survey:
    """The survey as the PNG draws it: its coverage path and the track flown along it."""

    robot: str
    waypoints: list[tuple[float, float]]
    track: list[tuple[float, float]] = field(default_factory=list)


def _length(points: Sequence[tuple[float, float]]) -> float:
    return sum(math.dist(a, b) for a, b in itertools.pairwise(points))


def quiet_logs() -> None:
    """The demo prints its own progress; of the log only warnings and worse, on stderr, as JSON lines."""
    configure_logging("warning", "stderr")


async def run_demo(
    *,
    scenario_name: str,
    time_scale: float,
    injections: Sequence[str],
    out: Path,
    time_limit_s: float,
    drones: str | None = None,
    ground: str = "sim",
    survey: str = "camera",
    on_camera_loss: str = "fail",
    record: bool = False,
    view: tuple[str, int] | None = None,
    stream: TextIO | None = None,
) -> dict[str, Any]:
    """Run the demo mission; with ``record``, record it to ``out/mission.mcap``; with ``view``,
    serve the live Foxglove view on that (host, port) while it runs. ``survey = "camera"`` (the
    default) surveys through the fake camera riding on a fake drone over MAVLink (``drones``
    defaults to ``mavlink`` with it, ``sim`` otherwise)."""
    stream = stream or sys.stdout
    if survey not in SURVEYS:
        raise ConfigError(f"--survey {survey!r}: expected one of {', '.join(SURVEYS)}")
    if drones is None:
        drones = "mavlink" if survey == "camera" else "sim"
    if survey == "camera" and drones != "mavlink":
        raise ConfigError(
            "--survey camera: the fake camera rides on a fake drone over MAVLink; use --drones mavlink "
            "(the default with it) or --survey simulated"
        )
    sc = scenario(scenario_name)
    names = [r.name for r in sc.team.robots]
    faults: dict[str, list[Fault]] = {n: [] for n in names}
    camera_faults: list[str] = []
    for text in injections:
        robot, fault = parse_injection(text, names)
        if fault.startswith("camera:"):
            camera_faults.append(fault.removeprefix("camera:"))
            continue
        faults[robot].append(parse_fault(fault))
    surveyor = next((r.name for r in sc.team.robots if r.platform.value == "aerial"), None)
    bad = [t for t in injections if t.split(":")[0] in CAMERA_FAULTS and t.split(":")[1] != surveyor]
    if bad or (camera_faults and survey != "camera"):
        raise ConfigError(
            f"--inject {(bad or injections)[0]!r}: camera faults go to the surveyor's camera "
            f"({surveyor}) with --survey camera"
        )
    depot = sc.grid.depot or (0.0, 0.0)
    camera: SitlCamera | None = None
    camera_settings = CameraSettings()
    if survey == "camera":
        from adapters.sitl import free_port

        endpoint = f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"
        camera, camera_settings = demo_camera(scenario_name, endpoint, camera_faults)
    fleet = sitl_fleet(
        sc.team.robots,
        faults,
        default_start=depot,
        time_scale=time_scale,
        drones=drones,
        ground=ground,
        camera=camera,
    )
    with tempfile.TemporaryDirectory(prefix="choral-demo-") as state:
        async with fleet as robot_configs:
            config = DaemonConfig(
                socket=Path(state) / "choral.sock",
                state_dir=Path(state),
                time_scale=time_scale,
                robots=robot_configs,
                # A wall second of silence at least: at a fast time scale a busy machine's
                # hiccup is not a lost robot.
                policy=ReplanPolicy(lost_after_s=max(5.0, 1.0 * time_scale), replan_time_limit_s=1.0),
                source="choral demo",
                origin=GeoOrigin(*DEMO_ORIGIN),
            )
            daemon = Daemon(config, default_start=depot)
            progress = Progress(0, stream)  # the total is known once the map is loaded
            replans: list[tuple[float, dict[str, tuple[float, float]]]] = []
            async with daemon, contextlib.AsyncExitStack() as viewing:
                if record or view is not None:
                    await _watch(viewing, daemon, out if record else None, view, stream)
                spec = MissionSpec(
                    name=f"demo-{scenario_name}",
                    scenario=scenario_name,
                    safety_distance=sc.safety_distance,
                    time_limit_s=time_limit_s,
                    survey=survey,
                    survey_speed=DEMO_SURVEY_SPEED,
                    on_camera_loss=on_camera_loss,
                    camera=camera_settings,
                )
                t0 = time.monotonic()
                await daemon.submit(spec)
                runner = daemon.running("demo")

                tracks: dict[str, list[tuple[float, float]]] = {}
                surveyed: list[Survey] = []

                def on_update(u: RobotUpdate) -> None:
                    if isinstance(u, Telemetry):
                        flying = runner.state.survey is not None and runner.state.survey.status == "flying"
                        if flying and surveyed and surveyed[0].robot == u.robot:
                            track = surveyed[0].track
                        else:
                            track = tracks.setdefault(u.robot, [])
                        if not track or math.dist(track[-1], (u.x, u.y)) > 0.05:
                            track.append((u.x, u.y))

                daemon.fleet.subscribe(on_update)

                def on_event(e: EventRecord) -> None:
                    if e.type == "survey_started":
                        waypoints = [(float(x), float(y)) for x, y in e.data["waypoints"]]
                        surveyed[:] = [Survey(str(e.data["robot"]), waypoints)]
                    if e.type == "plan" and e.data.get("seq", 1) > 1:
                        starts = {n: (float(x), float(y)) for n, (x, y) in e.data["starts"].items()}
                        replans.append((e.at_s, starts))
                    if e.type == "phase" and e.data["phase"] == "MAP":
                        progress.total = int(e.data["targets"])
                    progress(e)

                daemon.subscribe(on_event)
                await until_finished(runner, stream)
                wall = time.monotonic() - t0
                report = daemon.status()
                plans = [e.data for e in daemon.journal.events(runner.mission_id) if e.type == "plan"]
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
        render_mission(
            report,
            plans,
            tracks,
            replans,
            scenario_name,
            out / "mission.png",
            survey=next(iter(surveyed), None),
        )
    inspected = sum(t["status"] == "inspected" for t in report["targets"])
    print(
        f"mission {report['outcome']}: {inspected}/{len(report['targets'])} targets inspected, "
        f"{len(report['replans']) - 1} replan(s), {report['at_s']:.0f} mission s in {wall:.1f} s wall",
        file=stream,
    )
    recorded = f", {out / 'mission.mcap'}" if record else ""
    print(f"wrote {out / 'report.json'}{recorded} and {out / 'mission.png'}", file=stream)
    return report


async def _watch(
    stack: contextlib.AsyncExitStack,
    daemon: Daemon,
    out: Path | None,
    view: tuple[str, int] | None,
    stream: TextIO,
) -> None:
    """Start the view's feed, and the recorder (to ``out/mission.mcap``) or the live server."""
    from ..view import LiveView, MissionFeed, Recorder

    feed = await stack.enter_async_context(MissionFeed(daemon))
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        await stack.enter_async_context(
            Recorder(feed, out, fixed_name="mission.mcap", max_file_bytes=1 << 40, max_total_bytes=1 << 40)
        )
    if view is not None:
        live = await stack.enter_async_context(LiveView(feed, *view))
        if live.url is not None:
            print(
                f"live view: open {live.url} in Foxglove (layout: config/foxglove-layout.json)", file=stream
            )


async def until_finished(runner: MissionRunner, stream: TextIO, wait_s: float = DEMO_WAIT_S) -> None:
    """Wait for the mission to end; a crash of the mission is raised here instead of hanging.
    A mission left waiting for ``wait_s`` mission seconds for a robot or an area to come back
    (targets left that no robot can serve now) is aborted: the demo has no operator to bring
    a robot back."""
    finished = asyncio.ensure_future(runner.finished.wait())
    crashed = asyncio.ensure_future(runner.wait_crashed())
    since: float | None = None
    try:
        while not (finished.done() or crashed.done()):
            await asyncio.wait({finished, crashed}, timeout=0.2)
            waiting = runner.state.waiting_for()
            since = None if not waiting else runner.now() if since is None else since
            if since is not None and runner.now() - since >= wait_s and not runner.ended():
                print(
                    f"the mission waited {wait_s:g} s for {', '.join(waiting)}: the demo aborts it",
                    file=stream,
                )
                await runner.abort()
    finally:
        for task in (finished, crashed):
            task.cancel()
    if crashed.done() and not crashed.cancelled() and not finished.done():
        raise RuntimeError(f"mission {runner.spec.name} crashed") from crashed.result()


def demo_succeeded(report: dict[str, Any]) -> bool:
    return report["phase"] == MissionPhase.DONE.value and all(
        t["status"] == "inspected" for t in report["targets"]
    )
