"""The cost of one SAC-Discrete update, per minibatch size: the learner's share of a training step.

    python benchmarks/bench_sacd_update.py [--batch-sizes 64,128,256] [--repeats 60] [--json] [--out FILE]

One thread, as agents.train runs the learner; the networks and optimisers of `SACDConfig()`, on
the merge observation's size, updated from a replay buffer of random transitions (the cost does
not depend on their values). Prints the median and 90th percentile per update, and what that
costs per env step at the default update interval.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.sacd import SACD, ReplayBuffer, SACDConfig  # noqa: E402
from shieldopt.io import atomic_write_json  # noqa: E402
from shieldopt.provenance import provenance  # noqa: E402


def observation_size() -> int:
    import shieldopt

    env = shieldopt.make_env("easy", seed=0)
    obs, _ = env.reset(seed=0)
    return int(np.prod(obs.shape))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-sizes", default="64,128,256")
    parser.add_argument("--repeats", type=int, default=60)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    try:
        sizes = [int(b) for b in args.batch_sizes.split(",")]
    except ValueError:
        parser.error("--batch-sizes must be comma-separated integers")
    if args.repeats < 11 or any(b <= 0 for b in sizes):
        parser.error("--repeats must be at least 11 and every batch size positive")
    torch.set_num_threads(1)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = SACDConfig()
    obs_dim = observation_size()
    buffer = ReplayBuffer(10_000, obs_dim)
    for _ in range(5_000):
        buffer.add(rng.normal(size=obs_dim), int(rng.integers(5)), float(rng.normal()), rng.normal(size=obs_dim), False)
    model = SACD(obs_dim, 5, cfg)
    rows = {}
    for batch in sizes:
        times = []
        for _ in range(args.repeats):
            sample = buffer.sample(batch, rng)
            t0 = time.perf_counter()
            model.update(sample)
            times.append((time.perf_counter() - t0) * 1e3)
        times = times[10:]  # the first updates warm up torch's allocator
        rows[str(batch)] = {"update_ms_p50": float(np.median(times)), "update_ms_p90": float(np.percentile(times, 90)),
                            "ms_per_env_step_at_default_interval": float(np.median(times)) * cfg.gradient_steps
                            / cfg.update_every}
    result = {"obs_dim": obs_dim, "update_every": cfg.update_every, "gradient_steps": cfg.gradient_steps,
              "hidden": cfg.hidden, "repeats": args.repeats, "batch_sizes": rows, "provenance": provenance()}
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for batch, r in rows.items():
            print(f"batch {batch}: {r['update_ms_p50']:.1f} ms per update (p90 {r['update_ms_p90']:.1f}), "
                  f"{r['ms_per_env_step_at_default_interval']:.1f} ms per env step at one update every "
                  f"{cfg.update_every} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
