"""Result files record the code that produced them."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_git_revision_is_the_imported_checkouts_not_the_working_directorys(tmp_path):
    # Run from a directory outside any repository, with the checkout on the path: the revision
    # must still be this checkout's (a benchmark run from one checkout against another's code).
    expected = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=ROOT).stdout.strip()
    out = subprocess.run([sys.executable, "-c", "from shieldopt.provenance import git_revision; print(git_revision())"],
                         capture_output=True, text=True, check=True, cwd=tmp_path,
                         env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}).stdout.strip()
    assert out.split("-")[0] == expected
