"""Tables of the shield experiments, from the summaries that `shieldopt verify` wrote.

    python scripts/shield_tables.py [--results results/shield]

Reads RESULTS/safety/POLICY_SHIELD/summary.json and RESULTS/recheck_random/summary.json;
writes RESULTS/safety.md and RESULTS/recheck.md.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path

from shieldopt.io import atomic_write_text

MODES = ("easy", "medium", "hard")
SHIELDS = ("none", "heuristic", "optimisation")
TYPES = ("rear-ended", "hit the leader", "side-swipe", "obstacle")


def _rate(m: dict) -> str:
    lo, hi = m["collision_ci95"]
    return f"{m['collisions']}/{m['episodes']} ({m['collision_rate']:.2f}, {lo:.2f}–{hi:.2f})"


def safety_table(root: Path) -> str:
    lines = ["# Safety of the shields", "",
             "Collisions of the ego per test episode (rate, Wilson 95% interval), average speed [m/s], "
             "and what the remaining collisions were. T_n = 7; 100 episodes per mode from the recorded seed "
             "list (`episode_seeds` in each summary.json). Certificates are not re-checked in these runs "
             "(see recheck.md).", ""]
    for policy in ("random", "faster"):
        lines += [f"## Policy: {policy}", "",
                  "| shield | mode | collisions | avg speed | success | interventions / decisions | "
                  "certified | collision types | HDV–HDV collisions | code (git) |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for shield in SHIELDS:
            path = root / "safety" / f"{policy}_{shield}" / "summary.json"
            if not path.exists():
                lines.append(f"| {shield} | – | not run | | | | | | | |")
                continue
            summary = json.loads(path.read_text())
            for mode in MODES:
                m = summary["modes"][mode]
                types = ", ".join(f"{t}: {m['collision_types'][t]}" for t in TYPES if m["collision_types"].get(t))
                inter = f"{m['interventions']} / {m['decisions']}" if m["decisions"] else "–"
                cert = str(m["certified"]) if m["decisions"] else "–"
                lines.append(f"| {shield} | {mode} | {_rate(m)} | {m['avg_speed']:.2f} | {m['success_rate']:.2f} | "
                             f"{inter} | {cert} | {types or '–'} | {m['hdv_collisions']} | "
                             f"{summary['provenance']['git']} |")
        lines.append("")
    lines += ["Regenerate: `bash scripts/shield_safety.sh && .venv/bin/python scripts/shield_tables.py`", ""]
    return "\n".join(lines)


def recheck_table(root: Path) -> str:
    path = root / "recheck_random" / "summary.json"
    if not path.exists():
        return "# Certificate re-check\n\nnot run\n"
    s = json.loads(path.read_text())
    lines = ["# Certificate re-check: optimisation shield, random policy", "",
             f"Every decision's certificate re-checked against highway-env's own simulation from a copy of "
             f"the state. Tolerance: max({s['tolerance']} m, {s['relative_tolerance']:.0%} of the claimed "
             f"margin); lateral tolerance {s['lateral_tolerance']} m. T_n = {s['horizon']}, seed {s['seed']}.", "",
             "| mode | episodes | decisions | certified | violations | min certified margin [m] | collisions | "
             "decision p50 / p99 [ms] |", "|---|---|---|---|---|---|---|---|"]
    for mode in MODES:
        m = s["modes"][mode]
        lines.append(f"| {mode} | {m['episodes']} | {m['decisions']} | {m['certified']} | {m['violations']} | "
                     f"{m['min_margin']:.2f} | {_rate(m)} | {m['solve_ms_p50']:.2f} / {m['solve_ms_p99']:.2f} |")
    lines += ["", f"Total certificate violations: {s['violations']}.", ""]
    lines += _violation_breakdown(root / "recheck_random")
    lines += ["",
              f"Command: `bash scripts/shield_recheck.sh` (`{s['provenance']['command']}`, git "
              f"{s['provenance']['git']}, {s['provenance']['date']}); decision times measured while other "
              "experiments shared the 2 cores.", ""]
    return "\n".join(lines)


def _violation_breakdown(folder: Path) -> list[str]:
    """How large the refuted claims were, from the certificates (plain or gzipped)."""
    plain, packed = folder / "certificates.jsonl", folder / "certificates.jsonl.gz"
    if plain.exists():
        text = plain.read_text()
    elif packed.exists():
        text = gzip.decompress(packed.read_bytes()).decode()
    else:
        return []
    rows = [json.loads(line) for line in text.splitlines()]
    certified = [r for r in rows if r["certified"]]
    violated = [r for r in certified if r["recheck"]["violated"]]
    buckets = [("< 5 m", 0, 5), ("5–10 m", 5, 10), ("10–30 m", 10, 29.9), ("at the 30 m cap", 29.9, 1e9)]
    lines = ["| claimed margin | certified | violated | share |", "|---|---|---|---|"]
    for name, lo, hi in buckets:
        c = sum(lo <= r["margin"] < hi for r in certified)
        v = sum(lo <= r["margin"] < hi for r in violated)
        lines.append(f"| {name} | {c} | {v} | {v / c:.2%} |" if c else f"| {name} | 0 | 0 | – |")
    worst = min((r["recheck"]["min_gap"] for r in violated), default=None)
    negative = sum(1 for r in certified if r["recheck"]["min_gap"] is not None and r["recheck"]["min_gap"] < 0)
    lines += ["", f"Smallest simulated gap among the violated certificates: "
                  f"{'–' if worst is None else f'{worst:.2f} m'}. Certified decisions whose simulated gap was "
                  f"negative (contact in the re-check): {negative}."]
    return lines


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("results/shield"))
    args = parser.parse_args(argv)
    atomic_write_text(args.results / "safety.md", safety_table(args.results))
    atomic_write_text(args.results / "recheck.md", recheck_table(args.results))
    print((args.results / "safety.md").read_text())
    print((args.results / "recheck.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
