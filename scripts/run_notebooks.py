"""Execute the analysis notebooks headless and save them with their outputs.

    python scripts/run_notebooks.py [NOTEBOOK ...]

With no argument, every notebooks/*.ipynb. Each runs with notebooks/ as its
working directory and reads only ../results.
"""

from __future__ import annotations

import sys
from pathlib import Path

import nbformat
from nbclient import NotebookClient

from shieldopt.io import atomic_write_text

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"


def execute(path: Path, timeout: int = 300) -> nbformat.NotebookNode:
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=timeout, kernel_name="python3",
                   resources={"metadata": {"path": str(path.parent)}}).execute()
    return nb


def main(argv=None) -> int:
    paths = [Path(p) for p in (argv if argv is not None else sys.argv[1:])] or sorted(NOTEBOOKS.glob("*.ipynb"))
    for path in paths:
        atomic_write_text(path, nbformat.writes(execute(path)))
        print(f"executed {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
