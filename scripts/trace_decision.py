"""Trace one optimisation-shield decision of a `shieldopt verify` episode: model against simulator.

    python scripts/trace_decision.py --mode medium --seed 1200014 --step 53 [--policy random] [--horizon 7]
                                     [--drivers nominal|family|family-clear|family-safe] [--bounds family-safe|...]

Replays the episode (reset seed `--seed`, the policy's random stream seeded the
same way, as `shieldopt verify` runs it) up to decision `--step`, prints the
certificate, and then, for every vehicle or object that comes within 40 m of
the ego, the model's predicted gap and lateral clearance next to the ones
highway-env's own models give for the certified plan, every simulation step,
for every roll-out the certificate was judged on: the main one and each cut-in
version (first, late), with driver bounds in each world (lo, up). A refuted certificate shows as a row
where the simulated gap falls below the claimed margin.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

import shieldopt
from shieldopt.recheck import clearances, recheck, simulate_plan
from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS, DRIVER_KINDS
from shieldopt.shield import Shield
from shieldopt.verify import load_policy, replay_decision


def trace(env, shield: Shield, cert: dict) -> None:
    base = env.unwrapped
    snap = shield.predictor.snapshot(env)
    print(f"certificate: executed {cert['executed']} (proposed {cert['proposed']}), margin {cert['margin']}, "
          f"correction {np.round(cert['correction'], 2).tolist()}, braking {cert['braking']}")
    r = recheck(env, cert, shield.settings.lateral_margin)
    print(f"re-check: min gap {r.min_gap:.2f} m at simulation step {r.step}, violated {r.violated}")
    u = np.asarray(cert["correction"], dtype=float)[:, None]
    (pred,) = shield.predictor.predict(snap, [cert["executed"]], u)
    # Every roll-out the certificate was judged on: the main one and the cut-in versions (first, late),
    # and with driver bounds each in its lower and its upper world.
    versions = shield._versions(pred)
    names = ["main", "first", "late"][:len(versions)]
    branches = {(f"{name} {world}" if len(worlds) == 2 else name): rollout
                for name, worlds in zip(names, versions)
                for world, rollout in zip(("lo", "up"), worlds)}
    slot = {id(v): j for j, v in enumerate(snap.neighbours) if v is not None}
    vehicles = list(base.road.vehicles)
    ego_i = vehicles.index(base.vehicle)
    print("modelled:", {j: (vehicles.index(v), tuple(v.lane_index), tuple(v.target_lane_index), round(v.speed, 1))
                        for j, v in enumerate(snap.neighbours) if v is not None}, "cut-ins:", snap.cut_ins)
    dt = 1.0 / base.config["simulation_frequency"]
    rows = []
    for k, road, ego in simulate_plan(env, cert["executed"], cert["correction"], cert["horizon"], cert.get("braking")):
        for idx, o in enumerate(list(road.vehicles) + list(road.objects)):
            if idx == ego_i or abs(o.position[0] - ego.position[0]) > 40:
                continue
            sim_gap, sim_dy = clearances(ego, o, dt, shield.settings.lateral_margin)
            orig = (vehicles + list(base.road.objects))[idx]
            j = slot.get(id(orig), len(snap.neighbours) if orig is snap.obstacle else None)
            model = {name: (b.gaps[j, k - 1], b.dy[j, k - 1]) if (b is not None and j is not None) else (None, None)
                     for name, b in branches.items()}
            rows.append((idx, k, j, o, sim_gap, sim_dy, model))
    for idx in sorted({r[0] for r in rows}):
        mine = [r for r in rows if r[0] == idx]
        o = mine[0][3]
        print(f"\nobject {idx} ({type(o).__name__}, model slot {mine[0][2]}):")
        print("  step  sim gap  sim dy | " + " | ".join(f"{name:>17}" for name in branches) + " | sim lane -> target")
        print("                        | " + " | ".join(f"{'gap':>8} {'dy':>8}" for _ in branches) + " |")
        for _, k, j, o, g, dy, model in mine:
            cells = " | ".join(f"{v[0]:8.2f} {v[1]:8.2f}" if v[0] is not None else f"{'-':>8} {'-':>8}"
                               for v in model.values())
            lane = (tuple(o.lane_index), tuple(o.target_lane_index)) if hasattr(o, "target_lane_index") else ""
            print(f"  {k:4d} {g:8.2f} {dy:7.2f} | {cells} | {lane}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", required=True, choices=list(shieldopt.MODES))
    p.add_argument("--seed", type=int, required=True, help="the episode's reset seed (certificates.jsonl 'seed')")
    p.add_argument("--step", type=int, required=True, help="the decision's step (certificates.jsonl 'step')")
    p.add_argument("--policy", default="random")
    p.add_argument("--horizon", type=int, default=7)
    p.add_argument("--drivers", default="nominal", choices=DRIVER_KINDS, help="the HDVs, as verify's --drivers")
    p.add_argument("--bounds", default=DEFAULT_BOUNDS, choices=BOUND_KINDS, help="whom the shield certifies for")
    args = p.parse_args(argv)
    policy = load_policy(args.policy)
    shield = Shield("optimisation", args.horizon, drivers=args.bounds)
    try:
        replay_decision(args.mode, args.seed, args.step, shield, policy, lambda env, cert: trace(env, shield, cert),
                        drivers=args.drivers)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
