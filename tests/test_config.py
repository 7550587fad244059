from __future__ import annotations

from pathlib import Path

import pytest

from choral_daemon.config import ConfigError, load_daemon_config, load_mission, mission_from_dict

CONFIG = Path(__file__).resolve().parents[1] / "config"


def test_field_config_loads_with_mavsdk_and_zenoh_robots() -> None:
    config = load_daemon_config(CONFIG / "choral.field.toml")
    drone, ugv1, ugv2 = config.robots
    assert (drone.adapter, ugv1.adapter, ugv2.adapter) == ("mavsdk", "zenoh", "zenoh")
    assert drone.link.url == "udpin://127.0.0.1:14540" and drone.link.origin.lat == 47.397742
    assert ugv1.link.namespace == "ugv1" and ugv1.link.connect == ugv2.link.connect


def test_example_config_and_mission_load() -> None:
    config = load_daemon_config(CONFIG / "choral.example.toml")
    assert [r.spec.name for r in config.robots] == ["uav1", "ugv1", "ugv2"]
    assert config.second_solve
    mission = load_mission(CONFIG / "mission.example.toml")
    assert mission.scenario == "orchard" and mission.safety_scale == "absolute"
    again = mission_from_dict(mission.to_dict(), "round trip")
    assert again == mission


def test_second_solve_is_a_switch(tmp_path: Path) -> None:
    example = (CONFIG / "choral.example.toml").read_text()
    off = tmp_path / "off.toml"
    off.write_text(example.replace("second_solve = true", "second_solve = false"))
    assert not load_daemon_config(off).second_solve
    bad = tmp_path / "bad.toml"
    bad.write_text(example.replace("second_solve = true", 'second_solve = "yes"'))
    expected = r"bad.toml: daemon.second_solve: expected true or false, got 'yes'"
    with pytest.raises(ConfigError, match=expected):
        load_daemon_config(bad)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('scenario = "orchard"\n', "name: missing; expected a non-empty string"),
        ('name = "m"\n', "exactly one of scenario"),
        (
            'name = "m"\nscenario = "orchard"\nsafety_scale = "big"\n',
            "safety_scale: expected one of 'absolute', 'normalised', got 'big'",
        ),
        (
            'name = "m"\nscenario = "orchard"\nmethod = "fast"\n',
            "method: expected one of 'het', 'hom', got 'fast'",
        ),
        (
            'name = "m"\nscenario = "orchard"\ntargets = [[1]]\n',
            "targets[0]: expected [x, y] in metres, got [1]",
        ),
        (
            'name = "m"\nscenario = "orchard"\ntime_limit_s = -1\n',
            "time_limit_s: expected a number of seconds in (0, 3600], got -1",
        ),
        (
            'name = "m"\nscenario = "orchard"\nsurvey = "lidar"\n',
            "survey: expected one of 'none', 'simulated', 'camera', got 'lidar'",
        ),
        (
            'name = "m"\nscenario = "orchard"\nsurvey_noise = 1.5\n',
            "survey_noise: expected a number >= 0 and < 1, got 1.5",
        ),
        (
            'name = "m"\nscenario = "orchard"\nsurvey_speed = 0\n',
            "survey_speed: expected a number > 0, got 0",
        ),
    ],
)
def test_bad_mission_files_name_file_and_field(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "mission.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_mission(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_survey_mission_spec_round_trips(tmp_path: Path) -> None:
    path = tmp_path / "mission.toml"
    text = 'name = "m"\nscenario = "orchard"\nsurvey = "simulated"\nsurvey_speed = 3\nsurvey_seed = 4\n'
    path.write_text(text)
    spec = load_mission(path)
    assert (spec.survey, spec.survey_speed, spec.survey_seed, spec.survey_noise) == ("simulated", 3.0, 4, 0.1)
    assert mission_from_dict(spec.to_dict(), "round trip") == spec


def test_normalised_mission_spec(tmp_path: Path) -> None:
    path = tmp_path / "mission.toml"
    path.write_text('name = "m"\nscenario = "orchard"\nsafety_scale = "normalised"\n')
    assert load_mission(path).safety_scale == "normalised"


ZENOH_ROBOT = """
[daemon]
socket = "s.sock"
state_dir = "state"

[[robots]]
name = "ugv1"
platform = "ground"
speed = 0.5
adapter = "zenoh"
{extra}
"""


def test_zenoh_robot_settings_are_validated_at_load(tmp_path: Path) -> None:
    path = tmp_path / "choral.toml"
    path.write_text(
        ZENOH_ROBOT.format(extra='zenoh = { connect = ["tcp/127.0.0.1:7447"], distro = "jazzy" }')
    )
    (robot,) = load_daemon_config(path).robots
    assert robot.adapter == "zenoh"
    assert robot.link.namespace == "ugv1" and robot.link.connect == ("tcp/127.0.0.1:7447",)
    assert robot.link.distro == "jazzy"


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        ('zenoh = { connect = ["127.0.0.1:7447"] }', "robots[0].zenoh.connect"),
        ('zenoh = { connect = ["tcp/127.0.0.1:7447"], distro = "kilted" }', "robots[0].zenoh.distro"),
        ("zenoh = {}", "robots[0].zenoh.connect"),
        ('zenoh = { connect = ["tcp/127.0.0.1:7447"] }\nfaults = ["stuck:5"]', "robots[0].faults"),
        (
            'mavsdk = { url = "udpin://127.0.0.1:14540" }',
            "robots[0].mavsdk: configures adapter 'mavsdk', but adapter is 'zenoh'",
        ),
        ('zenoh = "tcp/127.0.0.1:7447"', "robots[0].zenoh: expected a table, got 'tcp/127.0.0.1:7447'"),
    ],
)
def test_bad_zenoh_robot_names_the_field(tmp_path: Path, extra: str, message: str) -> None:
    path = tmp_path / "choral.toml"
    path.write_text(ZENOH_ROBOT.format(extra=extra))
    with pytest.raises(ConfigError) as err:
        load_daemon_config(path)
    assert str(path) in str(err.value) and message in str(err.value)


def test_unknown_adapter_lists_the_known_ones(tmp_path: Path) -> None:
    path = tmp_path / "choral.toml"
    path.write_text(ZENOH_ROBOT.replace('adapter = "zenoh"', 'adapter = "ros1"').format(extra=""))
    with pytest.raises(
        ConfigError, match=r"robots\[0\]\.adapter: expected one of 'sim', 'mavsdk', 'zenoh', got 'ros1'"
    ):
        load_daemon_config(path)
