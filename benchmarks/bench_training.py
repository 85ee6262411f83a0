"""Training throughput: env steps per second including SAC-Discrete updates, per shield, in one run.

    python benchmarks/bench_training.py [--steps N] [--json] [--out FILE]

Each configuration trains SAC-Discrete on easy mode for the same number of steps
(updates every 4 steps after a short warm-up), in rotating order over `--repeats`.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from agents.sacd import SACDConfig
from agents.train import TrainConfig, train
from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance

SHIELDS = ("none", "heuristic", "optimisation")


def run_once(shield: str, steps: int, seed: int) -> float:
    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(algo="sacd", shield=shield, mode="easy", steps=steps, seed=seed, out=out,
                          eval_every_episodes=10**9, eval_episodes=1, checkpoint_every=10**9,
                          sacd=replace(SACDConfig(), start_steps=min(256, steps // 4)))
        t0 = time.perf_counter()
        train(cfg, progress=False)
        return steps / (time.perf_counter() - t0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    rates = {s: [] for s in SHIELDS}
    for r in range(args.repeats):
        for shield in SHIELDS[r % 3:] + SHIELDS[:r % 3]:
            rates[shield].append(run_once(shield, args.steps, args.seed))
    base = float(np.median(rates["none"]))
    result = {"steps": args.steps, "repeats": args.repeats,
              "steps_per_s": {s: float(np.median(v)) for s, v in rates.items()},
              "relative_to_unshielded": {s: float(np.median(v)) / base for s, v in rates.items()},
              "note": "includes one final evaluation episode per run", "provenance": provenance()}
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for s in SHIELDS:
            print(f"{s:>13}: {result['steps_per_s'][s]:.0f} steps/s ({result['relative_to_unshielded'][s]:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
