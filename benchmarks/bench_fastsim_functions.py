"""What numpy-valued scalar functions cost the fast path: unshielded hard steps with fastsim's chosen
functions against math's, side by side in one process.

    python benchmarks/bench_fastsim_functions.py [--repeats 5] [--steps 300] [--json] [--out FILE]

On a machine where numpy's SIMD code gives other values than math's, `shieldopt.fastsim` takes numpy's
(`_numpy_valued`); this puts math's back for half the runs, in turns, and reports the median step time of
each run, the ratio of the medians, and which functions are numpy's here. On a machine where every
function is math's the two arms are the same code.
"""

from __future__ import annotations

import argparse
import json
import math
import operator
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import shieldopt  # noqa: E402
from shieldopt import fastsim  # noqa: E402
from shieldopt.io import atomic_write_json  # noqa: E402
from shieldopt.provenance import provenance  # noqa: E402

NAMES = ("sin", "cos", "tan", "atan", "asin", "power")
MATH = {"sin": math.sin, "cos": math.cos, "tan": math.tan, "atan": math.atan, "asin": math.asin,
        "power": operator.pow}


def median_step_ms(functions: dict, steps: int, seed: int) -> float:
    for name, f in functions.items():
        setattr(fastsim, name, f)
    env = shieldopt.make_env("hard", seed=seed)
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        times.append(time.perf_counter() - t0)
        if terminated or truncated:
            env.reset()
    return 1e3 * float(np.median(times))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--out", type=Path, help="also write the JSON here")
    args = p.parse_args(argv)
    if args.repeats <= 0 or args.steps <= 0:
        p.error("--repeats and --steps must be positive")
    chosen = {name: getattr(fastsim, name) for name in NAMES}
    runs = {"chosen": [], "math": []}
    for seed in range(args.repeats):  # in turns, so that the machine's load falls on both alike
        runs["chosen"].append(median_step_ms(chosen, args.steps, seed))
        runs["math"].append(median_step_ms(MATH, args.steps, seed))
    for name, f in chosen.items():
        setattr(fastsim, name, f)
    result = {"numpy_valued_here": list(fastsim.NUMPY_VALUED),
              "step_ms_p50_per_run": runs, "ratio_of_medians": float(np.median(runs["chosen"]) / np.median(runs["math"])),
              "steps": args.steps, "repeats": args.repeats, "provenance": provenance()}
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"numpy's functions here: {', '.join(result['numpy_valued_here']) or 'none'}")
        print(f"hard step p50, chosen / math's: {result['ratio_of_medians']:.3f} "
              f"(runs: {[round(x, 3) for x in runs['chosen']]} vs {[round(x, 3) for x in runs['math']]} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
