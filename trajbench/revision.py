"""The code revision a result comes from (``git`` of the checkout holding the package)."""

from __future__ import annotations

import subprocess
from pathlib import Path

#: the folder whose checkout is asked (the installed ``trajbench`` package)
PACKAGE_DIR = Path(__file__).parent


def git_revision(folder: Path = PACKAGE_DIR) -> str:
    """``<short sha>`` (``+dirty`` with local changes to tracked files) of the checkout holding
    `folder`, or ``"unknown (not a git checkout)"``."""
    try:
        sha = subprocess.run(["git", "-C", str(folder), "rev-parse", "--short", "HEAD"],
                             capture_output=True, text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(folder), "status", "--porcelain",
                                "--untracked-files=no"], capture_output=True, text=True,
                               timeout=10).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown (not a git checkout)"
