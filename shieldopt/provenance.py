"""What produced a result: the command, the git revision, the machine."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from datetime import datetime, timezone
from pathlib import Path


def _git(args: list[str], cwd) -> str:
    return subprocess.run(["git", *args], capture_output=True, text=True, check=True, cwd=cwd).stdout.strip()


def git_revision() -> str:
    """The revision of the checkout the running shieldopt was imported from (else the working directory's).

    Not simply the working directory's: a run from one checkout with PYTHONPATH at another
    must record the code that ran.
    """
    for where in (Path(__file__).resolve().parent, None):
        try:
            root = _git(["rev-parse", "--show-toplevel"], where)
            rev = _git(["rev-parse", "--short", "HEAD"], root)
            # Result files being rewritten do not make the code dirty.
            dirty = _git(["status", "--porcelain", "--untracked-files=no", "--", ".", ":!results"], root)
            return rev + ("-dirty" if dirty else "")
        except (OSError, subprocess.CalledProcessError):
            continue
    return "unknown"


def provenance(argv: list[str] | None = None) -> dict:
    argv = sys.argv if argv is None else argv
    return {
        "command": " ".join(shlex.quote(a) for a in ["python", *argv]) if argv and argv[0].endswith(".py")
        else " ".join(shlex.quote(a) for a in argv),
        "git": git_revision(),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
    }
