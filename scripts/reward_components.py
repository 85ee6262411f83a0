"""Where a policy's return comes from: each reward term summed per episode, under a shield.

    python scripts/reward_components.py [--mode hard] [--episodes 10] [--shield optimisation] [--horizon 7]
                                        [--bounds family-clear|family|nominal]
                                        [--policy rule|idle|faster|CHECKPOINT ...] [--json OUT]

Plays the first --episodes episodes of the validation ("eval") stream with base seed 0, the
episodes of the learning curves, for each policy (a built-in driver or a checkpoint's actor), and
prints per policy the mean over episodes of every term of `info["rewards"]` and of the return,
the mean episode length, the average speed over all steps, and how often each action was proposed
and executed. Every policy after the first also gets the mean per-episode difference of its return
from the first's, on the same episodes, with a 95% percentile-bootstrap interval.
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import shieldopt  # noqa: E402
from agents.aggregate import paired_difference  # noqa: E402
from agents.workers import EnvSpec, run_episodes  # noqa: E402
from shieldopt import drivers  # noqa: E402
from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS  # noqa: E402
from shieldopt.seeds import episode_seeds  # noqa: E402

BUILT_IN = {"rule": drivers.rule_based, "idle": drivers.idle, "faster": drivers.faster}


def components(policy, mode: str, episodes: int, shield: str, horizon: int, bounds: str = DEFAULT_BOUNDS) -> dict:
    env = EnvSpec(mode, shield, horizon, bounds).make()
    totals, proposed, executed = collections.Counter(), collections.Counter(), collections.Counter()
    rng = np.random.default_rng(0)

    def tally(action: int, info: dict) -> None:
        totals.update(info.get("rewards", {}))
        proposed[action] += 1
        executed[info["shield"]["executed"] if "shield" in info else action] += 1

    records = run_episodes(lambda obs: int(policy(env.unwrapped, rng, obs)), env,
                           episode_seeds("eval", mode, 0, episodes), on_step=tally)
    totals["return"] = sum(r["return"] for r in records)
    steps = sum(r["length"] for r in records)
    return {"terms": {k: v / episodes for k, v in totals.items()}, "length": steps / episodes,
            "avg_speed": sum(r["speed_sum"] for r in records) / steps,
            "proposed": dict(sorted(proposed.items())), "executed": dict(sorted(executed.items())),
            "returns": [float(r["return"]) for r in records]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", choices=sorted(shieldopt.MODES), default="hard")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--shield", choices=["none", "heuristic", "optimisation"], default="optimisation")
    parser.add_argument("--horizon", type=int, default=7)
    parser.add_argument("--bounds", choices=list(BOUND_KINDS), default=DEFAULT_BOUNDS, help="whom the shield certifies for")
    parser.add_argument("--policy", nargs="+", default=["rule"], help="rule, idle, faster or a checkpoint path")
    parser.add_argument("--json", help="also write every policy's figures and per-episode returns here")
    args = parser.parse_args(argv)
    if args.episodes <= 0:
        parser.error("--episodes must be positive")
    from agents import checkpoint  # torch only where a checkpoint is asked for
    policies = {}
    for name in args.policy:
        try:
            policies[name] = BUILT_IN[name] if name in BUILT_IN else checkpoint.load_policy(name)
        except checkpoint.CheckpointError as exc:
            parser.error(str(exc))
    results = {}
    for name, policy in policies.items():
        r = results[name] = components(policy, args.mode, args.episodes, args.shield, args.horizon, args.bounds)
        terms = ", ".join(f"{k} {v:.1f}" for k, v in r["terms"].items())
        print(f"{name}: {terms}; length {r['length']:.1f}; speed {r['avg_speed']:.2f} m/s; proposed {r['proposed']}; executed {r['executed']}")
    first, *others = results
    for name in others:  # the same episodes for every policy: differences per episode are paired
        mean, lo, hi = results[name]["paired_vs_first"] = paired_difference(results[name]["returns"], results[first]["returns"])
        print(f"{name} - {first}: return {mean:+.1f} per episode [95% bootstrap {lo:+.1f}, {hi:+.1f}]")
    if args.json:
        from shieldopt.io import atomic_write_json

        atomic_write_json(args.json, {"mode": args.mode, "episodes": args.episodes, "shield": args.shield,
                                      "horizon": args.horizon, "bounds": args.bounds, "policies": results})
    return 0


if __name__ == "__main__":
    sys.exit(main())
