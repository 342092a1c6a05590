"""Machine record written into every benchmark result."""

from __future__ import annotations

import contextlib
import os
import platform
import subprocess
from datetime import UTC, datetime
from typing import Any


def machine_info() -> dict[str, Any]:
    """CPU, cores, memory, Python and key package versions, the commit and the time of the run.

    The commit is marked ``+changes`` when the code (``mpcmerge/``, ``benchmarks/`` but its
    results) differs from it.
    """
    from importlib.metadata import PackageNotFoundError, version

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    mem_gib = None
    with contextlib.suppress(ValueError, OSError):
        mem_gib = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    pkgs = {}
    for name in ("mpcmerge", "numpy", "pandas", "eclipse-sumo", "libsumo", "osqp", "torch", "scikit-learn"):
        try:
            pkgs[name] = version(name)
        except PackageNotFoundError:
            pkgs[name] = None
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
        ).stdout.strip()
        changed = subprocess.run(  # code changed since the commit: the run is not the commit's
            [
                "git",
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                "mpcmerge",
                "benchmarks",
                ":!benchmarks/results",
            ],
            capture_output=True,
            text=True,
            check=False,
        ).stdout.strip()
        if commit and changed:
            commit += "+changes"
    except OSError:
        commit = ""
    return {
        "utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory_gib": mem_gib,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "packages": pkgs,
        "git_commit": commit,
    }
