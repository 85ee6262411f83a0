"""Pick the Safe SACD agent to ship by the rule fixed in advance, and make it `shieldopt verify`'s default policy.

    python scripts/ship_default_policy.py [--root results/runs_issue20] [--episodes 100] [--out PATH.npz]

The rule is `agents.selection.RULE`: among the Safe SACD runs with the optimisation
shield at T_n = 7, the final policy with no collision and the highest mean return on
the validation episodes of every mode; test seeds are never used. Writes
shieldopt/data/safe_sacd.npz (the weights, through export_policy.py) and
safe_sacd.json (the source, the rule, every candidate's validation figures).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import export_policy  # scripts/, beside this file

from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance
from shieldopt.verify import SHIPPED_POLICIES

from agents.experiments import default_root
from agents.selection import DEFAULT_EPISODES, select


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=Path(default_root("issue20")))
    p.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="validation episodes per mode")
    p.add_argument("--out", type=Path, default=SHIPPED_POLICIES["safe-sacd"], help="the weights file to write")
    p.add_argument("--check", type=int, default=20_000, help="observations export_policy compares the policies on")
    args = p.parse_args(argv)
    try:
        stage, record = select(args.root, args.episodes)
    except (ValueError, OSError) as exc:
        print(f"ship_default_policy: error: {exc}", file=sys.stderr)
        return 2
    atomic_write_json(args.out.with_suffix(".json"), {
        "source": str(stage / "model.pt"), "rule": record["rule"], "validation_episodes_per_mode": args.episodes,
        "candidates": record["candidates"], "provenance": provenance()})
    # The shipped policy is plain weights: export_policy converts the checkpoint, checks that numpy
    # and torch choose the same actions, and adds the weights' sha256 to the .json written above.
    code = export_policy.main(["--checkpoint", str(stage / "model.pt"), "--out", str(args.out),
                               "--check", str(args.check)])
    if code:
        return code
    pick = record["candidates"][record["pick"]]
    print(f"shipped {stage / 'model.pt'} as {args.out}: {pick['collisions']} validation collisions, "
          f"mean validation return {pick['return']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
