"""Certificates of both shields on the latency benchmark's states, for comparing two versions of the code.

    PYTHONPATH=<checkout> python scripts/certificate_dump.py OUT.json
    python scripts/certificate_dump.py --compare A.json B.json

The first form decides on 100 + 100 hard-mode states (bench_shield.py's shielded and
unshielded sets, seed 0) with each shield at T_n = 3, 7 and 9, and writes the 1,200
certificates without their solve times. The second counts the decisions that differ,
field by field, in the executed action and in the certified flag, and the largest
difference between two certified margins. Fields that only one of the two versions writes
are named and left out of the field-by-field count. Under the shielded set, a version whose
shield can change an episode's course (a backup where the other version fell back) samples
different states from there on.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def _without_times(obj):
    if isinstance(obj, dict):
        return {k: _without_times(v) for k, v in obj.items() if k != "solve_ms"}
    if isinstance(obj, list):
        return [_without_times(v) for v in obj]
    return obj


def dump(out: Path) -> None:
    from bench_shield import sample_states
    from shieldopt.shield import Shield
    states = sample_states(100, 0, shielded=True) + sample_states(100, 0, shielded=False)
    rows = []
    for kind in ("heuristic", "optimisation"):
        for horizon in (3, 7, 9):
            shield = Shield(kind, horizon)
            rows += [_without_times(shield.certify_action(env, a).certificate.to_dict()) for env, a in states]
    out.write_text(json.dumps(rows))
    print(f"wrote {len(rows)} certificates to {out}")


def compare(a_path: Path, b_path: Path) -> int:
    a, b = (json.loads(Path(p).read_text()) for p in (a_path, b_path))
    if len(a) != len(b):
        print(f"different numbers of decisions: {len(a)} and {len(b)}")
        return 1
    executed = sum(x["executed"] != y["executed"] for x, y in zip(a, b))
    certified = sum(x["certified"] != y["certified"] for x, y in zip(a, b))
    margins = [abs(x["margin"] - y["margin"]) for x, y in zip(a, b)
               if x["margin"] is not None and y["margin"] is not None]
    only = sorted(set(a[0]) ^ set(b[0])) if a else []
    identical = sum({k: v for k, v in x.items() if k not in only} == {k: v for k, v in y.items() if k not in only}
                    for x, y in zip(a, b))
    differ = [i for i, (x, y) in enumerate(zip(a, b)) if x["executed"] != y["executed"] or x["certified"] != y["certified"]]
    print(f"{len(a)} decisions: {identical} identical in every common field; executed action differs in {executed}, "
          f"certified flag in {certified} (decisions {differ[:20]}{' ...' if len(differ) > 20 else ''}); "
          f"largest margin difference {max(margins, default=0.0):.3g} m"
          + (f"; fields in one version only: {only}" if only else ""))
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="+", type=Path)
    parser.add_argument("--compare", action="store_true", help="compare two dumps instead of writing one")
    args = parser.parse_args(argv)
    if args.compare:
        if len(args.paths) != 2:
            parser.error("--compare takes two dumps")
        return compare(*args.paths)
    if len(args.paths) != 1:
        parser.error("give one output path")
    dump(args.paths[0])
    return 0


if __name__ == "__main__":
    sys.exit(main())
