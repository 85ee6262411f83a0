"""Decision latency of this checkout's optimisation shield against another version's, in one process.

    python scripts/latency_ab.py --ref 0df55a6 [--states N] [--repeats R] [--json]

The other version is `shieldopt/shield.py` as it was at git ref REF, loaded as a module of its
own beside this checkout's (it must still run on this checkout's predictor, model and
certificate). Both decide the same states, bench_shield.py's two hard-mode sets, in turn,
each decision timed R times and its fastest kept, so that the machine's load falls on both
alike. Reported per set: the median latency over every state, and over the states that both
decided on the proposed action's nominal roll-out alone (the nominal path).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))


def load_shield_at(ref: str):
    source = subprocess.run(["git", "show", f"{ref}:shieldopt/shield.py"], cwd=ROOT, check=True,
                            capture_output=True, text=True).stdout
    path = Path(tempfile.mkdtemp()) / f"shield_{ref}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(f"shield_{ref}", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ref", required=True, help="git ref of the other version's shieldopt/shield.py")
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    from bench_shield import decision_path, sample_states
    from shieldopt.shield import Shield
    other = load_shield_at(args.ref)
    shields = {"this": Shield("optimisation", 7), args.ref: other.Shield("optimisation", 7)}
    sets = {name: sample_states(args.states, args.seed, shielded=name == "shielded") for name in ("shielded", "unshielded")}
    for shield in shields.values():  # build and set up outside the timing
        shield.certify_action(*sets["unshielded"][0])
    result = {"ref": args.ref, "states": args.states, "repeats": args.repeats}
    for name, states in sets.items():
        times = {k: [] for k in shields}
        paths = {k: [] for k in shields}
        for i, (env, action) in enumerate(states):
            order = list(shields) if i % 2 else list(shields)[::-1]
            best, last = {k: np.inf for k in shields}, {}
            for _ in range(args.repeats):
                for k in order:
                    t0 = time.perf_counter()
                    last[k] = shields[k].certify_action(env, action)
                    best[k] = min(best[k], (time.perf_counter() - t0) * 1e3)
            for k in shields:
                times[k].append(best[k])
                paths[k].append(decision_path(last[k].certificate))
        both = [i for i in range(len(states)) if paths["this"][i] == paths[args.ref][i] == "nominal"]
        result[name] = {k: {"decision_ms_p50": float(np.median(times[k])),
                            "nominal_ms_p50": float(np.median([times[k][i] for i in both])) if both else None}
                        for k in shields}
        result[name]["nominal_states"] = len(both)
        result[name]["ratio_nominal_p50"] = (result[name]["this"]["nominal_ms_p50"]
                                             / result[name][args.ref]["nominal_ms_p50"]) if both else None
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for name in sets:
            r = result[name]
            print(f"{name}: this {r['this']['decision_ms_p50']:.3f} ms against {r[args.ref]['decision_ms_p50']:.3f} (p50, "
                  f"all states); nominal path on {r['nominal_states']} states: {r['this']['nominal_ms_p50']:.3f} "
                  f"against {r[args.ref]['nominal_ms_p50']:.3f} ms, ratio {r['ratio_nominal_p50']:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
