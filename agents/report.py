"""Tables and learning-curve figures from the recorded experiment runs.

    python -m agents.report [--root results/runs] [--out results]

Reads ROOT/<run>/<mode>/{test.json, metrics.csv, config.json} as written by
`python -m agents.experiments` and writes
  OUT/tables/table3.{md,csv}   Safe SACD by shield and horizon T_n, and no shield
  OUT/tables/table4.{md,csv}   by method
  OUT/tables/paper_comparison.md   our collision rate and speed beside the paper's
  OUT/figures/curves_by_horizon.png, OUT/figures/curves_by_method.png
Rows pool the test episodes of every seed of a method; a stage that has not
finished yet is left out and the seeds column says how many went in.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shieldopt.io import atomic_write_bytes, atomic_write_text

from agents.evaluation import summarise

MODES = ("easy", "medium", "hard")
ALGO_NAMES = {"sacd": "SAC-Discrete", "ppo": "PPO", "a2c": "A2C", "acktr": "ACKTR"}


@dataclass(frozen=True)
class Method:
    algo: str
    shield: str
    horizon: int

    @property
    def label(self) -> str:
        if self.shield == "none":
            return ALGO_NAMES[self.algo]
        return f"Safe SACD, {self.shield} shield, T_n={self.horizon}"


TABLE3 = [Method("sacd", "none", 7)] + [Method("sacd", s, h) for s in ("heuristic", "optimisation") for h in (3, 7, 9)]
TABLE4 = [Method(a, "none", 7) for a in ("acktr", "ppo", "a2c", "sacd")] + [Method("sacd", s, 7) for s in ("heuristic", "optimisation")]
COLUMNS = ("method", "mode", "seeds", "episodes", "collisions", "collision_rate", "collision_lo", "collision_hi",
           "avg_speed", "speed_sd", "return", "return_sd", "success_rate", "success_lo", "success_hi",
           "intervention_rate", "train_episodes", "train_collisions", "train_steps")


def method_of(test: dict) -> Method:
    return Method(test["algo"], test["shield"], test["horizon"] if test["shield"] != "none" else 7)


def load_stages(root: Path) -> dict[tuple[Method, str], list[Path]]:
    """(method, mode) -> the stage folders that have a test.json, one per seed."""
    stages: dict[tuple[Method, str], list[Path]] = {}
    for path in sorted(root.glob("*/*/test.json")):
        test = json.loads(path.read_text())
        stages.setdefault((method_of(test), test["mode"]), []).append(path.parent)
    return stages


def train_rows(stage: Path) -> list[dict]:
    return [r for r in csv.DictReader((stage / "metrics.csv").open())]


def row(method: Method, mode: str, stages: list[Path]) -> dict:
    episodes = [e for s in stages for e in json.loads((s / "test.json").read_text())["test"]["per_episode"]]
    t = summarise(episodes)
    train = [r for s in stages for r in train_rows(s) if r["kind"] == "train"]
    return {"method": method.label, "mode": mode, "seeds": len(stages), "episodes": t["episodes"],
            "collisions": t["collisions"], "collision_rate": t["collision_rate"],
            "collision_lo": t["collision_ci95"][0], "collision_hi": t["collision_ci95"][1],
            "avg_speed": t["avg_speed"], "speed_sd": t["speed_sd"], "return": t["return"], "return_sd": t["return_sd"],
            "success_rate": t["success_rate"], "success_lo": t["success_ci95"][0], "success_hi": t["success_ci95"][1],
            "intervention_rate": t["intervention_rate"],
            "train_episodes": len(train), "train_collisions": int(sum(float(r["collision_rate"]) for r in train)),
            "train_steps": sum(int(r["length"]) for r in train)}


def table(methods: list[Method], stages: dict) -> list[dict]:
    return [row(m, mode, stages[(m, mode)]) for m in methods for mode in MODES if (m, mode) in stages]


def to_csv(rows: list[dict]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def to_markdown(rows: list[dict], title: str) -> str:
    lines = [f"# {title}", "",
             "Test episodes pooled over the training seeds (every seed is tested on the same episodes, env seeds "
             "20000000 + i). Rates with Wilson 95% "
             "intervals; speed is the mean over all test steps ± the sd of per-episode means; interventions are "
             "the share of test decisions the shield changed; training collisions count training episodes that "
             "ended in a crash. Regenerate: `python -m agents.report`.", "",
             "| method | mode | seeds | collision rate [95% CI] | avg speed [m/s] | return | merge success [95% CI] "
             "| interventions | training collisions |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['method']} | {r['mode']} | {r['seeds']} | {r['collisions']}/{r['episodes']} = {r['collision_rate']:.3f} "
            f"[{r['collision_lo']:.3f}, {r['collision_hi']:.3f}] | {r['avg_speed']:.2f} ± {r['speed_sd']:.2f} "
            f"| {r['return']:.1f} ± {r['return_sd']:.1f} | {r['success_rate']:.2f} [{r['success_lo']:.2f}, "
            f"{r['success_hi']:.2f}] | {r['intervention_rate']:.3f} | {r['train_collisions']}/{r['train_episodes']} |")
    return "\n".join(lines) + "\n"


def curves(methods: list[Method], stages: dict, path: Path, title: str) -> None:
    """Evaluation return and speed against env steps, one column per mode: the mean over seeds, seeds thin."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), sharex="col")
    for m_index, method in enumerate(methods):
        colour = f"C{m_index}"
        for col, mode in enumerate(MODES):
            runs = [[r for r in train_rows(s) if r["kind"] == "eval"] for s in stages.get((method, mode), [])]
            runs = [r for r in runs if r]
            if not runs:
                continue
            grid = np.linspace(max(int(r[0]["step"]) for r in runs), min(int(r[-1]["step"]) for r in runs), 50)
            for ax, key in zip(axes[:, col], ("return", "avg_speed")):
                ys = []
                for r in runs:
                    x, y = [int(v["step"]) for v in r], [float(v[key]) for v in r]
                    ax.plot(x, y, color=colour, alpha=0.3, lw=0.8, marker=".")
                    ys.append(np.interp(grid, x, y))
                ax.plot(grid, np.mean(ys, axis=0), color=colour, lw=2,
                        label=f"{method.label} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
            axes[0, col].set_title(f"{mode} mode")
    for col in range(3):
        axes[0, col].set_ylabel("evaluation return")
        axes[1, col].set_ylabel("average speed [m/s]")
        axes[1, col].set_xlabel("env steps in this curriculum stage")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


# The paper's test results (collision rate, average speed [m/s]) per mode, quoted from SPEC §5
# (the paper's Tables III and IV, 30 test episodes each). Its T_n rows use its own (heuristic) shield.
PAPER = {
    "SAC-Discrete": ((0.17, 25.35), (0.0, 24.59), (0.1, 22.45)),
    "Safe SACD, heuristic shield, T_n=3": ((0.0, 26.63), (0.1, 25.75), (0.07, 23.36)),
    "Safe SACD, heuristic shield, T_n=7": ((0.0, 27.47), (0.0, 25.51), (0.0, 25.01)),
    "Safe SACD, heuristic shield, T_n=9": ((0.0, 26.33), (0.0, 24.99), (0.0, 24.5)),
    "ACKTR": ((0.2, 24.42), (0.4, 20.98), (0.5, 20.33)),
    "PPO": ((0.0, 20.06), (0.1, 16.13), (0.0, 11.17)),
    "A2C": ((0.07, 24.46), (0.2, 22.95), (0.1, 18.13)),
}


def comparison(rows: list[dict]) -> str:
    """Our collision rate and speed beside the paper's, per method and mode."""
    ours = {(r["method"], r["mode"]): r for r in rows}
    methods = list(dict.fromkeys(r["method"] for r in rows))
    lines = ["# Ours beside the paper", "",
             "Collision rate [95% CI] / average speed [m/s] per test mode. *Ours*: measured, episodes pooled "
             "over seeds (see table3.md, table4.md). *Paper*: its Tables III and IV as quoted in SPEC §5 (30 test "
             "episodes, no interval; its T_n rows used its heuristic shield). Regenerate: `python -m agents.report`.",
             "", "| method | " + " | ".join(f"{m} ours | {m} paper" for m in MODES) + " |",
             "|---|" + "---|---|" * len(MODES)]
    for method in methods:
        cells = []
        for k, mode in enumerate(MODES):
            r = ours.get((method, mode))
            cells.append("–" if r is None else f"{r['collisions']}/{r['episodes']} = {r['collision_rate']:.3f} "
                         f"[{r['collision_lo']:.3f}, {r['collision_hi']:.3f}] / {r['avg_speed']:.1f}")
            paper = PAPER.get(method)
            cells.append("–" if paper is None else f"{paper[k][0]:g} / {paper[k][1]:.2f}")
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_report(root: Path, out: Path) -> list[Path]:
    stages = load_stages(root)
    written = []
    every: dict[tuple[str, str], dict] = {}  # rows of both tables, each (method, mode) once
    for name, methods, title in (("table3", TABLE3, "Table III: Safe SACD by shield and horizon T_n"),
                                 ("table4", TABLE4, "Table IV: by method")):
        rows = table(methods, stages)
        for r in rows:
            every.setdefault((r["method"], r["mode"]), r)
        for ext, text in (("csv", to_csv(rows)), ("md", to_markdown(rows, title))):
            path = out / "tables" / f"{name}.{ext}"
            atomic_write_text(path, text)
            written.append(path)
    path = out / "tables" / "paper_comparison.md"
    atomic_write_text(path, comparison(list(every.values())))
    written.append(path)
    for name, methods, title in (("curves_by_horizon", TABLE3, "Safe SACD by shield and T_n (evaluation every 50 episodes)"),
                                 ("curves_by_method", TABLE4[:5], "By method (evaluation every 50 episodes)")):
        path = out / "figures" / f"{name}.png"
        curves(methods, stages, path, title)
        written.append(path)
    return written


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m agents.report", description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=Path("results/runs"))
    p.add_argument("--out", type=Path, default=Path("results"))
    args = p.parse_args(argv)
    if not args.root.is_dir():
        print(f"agents.report: error: no runs folder {args.root}", file=sys.stderr)
        return 2
    for path in write_report(args.root, args.out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
