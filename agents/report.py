"""Tables and learning-curve figures from the recorded experiment runs.

    python -m agents.report [--root results/runs_issue20] [--out results]

Reads ROOT/<run>/<mode>/{test.json, metrics.csv, config.json} as written by
`python -m agents.experiments` (and the floor rows' test.json of `python -m agents.floors`) and writes
  OUT/tables/table3.{md,csv}   Safe SACD by shield and horizon T_n, and no shield
  OUT/tables/table4.{md,csv}   by method, with the floor rows (drivers that do not learn)
  OUT/tables/aggregate.{md,csv}   per method, the IQM over seeds and modes with stratified bootstrap 95% CIs
  OUT/tables/paper_comparison.md   our collision rate and speed beside the paper's
  OUT/tables/vs_floors.{md,csv}   each shielded learner's test return minus each floor's, paired by episode
  OUT/figures/curves_by_horizon.{png,csv}, OUT/figures/curves_by_method.{png,csv}
    evaluation return and speed per curriculum stage: the mean over seeds with a Student t 95% band
Rows pool the test episodes of every seed of a method; a stage that has not
finished yet is left out and the seeds column says how many went in. Every
table and figure names the git revision(s) of the runs it was made from.
"""

from __future__ import annotations

import argparse
import csv
import io
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shieldopt.io import atomic_write_bytes, atomic_write_text, read_json

from agents.aggregate import iqm_ci, mean_band, paired_difference
from agents.evaluation import summarise

MODES = ("easy", "medium", "hard")
ALGO_NAMES = {"sacd": "SAC-Discrete", "ppo": "PPO", "a2c": "A2C", "acktr": "ACKTR"}
FLOOR_NAMES = {"idle": "always-IDLE", "faster": "always-FASTER", "rule": "rule-based"}  # agents.floors.DRIVERS


class ReportError(ValueError):
    """A run folder the report cannot read: a clear line instead of a traceback."""


@dataclass(frozen=True)
class Method:
    algo: str
    shield: str
    horizon: int
    teacher: str = ""  # kickstarted by this driver (agents.experiments.Run.teacher)

    @property
    def label(self) -> str:
        if self.algo in FLOOR_NAMES:
            shield = "no shield" if self.shield == "none" else f"{self.shield} shield, T_n={self.horizon}"
            return f"{FLOOR_NAMES[self.algo]}, {shield}"
        kickstarted = f", kickstarted by the {self.teacher} driver" if self.teacher else ""
        if self.shield == "none":
            return ALGO_NAMES[self.algo] + kickstarted
        name = "Safe SACD" if self.algo == "sacd" else ALGO_NAMES[self.algo]
        return f"{name}, {self.shield} shield, T_n={self.horizon}{kickstarted}"


@dataclass(frozen=True)
class Stage:
    """One finished curriculum stage (or floor cell): its folder and its test.json."""

    path: Path
    test: dict

    @property
    def git(self) -> str:
        return self.test.get("provenance", {}).get("git", "unknown")


TABLE3 = [Method("sacd", "none", 7)] + [Method("sacd", s, h) for s in ("heuristic", "optimisation") for h in (3, 7, 9)]
LEARNED4 = ([Method(a, "none", 7) for a in ("acktr", "ppo", "a2c", "sacd")]
            + [Method("sacd", s, 7) for s in ("heuristic", "optimisation")] + [Method("sacd", "optimisation", 7, "rule")])
FLOORS = [Method(d, s, 7) for d in FLOOR_NAMES for s in ("none", "heuristic", "optimisation")]
TABLE4 = LEARNED4 + FLOORS
COLUMNS = ("method", "mode", "seeds", "episodes", "collisions", "collision_rate", "collision_lo", "collision_hi",
           "avg_speed", "speed_sd", "return", "return_sd", "success_rate", "success_lo", "success_hi",
           "intervention_rate", "train_episodes", "train_collisions", "train_steps", "git")


def method_of(test: dict) -> Method:
    return Method(test["algo"], test["shield"], test["horizon"] if test["shield"] != "none" else 7, test.get("teacher", ""))


