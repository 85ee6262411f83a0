"""Predictor fidelity table: the CasADi model against highway-env, on states sampled across the modes.

    python scripts/predictor_fidelity.py [--states-per-mode N] [--out DIR]

Writes DIR/predictor_fidelity.json and DIR/predictor_fidelity.md.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from shieldopt.fidelity import collect, table
from shieldopt.io import atomic_write_json, atomic_write_text
from shieldopt.provenance import provenance


def markdown(rows, n_states: int, prov: dict) -> str:
    def f(v):
        return "-" if v is None else f"{v:.3f}"

    lines = [
        "# Predictor fidelity: CasADi model vs highway-env",
        "",
        f"{n_states} states sampled from random-policy episodes (easy, medium, hard); every one of the 5",
        "actions predicted (then IDLE) and simulated by highway-env's own vehicle models from a copy of the",
        "state. Position errors in metres, at 1, 3, 7 and 9 policy steps (5 Hz) ahead. \"No lane change\":",
        "samples where no modelled neighbour was changing lanes or started to in the simulation.",
        "",
        "| steps ahead | samples | ego p50 | ego p95 | ego max | neighbour p50 | neighbour p95 | neighbour max |"
        " no-lane-change samples | ego max | neighbour p50 | neighbour p95 | neighbour max |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['step']} | {r['samples']} | {f(r['ego_all_p50'])} | {f(r['ego_all_p95'])} | {f(r['ego_all_p100'])} | "
            f"{f(r['neighbour_all_p50'])} | {f(r['neighbour_all_p95'])} | {f(r['neighbour_all_p100'])} | "
            f"{r['samples_no_lane_change']} | {f(r['ego_no_lane_change_p100'])} | {f(r['neighbour_no_lane_change_p50'])} | "
            f"{f(r['neighbour_no_lane_change_p95'])} | {f(r['neighbour_no_lane_change_p100'])} |")
    lines += ["", f"Command: `{prov['command']}` (git {prov['git']}, {prov['date']}, {prov['machine']})", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states-per-mode", type=int, default=70)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("results/shield"))
    args = parser.parse_args(argv)
    samples = collect(states_per_mode=args.states_per_mode, horizon=9, seed=args.seed)
    rows = table(samples)
    prov = provenance()
    n_states = 3 * args.states_per_mode
    atomic_write_json(args.out / "predictor_fidelity.json", {"states": n_states, "rows": rows, "provenance": prov})
    atomic_write_text(args.out / "predictor_fidelity.md", markdown(rows, n_states, prov))
    print(markdown(rows, n_states, prov))
    return 0


if __name__ == "__main__":
    sys.exit(main())
