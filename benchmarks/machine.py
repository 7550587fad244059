"""The machine a benchmark ran on, for the header of its table."""

from __future__ import annotations

import os
import platform
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any


def machine_info(packages: Sequence[str] = ("numpy", "scipy", "ortools", "pyvrp")) -> dict[str, Any]:
    """CPU model, cores, platform and the versions of ``packages`` on this machine."""
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        usable = os.cpu_count() or 1
    versions = {}
    for pkg in packages:
        try:
            versions[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:  # pragma: no cover
            versions[pkg] = "absent"
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:  # pragma: no cover
        load = []
    return {
        "cpu": cpu,
        "cores": os.cpu_count() or 1,
        "usable_cores": usable,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "load_average_at_start": load,
    }


def machine_line(packages: Sequence[str] = ("numpy", "scipy")) -> str:
    """One line: CPU, cores, load average, Python and package versions."""
    m = machine_info(packages)
    versions = ", ".join(f"{k} {v}" for k, v in m["versions"].items())
    load = ", ".join(str(x) for x in m["load_average_at_start"]) or "n/a"
    return (
        f"{m['cpu']}, {m['cores']} cores ({m['usable_cores']} usable), load average {load}; "
        f"Python {m['python']}, {versions}"
    )