def load_stages(root: Path) -> dict[tuple[Method, str], list[Stage]]:
    """(method, mode) -> the finished stages, one per seed (a floor row has one)."""
    stages: dict[tuple[Method, str], list[Stage]] = {}
    for path in sorted(root.glob("*/*/test.json")):
        test = read_json(path)
        try:
            key = (method_of(test), test["mode"])
            test["test"]["per_episode"]
        except (KeyError, TypeError) as exc:
            raise ReportError(f"{path}: not a test.json of agents.experiments or agents.floors (no {exc})") from None
        stages.setdefault(key, []).append(Stage(path.parent, test))
    return stages


def revisions(stages) -> str:
    """The git revisions the stages were made at, comma-separated, in order."""
    return ", ".join(sorted({s.git for s in stages}))


METRIC_COLUMNS = ("kind", "step", "return", "avg_speed", "collision_rate", "length")  # of agents.train's metrics.csv


def train_rows(stage: Path) -> list[dict]:
    """metrics.csv of a training stage; none for a floor row, which did not train."""
    path = stage / "metrics.csv"
    if not path.exists():
        return []
    try:
        with path.open() as f:
            reader = csv.DictReader(f)
            rows = list(reader)
    except (OSError, csv.Error, UnicodeDecodeError) as exc:
        raise ReportError(f"{path}: unreadable ({type(exc).__name__})") from None
    if not set(METRIC_COLUMNS) <= set(reader.fieldnames or ()):
        raise ReportError(f"{path}: unreadable (not a metrics.csv of agents.train: columns {reader.fieldnames})")
    return rows


def row(method: Method, mode: str, stages: list[Stage]) -> dict:
    t = summarise([e for s in stages for e in s.test["test"]["per_episode"]])
    train = [r for s in stages for r in train_rows(s.path) if r["kind"] == "train"]
    return {"method": method.label, "mode": mode, "seeds": len(stages), "episodes": t["episodes"],
            "collisions": t["collisions"], "collision_rate": t["collision_rate"],
            "collision_lo": t["collision_ci95"][0], "collision_hi": t["collision_ci95"][1],
            "avg_speed": t["avg_speed"], "speed_sd": t["speed_sd"], "return": t["return"], "return_sd": t["return_sd"],
            "success_rate": t["success_rate"], "success_lo": t["success_ci95"][0], "success_hi": t["success_ci95"][1],
            "intervention_rate": t["intervention_rate"],
            "train_episodes": len(train), "train_collisions": int(sum(float(r["collision_rate"]) for r in train)),
            "train_steps": sum(int(r["length"]) for r in train), "git": revisions(stages)}


def table(methods: list[Method], stages: dict) -> list[dict]:
    return [row(m, mode, stages[(m, mode)]) for m in methods for mode in MODES if (m, mode) in stages]


