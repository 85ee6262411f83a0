"""Benchmark of the scenario: fast vs highway-env observation, and env steps/s per mode.

    python benchmarks/bench_env.py [--states N] [--steps N] [--json] [--out FILE]

Both observations are timed on the same states, alternating which goes first,
and compared element-wise. Step rates use a random policy and exclude resets.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from highway_env.envs.common.observation import KinematicObservation

import shieldopt
from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance


def bench_observation(n_states: int, seed: int) -> dict:
    fast_ms, pandas_ms, max_diff = [], [], 0.0
    for mode in sorted(shieldopt.MODES):
        env = shieldopt.make_env(mode, seed=seed)
        base = env.unwrapped
        rng = np.random.default_rng(seed)
        env.reset()
        for i in range(n_states // 3):
            fast = base.observation_type
            reference = KinematicObservation(base, **base.observation_settings())
            order = [(fast, fast_ms), (reference, pandas_ms)]
            results = {}
            for obs_type, times in (order if i % 2 == 0 else order[::-1]):
                t0 = time.perf_counter()
                results[id(obs_type)] = obs_type.observe()
                times.append((time.perf_counter() - t0) * 1e3)
            max_diff = max(max_diff, float(np.max(np.abs(results[id(fast)] - results[id(reference)]))))
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                env.reset()
    return {
        "states": len(fast_ms),
        "fast_ms_p50": float(np.median(fast_ms)),
        "highway_env_ms_p50": float(np.median(pandas_ms)),
        "speedup_p50": float(np.median(pandas_ms) / np.median(fast_ms)),
        "max_abs_diff": max_diff,
    }


def bench_steps(n_steps: int, seed: int) -> dict:
    out = {}
    for mode in sorted(shieldopt.MODES):
        env = shieldopt.make_env(mode, seed=seed)
        rng = np.random.default_rng(seed)
        env.reset()
        step_ms = []
        for _ in range(n_steps):
            action = int(rng.integers(5))
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            step_ms.append((time.perf_counter() - t0) * 1e3)
            if terminated or truncated:
                env.reset()
        out[mode] = {"steps": n_steps, "step_ms_p50": float(np.median(step_ms)),
                     "steps_per_s": float(1e3 / np.mean(step_ms))}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=1500, help="states for the observation comparison")
    parser.add_argument("--steps", type=int, default=1000, help="env steps per mode")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    result = {
        "observation": bench_observation(args.states, args.seed),
        "env_steps": bench_steps(args.steps, args.seed),
        "provenance": provenance(),
    }
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        o = result["observation"]
        print(f"observation: fast {o['fast_ms_p50']:.3f} ms, highway-env {o['highway_env_ms_p50']:.3f} ms "
              f"(p50), speed-up {o['speedup_p50']:.1f}x, max |diff| {o['max_abs_diff']:.2e} over {o['states']} states")
        for mode, s in result["env_steps"].items():
            print(f"{mode:>6}: {s['steps_per_s']:.0f} steps/s (p50 step {s['step_ms_p50']:.2f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
