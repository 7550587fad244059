"""``choral demo``: the daemon in-process on a built-in scenario with simulated robots."""

from __future__ import annotations

import asyncio
import json
import math
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from adapters.sim import Fault
from adapters.types import RobotUpdate, Telemetry
from planners.grid import CellKind
from planners.scenarios import scenario

from ..config import ConfigError, DaemonConfig, parse_fault
from ..daemon import Daemon
from ..journal import EventRecord
from ..mission import MissionPhase, MissionRunner, MissionSpec, ReplanPolicy
from ..sitl_fleet import sitl_fleet
from .daemon import configure_logging

#: m/s: the demo's survey flight is faster than its inspection flights.
DEMO_SURVEY_SPEED = 4.0


def parse_injection(text: str, robots: Sequence[str]) -> tuple[str, str]:
    """``KIND:ROBOT:SECONDS[:DURATION]`` -> (robot, fault text for :func:`parse_fault`)."""
    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise ConfigError(
            f"--inject {text!r}: expected KIND:ROBOT:SECONDS[:DURATION], e.g. link_loss:ugv1:20"
        )
    kind, robot, *rest = parts
    if robot not in robots:
        raise ConfigError(f"--inject {text!r}: unknown robot {robot!r}; robots: {', '.join(robots)}")
    fault = ":".join([kind, *rest])
    parse_fault(fault)
    return robot, fault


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
        elif e.type == "phase":
            line = f"phase {d['phase']}"
        elif e.type == "survey_started":
            line = (
                f"survey: {d['robot']} flies {d['length_m']:.0f} m at {d['altitude_m']:.1f} m, "
                f"a frame every {d['frame_spacing_m']:.1f} m"
            )
        elif e.type == "survey":
            iou = ", ".join(f"{k} {v:.3f}" for k, v in d["iou"].items())
            line = (
                f"survey: {d['frames']} frames fused; IoU {iou}; targets {d['surveyed_targets']} found, "
                f"{d['recovered']}/{d['true_targets']} true ones recovered, {d['spurious']} spurious"
            )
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
) -> None:
    """Routes as planned (dashed, first plan), as driven (solid), replans marked."""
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
        if len(track):
            ax.plot(
                track[:, 0],
                track[:, 1],
                "-",
                color=c,
                lw=1.8,
                label=f"{name}: {robot['targets_inspected']} targets, {robot['distance_m']:.0f} m "
                f"({robot['final_state']})",
            )
    for at_s, positions in replans:
        for x, y in positions.values():
            ax.plot(x, y, marker="*", ms=12, color="red", mec="black")
        ax.annotate(f"replan {at_s:.0f} s", next(iter(positions.values()), (0, 0)), fontsize=7)
    for t in report["targets"]:
        colour = {"inspected": "#2a9d2a", "unserved": "red"}.get(t["status"], "black")
        ax.plot(*t["xy"], "o", ms=4, color=colour)
    ax.set_xlim(0, w)
    ax.set_ylim(0, h)
    ax.set_title(
        f"CHORAL mission {report['mission']}: {report['outcome']}  (dashed: first plan; solid: driven; "
        f"stars: replans)",
        fontsize=9,
    )
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.06), fontsize=8, frameon=False)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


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
    drones: str = "sim",
    ground: str = "sim",
    survey: str = "simulated",
    stream: TextIO | None = None,
) -> dict[str, Any]:
    stream = stream or sys.stdout
    sc = scenario(scenario_name)
    names = [r.name for r in sc.team.robots]
    faults: dict[str, list[Fault]] = {n: [] for n in names}
    for text in injections:
        robot, fault = parse_injection(text, names)
        faults[robot].append(parse_fault(fault))
    depot = sc.grid.depot or (0.0, 0.0)
    fleet = sitl_fleet(
        sc.team.robots, faults, default_start=depot, time_scale=time_scale, drones=drones, ground=ground
    )
    with tempfile.TemporaryDirectory(prefix="choral-demo-") as state:
        async with fleet as robot_configs:
            config = DaemonConfig(
                socket=Path(state) / "choral.sock",
                state_dir=Path(state),
                time_scale=time_scale,
                robots=robot_configs,
                policy=ReplanPolicy(lost_after_s=5.0, replan_time_limit_s=1.0),
                source="choral demo",
            )
            daemon = Daemon(config, default_start=depot)
            progress = Progress(0, stream)  # the total is known once the map is loaded
            replans: list[tuple[float, dict[str, tuple[float, float]]]] = []
            async with daemon:
                spec = MissionSpec(
                    name=f"demo-{scenario_name}",
                    scenario=scenario_name,
                    safety_distance=sc.safety_distance,
                    time_limit_s=time_limit_s,
                    survey=survey,
                    survey_speed=DEMO_SURVEY_SPEED,
                )
                t0 = time.monotonic()
                await daemon.submit(spec)
                runner = daemon.running("demo")

                tracks: dict[str, list[tuple[float, float]]] = {}

                def on_update(u: RobotUpdate) -> None:
                    if isinstance(u, Telemetry):
                        track = tracks.setdefault(u.robot, [])
                        if not track or math.dist(track[-1], (u.x, u.y)) > 0.05:
                            track.append((u.x, u.y))

                daemon.fleet.subscribe(on_update)

                def on_event(e: EventRecord) -> None:
                    if e.type == "plan" and e.data.get("seq", 1) > 1:
                        starts = {n: (float(x), float(y)) for n, (x, y) in e.data["starts"].items()}
                        replans.append((e.at_s, starts))
                    if e.type == "phase" and e.data["phase"] == "MAP":
                        progress.total = int(e.data["targets"])
                    progress(e)

                daemon.subscribe(on_event)
                await until_finished(runner)
                wall = time.monotonic() - t0
                report = daemon.status()
                plans = [e.data for e in daemon.journal.events(runner.mission_id) if e.type == "plan"]
        out.mkdir(parents=True, exist_ok=True)
        (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
        render_mission(report, plans, tracks, replans, scenario_name, out / "mission.png")
    inspected = sum(t["status"] == "inspected" for t in report["targets"])
    print(
        f"mission {report['outcome']}: {inspected}/{len(report['targets'])} targets inspected, "
        f"{len(report['replans']) - 1} replan(s), {report['at_s']:.0f} mission s in {wall:.1f} s wall",
        file=stream,
    )
    print(f"wrote {out / 'report.json'} and {out / 'mission.png'}", file=stream)
    return report


async def until_finished(runner: MissionRunner) -> None:
    """Wait for the mission to end; a crash of the mission is raised here instead of hanging."""
    finished = asyncio.ensure_future(runner.finished.wait())
    crashed = asyncio.ensure_future(runner.wait_crashed())
    try:
        await asyncio.wait({finished, crashed}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (finished, crashed):
            task.cancel()
    if crashed.done() and not crashed.cancelled() and not finished.done():
        raise RuntimeError(f"mission {runner.spec.name} crashed") from crashed.result()


def demo_succeeded(report: dict[str, Any]) -> bool:
    return report["phase"] == MissionPhase.DONE.value and all(
        t["status"] == "inspected" for t in report["targets"]
    )