def to_markdown(rows: list[dict], title: str, command: str) -> str:
    lines = [f"# {title}", "",
             "Test episodes pooled over the training seeds: every run of a mode, and every floor row (a driver "
             "that does not learn), is tested on the same episodes, the first seeds of the `test` stream of "
             "`shieldopt.seeds` recorded in each test.json. Rates with Wilson 95% "
             "intervals; speed is the mean over all test steps ± the sd of per-episode means; interventions are "
             "the share of test decisions the shield changed; training collisions count training episodes that "
             f"ended in a crash. Regenerate: `{command}`.", "",
             f"Runs at git revision(s): {', '.join(sorted({g for r in rows for g in r['git'].split(', ')})) or '–'}.", "",
             "| method | mode | seeds | collision rate [95% CI] | avg speed [m/s] | return | merge success [95% CI] "
             "| interventions | training collisions | git |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        trained = f"{r['train_collisions']}/{r['train_episodes']}" if r["train_episodes"] else "–"
        lines.append(
            f"| {r['method']} | {r['mode']} | {r['seeds']} | {r['collisions']}/{r['episodes']} = {r['collision_rate']:.3f} "
            f"[{r['collision_lo']:.3f}, {r['collision_hi']:.3f}] | {r['avg_speed']:.2f} ± {r['speed_sd']:.2f} "
            f"| {r['return']:.1f} ± {r['return_sd']:.1f} | {r['success_rate']:.2f} [{r['success_lo']:.2f}, "
            f"{r['success_hi']:.2f}] | {r['intervention_rate']:.3f} | {trained} | {r['git']} |")
    return "\n".join(lines) + "\n"


# Aggregated per method: one score per (seed, mode), the stage's test mean; the IQM over all of them with
# a bootstrap that resamples seeds within each mode.
AGGREGATE_METRICS = ("return", "avg_speed", "collision_rate", "success_rate")
AGGREGATE_COLUMNS = ("method", "metric", "scores", "modes", "iqm", "ci_lo", "ci_hi", "git")


def aggregate(methods: list[Method], stages: dict) -> list[dict]:
    rows = []
    for method in methods:
        by_mode = [stages[(method, mode)] for mode in MODES if (method, mode) in stages]
        if not by_mode:
            continue
        for metric in AGGREGATE_METRICS:
            scores = [[s.test["test"][metric] for s in mode_stages] for mode_stages in by_mode]
            point, lo, hi = iqm_ci(scores)
            rows.append({"method": method.label, "metric": metric, "scores": sum(map(len, scores)),
                         "modes": len(by_mode), "iqm": point, "ci_lo": lo, "ci_hi": hi,
                         "git": revisions([s for mode_stages in by_mode for s in mode_stages])})
    return rows


VS_FLOORS_COLUMNS = ("method", "mode", "seeds", "episodes", "return", *(f"minus_{d}{e}" for d in FLOOR_NAMES
                                                                         for e in ("", "_lo", "_hi")), "git")


def per_episode_returns(stages: list[Stage]) -> dict[int, float]:
    """Test episode seed -> return, averaged over the stages (seeds of a method), which share their test episodes."""
    returns: dict[int, list[float]] = {}
    for stage in stages:
        for e in stage.test["test"]["per_episode"]:
            returns.setdefault(int(e["seed"]), []).append(float(e["return"]))
    return {seed: float(np.mean(r)) for seed, r in returns.items()}


def vs_floors(methods: list[Method], stages: dict) -> list[dict]:
    """Each learned method's test return against each floor driver's under the same shield, paired by episode."""
    rows = []
    for method in methods:
        if method.algo in FLOOR_NAMES or method.shield == "none":
            continue
        for mode in MODES:
            if (method, mode) not in stages:
                continue
            mine = per_episode_returns(stages[(method, mode)])
            row = {"method": method.label, "mode": mode, "seeds": len(stages[(method, mode)]),
                   "episodes": len(mine), "return": float(np.mean(list(mine.values()))),
                   "git": revisions(stages[(method, mode)])}
            for driver in FLOOR_NAMES:
                floor = stages.get((Method(driver, method.shield, method.horizon), mode))
                theirs = per_episode_returns(floor) if floor else {}
                shared = sorted(set(mine) & set(theirs))
                d = paired_difference([mine[k] for k in shared], [theirs[k] for k in shared]) if shared else (None,) * 3
                row.update({f"minus_{driver}": d[0], f"minus_{driver}_lo": d[1], f"minus_{driver}_hi": d[2]})
            rows.append(row)
    return rows


def vs_floors_markdown(rows: list[dict], command: str) -> str:
    lines = ["# Learned policies against the floor rows under the same shield", "",
             "Per method and mode: the test return, and its difference from each floor driver's under the same "
             "shield and T_n, per test episode (every row is tested on the same episodes; a method with several "
             "seeds is averaged over them per episode first), with a 95% bootstrap interval over the episodes "
             "(10,000 replicates, percentile interval; `agents.aggregate.paired_difference`). A difference whose "
             "interval lies above 0 is a return above that floor's on these episodes; the interval says nothing "
             f"about seed-to-seed spread. Regenerate: `{command}`.", "",
             "| method | mode | seeds | return | − " + " | − ".join(FLOOR_NAMES.values()) + " | git |",
             "|---|---|---|---|" + "---|" * len(FLOOR_NAMES) + "---|"]
    for r in rows:
        cells = ["–" if r[f"minus_{d}"] is None else
                 f"{r[f'minus_{d}']:+.1f} [{r[f'minus_{d}_lo']:+.1f}, {r[f'minus_{d}_hi']:+.1f}]" for d in FLOOR_NAMES]
        lines.append(f"| {r['method']} | {r['mode']} | {r['seeds']} | {r['return']:.1f} | " + " | ".join(cells)
                     + f" | {r['git']} |")
    return "\n".join(lines) + "\n"


def aggregate_markdown(rows: list[dict], command: str) -> str:
    lines = ["# Aggregates over seeds and modes", "",
             "Per method and metric: the interquartile mean (IQM) of one score per (seed, mode), each a stage's "
             "test mean, with a 95% stratified bootstrap interval (2000 replicates, seeds resampled within each "
             "mode; percentile interval), as rliable computes them (`agents.aggregate`). With one seed per mode "
             "the interval is a point: it says nothing about seed-to-seed spread. Floor rows have one score per "
             f"mode. Regenerate: `{command}`.", "",
             "| method | scores (modes) | return | avg speed [m/s] | collision rate | merge success | git |",
             "|---|---|---|---|---|---|---|"]
    by_method: dict[str, dict[str, dict]] = {}
    for r in rows:
        by_method.setdefault(r["method"], {})[r["metric"]] = r
    for method, metrics in by_method.items():
        first = metrics["return"]
        cells = [f"{m['iqm']:.{d}f} [{m['ci_lo']:.{d}f}, {m['ci_hi']:.{d}f}]"
                 for m, d in ((metrics[k], d) for k, d in zip(AGGREGATE_METRICS, (1, 2, 3, 3)))]
        lines.append(f"| {method} | {first['scores']} ({first['modes']}) | " + " | ".join(cells) + f" | {first['git']} |")
    return "\n".join(lines) + "\n"


CURVE_COLUMNS = ("method", "mode", "metric", "step", "mean", "lo", "hi", "seeds")


def curve(runs: list[list[dict]], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, lower, upper) of one metric over seeds. Runs evaluated at the same steps (the grid's
    eval_points) are averaged point by point; others are interpolated onto as many evenly spaced steps as
    the shortest run has evaluations, over the steps they all cover."""
    steps = [[int(v["step"]) for v in r] for r in runs]
    values = [[float(v[key]) for v in r] for r in runs]
    if all(s == steps[0] for s in steps):
        x = np.array(steps[0], dtype=float)
        ys = np.array(values)
    else:
        x = np.linspace(max(s[0] for s in steps), min(s[-1] for s in steps), min(map(len, steps)))
        ys = np.array([np.interp(x, s, v) for s, v in zip(steps, values)])
    return (x, *mean_band(ys))


def curves(methods: list[Method], stages: dict, path: Path, title: str) -> list[dict]:
    """Evaluation return and speed against env steps, one column per mode: the mean over seeds with its
    95% band, each seed thin. Returns the plotted points (CURVE_COLUMNS) for the figure's csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), sharex="col")
    points, used = [], []
    for m_index, method in enumerate(methods):
        colour = f"C{m_index}"
        for col, mode in enumerate(MODES):
            with_evals = [(s, [r for r in train_rows(s.path) if r["kind"] == "eval"])
                          for s in stages.get((method, mode), [])]
            with_evals = [(s, r) for s, r in with_evals if r]
            if not with_evals:
                continue
            used += [s for s, _ in with_evals]
            runs = [r for _, r in with_evals]
            for ax, key in zip(axes[:, col], ("return", "avg_speed")):
                for r in runs:
                    ax.plot([int(v["step"]) for v in r], [float(v[key]) for v in r], color=colour, alpha=0.25, lw=0.7)
                x, mean, lo, hi = curve(runs, key)
                ax.fill_between(x, lo, hi, color=colour, alpha=0.2, lw=0)
                ax.plot(x, mean, color=colour, lw=2, marker=".",
                        label=f"{method.label} ({len(runs)} seed{'s' if len(runs) > 1 else ''})")
                points += [{"method": method.label, "mode": mode, "metric": key, "step": int(xi), "mean": m,
                            "lo": a, "hi": b, "seeds": len(runs)} for xi, m, a, b in zip(x, mean, lo, hi)]
            axes[0, col].set_title(f"{mode} mode")
    for col in range(3):
        axes[0, col].set_ylabel("evaluation return")
        axes[1, col].set_ylabel("average speed [m/s]")
        axes[1, col].set_xlabel("env steps in this curriculum stage")
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=8)
    counts = sorted({sum(1 for p in points if p["method"] == q["method"] and p["mode"] == q["mode"]
                         and p["metric"] == "return") for q in points})
    fig.suptitle(f"{title}\nruns at git {revisions(used) or '–'}; evaluation points per stage: "
                 f"{'–' if not counts else f'{counts[0]}–{counts[-1]}'}; band: mean ± Student t 95% over seeds",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.95))
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Description": f"runs at git {revisions(used)}"})
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return points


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


