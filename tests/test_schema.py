"""Every file CHORAL reads goes through one schema: unknown keys, wrong types and out-of-range
values are refused, one line per problem, each naming the file and the key path once."""

from __future__ import annotations

import tomllib
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from adapters.errors import AdapterConfigError
from adapters.geo import GeoOrigin
from adapters.mavsdk_config import mavsdk_config_from_table
from adapters.zenoh_config import zenoh_config_from_table
from choral_daemon.config import ConfigError, load_daemon_config, load_mission, mission_from_dict
from choral_daemon.mission.spec import MissionSpec
from planners.errors import MapError, TeamError
from planners.maps import load_map
from planners.schema import key_path, unknown_key
from planners.team import load_team

CONFIG = Path(__file__).resolve().parents[1] / "config"

# -- tiny valid files, one of each kind ------------------------------------------------------

DAEMON = """\
[daemon]
socket = "choral.sock"
state_dir = "state"
origin = [47.397742, 8.545594, 488.0]

[policy]
lost_after_s = 10.0
battery_threshold = 0.2

[[robots]]
name = "uav1"
platform = "aerial"
speed = 1.0
adapter = "mavsdk"
[robots.collision]
beta = 10.0
[robots.mavsdk]
sysid = 1

[[robots]]
name = "ugv1"
platform = "ground"
speed = 0.5
adapter = "zenoh"
[robots.zenoh]
namespace = "ugv1"
connect = ["tcp/127.0.0.1:7447"]
link_timeout_s = 3.0
"""

MISSION = 'name = "m"\nscenario = "orchard"\nmin_samples = 2\nsurvey_noise = 0.1\ntargets = [[1.0, 2.0]]\n'

TEAM = """\
safety_weight = 3.0

[[robots]]
name = "uav1"
platform = "aerial"
speed = 1.0
collision = { beta = 10.0, d_half = 0.25 }
"""

MAP = """\
image: m.png
resolution: 0.5
origin: [0.0, 0.0, 0.0]
classes:
  - {value: 0, name: obstacle, kind: obstacle}
  - {value: 255, name: free, kind: free}
"""


def daemon(tmp: Path, text: str) -> tuple[str, Callable[[], object]]:
    path = tmp / "choral.toml"
    path.write_text(text)
    return str(path), lambda: load_daemon_config(path)


def mission(tmp: Path, text: str) -> tuple[str, Callable[[], object]]:
    path = tmp / "mission.toml"
    path.write_text(text)
    return str(path), lambda: load_mission(path)


def inline(tmp: Path, text: str) -> tuple[str, Callable[[], object]]:
    return "inline mission", lambda: mission_from_dict(tomllib.loads(text), "inline mission")


def team(tmp: Path, text: str) -> tuple[str, Callable[[], object]]:
    path = tmp / "team.toml"
    path.write_text(text)
    return str(path), lambda: load_team(path)


def map_yaml(tmp: Path, text: str) -> tuple[str, Callable[[], object]]:
    image = np.full((4, 4), 255, dtype=np.uint8)
    image[1, 1] = 0
    Image.fromarray(image, mode="L").save(tmp / "m.png")
    path = tmp / "map.yaml"
    path.write_text(text)
    return str(path), lambda: load_map(path)


KINDS = {
    "daemon": (daemon, DAEMON, ConfigError),
    "mission": (mission, MISSION, ConfigError),
    "inline": (inline, MISSION, ConfigError),
    "team": (team, TEAM, TeamError),
    "map": (map_yaml, MAP, MapError),
}


def problems(tmp: Path, kind: str, old: str, new: str) -> tuple[str, list[str]]:
    """The file's name and its problems (one a line, the file's name taken off) once ``old``
    is replaced by ``new`` in the valid file of ``kind``."""
    make, valid, error = KINDS[kind]
    assert old in valid
    source, load = make(tmp, valid.replace(old, new, 1))
    with pytest.raises(error) as err:
        load()
    lines = str(err.value).splitlines()
    for line in lines:  # every line names the file once, first
        assert line.startswith(f"{source}: ") and line.count(source) == 1, line
    return source, [line.removeprefix(f"{source}: ") for line in lines]


