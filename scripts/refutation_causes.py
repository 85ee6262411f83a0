"""Why certificates are refuted: classify every refuted optimisation-shield certificate by cause.

    python scripts/refutation_causes.py [--episodes 30] [--seed 1] [--policy random] [--modes easy,medium,hard]
                                        [--drivers nominal|family|family-clear|family-safe]
                                        [--bounds family-clear|family-safe|family|nominal] [--out FILE.json]

Runs the policy under the optimisation shield (T_n = 7) in every mode and
re-checks each certified decision as `shieldopt verify` does. For a refuted
one it finds the object that gives the simulator's smallest gap and sorts the
refutation into one cause:
  unmodelled    the object is not among the shield's modelled neighbours
  lane_change   a modelled neighbour whose lane or target lane in the simulation
                differs from what the model held (MOBIL decided, or aborted, later);
                `outside_claim` says whether the change, where it started, broke a rule the
                shield's bounds declare for every driver (the keeps-clear gap, and with
                family-safe bounds the safe-entry distance, to the ego): then the
                certificate made no claim for that driver
  ego_lateral   the ego's own lateral motion differs (a lane change the ego aborted)
  longitudinal  same lanes as predicted: an IDM or controller mismatch
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

import shieldopt
from shieldopt.claim import rule_breakers
from shieldopt.io import atomic_write_json
from shieldopt.model import Geometry
from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS, DRIVER_KINDS
from shieldopt.provenance import provenance
from shieldopt.recheck import overlap_gap, recheck, simulate_plan
from shieldopt.shield import Shield
from shieldopt.verify import episode_seeds, load_policy
from shieldopt.wrapper import ShieldWrapper


def classify(env, shield: Shield, cert: dict) -> dict:
    base = env.unwrapped
    snap = shield.predictor.snapshot(env)
    modelled = {id(v) for v in snap.neighbours if v is not None}
    if snap.obstacle is not None:
        modelled.add(id(snap.obstacle))
    # Lanes as routes: follow_road's switch to the next segment of the same route is no lane change.
    start = {id(v): (Geometry.route_of(v.lane_index), Geometry.route_of(v.target_lane_index)) for v in base.road.vehicles}
    lateral = shield.settings.lateral_margin - 0.25
    dt = 1.0 / base.config["simulation_frequency"]
    worst = (np.inf, None, None, None)
    for k, road, ego in simulate_plan(env, cert["executed"], cert["correction"], cert["horizon"], cert.get("braking")):
        for o in [v for v in road.vehicles if v is not ego] + list(road.objects):
            g = overlap_gap(ego, o, lateral, dt, band_margin=shield.settings.lateral_margin)
            if g < worst[0]:
                worst = (g, k, o, ego)
    gap, k, o, ego = worst
    # The copies in simulate_plan are new objects: match them to the originals by position order.
    originals = [v for v in base.road.vehicles] + list(base.road.objects)
    copies = {id(c): orig for c, orig in zip(list(o.road.vehicles) + list(o.road.objects), originals)}
    orig = copies.get(id(o))
    if orig is None or id(orig) not in modelled:
        cause = "unmodelled"
    else:
        lanes_then = start.get(id(orig))
        lanes_now = ((Geometry.route_of(o.lane_index), Geometry.route_of(o.target_lane_index))
                     if hasattr(o, "target_lane_index") else lanes_then)
        if lanes_then is not None and lanes_now[1] != lanes_then[1]:
            cause = "lane_change"
            outside = (next(i for i, x in enumerate(originals) if x is orig)
                       in rule_breakers(env, cert, shield.predictor.bounds))
        elif Geometry.route_of(ego.target_lane_index) != start[id(base.vehicle)][1] and cert["executed"] not in (0, 2):
            cause = "ego_lateral"
        else:
            cause = "longitudinal"
    row = {"cause": cause, "sim_gap": float(gap), "sim_step": k, "claimed": cert["margin"],
           "object": type(o).__name__}
    if cause == "lane_change":
        row["outside_claim"] = outside
    return row


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--policy", default="random", help="safe-sacd | idle | random | faster | PATH")
    p.add_argument("--modes", default="easy,medium,hard")
    p.add_argument("--drivers", default="nominal", choices=DRIVER_KINDS,
                   help="the HDVs' parameters: highway-env's defaults, or drawn from the declared family")
    p.add_argument("--bounds", default=DEFAULT_BOUNDS, choices=BOUND_KINDS, help="whom the shield certifies for")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    policy = load_policy(args.policy)
    rows, counts = [], Counter()
    decisions = 0
    for mode in args.modes.split(","):
        shield = Shield("optimisation", 7, drivers=args.bounds)
        found, episode_seed = [], [None]

        def on_decision(env, decision, found=found, shield=shield, episode_seed=episode_seed):
            cert = decision.certificate.to_dict()
            if cert["certified"] and recheck(env, cert, shield.settings.lateral_margin).violated:
                found.append({"seed": episode_seed[0], "step": cert["step"], **classify(env, shield, cert)})

        env = ShieldWrapper(shieldopt.make_env(mode, drivers=args.drivers), shield, on_decision=on_decision)
        for seed in episode_seeds(args.seed, mode, args.episodes):  # the seeds `shieldopt verify` uses
            rng = np.random.default_rng(seed)
            episode_seed[0] = seed
            obs, _ = env.reset(seed=seed)
            done = False
            while not done:
                obs, _, terminated, truncated, _ = env.step(policy(env, rng, obs))
                decisions += 1
                done = terminated or truncated
        for r in found:
            r["mode"] = mode
            counts[r["cause"]] += 1
        rows += found
        print(f"{mode}: {len(found)} refuted; causes so far {dict(counts)}", flush=True)
    result = {"episodes_per_mode": args.episodes, "policy": args.policy, "drivers": args.drivers, "bounds": args.bounds,
              "outside_claim": sum(bool(r.get("outside_claim")) for r in rows), "decisions": decisions,
              "refuted": len(rows), "causes": dict(counts), "rows": rows, "provenance": provenance()}
    if args.out:
        atomic_write_json(args.out, result)
    print(json.dumps({k: result[k] for k in ("decisions", "refuted", "causes", "outside_claim")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
