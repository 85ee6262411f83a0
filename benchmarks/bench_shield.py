"""Decision latency of the shields, per kind and horizon, side by side on the same states.

    python benchmarks/bench_shield.py [--states N] [--steps N] [--json] [--out FILE]
    python benchmarks/bench_shield.py --reference DIR [--states N] [--chunk K] [--json] [--out FILE]
    (both: [--kinds heuristic,optimisation] [--horizons 3,7,9] [--drivers family-clear|family-safe|family|nominal])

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

`--reference DIR` (another checkout, say a `git worktree` of an older commit) times
the decisions of this checkout's code against DIR's instead: one process per
checkout, each with its own shieldopt, samples the same states and decides on them
in turns of K states per configuration, so that load on the machine falls on both
alike. It reports each configuration's p50 and p99 in both, their ratio, and how
many decisions took a different path (0 when both decide alike).
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import time
from dataclasses import fields
from pathlib import Path

import numpy as np

import shieldopt
from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance
from shieldopt.shield import ACTIONS, Shield, ShieldSettings
from shieldopt.wrapper import ShieldWrapper


def shield_of(kind: str, horizon: int, drivers: str | None = None) -> Shield:
    """A shield with its `drivers` setting (None: the checkout's default; a checkout older than the
    setting has only its nominal drivers)."""
    has_drivers = any(f.name == "drivers" for f in fields(ShieldSettings))
    return Shield(kind, horizon, **({"drivers": drivers} if drivers and has_drivers else {}))


def sample_states(n: int, seed: int, shielded: bool = False) -> list[tuple]:
    """n (env copy, random action) pairs from hard-mode episodes, run with or without the shield (the
    optimisation shield with nominal drivers, in every checkout, so that all decide the same states)."""
    env = shieldopt.make_env("hard", seed=seed)
    if shielded:
        env = ShieldWrapper(env, shield_of("optimisation", 7, "nominal"))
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


def bench_decisions(states, configs, drivers: str | None = None) -> dict:
    shields = {c: shield_of(c[0], c[1], drivers) for c in configs}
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


def bench_step_cost(n_steps: int, seed: int, kind: str, horizon: int, drivers: str | None = None) -> dict:
    """Wall time of an env step with and without the shield, the two envs stepped in lockstep.

    Same seeds and the same random actions; which env steps first alternates, so
    load on the machine falls on both alike.
    """
    envs = {"unshielded": shieldopt.make_env("hard", seed=seed),
            "shielded": ShieldWrapper(shieldopt.make_env("hard", seed=seed), shield_of(kind, horizon, drivers))}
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


def serve(n_states: int, seed: int, configs, drivers: str | None = None) -> None:
    """The --reference comparison's worker: decides on request, one JSON line in, one out.

    Request: {"set", "config" (index), "start", "stop"}; answer: {"ms": [...], "dict_ms": [...], "paths": [...]},
    dict_ms the decision and its certificate's to_dict() together, as ShieldWrapper makes both.
    """
    shields = [shield_of(kind, h, drivers) for kind, h in configs]
    sets = {name: sample_states(n_states, seed, shielded=name == "shielded") for name in ("shielded", "unshielded")}
    for shield in shields:  # build the model and the QPs before timing anything
        shield.certify_action(*sets["unshielded"][0])
    print(json.dumps({"ready": True}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        shield, ms, dict_ms, paths = shields[req["config"]], [], [], []
        for env, action in sets[req["set"]][req["start"]:req["stop"]]:
            t0 = time.perf_counter()
            decision = shield.certify_action(env, action)
            t1 = time.perf_counter()
            decision.certificate.to_dict()
            t2 = time.perf_counter()
            ms.append((t1 - t0) * 1e3)
            dict_ms.append((t2 - t0) * 1e3)
            paths.append(decision_path(decision.certificate))
        print(json.dumps({"ms": ms, "dict_ms": dict_ms, "paths": paths}), flush=True)


def compare_with(reference: Path, n_states: int, seed: int, chunk: int, configs, drivers: str | None = None) -> dict:
    """Decision latency of this checkout's code and `reference`'s, interleaved (see the module's doc)."""
    here = Path(__file__).resolve().parents[1]
    procs = {}
    for label, code in (("current", here), ("reference", reference)):
        env = {**os.environ, "PYTHONPATH": str(code)}
        mine = ["--drivers", drivers] if drivers and label == "current" else []  # the reference keeps its default
        procs[label] = subprocess.Popen([sys.executable, __file__, "--serve", "--states", str(n_states), "--seed",
                                         str(seed), "--kinds", ",".join(sorted({k for k, _ in configs})),
                                         "--horizons", ",".join(str(h) for h in sorted({h for _, h in configs})),
                                         *mine], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    try:
        for proc in procs.values():
            if not json.loads(proc.stdout.readline() or "{}").get("ready"):
                raise RuntimeError("a --reference worker failed to start")
        ms = {label: {} for label in procs}
        dict_ms = {label: {} for label in procs}
        paths = {label: {} for label in procs}
        turn = 0
        for name in ("shielded", "unshielded"):
            for c, (kind, h) in enumerate(configs):
                key = f"{name}_states/{kind}_T{h}"
                for start in range(0, n_states, chunk):
                    turn += 1
                    for label in (("current", "reference") if turn % 2 else ("reference", "current")):
                        proc = procs[label]
                        proc.stdin.write(json.dumps({"set": name, "config": c, "start": start,
                                                     "stop": start + chunk}) + "\n")
                        proc.stdin.flush()
                        answer = json.loads(proc.stdout.readline())
                        ms[label].setdefault(key, []).extend(answer["ms"])
                        dict_ms[label].setdefault(key, []).extend(answer["dict_ms"])
                        paths[label].setdefault(key, []).extend(answer["paths"])
    finally:
        for proc in procs.values():
            proc.stdin.close()
            proc.wait(timeout=60)
    out = {}
    for key in ms["current"]:
        row = {}
        for label in procs:
            row[f"{label}_ms_p50"] = float(np.median(ms[label][key]))
            row[f"{label}_ms_p99"] = float(np.percentile(ms[label][key], 99))
        row["ratio_p50"] = row["current_ms_p50"] / row["reference_ms_p50"]
        row["ratio_mean"] = float(np.mean(ms["current"][key]) / np.mean(ms["reference"][key]))
        # With the certificate's to_dict(), as the wrapper has it made at every step.
        row["with_dict_ratio_p50"] = float(np.median(dict_ms["current"][key]) / np.median(dict_ms["reference"][key]))
        row["paths_differ"] = sum(a != b for a, b in zip(paths["current"][key], paths["reference"][key]))
        out[key] = row
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200, help="sampled states")
    parser.add_argument("--steps", type=int, default=600, help="env steps for the step-cost comparison")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print the results as JSON")
    parser.add_argument("--out", type=Path, help="also write the JSON here")
    parser.add_argument("--reference", type=Path, help="another checkout to compare the decision latency with")
    parser.add_argument("--chunk", type=int, default=10, help="states per turn in a --reference comparison")
    parser.add_argument("--kinds", default="heuristic,optimisation", help="shield kinds, comma-separated")
    parser.add_argument("--horizons", default="3,7,9", help="T_n values, comma-separated")
    # spelled out, not scenario.BOUND_KINDS: this script also runs on a --reference checkout's older shieldopt
    parser.add_argument("--drivers", choices=("family-clear", "family-safe", "family", "nominal"),
                        help="this checkout's shield setting `drivers` (default: its default)")
    parser.add_argument("--serve", action="store_true", help=argparse.SUPPRESS)  # a --reference worker
    args = parser.parse_args(argv)
    try:
        configs = [(kind, int(h)) for kind in args.kinds.split(",") for h in args.horizons.split(",")]
    except ValueError:
        parser.error(f"--horizons must be integers, got {args.horizons!r}")
    if any(kind not in ("heuristic", "optimisation") for kind, _ in configs):
        parser.error(f"--kinds: heuristic and/or optimisation, got {args.kinds!r}")
    if args.serve:
        serve(args.states, args.seed, configs, args.drivers)
        return 0
    if args.reference is not None:
        if not (args.reference / "shieldopt" / "__init__.py").exists() or args.chunk < 1:
            parser.error(f"--reference {args.reference} is not a checkout of this project, or --chunk < 1")
        reference = args.reference.resolve()
        result = {"states": args.states, "seed": args.seed, "chunk": args.chunk, "drivers": args.drivers,
                  "reference": {"path": str(reference), "commit": subprocess.run(
                      ["git", "-C", str(reference), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()},
                  "latency": compare_with(reference, args.states, args.seed, args.chunk, configs, args.drivers),
                  "provenance": provenance()}
        if args.out:
            atomic_write_json(args.out, result)
        if args.json:
            print(json.dumps(result, indent=2))
        else:
            for key, r in result["latency"].items():
                print(f"{key:>35}: p50 {r['current_ms_p50']:.2f} ms against {r['reference_ms_p50']:.2f} "
                      f"({r['ratio_p50']:.2f}x), mean {r['ratio_mean']:.2f}x, with to_dict() {r['with_dict_ratio_p50']:.2f}x "
                      f"(p50); paths differ in {r['paths_differ']}")
        return 0
    for kind, h in configs:  # build the CasADi functions before timing anything
        shield_of(kind, h, args.drivers).certify_action(*sample_states(1, args.seed)[0])
    sets = {name: sample_states(args.states, args.seed, shielded=name == "shielded") for name in ("shielded", "unshielded")}
    result = {
        "states": args.states, "neighbours": 5, "candidates": 5,
        "drivers": args.drivers,
        "latency": {f"{name}_states": bench_decisions(states, configs, args.drivers) for name, states in sets.items()},
        "step_cost_T7": {kind: bench_step_cost(args.steps, args.seed, kind, 7, args.drivers)
                         for kind in sorted({k for k, _ in configs})},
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
