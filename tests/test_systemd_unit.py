"""The systemd unit and sysusers snippet: required settings, a command line the CLI accepts,
``systemd-analyze verify`` where it exists, and the planning stack under W^X memory."""

from __future__ import annotations

import ctypes
import shlex
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from choral_daemon.cli import build_parser
from choral_daemon.cli.ctl import DEFAULT_SOCKET

SYSTEMD = Path(__file__).resolve().parents[1] / "systemd"
UNIT = SYSTEMD / "choral.service"


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    """section -> key -> every value given, in order (systemd keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{raw!r} comes before any section"
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {raw!r}"
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


@pytest.fixture(scope="module")
def unit() -> dict[str, dict[str, list[str]]]:
    return parse_unit(UNIT.read_text())


def last(unit: dict[str, dict[str, list[str]]], key: str, section: str = "Service") -> str:
    values = unit[section].get(key)
    assert values, f"[{section}] {key}= is missing"
    return values[-1]


REQUIRED = {
    "Type": "notify",
    "NotifyAccess": "main",
    "WatchdogSec": "30",
    "Restart": "on-failure",
    "User": "choral",
    "Group": "choral",
    "RuntimeDirectory": "choral",
    "StateDirectory": "choral",
    "UMask": "0007",
    "KillMode": "mixed",
    "NoNewPrivileges": "yes",
    "ProtectSystem": "strict",
    "ProtectHome": "yes",
    "PrivateTmp": "yes",
    "PrivateDevices": "yes",
    "ProtectKernelTunables": "yes",
    "ProtectKernelModules": "yes",
    "ProtectKernelLogs": "yes",
    "ProtectControlGroups": "yes",
    "RestrictNamespaces": "yes",
    "LockPersonality": "yes",
    "MemoryDenyWriteExecute": "no",  # the planning kernels are compiled at run time
    "CacheDirectory": "choral",
    "SystemCallArchitectures": "native",
    "CapabilityBoundingSet": "",
}


@pytest.mark.parametrize("key", sorted(REQUIRED))
def test_required_settings(unit: dict[str, dict[str, list[str]]], key: str) -> None:
    assert last(unit, key) == REQUIRED[key]


def test_restart_delay_address_families_and_install(unit: dict[str, dict[str, list[str]]]) -> None:
    assert float(last(unit, "RestartSec")) > 0
    assert set(last(unit, "RestrictAddressFamilies").split()) == {
        "AF_UNIX",
        "AF_INET",
        "AF_INET6",
        "AF_NETLINK",
    }
    assert last(unit, "WantedBy", "Install") == "multi-user.target"


def test_exec_start_is_a_command_line_the_cli_accepts(unit: dict[str, dict[str, list[str]]]) -> None:
    argv = shlex.split(last(unit, "ExecStart"))
    assert argv[:3] == ["/usr/bin/env", "choral", "daemon"]
    args = build_parser().parse_args(argv[2:])
    assert args.config == Path("/etc/choral/choral.toml")
    # The socket and journal live in the directories systemd makes for the unit, the
    # socket where `choral ctl` looks by default, and the socket's group is the unit's.
    assert args.socket == DEFAULT_SOCKET and args.socket.parent == Path("/run") / last(
        unit, "RuntimeDirectory"
    )
    assert args.state_dir == Path("/var/lib") / last(unit, "StateDirectory")
    assert args.group == last(unit, "Group")


def test_sysusers_creates_the_unit_user_with_its_home_in_the_state_directory(
    unit: dict[str, dict[str, list[str]]],
) -> None:
    lines = [
        shlex.split(line)
        for line in (SYSTEMD / "choral.sysusers.conf").read_text().splitlines()
        if line.strip() and not line.lstrip().startswith("#")
    ]
    users = [f for f in lines if f[0] == "u"]
    assert len(users) == 1
    _, name, uid, description, home, *_ = users[0]
    assert name == last(unit, "User") == last(unit, "Group")
    assert uid == "-" and description and home == "/var/lib/" + last(unit, "StateDirectory")


def test_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed")
    copy = tmp_path / "choral.service"  # verify the file as installed, away from the repository
    shutil.copy(UNIT, copy)
    done = subprocess.run(
        [analyze, "verify", "--man=no", str(copy)], capture_output=True, text=True, timeout=60, check=False
    )
    # ExecStart is /usr/bin/env, which exists, so there is no missing-binary complaint to allow.
    complaints = [line for line in (done.stdout + done.stderr).splitlines() if "choral.service" in line]
    assert done.returncode == 0 and not complaints, done.stdout + done.stderr


def test_planning_works_without_writable_executable_memory() -> None:
    """MemoryDenyWriteExecute=yes: plan a mission under the kernel's prctl(PR_SET_MDWE) twin."""
    pr_get_mdwe = 66
    if ctypes.CDLL(None).prctl(pr_get_mdwe, 0, 0, 0, 0) < 0:
        pytest.skip("this kernel has no PR_SET_MDWE (Linux 6.3+)")
    script = textwrap.dedent("""
        import ctypes, mmap, sys
        PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN = 65, 1
        assert ctypes.CDLL(None).prctl(PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN, 0, 0, 0) == 0
        try:
            mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
            sys.exit("a writable and executable mapping was allowed")
        except OSError:
            pass
        from planners.planning import PlanParams, plan_mission
        from planners.scenarios import scenario
        sc = scenario("orchard")
        for engine in ("ortools", "pyvrp"):
            plan = plan_mission(sc.grid, sc.team, PlanParams(time_limit_s=0.3, engine=engine))
            assert not plan.unserved, engine
        # The daemon's planning session, a block repaired on its kept roadmap included.
        from planners.blocking import BlockedArea
        from planners.jit import COMPILED
        from planners.session import PlanningSession
        from planners.targets import TargetParams, find_targets
        assert not COMPILED
        targets = find_targets(sc.grid, TargetParams(safety_distance=sc.safety_distance))
        starts = [(1.5, 1.5), (20.0, 12.0), (30.5, 3.2)][: len(sc.team.robots)]
        session = PlanningSession()
        for blocks in ({}, {1: BlockedArea(centre=(14.0, 6.0), radius=1.0)}):
            model = session.cost_model(
                sc.grid, sc.team, targets, safety_distance=sc.safety_distance, starts=starts, blocks=blocks
            )
        assert session.updates == 1 and model.cost.shape[0] == len(sc.team.robots)
        print("planned")
    """)
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0 and done.stdout.strip() == "planned", done.stderr[-2000:]
