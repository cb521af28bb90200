"""Where a result comes from: the checkout's commit and the machine (stamps, recordings).

:class:`policies.stamp.Stamp` puts these on every results file and page; the env puts them on
its recordings (:mod:`tacgraph_gym.envs.recording`).
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from pathlib import Path

import tacgraph_gym

__all__ = ["git_commit", "machine_description", "provenance"]

#: The checkout the packages are imported from (when they are run from one).
_SOURCE_ROOT = Path(tacgraph_gym.__file__).resolve().parents[1]


def provenance(command: str = "") -> dict[str, str]:
    """``command``, ``version``, ``commit``, ``date`` (UTC, ISO 8601) and ``machine``, now."""
    now = datetime.datetime.now(datetime.timezone.utc)
    return {
        "command": command,
        "version": tacgraph_gym.__version__,
        "commit": git_commit(),
        "date": now.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine_description(),
    }


def git_commit(root: Path = _SOURCE_ROOT) -> str:
    """The short commit hash of the checkout at ``root``, ``+dirty`` with changes to tracked files.

    ``unknown`` where ``root`` is not the top of a git checkout (an installed package) or git
    is missing.
    """
    try:
        top = _git(root, "rev-parse", "--show-toplevel")
        if Path(top).resolve() != root.resolve():
            return "unknown"
        commit = _git(root, "rev-parse", "--short", "HEAD")
        dirty = _git(root, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+dirty" if dirty else "")


def _git(root: Path, *args: str) -> str:
    """Stdout of ``git -C root ARGS``, stripped; raises on a non-zero exit."""
    done = subprocess.run(
        ["git", "-C", str(root), *args], capture_output=True, text=True, timeout=30, check=True
    )
    return done.stdout.strip()


def machine_description() -> str:
    """CPU model, core count and Python version."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as handle:
            for line in handle:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"