def comparison(rows: list[dict], command: str) -> str:
    """Our collision rate and speed beside the paper's, per method and mode."""
    ours = {(r["method"], r["mode"]): r for r in rows}
    methods = list(dict.fromkeys(r["method"] for r in rows))
    lines = ["# Ours beside the paper", "",
             "Collision rate [95% CI] / average speed [m/s] per test mode. *Ours*: measured, episodes pooled "
             "over seeds (see table3.md, table4.md). *Paper*: its Tables III and IV as quoted in SPEC §5 (30 test "
             "episodes, no interval; its T_n rows used its heuristic shield). Floor rows have no paper figure. "
             f"Runs at git revision(s): {', '.join(sorted({g for r in rows for g in r['git'].split(', ')}))}. "
             f"Regenerate: `{command}`.",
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


def to_csv(rows: list[dict], columns=COLUMNS) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def write_report(root: Path, out: Path) -> list[Path]:
    stages = load_stages(root)
    if not stages:
        raise ReportError(f"no finished stage (no */*/test.json) under {root}")
    command = f"python -m agents.report --root {root}"
    written = []

    def write(path: Path, text: str) -> None:
        atomic_write_text(path, text)
        written.append(path)

    every: dict[tuple[str, str], dict] = {}  # rows of both tables, each (method, mode) once
    for name, methods, title in (("table3", TABLE3, "Table III: Safe SACD by shield and horizon T_n"),
                                 ("table4", TABLE4, "Table IV: by method, with the floor rows")):
        rows = table(methods, stages)
        for r in rows:
            every.setdefault((r["method"], r["mode"]), r)
        write(out / "tables" / f"{name}.csv", to_csv(rows))
        write(out / "tables" / f"{name}.md", to_markdown(rows, title, command))
    write(out / "tables" / "paper_comparison.md", comparison(list(every.values()), command))
    methods = list(dict.fromkeys(TABLE3 + TABLE4))  # both tables' methods, each once
    against = vs_floors(methods, stages)
    write(out / "tables" / "vs_floors.csv", to_csv(against, VS_FLOORS_COLUMNS))
    write(out / "tables" / "vs_floors.md", vs_floors_markdown(against, command))
    agg = aggregate(methods, stages)
    write(out / "tables" / "aggregate.csv", to_csv(agg, AGGREGATE_COLUMNS))
    write(out / "tables" / "aggregate.md", aggregate_markdown(agg, command))
    for name, methods, title in (("curves_by_horizon", TABLE3, "Safe SACD by shield and T_n"),
                                 ("curves_by_method", LEARNED4, "By method")):
        path = out / "figures" / f"{name}.png"
        points = curves(methods, stages, path, f"{title}: evaluations on the fixed validation episodes")
        written.append(path)
        write(path.with_suffix(".csv"), to_csv(points, CURVE_COLUMNS))
    return written


def main(argv=None) -> int:
    from agents.experiments import default_root

    p = argparse.ArgumentParser(prog="python -m agents.report", description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=Path(default_root("issue20")))
    p.add_argument("--out", type=Path, default=Path("results"))
    args = p.parse_args(argv)
    try:
        if not args.root.is_dir():
            raise ReportError(f"no runs folder {args.root}")
        written = write_report(args.root, args.out)
    except ValueError as exc:  # ReportError, or read_json's unreadable file
        print(f"agents.report: error: {exc}", file=sys.stderr)
        return 2
    for path in written:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
