"""Where a shield decision's time goes: cProfile over the decisions of a random-policy hard-mode run.

    python scripts/profile_shield.py [--drivers family|nominal] [--steps 400] [--top 30] [--sort cumulative|tottime]

Profiles `Shield.certify_action` only (the env step is left out), after one warm-up step that
builds and compiles the model, and prints the mean decision time under the profiler (which slows
Python more than the compiled roll-out) and the functions by cumulative time.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import shieldopt  # noqa: E402
from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS  # noqa: E402
from shieldopt.shield import Shield  # noqa: E402
from shieldopt.wrapper import ShieldWrapper  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--drivers", choices=list(BOUND_KINDS), default=DEFAULT_BOUNDS, help="the shield's bounds")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--top", type=int, default=30)
    parser.add_argument("--sort", choices=["cumulative", "tottime"], default="cumulative", help="order of the functions")
    args = parser.parse_args(argv)
    if args.steps <= 0 or args.top <= 0:
        parser.error("--steps and --top must be positive")
    shield = Shield("optimisation", 7, drivers=args.drivers)
    env = ShieldWrapper(shieldopt.make_env("hard", seed=0), shield)
    rng = np.random.default_rng(0)
    env.reset(seed=1)
    env.step(1)  # builds the model outside the profile
    profile = cProfile.Profile()
    decide = shield.certify_action

    def profiled(*a, **k):
        profile.enable()
        try:
            return decide(*a, **k)
        finally:
            profile.disable()

    shield.certify_action = profiled
    for _ in range(args.steps):
        _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        if terminated or truncated:
            env.reset(seed=int(rng.integers(1_000_000)))
    stats = pstats.Stats(profile)
    print(f"{args.drivers} bounds: {1000 * stats.total_tt / args.steps:.1f} ms per decision under the profiler, "
          f"{args.steps} decisions")
    stats.sort_stats(args.sort).print_stats(args.top)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
