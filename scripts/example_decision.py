"""One optimisation-shield decision, unpacked for notebook (b): the gap per candidate over the horizon.

    python scripts/example_decision.py [--mode medium] [--seed 3] [--out results/shield/example_decision.json]

Drives the `faster` policy under the optimisation shield until the shield first
replaces the proposed action with a certified one. For that state and each candidate it
records the smallest predicted gap per simulation step with u = 0 and with the
candidate's certified correction, and the same gap in highway-env's own
simulation (the re-check), next to the decision's certificate.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import shieldopt
from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance
from shieldopt.recheck import simulate_gaps
from shieldopt.scenario import ACTIONS
from shieldopt.shield import Shield

FASTER = 3


def min_gap_per_step(shield: Shield, snap, action: int, correction) -> list[float]:
    pred = shield.predictor.predict(snap, [action], np.asarray(correction, float).reshape(-1, 1))[0]
    a = shield.assess(pred)
    masked = np.where(a.overlap, a.gaps, np.inf).min(axis=0)
    return [float(g) if np.isfinite(g) else None for g in masked]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", default="medium")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--horizon", type=int, default=7)
    p.add_argument("--out", type=Path, default=Path("results/shield/example_decision.json"))
    args = p.parse_args(argv)
    env = shieldopt.make_env(args.mode)
    shield = Shield("optimisation", args.horizon)
    s = shield.settings
    env.reset(seed=args.seed)
    for step in range(1000):
        decision = shield.certify_action(env, FASTER)
        cert = decision.certificate.to_dict()
        if cert["executed"] != cert["proposed"] and cert["certified"] and len(cert["candidates"]) == len(ACTIONS):
            break
        _, _, terminated, truncated, _ = env.step(decision.action)
        if terminated or truncated:
            print("example_decision: no intervention in this episode; try another --seed", file=sys.stderr)
            return 2
    snap = shield.predictor.snapshot(env)
    candidates = []
    for c in cert["candidates"]:
        correction = c["correction"] or [0.0] * s.horizon
        candidates.append({
            "action": c["action"], "name": ACTIONS[c["action"]], "certified": c["certified"], "status": c["status"],
            "margin": c["margin"], "correction": correction,
            "predicted_nominal": min_gap_per_step(shield, snap, c["action"], [0.0] * s.horizon),
            "predicted_corrected": min_gap_per_step(shield, snap, c["action"], correction),
            "simulated_corrected": [float(g) if np.isfinite(g) else None
                                    for g in simulate_gaps(env, c["action"], correction, s.horizon, s.lateral_margin)]})
    result = {"mode": args.mode, "seed": args.seed, "policy_step": step, "dt": 1.0 / env.unwrapped.config["simulation_frequency"],
              "d_min": s.d_min, "t_cap": s.t_cap, "certificate": cert, "candidates": candidates,
              "provenance": provenance()}
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}: step {step}, proposed {ACTIONS[cert['proposed']]}, executed "
          f"{ACTIONS[cert['executed']]}, margin {cert['margin']:.2f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