def problem_at(lines: list[str], path: str) -> str:
    """The one problem at ``path``, which names its path once."""
    (found,) = [line for line in lines if line.startswith(f"{path}: ")]
    assert found.count(f"{path}: ") == 1 and f"{path}: {path}" not in found
    return found.removeprefix(f"{path}: ")


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_the_tiny_files_are_valid(tmp_path: Path, kind: str) -> None:
    make, valid, _ = KINDS[kind]
    _, load = make(tmp_path, valid)
    load()


@pytest.mark.parametrize(
    "path",
    [*sorted(CONFIG.glob("*.toml")), *sorted((CONFIG / "teams").glob("*.toml"))],
    ids=lambda p: p.name,
)
def test_shipped_config_files_load(path: Path) -> None:
    if path.parent.name == "teams":
        assert load_team(path).robots
    elif path.name.startswith("mission"):
        assert load_mission(path).name
    else:
        assert load_daemon_config(path).robots


# -- unknown keys: the key path, the nearest valid name and every valid one -----------------


@pytest.mark.parametrize(
    ("kind", "old", "new", "path", "nearest"),
    [
        ("daemon", "[policy]", "[polcy]", "polcy", "policy"),
        ("daemon", "socket =", "sockt =", "daemon.sockt", "socket"),
        ("daemon", "lost_after_s =", "lost_afer_s =", "policy.lost_afer_s", "lost_after_s"),
        ("daemon", "speed = 0.5", "sped = 0.5\nspeed = 0.5", "robots[1].sped", "speed"),
        ("daemon", "beta = 10.0", "betta = 10.0", "robots[0].collision.betta", "beta"),
        ("daemon", "sysid = 1", "sysd = 1", "robots[0].mavsdk.sysd", "sysid"),
        ("daemon", 'namespace = "ugv1"', 'namespce = "ugv1"', "robots[1].zenoh.namespce", "namespace"),
        ("mission", "min_samples =", "min_sample =", "min_sample", "min_samples"),
        ("mission", "survey_noise = 0.1", "time_limt_s = 2", "time_limt_s", "time_limit_s"),
        ("inline", "survey_noise = 0.1", "time_limt_s = 2", "time_limt_s", "time_limit_s"),
        ("team", "safety_weight =", "safety_weigth =", "safety_weigth", "safety_weight"),
        ("team", "d_half =", "d_halve =", "robots[0].collision.d_halve", "d_half"),
        ("map", "origin:", "orign:", "orign", "origin"),
        ("map", "name: free,", "name: free, knd: free,", "classes[1].knd", "kind"),
    ],
)
def test_unknown_keys_name_the_path_and_the_nearest_valid_key(
    tmp_path: Path, kind: str, old: str, new: str, path: str, nearest: str
) -> None:
    _, lines = problems(tmp_path, kind, old, new)
    message = problem_at(lines, path)
    assert message.startswith("unknown key; ")
    assert f"did you mean {nearest!r}?" in message
    assert "valid keys: " in message and nearest in message.split("valid keys: ")[1].split(", ")


def test_unknown_key_without_a_near_one_lists_the_valid_keys() -> None:
    message = unknown_key("zzz", ["beta", "d_half"])
    assert "did you mean" not in message and message.endswith("valid keys: beta, d_half")


def test_key_paths_read_like_the_file() -> None:
    assert key_path(("robots", 1, "zenoh", "namespce")) == "robots[1].zenoh.namespce"
    assert key_path(("targets", 0)) == "targets[0]" and key_path(()) == ""


# -- wrong types are refused, never coerced --------------------------------------------------


