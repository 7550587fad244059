"""Daemon configuration and mission files (TOML), validated with errors naming file and field."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from adapters.sim import Fault
from adapters.sim import parse_fault as sim_fault
from planners.errors import TeamError
from planners.team import SAFETY_SCALES, RobotSpec, team_from_dict

from .mission.policy import ReplanPolicy
from .mission.spec import SURVEYS, MissionSpec


class ConfigError(Exception):
    """A configuration or mission file is invalid."""


#: Robot adapters: in-process simulation, PX4 drones through MAVSDK, Nav2 robots over Zenoh.
ADAPTERS = ("sim", "mavsdk", "zenoh")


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


@dataclass(frozen=True, slots=True)
class DaemonConfig:
    socket: Path
    state_dir: Path
    group: str | None = None
    time_scale: float = 1.0
    robots: tuple[RobotConfig, ...] = ()
    policy: ReplanPolicy = field(default_factory=ReplanPolicy)
    source: str = "<config>"


def _read_toml(path: Path) -> dict[str, Any]:
    try:
        return tomllib.loads(path.read_text())
    except OSError as e:
        raise ConfigError(f"{path}: cannot read: {e.strerror or e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e


def _number(doc: dict[str, Any], key: str, default: float, where: str, *, positive: bool = True) -> float:
    value = doc.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ConfigError(f"{where}.{key} must be a number, got {value!r}")
    if positive and not value > 0:
        raise ConfigError(f"{where}.{key} must be positive, got {value!r}")
    if not positive and value < 0:
        raise ConfigError(f"{where}.{key} must be >= 0, got {value!r}")
    return float(value)


def parse_fault(text: str) -> Fault:
    """``KIND:SECONDS[:DURATION]``, e.g. ``link_loss:20`` or ``stuck:10:5``."""
    try:
        return sim_fault(text)
    except ValueError as e:
        raise ConfigError(str(e)) from None


def _adapter_link(adapter: str, name: str, raw: dict[str, Any], where: str, origin: Any) -> Any:
    """The adapter's settings from the robot's ``[robots.<adapter>]`` table, validated."""
    from adapters.errors import AdapterConfigError

    others = [a for a in ADAPTERS if a != adapter and a in raw]
    if others:
        raise ConfigError(f"{where}.{others[0]} configures adapter {others[0]!r}, but adapter is {adapter!r}")
    if adapter == "sim":
        return None
    table = raw.get(adapter, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{where}.{adapter} must be a table")
    try:
        if adapter == "mavsdk":
            from adapters.mavsdk_config import mavsdk_config_from_table

            if "origin" not in table and origin is not None:
                table = {**table, "origin": origin}
            return mavsdk_config_from_table(name, table, f"{where}.mavsdk")
        from adapters.zenoh_config import zenoh_config_from_table

        return zenoh_config_from_table(name, table, f"{where}.zenoh")
    except AdapterConfigError as e:
        raise ConfigError(str(e)) from None


def daemon_config_from_dict(doc: dict[str, Any], source: str, base: Path) -> DaemonConfig:
    try:
        daemon = doc.get("daemon", {})
        if not isinstance(daemon, dict):
            raise ConfigError("[daemon] must be a table")
        socket = Path(daemon.get("socket", "/run/choral/choral.sock"))
        state_dir = Path(daemon.get("state_dir", "/var/lib/choral"))
        group = daemon.get("group")
        if group is not None and not isinstance(group, str):
            raise ConfigError("daemon.group must be a group name")
        time_scale = _number(daemon, "time_scale", 1.0, "daemon")
        pol = doc.get("policy", {})
        if not isinstance(pol, dict):
            raise ConfigError("[policy] must be a table")
        policy = ReplanPolicy(
            lost_after_s=_number(pol, "lost_after_s", 10.0, "policy"),
            battery_threshold=_number(pol, "battery_threshold", 0.2, "policy", positive=False),
            behind_schedule_s=_number(pol, "behind_schedule_s", 30.0, "policy"),
            behind_schedule_ratio=_number(pol, "behind_schedule_ratio", 0.5, "policy", positive=False),
            replan_time_limit_s=_number(pol, "replan_time_limit_s", 1.0, "policy"),
        )
        raw_robots = doc.get("robots", [])
        if not isinstance(raw_robots, list) or not raw_robots:
            raise ConfigError("expected at least one [[robots]] table")
        robots = []
        for i, raw in enumerate(raw_robots):
            if not isinstance(raw, dict):
                raise ConfigError(f"robots[{i}] must be a table")
            planning = {k: v for k, v in raw.items() if k not in ("adapter", "faults", *ADAPTERS)}
            try:
                (spec,) = team_from_dict({"robots": [planning]}, f"robots[{i}]").robots
            except TeamError as e:
                raise ConfigError(str(e).replace("robots[0]", f"robots[{i}]", 1)) from None
            adapter = raw.get("adapter", "sim")
            if adapter not in ADAPTERS:
                raise ConfigError(f"robots[{i}].adapter must be one of {list(ADAPTERS)}, got {adapter!r}")
            link = _adapter_link(adapter, spec.name, raw, f"robots[{i}]", daemon.get("origin"))
            faults_raw = raw.get("faults", [])
            if not isinstance(faults_raw, list) or not all(isinstance(f, str) for f in faults_raw):
                raise ConfigError(f"robots[{i}].faults must be a list of 'KIND:SECONDS[:DURATION]' strings")
            if faults_raw and adapter != "sim":
                raise ConfigError(
                    f"robots[{i}].faults: injected faults are for the 'sim' adapter; a fake robot "
                    "process takes them as --fault"
                )
            robots.append(RobotConfig(spec, adapter, tuple(parse_fault(f) for f in faults_raw), link))
        names = [r.spec.name for r in robots]
        if len(set(names)) != len(names):
            raise ConfigError(f"robot names must be unique, got {names}")
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None
    return DaemonConfig(
        socket=socket if socket.is_absolute() else base / socket,
        state_dir=state_dir if state_dir.is_absolute() else base / state_dir,
        group=group,
        time_scale=time_scale,
        robots=tuple(robots),
        policy=policy,
        source=source,
    )


def load_daemon_config(path: Path) -> DaemonConfig:
    return daemon_config_from_dict(_read_toml(path), str(path), Path.cwd())


def mission_from_dict(doc: dict[str, Any], source: str, base: Path | None = None) -> MissionSpec:
    try:
        name = doc.get("name")
        if not isinstance(name, str) or not name:
            raise ConfigError("name must be a non-empty string")
        scenario, map_path = doc.get("scenario"), doc.get("map")
        if (scenario is None) == (map_path is None):
            raise ConfigError("give exactly one of scenario (a built-in name) or map (a file)")
        if scenario is not None and not isinstance(scenario, str):
            raise ConfigError("scenario must be a name")
        if map_path is not None:
            if not isinstance(map_path, str):
                raise ConfigError("map must be a file path")
            if base is not None and not Path(map_path).is_absolute():
                map_path = str(base / map_path)
        resolution = doc.get("resolution")
        if resolution is not None:
            resolution = _number(doc, "resolution", 0.0, "mission")
        method = doc.get("method", "het")
        if method not in ("het", "hom"):
            raise ConfigError(f"method must be 'het' or 'hom', got {method!r}")
        safety_scale = doc.get("safety_scale", "absolute")
        if safety_scale not in SAFETY_SCALES:
            raise ConfigError(f"safety_scale must be one of {list(SAFETY_SCALES)}, got {safety_scale!r}")
        robots = doc.get("robots", [])
        if not isinstance(robots, list) or not all(isinstance(r, str) for r in robots):
            raise ConfigError("robots must be a list of robot names")
        extra = doc.get("targets", [])
        if not isinstance(extra, list) or not all(
            isinstance(t, list) and len(t) == 2 and all(isinstance(v, int | float) for v in t) for t in extra
        ):
            raise ConfigError("targets must be a list of [x, y] points in metres")
        eps = doc.get("eps")
        survey = doc.get("survey", "none")
        if survey not in SURVEYS:
            raise ConfigError(f"survey must be one of {list(SURVEYS)}, got {survey!r}")
        survey_speed = doc.get("survey_speed")
        if survey_speed is not None:
            survey_speed = _number(doc, "survey_speed", 0.0, "mission")
        survey_altitude = doc.get("survey_altitude_m")
        if survey_altitude is not None:
            survey_altitude = _number(doc, "survey_altitude_m", 0.0, "mission")
        noise = _number(doc, "survey_noise", 0.1, "mission", positive=False)
        if noise >= 1.0:
            raise ConfigError(f"mission.survey_noise must be below 1, got {noise!r}")
        seed = doc.get("survey_seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int):
            raise ConfigError(f"mission.survey_seed must be an integer, got {seed!r}")
        return MissionSpec(
            name=name,
            scenario=scenario,
            map=map_path,
            resolution=resolution,
            safety_distance=_number(doc, "safety_distance", 0.4, "mission", positive=False),
            method=method,
            time_limit_s=_number(doc, "time_limit_s", 2.0, "mission"),
            safety_weight=_number(doc, "safety_weight", 3.0, "mission", positive=False),
            safety_scale=safety_scale,
            robots=tuple(robots),
            extra_targets=tuple((float(x), float(y)) for x, y in extra),
            eps=None if eps is None else _number(doc, "eps", 0.0, "mission"),
            min_samples=int(_number(doc, "min_samples", 1, "mission")),
            standoff=_number(doc, "standoff", 0.0, "mission", positive=False),
            survey=survey,
            survey_speed=survey_speed,
            survey_altitude_m=survey_altitude,
            survey_noise=noise,
            survey_seed=seed,
        )
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def load_mission(path: Path) -> MissionSpec:
    return mission_from_dict(_read_toml(path), str(path), path.resolve().parent)
