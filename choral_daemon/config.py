"""Daemon configuration and mission files (TOML), read through one schema.

A daemon config is a ``[daemon]`` table (:class:`DaemonSection`), a ``[policy]`` table (the
fields of :class:`~choral_daemon.mission.policy.ReplanPolicy`), a ``[view]`` table (the live
Foxglove view and the mission recordings, :class:`ViewSection`) and ``[[robots]]`` tables
(:class:`RobotTable`: a team robot's planning fields, its adapter and that adapter's table,
``[robots.mavsdk]`` or ``[robots.zenoh]``). A mission file's keys are the fields of
:class:`~choral_daemon.mission.spec.MissionSpec`. Every problem of a file is reported at once,
one line each naming the file and the key path (see :mod:`planners.schema`).
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BeforeValidator, Field, TypeAdapter

from adapters.geo import GeoOrigin
from adapters.mavsdk_config import MavsdkDroneConfig, Origin
from adapters.sim import Fault
from adapters.sim import parse_fault as sim_fault
from adapters.zenoh_config import ZenohGroundConfig
from planners.files import FileProblem, read_text
from planners.schema import FILE_CONFIG, Problem, report, shown, validate
from planners.team import RobotSpec

from .mission.policy import ReplanPolicy
from .mission.spec import MissionSpec


class ConfigError(Exception):
    """A configuration or mission file is invalid."""


#: Robot adapters: in-process simulation, PX4 drones through MAVSDK, Nav2 robots over Zenoh.
ADAPTERS = ("sim", "mavsdk", "zenoh")
#: The adapters that take a table of their own, ``[robots.<adapter>]``.
LINKS = ("mavsdk", "zenoh")


@dataclass(frozen=True, slots=True)
class RobotConfig:
    """A robot: its planning model, the adapter that drives it and that adapter's settings.

    ``link`` is the adapter's own validated settings (``MavsdkDroneConfig`` for ``mavsdk``,
    ``ZenohGroundConfig`` for ``zenoh``, ``None`` for ``sim``); ``faults`` are for ``sim``.
    """

    spec: RobotSpec
    adapter: str = "sim"
    faults: tuple[Fault, ...] = ()
    link: Any = None


def _listen_address(value: str) -> str:
    if value and parse_listen(value) is None:
        raise ValueError(f'expected HOST:PORT (port 0 to 65535) or "" for no live view, got {shown(value)}')
    return value


def parse_listen(value: str) -> tuple[str, int] | None:
    """``"127.0.0.1:8765"`` or ``"[::1]:8765"`` as (host, port); None when it is neither."""
    host, sep, port = value.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not (sep and host and port.isascii() and port.isdigit() and int(port) <= 65535):
        return None
    return host, int(port)


@dataclass(frozen=True, slots=True)
class ViewSection:
    """The ``[view]`` table: the live Foxglove view and the recording of every mission.

    ``listen`` is where the Foxglove WebSocket server listens (``""``: no live view). Each
    mission is recorded as MCAP under ``record_dir`` (default: the state directory's
    ``recordings``), a new file once one passes ``record_max_file_mb``, the oldest files
    deleted while all of them pass ``record_max_total_mb``; the file is flushed every
    ``record_flush_s`` wall seconds, which is what a ``kill -9`` may lose.
    """

    __pydantic_config__ = FILE_CONFIG

    listen: Annotated[str, AfterValidator(_listen_address), Field(max_length=300)] = "127.0.0.1:8765"
    record: bool = True
    record_dir: FilePath | None = None
    record_max_file_mb: Annotated[float, Field(gt=0, le=1e6)] = 512.0
    record_max_total_mb: Annotated[float, Field(gt=0, le=1e9)] = 4096.0
    record_flush_s: Annotated[float, Field(gt=0, le=3600)] = 1.0

    def __post_init__(self) -> None:
        if self.record_max_total_mb < self.record_max_file_mb:
            raise ValueError(
                f"record_max_total_mb ({self.record_max_total_mb:g}) must be at least "
                f"record_max_file_mb ({self.record_max_file_mb:g})"
            )

    @property
    def address(self) -> tuple[str, int] | None:
        """Where the live view listens, or None when it is off."""
        return parse_listen(self.listen) if self.listen else None


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    socket: Path
    state_dir: Path
    group: str | None = None
    time_scale: float = 1.0
    robots: tuple[RobotConfig, ...] = ()
    policy: ReplanPolicy = field(default_factory=ReplanPolicy)
    source: str = "<config>"
    view: ViewSection = field(default_factory=ViewSection)
    origin: GeoOrigin | None = None  # [daemon] origin: where the planning frame is on the globe
    second_solve: bool = True  # [daemon] second_solve: the planning worker's partner solve

    @property
    def recordings(self) -> Path:
        """Where the missions are recorded."""
        return self.view.record_dir or self.state_dir / "recordings"


def parse_fault(text: str) -> Fault:
    """``KIND:SECONDS[:DURATION]``, e.g. ``link_loss:20`` or ``stuck:10:5``."""
    try:
        return sim_fault(text)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def _fault_text(text: str) -> str:
    sim_fault(text)  # its ValueError says what was expected
    return text


def _usable_path(value: Any) -> Any:
    if isinstance(value, str) and (value == "" or "\0" in value):
        raise ValueError("expected a non-empty path without NUL characters")
    return value


#: A path in a daemon config: a non-empty string with no NUL in it.
FilePath = Annotated[Path, BeforeValidator(_usable_path)]


@dataclass(frozen=True, slots=True)
class DaemonSection:
    """The ``[daemon]`` table; ``origin`` is the drones' planning-frame origin when they give none;
    ``second_solve``: the planning worker solves first plans and large replans a second time
    from scratch on another core (a helper process), and the better plan goes out."""

    __pydantic_config__ = FILE_CONFIG

    socket: FilePath = Path("/run/choral/choral.sock")
    state_dir: FilePath = Path("/var/lib/choral")
    group: Annotated[str, Field(min_length=1, max_length=256, description="a group name")] | None = None
    time_scale: Annotated[float, Field(gt=0, le=1000)] = 1.0
    origin: Origin | None = None
    second_solve: bool = True


@dataclass(frozen=True, slots=True)
class RobotTable(RobotSpec):
    """A ``[[robots]]`` table: a team robot's planning fields, its adapter and the adapter's table."""

    adapter: Literal["sim", "mavsdk", "zenoh"] = "sim"
    faults: Annotated[
        tuple[Annotated[str, AfterValidator(_fault_text)], ...],
        Field(description="a list of 'KIND:SECONDS[:DURATION]' strings"),
    ] = ()
    mavsdk: MavsdkDroneConfig | None = None
    zenoh: ZenohGroundConfig | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class DaemonFile:
    """A daemon configuration file."""

    __pydantic_config__ = FILE_CONFIG

    daemon: DaemonSection = field(default_factory=DaemonSection)
    policy: ReplanPolicy = field(default_factory=ReplanPolicy)
    view: ViewSection = field(default_factory=ViewSection)
    robots: Annotated[
        tuple[RobotTable, ...], Field(min_length=1, description="at least one [[robots]] table")
    ]


DAEMON_SCHEMA = TypeAdapter(DaemonFile)
MISSION_SCHEMA = TypeAdapter(MissionSpec)
_ORIGIN_SCHEMA = TypeAdapter(Origin)


def _read_toml(path: Path) -> dict[str, Any]:
    """A regular UTF-8 file of at most 1 MiB, parsed as TOML (a FIFO or a device is refused unread)."""
    try:
        return tomllib.loads(read_text(path))
    except FileProblem as e:
        raise ConfigError(str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    except RecursionError:
        raise ConfigError(f"{path}: not valid TOML: nested too deeply") from None


def _adapter_tables(doc: dict[str, Any], problems: list[Problem]) -> dict[str, Any]:
    """``doc`` with each robot's adapter table named after its robot.

    A robot whose adapter takes a table gets an empty one if it has none; a drone's table
    without an origin takes ``[daemon] origin`` (if that is valid: else it is reported there);
    a table for an adapter the robot does not use is refused.
    """
    robots, daemon = doc.get("robots"), doc.get("daemon")
    if not isinstance(robots, list):
        return doc
    raw_origin = daemon.get("origin") if isinstance(daemon, dict) else None
    origin = None if raw_origin is None else validate(_ORIGIN_SCHEMA, raw_origin, [])
    out: list[Any] = []
    for i, robot in enumerate(robots):
        if not isinstance(robot, dict):
            out.append(robot)
            continue
        robot = dict(robot)
        adapter, name = robot.get("adapter", "sim"), robot.get("name")
        if adapter in LINKS:
            robot.setdefault(adapter, {})
        for key in LINKS:
            table = robot.get(key)
            if not isinstance(table, dict):
                continue
            if adapter in ADAPTERS and key != adapter:
                problems.append(
                    Problem(("robots", i, key), f"configures adapter {key!r}, but adapter is {adapter!r}")
                )
                del robot[key]
                continue
            if "name" in table:
                problems.append(
                    Problem(("robots", i, key, "name"), "unknown key: the robot's name is its adapter's")
                )
            table = {**table, "name": name if isinstance(name, str) and name else "?"}
            if key == "mavsdk" and origin is not None:
                table.setdefault("origin", [origin.lat, origin.lon, origin.alt])
            robot[key] = table
        out.append(robot)
    return {**doc, "robots": out}


def _robot_config(i: int, table: RobotTable, problems: list[Problem]) -> RobotConfig:
    if table.faults and table.adapter != "sim":
        problems.append(
            Problem(
                ("robots", i, "faults"),
                "injected faults are for the 'sim' adapter; a fake robot process takes them as --fault",
            )
        )
    spec = RobotSpec(**{f.name: getattr(table, f.name) for f in fields(RobotSpec)})
    link = {"sim": None, "mavsdk": table.mavsdk, "zenoh": table.zenoh}[table.adapter]
    return RobotConfig(spec, table.adapter, tuple(sim_fault(f) for f in table.faults), link)


def daemon_config_from_dict(doc: dict[str, Any], source: str, base: Path) -> DaemonConfig:
    """The configuration a parsed daemon config describes; relative paths are from ``base``.

    :class:`ConfigError` lists every problem, one a line.
    """
    problems: list[Problem] = []
    parsed = validate(DAEMON_SCHEMA, _adapter_tables(doc, problems), problems)
    if parsed is None:
        raise ConfigError(report(source, problems))
    robots = tuple(_robot_config(i, r, problems) for i, r in enumerate(parsed.robots))
    first: dict[str, int] = {}
    for i, r in enumerate(parsed.robots):
        if (j := first.setdefault(r.name, i)) != i:
            problems.append(Problem(("robots", i, "name"), f"{r.name!r} is robots[{j}]'s name already"))
    if problems:
        raise ConfigError(report(source, problems))
    daemon, view = parsed.daemon, parsed.view
    if view.record_dir is not None:
        view = replace(view, record_dir=base / view.record_dir)
    return DaemonConfig(
        socket=base / daemon.socket,  # an absolute path stays as it is
        state_dir=base / daemon.state_dir,
        group=daemon.group,
        time_scale=daemon.time_scale,
        robots=robots,
        policy=parsed.policy,
        source=source,
        view=view,
        origin=daemon.origin,
        second_solve=daemon.second_solve,
    )


def load_daemon_config(path: Path) -> DaemonConfig:
    return daemon_config_from_dict(_read_toml(path), str(path), Path.cwd())


def mission_from_dict(doc: dict[str, Any], source: str, base: Path | None = None) -> MissionSpec:
    """The mission a parsed mission file (or inline mission) describes; a relative ``map`` is
    taken from ``base``. :class:`ConfigError` lists every problem, one a line."""
    from planners.scenarios import SCENARIOS

    problems: list[Problem] = []
    spec = validate(MISSION_SCHEMA, doc, problems)
    if spec is not None:
        if (spec.scenario is None) == (spec.map is None):
            problems.append(Problem((), "give exactly one of scenario (a built-in name) or map (a file)"))
        elif spec.scenario is not None and spec.scenario not in SCENARIOS:
            expected = ", ".join(map(repr, SCENARIOS))
            problems.append(Problem(("scenario",), f"expected one of {expected}, got {shown(spec.scenario)}"))
    if spec is None or problems:
        raise ConfigError(report(source, problems))
    if base is not None and spec.map is not None:
        spec = replace(spec, map=str(base / spec.map))
    return spec


def load_mission(path: Path) -> MissionSpec:
    return mission_from_dict(_read_toml(path), str(path), path.resolve().parent)