@pytest.mark.parametrize(
    ("kind", "old", "new", "path", "got"),
    [
        # a float is not an integer (no truncation)
        ("mission", "min_samples = 2", "min_samples = 2.7", "min_samples", "got 2.7"),
        ("inline", "min_samples = 2", "min_samples = 2.0", "min_samples", "got 2.0"),
        ("daemon", "sysid = 1", "sysid = 1.0", "robots[0].mavsdk.sysid", "got 1.0"),
        # a string is not a number
        ("daemon", "speed = 1.0", 'speed = "1.0"', "robots[0].speed", "got '1.0'"),
        ("team", "speed = 1.0", 'speed = "fast"', "robots[0].speed", "got 'fast'"),
        ("map", "resolution: 0.5", 'resolution: "0.5"', "resolution", "got '0.5'"),
        (
            "daemon",
            "link_timeout_s = 3.0",
            'link_timeout_s = "3"',
            "robots[1].zenoh.link_timeout_s",
            "got '3'",
        ),
        # a boolean is not a number
        ("daemon", "lost_after_s = 10.0", "lost_after_s = true", "policy.lost_after_s", "got true"),
        ("team", "d_half = 0.25", "d_half = false", "robots[0].collision.d_half", "got false"),
        ("map", "resolution: 0.5", "resolution: yes", "resolution", "got true"),
        # a number is not a string
        ("daemon", 'namespace = "ugv1"', "namespace = 1", "robots[1].zenoh.namespace", "got 1"),
        ("daemon", '"tcp/127.0.0.1:7447"', "7447", "robots[1].zenoh.connect[0]", "got 7447"),
        ("mission", 'name = "m"', "name = 3", "name", "got 3"),
        ("team", 'name = "uav1"', "name = 1", "robots[0].name", "got 1"),
        ("map", "name: free,", "name: 7,", "classes[1].name", "got 7"),
        # a table is not an array, an array is not a table
        ("mission", "targets = [[1.0, 2.0]]", "targets = { x = 1.0 }", "targets", "got {"),
        (
            "team",
            "collision = { beta = 10.0, d_half = 0.25 }",
            "collision = [10.0]",
            "robots[0].collision",
            "got [10.0]",
        ),
    ],
)
def test_wrong_types_are_refused_without_coercion(
    tmp_path: Path, kind: str, old: str, new: str, path: str, got: str
) -> None:
    _, lines = problems(tmp_path, kind, old, new)
    message = problem_at(lines, path)
    assert message.startswith("expected ") and got in message


# -- values out of range say what was expected -----------------------------------------------


@pytest.mark.parametrize(
    ("kind", "old", "new", "path", "expected"),
    [
        (
            "daemon",
            "sysid = 1",
            "sysid = 300",
            "robots[0].mavsdk.sysid",
            "expected an integer in 1..254, got 300",
        ),
        ("daemon", "speed = 1.0", "speed = 0", "robots[0].speed", "expected a positive number of m/s, got 0"),
        (
            "daemon",
            "battery_threshold = 0.2",
            "battery_threshold = 1.5",
            "policy.battery_threshold",
            "expected a state of charge in 0..1, got 1.5",
        ),
        (
            "daemon",
            "link_timeout_s = 3.0",
            "link_timeout_s = 0",
            "robots[1].zenoh.link_timeout_s",
            "expected a positive number of seconds",
        ),
        ("daemon", "origin = [47.397742", "origin = [97.0", "daemon.origin", "latitude must be in [-90, 90]"),
        (
            "mission",
            "survey_noise = 0.1",
            "survey_noise = 1.0",
            "survey_noise",
            "expected a number >= 0 and < 1",
        ),
        ("mission", "min_samples = 2", "min_samples = 0", "min_samples", "expected an integer > 0, got 0"),
        ("inline", 'scenario = "orchard"', 'scenario = "meadow"', "scenario", "expected one of 'orchard'"),
        ("team", "speed = 1.0", "speed = -1", "robots[0].speed", "expected a positive number of m/s, got -1"),
        ("team", "speed = 1.0", "speed = nan", "robots[0].speed", "expected a finite number"),
        (
            "team",
            "safety_weight = 3.0",
            "safety_weight = -3",
            "safety_weight",
            "expected a number >= 0, got -3",
        ),
        (
            "map",
            "resolution: 0.5",
            "resolution: 0",
            "resolution",
            "expected a positive number of metres per pixel",
        ),
        (
            "map",
            "value: 255,",
            "value: 300,",
            "classes[1].value",
            "expected a pixel value in 0..255, got 300",
        ),
        ("map", "origin: [0.0, 0.0, 0.0]", "origin: [0.0]", "origin", "expected [x, y] or [x, y, yaw]"),
    ],
)
def test_values_out_of_range_say_what_was_expected(
    tmp_path: Path, kind: str, old: str, new: str, path: str, expected: str
) -> None:
    _, lines = problems(tmp_path, kind, old, new)
    assert expected in problem_at(lines, path)


