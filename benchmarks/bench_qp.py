"""The QP on all objects against the QP on the objects some row applies to (qp.CompactMarginQP).

    python benchmarks/bench_qp.py [--states N] [--json] [--out FILE]

Captures the QPs the optimisation shield (T_n = 7) solves on hard-mode states of
the random policy run unshielded (as bench_shield.py samples them), then solves
each, side by side and in alternation, with one MarginQP over all N + 1 objects
and with CompactMarginQP: OSQP's solve time (mean and median), iterations, how
many objects the compact QP keeps, and the largest difference in the optimum t.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from shieldopt import qp
from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance
from shieldopt.shield import Shield

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_shield import sample_states  # noqa: E402


def capture(states) -> tuple[list[dict], Shield]:
    """The keyword arguments of every QP the shield solves on these states, over all its objects."""
    shield = Shield("optimisation", 7)
    captured = []
    solve = qp.CompactMarginQP.solve

    def recording(self, **kw):
        captured.append({k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in kw.items()})
        return solve(self, **kw)

    qp.CompactMarginQP.solve = recording
    try:
        for env, action in states:
            shield.certify_action(env, action)
    finally:
        qp.CompactMarginQP.solve = solve
    return captured, shield


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    captured, shield = capture(sample_states(args.states, args.seed))
    s = shield.settings
    n_objects = s.n_neighbours + 1
    full = qp.MarginQP(s.horizon, n_objects, s.horizon, s.epsilon, s.osqp_settings())
    compact = qp.CompactMarginQP(s.horizon, n_objects, s.horizon, s.epsilon, s.osqp_settings())
    times = {"full": [], "compact": []}
    iterations = {"full": [], "compact": []}
    kept, dt_max, status_differs = [], 0.0, 0
    for r in range(args.repeats):
        for k, kw in enumerate(captured):
            order = (("full", full), ("compact", compact)) if (k + r) % 2 else (("compact", compact), ("full", full))
            res = {name: solver.solve(**dict(kw, fresh=True)) for name, solver in order}
            for name in times:
                times[name].append(res[name].solve_ms)
                iterations[name].append(res[name].iterations)
            if r == 0:
                kept.append(int((kw["active"].any(axis=1) | kw["constrained"]).sum()))
                if res["full"].status != res["compact"].status:
                    status_differs += 1
                elif res["full"].status == "solved":
                    dt_max = max(dt_max, abs(res["full"].t - res["compact"].t))
    result = {
        "qps": len(captured), "repeats": args.repeats, "objects": n_objects,
        "objects_kept_mean": float(np.mean(kept)),
        "osqp_ms": {name: {"mean": float(np.mean(v)), "p50": float(np.median(v))} for name, v in times.items()},
        "iterations_mean": {name: float(np.mean(v)) for name, v in iterations.items()},
        "status_differs": status_differs, "optimum_t_max_abs_difference": dt_max,
        "provenance": provenance(),
    }
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{result['qps']} QPs, {result['objects_kept_mean']:.2f} of {n_objects} objects kept on average")
        for name, t in result["osqp_ms"].items():
            print(f"{name:>8}: OSQP mean {t['mean']:.3f} ms, p50 {t['p50']:.3f} ms, "
                  f"{result['iterations_mean'][name]:.1f} iterations")
        print(f"status differs in {status_differs}; optimum t differs by at most {dt_max:.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
