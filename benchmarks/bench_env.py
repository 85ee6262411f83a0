"""Benchmark of the scenario: fast vs stock simulation, fast vs highway-env observation, env steps/s per mode.

    python benchmarks/bench_env.py [--states N] [--steps N] [--sim-steps N] [--json] [--out FILE]

Simulation: a fast-path env and a stock-path env (`fast_simulation`) from the same
seed take the same random actions in lockstep, so both step from the same states;
each step is timed, alternating which path goes first, and every vehicle's
position, speed and heading are compared after it. Observations are timed on the
same states the same way and compared element-wise. Step rates use a random
policy and exclude resets.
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


def _vehicle_states(env) -> np.ndarray:
    return np.array([[*v.position, v.speed, v.heading] for v in env.unwrapped.road.vehicles])


def bench_simulation(n_steps: int, seed: int) -> dict:
    """Both simulation paths on the same states, per mode: step time (p50, mean) and the largest difference."""
    out = {}
    for mode in sorted(shieldopt.MODES):
        envs = {fast: shieldopt.make_env(mode, seed=seed, fast_simulation=fast) for fast in (True, False)}
        times = {True: [], False: []}
        rng = np.random.default_rng(seed)
        for env in envs.values():
            env.reset()
        max_diff, flags_differ, episodes = 0.0, 0, 1
        for i in range(n_steps):
            action = int(rng.integers(5))
            results = {}
            for fast in ((True, False) if i % 2 == 0 else (False, True)):
                t0 = time.perf_counter()
                results[fast] = envs[fast].step(action)
                times[fast].append((time.perf_counter() - t0) * 1e3)
            a, b = (_vehicle_states(envs[fast]) for fast in (True, False))
            max_diff = max(max_diff, float(np.max(np.abs(a - b))))
            crashed = [[v.crashed for v in envs[fast].unwrapped.road.vehicles] for fast in (True, False)]
            flags_differ += crashed[0] != crashed[1] or results[True][2:4] != results[False][2:4]
            if results[True][2] or results[True][3]:
                for env in envs.values():
                    env.reset()
                episodes += 1
        fast_p50, stock_p50 = float(np.median(times[True])), float(np.median(times[False]))
        out[mode] = {
            "steps": n_steps, "episodes": episodes,
            "fast_step_ms_p50": fast_p50, "stock_step_ms_p50": stock_p50,
            "speedup_p50": stock_p50 / fast_p50,
            "speedup_mean": float(np.mean(times[False]) / np.mean(times[True])),
            "max_abs_state_diff": max_diff, "steps_with_different_flags": int(flags_differ),
        }
    return out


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
    parser.add_argument("--steps", type=int, default=1000, help="env steps per mode (default path)")
    parser.add_argument("--sim-steps", type=int, default=600, help="lockstep env steps per mode, fast vs stock")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    result = {
        "simulation": bench_simulation(args.sim_steps, args.seed),
        "observation": bench_observation(args.states, args.seed),
        "env_steps": bench_steps(args.steps, args.seed),
        "provenance": provenance(),
    }
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for mode, s in result["simulation"].items():
            print(f"simulation {mode:>6}: fast {s['fast_step_ms_p50']:.2f} ms, stock {s['stock_step_ms_p50']:.2f} ms "
                  f"(p50), speed-up {s['speedup_p50']:.2f}x, max |diff| {s['max_abs_state_diff']:.1e}, "
                  f"{s['steps_with_different_flags']} steps with other flags")
        o = result["observation"]
        print(f"observation: fast {o['fast_ms_p50']:.3f} ms, highway-env {o['highway_env_ms_p50']:.3f} ms "
              f"(p50), speed-up {o['speedup_p50']:.1f}x, max |diff| {o['max_abs_diff']:.2e} over {o['states']} states")
        for mode, s in result["env_steps"].items():
            print(f"{mode:>6}: {s['steps_per_s']:.0f} steps/s (p50 step {s['step_ms_p50']:.2f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
