"""Learning curves from training runs: evaluation return and average speed against env steps.

    python scripts/plot_curves.py RUN_DIR [RUN_DIR ...] --out FILE.png

Each RUN_DIR holds the metrics.csv that `python -m agents.train` wrote; the
legend shows each run's algo and shield from its config.json.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from shieldopt.io import atomic_write_bytes  # noqa: E402


def load(run: Path) -> tuple[str, list[dict]]:
    cfg = json.loads((run / "config.json").read_text())
    rows = [r for r in csv.DictReader((run / "metrics.csv").open()) if r["kind"] == "eval"]
    return f"{cfg['algo']} / {cfg['shield']} / {cfg['mode']} / seed {cfg['seed']}", rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for run in args.runs:
        label, rows = load(run)
        steps = [int(r["step"]) for r in rows]
        axes[0].plot(steps, [float(r["return"]) for r in rows], marker="o", label=label)
        axes[1].plot(steps, [float(r["avg_speed"]) for r in rows], marker="o", label=label)
    axes[0].set(xlabel="env steps", ylabel="evaluation return", title="Evaluation return")
    axes[1].set(xlabel="env steps", ylabel="average speed [m/s]", title="Average speed")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(args.out, buf.getvalue())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
