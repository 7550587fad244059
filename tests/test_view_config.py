"""The ``[view]`` table of a daemon config, read through the schema like every other table."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from choral_daemon.config import ConfigError, ViewSection, daemon_config_from_dict

ROBOTS = [{"name": "ugv1", "platform": "ground", "speed": 0.5}]


def config(view: dict[str, Any]) -> Any:
    return daemon_config_from_dict({"robots": ROBOTS, "view": view}, "choral.toml", Path("/srv"))


def refusal(view: dict[str, Any]) -> str:
    with pytest.raises(ConfigError) as e:
        config(view)
    return str(e.value)


def test_defaults_serve_on_loopback_and_record_under_the_state_directory() -> None:
    c = daemon_config_from_dict({"robots": ROBOTS, "daemon": {"state_dir": "state"}}, "c.toml", Path("/srv"))
    assert c.view == ViewSection()
    assert c.view.address == ("127.0.0.1", 8765)
    assert c.view.record and c.recordings == Path("/srv/state/recordings")


def test_listen_off_ipv6_and_a_relative_record_dir() -> None:
    assert config({"listen": ""}).view.address is None
    c = config({"listen": "[::1]:9000", "record_dir": "rec", "record": False})
    assert c.view.address == ("::1", 9000) and c.recordings == Path("/srv/rec") and not c.view.record


def test_a_typo_names_the_nearest_key() -> None:
    message = refusal({"listne": "127.0.0.1:8765"})
    assert "choral.toml: view.listne: unknown key; did you mean 'listen'?" in message


@pytest.mark.parametrize(
    ("view", "expected"),
    [
        ({"listen": 8765}, "view.listen: expected a string, got 8765"),
        ({"listen": "localhost"}, "view.listen: expected HOST:PORT"),
        ({"listen": "127.0.0.1:70000"}, "view.listen: expected HOST:PORT"),
        ({"record": "yes"}, "view.record: expected true or false"),
        ({"record_max_file_mb": "64"}, "view.record_max_file_mb: expected a number"),
        ({"record_flush_s": 0}, "view.record_flush_s: expected a number > 0"),
        ({"record_max_file_mb": 100.0, "record_max_total_mb": 10.0}, "must be at least record_max_file_mb"),
    ],
)
def test_wrong_types_and_ranges_are_refused(view: dict[str, Any], expected: str) -> None:
    assert expected in refusal(view)


def test_the_shipped_configs_take_the_view_table() -> None:
    from choral_daemon.config import load_daemon_config

    root = Path(__file__).resolve().parents[1] / "config"
    for name in ("choral.example.toml", "choral.field.toml"):
        assert load_daemon_config(root / name).view.address is not None
