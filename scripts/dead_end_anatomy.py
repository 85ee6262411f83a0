"""Where the optimisation shield's dead ends come from: the failing object and roll-out of each one.

    python scripts/dead_end_anatomy.py [--mode hard] [--episodes 20] [--seed 0] [--policy rule]
                                       [--drivers nominal|family|family-clear|family-safe] [--bounds family-clear]
                                       [--out FILE.json] [--markdown FILE.md]

Runs the policy under the optimisation shield (T_n = 7) on `shieldopt verify`'s episodes for
`--seed` (not re-checked), and at every dead end takes the roll-out the shield judged, the
remembered plan shifted to now (`Shield._dead_end_cause`). For a plan that fails its terminal
condition on an object it records which roll-out fails (the main one or a cut-in version, and
with driver bounds which world), the object's state at the end of the horizon beside the ego's,
the branch rule that made its lane change, and one of these classes:

  alongside, change pending   the object ends the horizon beside the ego (bumper gap along x
                              below 0, not across its lane yet): its change onto the ego's lane
                              waits while it is alongside (keeps-clear drivers), and the terminal
                              condition judges it as a leader or follower already in the lane
  cut-in behind, faster       it ends behind the ego, faster, changing onto its lane: it could
                              not stop behind the ego braking on the plan's continuation
  cut-in behind, slower / cut-in ahead   the other terminal failures
  gap in the horizon          a predicted gap below d_min within the horizon
  other                       the unmodelled vehicles' bound, a stop on a lane line, or no object
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

import shieldopt
from shieldopt.io import atomic_write_json
from shieldopt.model import ego_final_speed, terminal_offset, terminal_speed
from shieldopt.plan import stopping_distance
from shieldopt.predictor import IDLE
from shieldopt.provenance import provenance
from shieldopt.scenario import BOUND_KINDS, DEFAULT_BOUNDS, DRIVER_KINDS
from shieldopt.shield import Shield
from shieldopt.verify import episode_seeds, load_policy
from shieldopt.wrapper import ShieldWrapper


def rollout_names(snap) -> list[str]:
    """The name of each roll-out an IDLE plan is judged on, in `[main, *branches]` order (Snapshot.branches)."""
    versions = [v["version"] for v in snap.branch_record(IDLE)["cut_ins"]]
    lower = ["main"] + versions
    if snap.upper_rows is None:
        return lower
    return [f"{name} (lower)" for name in lower] + [f"{name} (upper)" for name in lower]


def anatomy(shield: Shield, snap, pred, check) -> dict:
    """The class of one dead end's failure, with the failing object's state at the end of the horizon."""
    s = shield.settings
    n = s.n_neighbours
    obj, why, in_branch = shield._failure(pred, check)
    row = {"object": obj, "why": why, "in_cut_in_branch_only": bool(in_branch)}
    if check.first_violation is not None:
        return {**row, "class": "gap in the horizon"}
    if obj is None or obj >= n:  # the obstacle (n), the unmodelled bound (n + 1), or none
        return {**row, "class": "other"}
    v_e = float(ego_final_speed(pred.terminal.tolist()))
    stop_lead = stopping_distance(v_e, s.a_min, shield.predictor.spec)[0]
    names = rollout_names(snap)
    worst = None  # (slack, roll-out index, roll-out)
    for k, p in enumerate([pred, *pred.branches]):
        overlap = p.dy < s.lateral_margin
        slack, constrained = shield.terminal_slack(p, overlap, stop_lead, behind_too=p is pred)
        if constrained[obj] and (worst is None or slack[obj] < worst[0]):
            worst = (float(slack[obj]), k, p)
    if worst is None:
        return {**row, "class": "other"}
    slack, k, p = worst
    terminal = p.terminal.tolist()
    dx, v_j, gap = float(terminal_offset(terminal, obj)), float(terminal_speed(terminal, obj)), float(p.gaps[obj, -1])
    version = names[k].split(" ")[0] if k < len(names) else "?"
    rule = next((c["rule"] for v in snap.branch_record(IDLE)["cut_ins"] if v["version"] == version
                 for c in v["changes"] if c["vehicle"] == obj), None)
    if gap < 0:
        kind = "alongside, change pending"
    elif dx < 0:
        kind = "cut-in behind, faster" if v_j > v_e else "cut-in behind, slower"
    else:
        kind = "cut-in ahead"
    return {**row, "class": kind, "rollout": names[k] if k < len(names) else str(k), "rule": rule,
            "slack": slack, "ego_speed": v_e, "object_speed": v_j, "offset": dx, "bumper_gap": gap,
            "lateral_to_ego_lane": float(p.dy_target[obj])}


def run(args) -> dict:
    policy = load_policy(args.policy)
    shield = Shield("optimisation", 7, drivers=args.bounds)
    rows, causes, decisions = [], Counter(), 0
    state = {"seed": None}
    judged = shield._dead_end_cause

    def record(env, snap, plan, shift, pred, check):
        cause = judged(env, snap, plan, shift, pred, check)
        causes[cause["cause"]] += 1
        if cause["cause"] in ("cut_in", "not_invariant"):
            rows.append({"seed": state["seed"], "step": shield.steps - 1, "cause": cause["cause"],
                         **anatomy(shield, snap, pred, check)})
        return cause

    shield._dead_end_cause = record  # the shield's own judgement, observed
    env = ShieldWrapper(shieldopt.make_env(args.mode, drivers=args.drivers), shield)
    for seed in episode_seeds(args.seed, args.mode, args.episodes):
        state["seed"] = seed
        rng = np.random.default_rng(seed)
        obs, _ = env.reset(seed=seed)
        done = False
        while not done:
            obs, _, terminated, truncated, _ = env.step(policy(env, rng, obs))
            decisions += 1
            done = terminated or truncated
    classes = Counter(r["class"] for r in rows)
    return {"mode": args.mode, "episodes": args.episodes, "seed": args.seed, "policy": args.policy,
            "drivers": args.drivers, "bounds": args.bounds, "decisions": decisions,
            "dead_ends": sum(causes.values()), "causes": dict(causes), "classes": dict(classes), "rows": rows,
            "command": "python scripts/dead_end_anatomy.py " + " ".join(sys.argv[1:]), "provenance": provenance()}


def markdown(result: dict) -> str:
    lines = [f"# Dead ends: {result['policy']}, {result['mode']}, {result['drivers']} drivers, "
             f"bounds {result['bounds']}", "",
             f"`{result['command']}` (code {result['provenance'].get('git', '?')}): "
             f"{result['episodes']} episodes, {result['decisions']} decisions, {result['dead_ends']} dead ends.", "",
             "| cause | dead ends |", "|---|---|"]
    lines += [f"| {c} | {k} |" for c, k in sorted(result["causes"].items(), key=lambda x: -x[1])]
    lines += ["", "The cut_in and not_invariant ones, by the failing object at the end of the horizon:", "",
              "| class | dead ends | median shortfall [m] | median ego / object speed [m/s] |", "|---|---|---|---|"]
    for c, k in sorted(result["classes"].items(), key=lambda x: -x[1]):
        mine = [r for r in result["rows"] if r["class"] == c and "slack" in r]
        if mine:
            short = float(np.median([-r["slack"] for r in mine]))
            speeds = f"{np.median([r['ego_speed'] for r in mine]):.1f} / {np.median([r['object_speed'] for r in mine]):.1f}"
            lines.append(f"| {c} | {k} | {short:.1f} | {speeds} |")
        else:
            lines.append(f"| {c} | {k} | | |")
    rollouts = Counter(r.get("rollout") for r in result["rows"] if "rollout" in r)
    rules = Counter(r.get("rule") for r in result["rows"] if "rollout" in r)
    lines += ["", "Failing roll-outs: " + ", ".join(f"{k} {v}" for k, v in rollouts.most_common()) + ".",
              "Branch rules of the failing objects' changes: " + ", ".join(f"{k} {v}" for k, v in rules.most_common())
              + "."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--mode", default="hard", choices=sorted(shieldopt.MODES))
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0, help="verify's seed stream (shieldopt verify --seed)")
    p.add_argument("--policy", default="rule", help="safe-sacd | rule | idle | random | faster | PATH")
    p.add_argument("--drivers", default="nominal", choices=DRIVER_KINDS)
    p.add_argument("--bounds", default=DEFAULT_BOUNDS, choices=BOUND_KINDS)
    p.add_argument("--out", type=Path)
    p.add_argument("--markdown", type=Path)
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error("--episodes must be positive")
    try:
        result = run(args)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.out:
        atomic_write_json(args.out, result)
    if args.markdown:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.markdown.with_suffix(".tmp")
        tmp.write_text(markdown(result))
        tmp.replace(args.markdown)
    print(json.dumps({k: result[k] for k in ("decisions", "dead_ends", "causes", "classes")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
