"""Where a decision's time goes: the roll-out (compiled against CasADi's VM), the snapshot, OSQP.

    python benchmarks/bench_model.py [--states N] [--json] [--out FILE]

On hard-mode states from random actions (as bench_shield.py samples them):
the trigonometric calls in the C code of one simulation step;
the median time of one roll-out call with 1 and 10 columns, for the compiled
model, for the same model in CasADi's virtual machine, and for the compiled
roll-out without the second-lane-change logic, side by side; the
median snapshot time (with the cut-in branches the proposed action needs) and
how many branch roll-outs that action carries; and, over the optimisation
shield's decisions (T_n = 7), OSQP's iterations and solve time per QP.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from shieldopt.io import atomic_write_json
from shieldopt.model import BufferedFunction, build_final, build_rollout, build_step

TRIG = ("sin", "cos", "tan", "asin", "acos", "atan", "atan2")


def trig_calls_per_step(spec, geometry) -> int:
    """Calls of trigonometric functions in the C code of one simulation step (without second changes)."""
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("step.c", {"with_header": False})
        gen.add(build_step(spec, geometry, second_changes=False))
        source = Path(gen.generate(tmp + os.sep)).read_text()
    return len(re.findall(r"\b(?:%s)\(" % "|".join(TRIG), source))
from shieldopt.provenance import provenance
from shieldopt.shield import Shield

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_shield import sample_states  # noqa: E402


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    states = sample_states(args.states, args.seed)
    shield = Shield("optimisation", 7)
    shield.certify_action(*states[0])  # builds (and compiles) the model
    predictor = shield.predictor
    spec, geometry = predictor.spec, predictor.geometry
    vm = build_rollout(spec, build_step(spec, geometry), build_final(spec, geometry))
    rollout = {}
    one_change = predictor.fns.rollout_one_change
    for k in (1, 10):
        calls = {"compiled": BufferedFunction(predictor.fns.rollout if k == 1 else predictor.fns.rollout.map(k)),
                 "vm": BufferedFunction(vm if k == 1 else vm.map(k)),
                 # What columns without a second lane change run on (most of them): the same results.
                 "compiled_one_change": BufferedFunction(one_change if k == 1 else one_change.map(k))}
        per_state = {name: [] for name in calls}
        for env, _ in states[:20]:
            snap = predictor.snapshot(env)
            z, p = np.repeat(snap.z0[:, None], k, 1), np.repeat(snap.params[:, None], k, 1)
            u = np.zeros((spec.horizon, k))
            for name, fn in calls.items():  # side by side on the same inputs
                per_state[name].append(median_ms(lambda fn=fn: fn(z, p, u), 20))
        rollout[f"columns_{k}"] = {f"{name}_ms": float(np.median(v)) for name, v in per_state.items()}
        rollout[f"columns_{k}"]["vm_over_compiled"] = rollout[f"columns_{k}"]["vm_ms"] / rollout[f"columns_{k}"]["compiled_ms"]
    # The snapshot as the nominal path pays for it: with the cut-in branches the proposed action needs.
    snapshot_ms = float(np.median([median_ms(lambda env=env, a=a: predictor.snapshot(env).branches(a), 5)
                                   for env, a in states]))
    # How many branch roll-outs the proposed action's nominal prediction carries (0, 1 or 2).
    branch_columns = [len(predictor.snapshot(env).branches(a)) for env, a in states]
    iterations, solve_ms = [], []
    for env, action in states:
        for c in shield.certify_action(env, action).certificate.candidates:
            if c.iterations:
                iterations.append(c.iterations)
                solve_ms.append(c.solve_ms)
    result = {
        "states": len(states), "rollout": rollout, "trig_calls_per_step": trig_calls_per_step(spec, geometry),
        "snapshot_ms_p50": snapshot_ms,
        "branch_columns": {str(n): branch_columns.count(n) for n in (0, 1, 2)},
        "osqp": {"candidates_solved": len(iterations),
                 "iterations_p50": float(np.median(iterations)) if iterations else None,
                 "solve_ms_p50": float(np.median(solve_ms)) if solve_ms else None},
        "provenance": provenance(),
    }
    if args.out:
        atomic_write_json(args.out, result)
    print(json.dumps(result, indent=2) if args.json else
          f"roll-out 1 column: compiled {rollout['columns_1']['compiled_ms']:.3f} ms, "
          f"VM {rollout['columns_1']['vm_ms']:.3f} ms, without second changes "
          f"{rollout['columns_1']['compiled_one_change_ms']:.3f} ms; snapshot {snapshot_ms:.2f} ms; "
          f"OSQP p50 {result['osqp']['iterations_p50']} iterations per candidate")
    return 0


if __name__ == "__main__":
    sys.exit(main())
