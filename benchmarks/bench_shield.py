"""Decision latency of the shields, per kind and horizon, side by side on the same states.

    python benchmarks/bench_shield.py [--states N] [--steps N] [--json] [--out FILE]

States are sampled from hard-mode episodes of the random policy, two ways:
run under the optimisation shield (T_n = 7), the states a shield meets in use,
and run unshielded, a harder set (76 of 100 such hard episodes end in a crash,
results/shield/safety.md), where most proposals need the QP. Every
(shield, horizon) decides on the same copies, in rotating order, each proposing
the random action the episode took. Per set and configuration: the latency of
a decision as the wrapper makes it (the proposed action first, more work only
when needed), also split by how far it had to go (`decision_path`), and the
latency when all 5 candidates go through the QP; and, at
T_n = 7, the cost of a shielded env step against an unshielded one on the same
episodes.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

import shieldopt
from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance
from shieldopt.shield import ACTIONS, Shield
from shieldopt.wrapper import ShieldWrapper


def sample_states(n: int, seed: int, shielded: bool = False) -> list[tuple]:
    """n (env copy, random action) pairs from hard-mode episodes, run with or without the shield."""
    env = shieldopt.make_env("hard", seed=seed)
    if shielded:
        env = ShieldWrapper(env, Shield("optimisation", 7))
    rng = np.random.default_rng(seed)
    env.reset()
    states = []
    while len(states) < n:
        action = int(rng.integers(5))
        states.append((copy.deepcopy(env.unwrapped), action))
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return states


def decision_path(cert) -> str:
    """How far a decision had to go: the proposed action's nominal roll-out certified, the proposed
    action certified with a correction, another action certified, or no candidate certified (then
    the remembered plan certified, a backup, or not, a dead end). The states here are copies, on
    which the shield has no plan to fall back on."""
    outcome = getattr(cert, "outcome", None)
    if outcome in ("backup", "dead_end"):
        return outcome
    if not cert.certified:
        return "uncertified"
    if len(cert.candidates) > 1:
        return "other_action"
    return "nominal" if cert.candidates[0].status in ("nominal", "heuristic") else "proposed_corrected"


def bench_decisions(states, configs) -> dict:
    shields = {c: Shield(c[0], c[1]) for c in configs}
    decide = {c: [] for c in configs}
    paths = {c: [] for c in configs}
    full = {c: [] for c in configs if c[0] == "optimisation"}
    for i, (env, action) in enumerate(states):
        order = configs[i % len(configs):] + configs[:i % len(configs)]
        for c in order:
            shield = shields[c]
            t0 = time.perf_counter()
            decision = shield.certify_action(env, action)
            decide[c].append((time.perf_counter() - t0) * 1e3)
            paths[c].append(decision_path(decision.certificate))
            if c in full:
                snap = shield.predictor.snapshot(env)
                t0 = time.perf_counter()
                shield._solve(snap, list(ACTIONS))
                full[c].append((time.perf_counter() - t0) * 1e3)
    out = {}
    for c in configs:
        key = f"{c[0]}_T{c[1]}"
        out[key] = {"decision_ms_p50": float(np.median(decide[c])), "decision_ms_p99": float(np.percentile(decide[c], 99))}
        by_path = {}
        for path in ("nominal", "proposed_corrected", "other_action", "backup", "dead_end", "uncertified"):
            ms = [t for t, q in zip(decide[c], paths[c]) if q == path]
            if ms:
                by_path[path] = {"decisions": len(ms), "ms_p50": float(np.median(ms)), "ms_max": float(np.max(ms))}
        out[key]["by_path"] = by_path
        if c in full:
            out[key]["all_candidates_qp_ms_p50"] = float(np.median(full[c]))
            out[key]["all_candidates_qp_ms_p99"] = float(np.percentile(full[c], 99))
    return out


def bench_step_cost(n_steps: int, seed: int, kind: str, horizon: int) -> dict:
    """Wall time of an env step with and without the shield, the two envs stepped in lockstep.

    Same seeds and the same random actions; which env steps first alternates, so
    load on the machine falls on both alike.
    """
    envs = {"unshielded": shieldopt.make_env("hard", seed=seed),
            "shielded": ShieldWrapper(shieldopt.make_env("hard", seed=seed), Shield(kind, horizon))}
    times = {label: [] for label in envs}
    for env in envs.values():
        env.reset()
    rng = np.random.default_rng(seed)
    for k in range(n_steps):
        action = int(rng.integers(5))
        for label in (("unshielded", "shielded") if k % 2 else ("shielded", "unshielded")):
            env = envs[label]
            t0 = time.perf_counter()
            _, _, terminated, truncated, _ = env.step(action)
            times[label].append((time.perf_counter() - t0) * 1e3)
            if terminated or truncated:
                env.reset()
    p50 = {k: float(np.median(v)) for k, v in times.items()}
    return {"unshielded_step_ms_p50": p50["unshielded"], "shielded_step_ms_p50": p50["shielded"],
            "ratio_p50": p50["shielded"] / p50["unshielded"],
            "ratio_mean": float(np.mean(times["shielded"]) / np.mean(times["unshielded"]))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200, help="sampled states")
    parser.add_argument("--steps", type=int, default=600, help="env steps for the step-cost comparison")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    args = parser.parse_args(argv)
    configs = [(kind, h) for kind in ("heuristic", "optimisation") for h in (3, 7, 9)]
    for kind, h in configs:  # build the CasADi functions before timing anything
        Shield(kind, h).certify_action(*sample_states(1, args.seed)[0])
    sets = {name: sample_states(args.states, args.seed, shielded=name == "shielded") for name in ("shielded", "unshielded")}
    result = {
        "states": args.states, "neighbours": 5, "candidates": 5,
        "latency": {f"{name}_states": bench_decisions(states, configs) for name, states in sets.items()},
        "step_cost_T7": {kind: bench_step_cost(args.steps, args.seed, kind, 7) for kind in ("heuristic", "optimisation")},
        "provenance": provenance(),
    }
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name, latency in result["latency"].items():
            print(name)
            for key, r in latency.items():
                extra = (f", all 5 candidates through the QP {r['all_candidates_qp_ms_p50']:.2f}/"
                         f"{r['all_candidates_qp_ms_p99']:.2f} ms" if "all_candidates_qp_ms_p50" in r else "")
                print(f"{key:>16}: decision p50 {r['decision_ms_p50']:.2f} ms, p99 {r['decision_ms_p99']:.2f} ms{extra}")
                print(" " * 18 + "; ".join(f"{path} {b['decisions']}: p50 {b['ms_p50']:.2f}, max {b['ms_max']:.2f} ms"
                                          for path, b in r["by_path"].items()))
        for kind, r in result["step_cost_T7"].items():
            print(f"{kind:>16}: shielded/unshielded step at T_n=7: {r['ratio_p50']:.2f}x (p50), {r['ratio_mean']:.2f}x (mean)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
