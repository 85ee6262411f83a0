"""Pick the best Safe SACD agent of the recorded runs and ship it as `shieldopt verify`'s default policy.

    python scripts/ship_default_policy.py [--root results/runs] [--prefix sacd_opt_T7_s]

Candidates are the final curriculum stage (hard) of every seed of the prefix.
The best has the fewest test collisions, then the highest test speed. Writes
shieldopt/data/safe_sacd.npz (the weights, through export_policy.py) and safe_sacd.json (where they came from).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import export_policy  # scripts/, beside this file

from shieldopt.io import atomic_write_json
from shieldopt.provenance import provenance
from shieldopt.verify import SHIPPED_POLICIES


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=Path("results/runs"))
    p.add_argument("--prefix", default="sacd_opt_T7_s")
    args = p.parse_args(argv)
    candidates = []
    for test_path in sorted(args.root.glob(f"{args.prefix}*/hard/test.json")):
        test = json.loads(test_path.read_text())["test"]
        candidates.append((test["collisions"], -test["avg_speed"], test_path.parent, test))
    if not candidates:
        print(f"ship_default_policy: error: no finished {args.prefix}*/hard runs under {args.root}", file=sys.stderr)
        return 2
    collisions, _, stage, test = min(candidates, key=lambda c: c[:2])
    target = SHIPPED_POLICIES["safe-sacd"]
    summary = {k: test[k] for k in ("episodes", "collisions", "collision_ci95", "avg_speed", "success_rate")}
    atomic_write_json(target.with_suffix(".json"), {
        "source": str(stage / "model.pt"), "rule": "fewest hard-mode test collisions, then highest test speed",
        "candidates": [str(c[2]) for c in candidates], "hard_test": summary, "provenance": provenance()})
    # The shipped policy is plain weights: export_policy converts the checkpoint, checks that numpy
    # and torch choose the same actions, and adds the weights' sha256 to the .json written above.
    code = export_policy.main(["--checkpoint", str(stage / "model.pt"), "--out", str(target)])
    if code:
        return code
    print(f"shipped {stage / 'model.pt'} as {target}: hard test {collisions} collisions, {test['avg_speed']:.2f} m/s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
