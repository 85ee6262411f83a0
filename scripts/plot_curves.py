"""Learning curves from training runs: evaluation return and average speed against env steps.

    python scripts/plot_curves.py RUN_DIR [RUN_DIR ...] --out FILE.png

Each RUN_DIR holds the metrics.csv and config.json that `python -m agents.train` wrote.
Runs that differ only in their seed form one curve: the mean over seeds with a Student t
95% band (`agents.report.curve`, the grid figures' method), each seed drawn thin. The
title names the git revision(s) the runs were made at (their test.json, when they have one).
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from shieldopt.io import atomic_write_bytes, read_json  # noqa: E402

from agents.report import ReportError, curve, train_rows  # noqa: E402


def load(run: Path) -> tuple[str, list[dict], str]:
    """(label without the seed, evaluation rows, git revision or '') of one run folder."""
    cfg = read_json(run / "config.json")
    rows = [r for r in train_rows(run) if r["kind"] == "eval"]
    if not rows:
        raise ReportError(f"{run}: no evaluation in metrics.csv")
    git = read_json(run / "test.json").get("provenance", {}).get("git", "") if (run / "test.json").exists() else ""
    return f"{cfg['algo']} / {cfg['shield']} T_n={cfg['horizon']} / {cfg['mode']}", rows, git


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    groups: dict[str, list[list[dict]]] = {}
    revisions = set()
    try:
        for run in args.runs:
            label, rows, git = load(run)
            groups.setdefault(label, []).append(rows)
            revisions.add(git or "unknown")
    except ValueError as exc:  # ReportError, or read_json's unreadable file
        print(f"plot_curves: error: {exc}", file=sys.stderr)
        return 2
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for i, (label, runs) in enumerate(groups.items()):
        for ax, key in zip(axes, ("return", "avg_speed")):
            for r in runs:
                ax.plot([int(v["step"]) for v in r], [float(v[key]) for v in r], color=f"C{i}", alpha=0.25, lw=0.7)
            x, mean, lo, hi = curve(runs, key)
            ax.fill_between(x, lo, hi, color=f"C{i}", alpha=0.2, lw=0)
            ax.plot(x, mean, color=f"C{i}", marker="o", ms=3, label=f"{label} ({len(runs)} seed{'s' * (len(runs) > 1)})")
    axes[0].set(xlabel="env steps", ylabel="evaluation return", title="Evaluation return")
    axes[1].set(xlabel="env steps", ylabel="average speed [m/s]", title="Average speed")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"mean over seeds ± Student t 95%; runs at git {', '.join(sorted(revisions))}", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write_bytes(args.out, buf.getvalue())
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
