"""Tables of the shield experiments, from the summaries that `shieldopt verify` wrote.

    python scripts/shield_tables.py [--results results/shield]

Reads RESULTS/safety/POLICY_SHIELD/summary.json and RESULTS/recheck_random/summary.json;
writes RESULTS/safety.md and RESULTS/recheck.md.
"""

from __future__ import annotations

import argparse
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
                  "certified | collision types | HDV–HDV collisions |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for shield in SHIELDS:
            path = root / "safety" / f"{policy}_{shield}" / "summary.json"
            if not path.exists():
                lines.append(f"| {shield} | – | not run | | | | | | |")
                continue
            summary = json.loads(path.read_text())
            for mode in MODES:
                m = summary["modes"][mode]
                types = ", ".join(f"{t}: {m['collision_types'][t]}" for t in TYPES if m["collision_types"].get(t))
                inter = f"{m['interventions']} / {m['decisions']}" if m["decisions"] else "–"
                cert = str(m["certified"]) if m["decisions"] else "–"
                lines.append(f"| {shield} | {mode} | {_rate(m)} | {m['avg_speed']:.2f} | {m['success_rate']:.2f} | "
                             f"{inter} | {cert} | {types or '–'} | {m['hdv_collisions']} |")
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
    lines += ["", f"Total certificate violations: {s['violations']}.", "",
              f"Command: `bash scripts/shield_recheck.sh` (`{s['provenance']['command']}`, git "
              f"{s['provenance']['git']}, {s['provenance']['date']}); decision times measured while other "
              "experiments shared the 2 cores.", ""]
    return "\n".join(lines)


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