# -- every problem, one a line ---------------------------------------------------------------


def test_every_problem_of_a_file_is_reported_once(tmp_path: Path) -> None:
    text = (
        DAEMON.replace("socket =", "sockt =")
        .replace("lost_after_s = 10.0", "lost_afer_s = 10.0")
        .replace("speed = 1.0", "speed = -1.0")
        .replace('namespace = "ugv1"', 'namespce = "ugv1"')
        .replace("state_dir = ", "time_scale = true\nstate_dir = ")
    )
    source, load = daemon(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load()
    lines = str(err.value).splitlines()
    paths = [line.removeprefix(f"{source}: ").split(": ", 1)[0] for line in lines]
    assert sorted(paths) == sorted(
        [
            "daemon.sockt",
            "daemon.time_scale",
            "policy.lost_afer_s",
            "robots[0].speed",
            "robots[1].zenoh.namespce",
        ]
    )
    assert all(line.count(source) == 1 for line in lines)


def test_robot_problems_name_their_robot_once(tmp_path: Path) -> None:
    text = DAEMON.replace('platform = "ground"', 'platform = "boat"')
    _, lines = problems(tmp_path, "daemon", "speed = 0.5", "speed = 0.5\nwheels = 4")
    assert problem_at(lines, "robots[1].wheels").startswith("unknown key")
    _, load = daemon(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load()
    assert "robots[1]: robots[1]" not in str(err.value) and str(err.value).count("robots[1]") == 1
    assert "robots[1].platform: expected one of 'aerial', 'ground', got 'boat'" in str(err.value)


def test_checks_across_keys_are_reported_at_their_key(tmp_path: Path) -> None:
    text = DAEMON.replace('name = "ugv1"', 'name = "uav1"').replace("sysid = 1", 'sysid = 1\nname = "d"')
    source, load = daemon(
        tmp_path, text.replace('adapter = "zenoh"', 'adapter = "zenoh"\nfaults = ["stuck:3"]')
    )
    with pytest.raises(ConfigError) as err:
        load()
    lines = [line.removeprefix(f"{source}: ") for line in str(err.value).splitlines()]
    assert problem_at(lines, "robots[0].mavsdk.name").startswith("unknown key")
    assert "'sim' adapter" in problem_at(lines, "robots[1].faults")
    source, load = daemon(tmp_path, text.replace('sysid = 1\nname = "d"', "sysid = 1"))
    with pytest.raises(ConfigError) as err:
        load()
    assert str(err.value) == f"{source}: robots[1].name: 'uav1' is robots[0]'s name already"


def test_a_drone_takes_the_daemon_origin_unless_it_has_its_own(tmp_path: Path) -> None:
    _, load = daemon(tmp_path, DAEMON)
    config = load()
    assert config.robots[0].link.origin == GeoOrigin(47.397742, 8.545594, 488.0)  # type: ignore[attr-defined]
    _, load = daemon(tmp_path, DAEMON.replace("sysid = 1", "sysid = 1\norigin = { lat = 1.0, lon = 2.0 }"))
    assert load().robots[0].link.origin == GeoOrigin(1.0, 2.0, 0.0)  # type: ignore[attr-defined]
    _, lines = problems(tmp_path, "daemon", "origin = [47.397742, 8.545594, 488.0]", "")
    assert problem_at(lines, "robots[0].mavsdk.origin").startswith("missing; expected [lat, lon]")


def test_inline_missions_round_trip_through_their_dict() -> None:
    spec = MissionSpec(
        name="m", map="/maps/field.yaml", extra_targets=((1.0, 2.0),), min_samples=3, survey="simulated"
    )
    assert mission_from_dict(spec.to_dict(), "journal mission 1") == spec
    assert mission_from_dict(
        {"name": "m", "scenario": "orchard", "targets": [[1, 2]]}, "x"
    ).extra_targets == ((1.0, 2.0),)


def test_mission_names_exactly_one_world(tmp_path: Path) -> None:
    _, lines = problems(tmp_path, "mission", 'scenario = "orchard"', 'scenario = "orchard"\nmap = "m.yaml"')
    assert lines == ["give exactly one of scenario (a built-in name) or map (a file)"]


# -- the adapters' tables on their own -------------------------------------------------------


@pytest.mark.parametrize(
    ("table", "field", "expected"),
    [
        ({"origin": [47.0, 8.0], "altitde_m": 3}, "altitde_m", "a known key; did you mean 'altitude_m'?"),
        ({"origin": {"lat": 47.0, "lon": 8.0, "hieght": 3}}, "origin.hieght", "a known key"),
        ({"origin": [47.0, 8.0], "sysid": 2.0}, "sysid", "an integer, got 2.0"),
        ({"origin": [47.0, 8.0], "speed": "4"}, "speed", "got '4'"),
        ({"origin": [47.0, 8.0], "hover_s": True}, "hover_s", "got True"),
        ({"origin": [47.0, 8.0], "url": 14540}, "url", "a string, got 14540"),
        ({"origin": [47.0, 8.0], "sysid": 255}, "sysid", "an integer in 1..254, got 255"),
    ],
)
def test_mavsdk_tables(table: dict[str, object], field: str, expected: str) -> None:
    with pytest.raises(AdapterConfigError) as err:
        mavsdk_config_from_table("uav1", table, "robots[0].mavsdk")
    assert (err.value.where, err.value.field) == ("robots[0].mavsdk", field)
    assert str(err.value).startswith(f"robots[0].mavsdk.{field}: expected ") and expected in str(err.value)


@pytest.mark.parametrize(
    ("table", "field", "expected"),
    [
        (
            {"connect": ["tcp/127.0.0.1:1"], "namespce": "a"},
            "namespce",
            "a known key; did you mean 'namespace'?",
        ),
        ({"connect": ["tcp/127.0.0.1:1"], "home": [1.0, "2"]}, "home[1]", "a number, got '2'"),
        ({"connect": ["tcp/127.0.0.1:1"], "link_timeout_s": True}, "link_timeout_s", "a number, got True"),
        ({"connect": ["tcp/127.0.0.1:1"], "distro": 2}, "distro", "a string, got 2"),
        ({"connect": ["tcp/127.0.0.1:1"], "goal_timeout_s": -1}, "goal_timeout_s", "a positive number"),
    ],
)
def test_zenoh_tables(table: dict[str, object], field: str, expected: str) -> None:
    with pytest.raises(AdapterConfigError) as err:
        zenoh_config_from_table("ugv1", table, "robots[1].zenoh")
    assert (err.value.where, err.value.field) == ("robots[1].zenoh", field)
    assert str(err.value).startswith(f"robots[1].zenoh.{field}: expected ") and expected in str(err.value)
