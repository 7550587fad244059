"""The ``choral`` command line."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from adapters.argtypes import non_negative as _non_negative
from adapters.argtypes import positive as _positive
from planners.errors import PlanningError

SCENARIOS = ("orchard",)  # planners.scenarios.SCENARIOS, without importing the planners here


def _add_plan(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "plan",
        help="plan routes for a team on a map and write plan.json and plan.png",
        description="Plan safe heterogeneous routes. Without MAP, plans the built-in orchard scenario.",
    )
    p.add_argument("map", nargs="?", type=Path, help="map file: .yaml (class table) or a paper .pgm")
    p.add_argument("--scenario", choices=SCENARIOS, default="orchard", help="built-in scenario when no MAP")
    p.add_argument("--team", type=Path, help="team file (TOML); default: the scenario's team")
    p.add_argument("--resolution", type=_positive, help="metres per pixel (paper .pgm maps)")
    p.add_argument("--method", choices=["het", "hom"], default="het")
    p.add_argument(
        "--engine", choices=["ortools", "pyvrp"], default="pyvrp", help="routing engine (default: pyvrp)"
    )
    p.add_argument("--time-limit", type=_positive, default=5.0, help="solver time limit, seconds")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--second-solve",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="solve again from the next seed in a helper process on a second core and keep the better "
        "plan, as the daemon's first plan is (default: on)",
    )
    p.add_argument("--safety-distance", type=_non_negative, help="metres; default 0.4")
    p.add_argument("--eps", type=_positive, help="DBSCAN eps for task cells, metres (default 1.5 cells)")
    p.add_argument("--min-samples", type=int, default=1, help="DBSCAN min_samples")
    p.add_argument("--standoff", type=_non_negative, default=0.0, help="inspection stand-off, metres")
    p.add_argument("--out", type=Path, default=Path("out"), help="output directory (default: out)")
    p.set_defaults(run=_run_plan)


def _run_plan(args: argparse.Namespace) -> int:
    from planners.costs import Method
    from planners.grid import SemanticGrid
    from planners.maps import load_map
    from planners.planning import PlanParams, RoutingSolver, plan_mission, single_solve
    from planners.scenarios import scenario
    from planners.team import Team, load_team

    grid: SemanticGrid
    team: Team
    if args.map is None:
        sc = scenario(args.scenario)
        grid, team = sc.grid, sc.team
        safety = sc.safety_distance
    else:
        grid = load_map(args.map, resolution=args.resolution)
        if args.team is None:
            raise PlanningError("--team is required with a MAP (for example config/teams/paper-ga.toml)")
        team = load_team(args.team)
        safety = 0.4
    if args.map is None and args.team is not None:
        team = load_team(args.team)
    if args.safety_distance is not None:
        safety = args.safety_distance
    params = PlanParams(
        method=Method(args.method),
        safety_distance=safety,
        time_limit_s=args.time_limit,
        seed=args.seed,
        engine=args.engine,
        eps=args.eps,
        min_samples=args.min_samples,
        standoff=args.standoff,
    )
    from ..planning_worker import PartnerSolve

    partner = PartnerSolve()
    solver: RoutingSolver = single_solve
    if args.second_solve:
        partner.start()  # its imports overlap the cost model's build (none on a single core)
        solver = partner
    try:
        plan = plan_mission(grid, team, params, solver)
    finally:
        partner.stop()
    from ..plan_report import summary_table, write_plan

    json_path, png_path = write_plan(plan, grid, args.out)
    n_tasks = sum(1 for t in plan.targets if t.kind.value == "task")
    print(f"{grid.source}: {n_tasks} targets, {len(team.robots)} robots, method {plan.method.value}")
    print(summary_table(plan))
    timings = ", ".join(f"{k} {v:.0f}" for k, v in plan.timings_ms.items())
    print(f"timings ms: {timings}")
    print(f"wrote {json_path} and {png_path}")
    return 0


def _add_demo(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "demo",
        help="run a whole mission on a built-in scenario with simulated robots",
        description="Run the daemon in-process on a built-in scenario with simulated robots, show progress, "
        "and write DIR/report.json and DIR/mission.png. Exits 0 when every target was inspected.",
    )
    p.add_argument("--scenario", choices=SCENARIOS, default="orchard")
    p.add_argument("--time-scale", type=_positive, default=10.0, help="mission seconds per wall second")
    p.add_argument(
        "--inject",
        action="append",
        default=[],
        metavar="KIND:ROBOT:SECONDS",
        help="inject a fault (link_loss, failed_leg, flat_battery, stuck, no_path) into a robot at a "
        "mission time; an optional :DURATION ends it; camera_stop and camera_no_depth break the drone's "
        "camera, SECONDS after its first frame",
    )
    p.add_argument("--time-limit", type=_positive, default=2.0, help="solver time limit of the first plan, s")
    p.add_argument(
        "--drones",
        choices=["sim", "mavlink"],
        help="sim: in-process drones; mavlink: fake PX4 autopilot processes over MAVLink on loopback "
        "UDP, flown through MAVSDK (default: mavlink with --survey camera, sim otherwise)",
    )
    p.add_argument(
        "--ground",
        choices=["sim", "zenoh"],
        default="sim",
        help="sim: in-process ground robots (default); zenoh: fake Nav2 robot processes over Zenoh "
        "on loopback TCP",
    )
    p.add_argument(
        "--survey",
        choices=["camera", "simulated", "none"],
        default="camera",
        help="camera: the drone first surveys the scenario with a fake RGB-D camera process riding on it, "
        "whose ROS 2 topics the daemon fuses over Zenoh, and the mission plans on the map it makes "
        "(default); simulated: the same with the daemon's own in-process simulated camera; none: plan "
        "on the scenario's own map",
    )
    p.add_argument(
        "--on-camera-loss",
        choices=["fail", "plan"],
        default="fail",
        help="when the camera stops or never starts: fail the mission (default) or plan on what was mapped",
    )
    p.add_argument("--out", type=Path, default=Path("out"), help="output directory (default: out)")
    p.add_argument("--record", action="store_true", help="record the mission to DIR/mission.mcap")
    p.add_argument(
        "--view",
        type=_listen,
        metavar="HOST:PORT",
        help="serve the live Foxglove view there while the demo runs (e.g. 127.0.0.1:8765)",
    )
    p.set_defaults(run=_run_demo)


def _listen(text: str) -> tuple[str, int]:
    from ..config import parse_listen

    address = parse_listen(text)
    if address is None:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return address


def _run_demo(args: argparse.Namespace) -> int:
    import asyncio

    from adapters.sitl import SitlError

    from ..config import ConfigError
    from .demo import demo_succeeded, quiet_logs, run_demo

    quiet_logs()
    try:
        report = asyncio.run(
            run_demo(
                scenario_name=args.scenario,
                time_scale=args.time_scale,
                injections=args.inject,
                out=args.out,
                time_limit_s=args.time_limit,
                drones=args.drones,
                ground=args.ground,
                survey=args.survey,
                on_camera_loss=args.on_camera_loss,
                record=args.record,
                view=args.view,
            )
        )
    except (ConfigError, SitlError) as e:
        print(f"choral demo: error: {e}", file=sys.stderr)
        return 2
    return 0 if demo_succeeded(report) else 1


def _add_daemon(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from . import daemon as run

    p = sub.add_parser(
        "daemon",
        help="run the mission daemon in the foreground (as the systemd unit does)",
        description="Run the daemon: journal, robots, missions and the command socket. Logs are JSON "
        "lines on stdout. SIGTERM or SIGINT stops it cleanly (exit 0); a crash exits 1; a bad config 2.",
    )
    run.add_arguments(p)
    p.set_defaults(run=run.run)


def _add_ctl(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from . import ctl

    p = sub.add_parser(
        "ctl",
        help="send a command to a running daemon over its socket",
        description="Talk to a running daemon. Exit status: 0 done, 1 the daemon refused the command "
        "(its message is printed), 3 the socket cannot be reached.",
    )
    ctl.add_arguments(p)
    p.set_defaults(run=ctl.run)


def _run_bench(args: argparse.Namespace) -> int:
    from benchmarks import paper

    return paper.run(args)


def _add_bench(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from benchmarks import options as paper

    p = sub.add_parser(
        "bench",
        help="reproduce the CHORAL paper's evaluation on its maps, beside its figures",
        description="Reproduce the paper's Tables I and II, the solver convergence and the path quality "
        "on the paper's maps, print them beside the paper's figures and check the targets of the "
        "evaluation. Parameters are the paper's per map. A run with --time-limit 120 takes over an hour.",
    )
    p.add_argument(
        "--maps",
        type=Path,
        default=Path("../shared/maps/paper"),
        help="folder with the paper's .pgm maps (default: ../shared/maps/paper)",
    )
    p.add_argument(
        "--reference",
        type=Path,
        help="folder with paper_cost_vs_solver_time.csv, peer_matrices_<map>.npz and "
        "paper_code_plans/<map>_<het|hom>.plan.json (default: MAPS/../../reference)",
    )
    p.add_argument(
        "--only",
        type=paper.map_list,
        default=paper.MAP_NAMES,
        metavar="NAMES",
        help="maps, comma-separated",
    )
    p.add_argument(
        "--tables",
        type=paper.table_list,
        default=paper.DEFAULT_TABLES,
        metavar="I,II,convergence,paths,replan,pareto",
        help="tables to produce (default: all but replan, minutes of cold solves on park and cave, and "
        "pareto, a solve per safety weight on every map)",
    )
    p.add_argument(
        "--teams",
        type=paper.team_list,
        default=paper.TEAM_KEYS,
        metavar="ga,2g2a",
        help="teams (default: both)",
    )
    p.add_argument(
        "--time-limit",
        type=_positive,
        default=10.0,
        help="solver time limit of Table II and largest convergence budget, s (default 10; paper: 120)",
    )
    p.add_argument("--repeat", type=int, default=5, help="runs per map for Table I (default 5)")
    p.add_argument("--seed", type=int, default=0, help="seed of roadmaps and solvers (default 0)")
    p.add_argument(
        "--parameters",
        choices=paper.PARAMETER_SETS,
        default="readme",
        help="readme: the paper's parameters as the maps' README lists them (default); results: those "
        "recorded in the paper's raw results (d_0.5 0.1 m, safety weight 2)",
    )
    p.add_argument("--json", type=Path, metavar="FILE", help="write every figure to FILE")
    p.add_argument(
        "--plot",
        type=Path,
        metavar="FILE",
        help="write the convergence plot (PNG) to FILE, and the Pareto plot beside it "
        "(-pareto before its suffix)",
    )
    p.set_defaults(run=_run_bench)


def _add_sim(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sim",
        help="run a SITL-style fake robot that speaks a real protocol on loopback",
        description="Run a fake robot process: a PX4-flavoured MAVLink autopilot (drone), a Nav2 "
        "robot over Zenoh (ground) or an RGB-D survey camera riding on a fake drone, publishing ROS 2 "
        "topics over Zenoh (camera). It prints READY once serving and stops on SIGTERM or SIGINT.",
    )
    kinds = p.add_subparsers(dest="kind", required=True, metavar="KIND")
    drone = kinds.add_parser("drone", help="fake PX4 autopilot over MAVLink (UDP)")
    ground = kinds.add_parser("ground", help="fake Nav2 ground robot over Zenoh (TCP)")
    camera = kinds.add_parser(
        "camera",
        help="fake RGB-D survey camera over Zenoh, following a fake drone's MAVLink",
        description="Render synthetic RGB-D frames and class probabilities of a map at the pose of the "
        "fake drone whose MAVLink passes through it, and publish them as ROS 2 topics over Zenoh.",
    )
    from adapters import fake_autopilot, fake_camera, fake_ground

    fake_autopilot.add_arguments(drone)
    drone.set_defaults(run=fake_autopilot.run)
    fake_ground.add_arguments(ground)
    ground.set_defaults(run=fake_ground.run)
    fake_camera.add_arguments(camera)
    camera.set_defaults(run=_run_sim_camera)


def _run_sim_camera(args: argparse.Namespace) -> int:
    """``choral sim camera``: the fake camera, seeing the map ``--map`` (default the orchard)."""
    import numpy as np

    from adapters import fake_camera
    from planners.grid import SemanticGrid
    from planners.mapping.simulate import CameraScene, SurveyParams

    from .map import load_world

    grid = load_world(args.map or "orchard", args.resolution)
    assert isinstance(grid, SemanticGrid)
    params = SurveyParams(noise=args.noise, image_width=args.width, hfov_deg=args.hfov)
    scene = CameraScene.of(grid, params, np.random.default_rng(args.seed))
    return fake_camera.run(args, scene)


def _add_map(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from . import map as map_command

    p = sub.add_parser(
        "map",
        help="build a planning map from a survey: a recorded ROS 2 bag or a simulated flight",
        description="Fuse RGB-D frames with class probabilities into a voxel map and write the 2D "
        "semantic grid (YAML + image + class table) that 'choral plan' loads.",
    )
    map_command.add_arguments(p)
    p.set_defaults(run=map_command.run)


def _add_replay(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from . import replay

    p = sub.add_parser(
        "replay",
        help="serve a mission recording (MCAP) to Foxglove over the live view's WebSocket",
        description="Serve a recording over the Foxglove WebSocket protocol at its original pace (or "
        "--speed times faster), with Foxglove's playback controls (play, pause, seek, speed). A file "
        "cut short by a kill is played up to its last complete chunk. Stops on SIGINT or SIGTERM.",
    )
    replay.add_arguments(p)
    p.set_defaults(run=replay.run)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="choral", description="CHORAL heterogeneous inspection missions")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_plan(sub)
    _add_demo(sub)
    _add_daemon(sub)
    _add_ctl(sub)
    _add_bench(sub)
    _add_sim(sub)
    _add_map(sub)
    _add_replay(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    if list(sys.argv[1:] if argv is None else argv)[:1] == ["daemon"]:
        from .daemon import install_early_handlers

        install_early_handlers()  # before the parser is built: SIGTERM from here on exits 0
    args = build_parser().parse_args(argv)
    try:
        code: int = args.run(args)
    except PlanningError as e:
        print(f"choral {args.command}: error: {e}", file=sys.stderr)
        return 2
    return code


if __name__ == "__main__":
    sys.exit(main())
