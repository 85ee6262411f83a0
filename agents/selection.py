"""The shipped agent: picked from the grid's runs by a rule fixed before they ran, on validation episodes only.

    python -m agents.selection [--root results/runs_issue20] [--episodes 100]

The rule (RULE below, recorded with every pick):
  1. Candidates: every run whose final curriculum stage (hard) has a model.pt and whose
     config.json says Safe SACD with the optimisation shield at T_n = 7.
  2. Each candidate's final policy drives, under its own shield, the first --episodes
     validation episodes of every mode: the "eval" stream of `shieldopt.seeds` with base
     seed EVAL_SEED, the stream of the learning curves. The test stream is never read,
     and neither is any test.json.
  3. The pick has no validation collision and the highest mean validation return over all
     those episodes. If every candidate collided: the fewest collisions, then the highest
     return. A tie goes to the lowest run name.
Writes ROOT/<run>/hard/validation.json per candidate (reused while its model.pt and the
episode count stay the same) and ROOT/selection.json (the candidates, the pick, the rule).
`scripts/ship_default_policy.py` applies it and exports the pick for `shieldopt verify`.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

from shieldopt.io import atomic_write_json, read_json
from shieldopt.provenance import provenance

from agents import checkpoint
from agents.evaluation import EVAL_SEED, evaluate_stream
from agents.experiments import CURRICULUM, default_root
from agents.workers import EnvSpec

CANDIDATE = {"algo": "sacd", "shield": "optimisation", "horizon": 7}  # config.json fields a candidate has
FINAL_STAGE = CURRICULUM[-1]
PURPOSE = "eval"  # shieldopt.seeds purpose of the validation episodes; never "test"
DEFAULT_EPISODES = 100  # per mode
RULE = ("among Safe SACD runs with the optimisation shield at T_n = 7, the final (hard-stage) policy with no "
        "collision on the validation episodes (the first N of each mode's 'eval' seed stream, base seed "
        f"{EVAL_SEED}) and the highest mean validation return; if all collided, the fewest collisions, then the "
        "highest return; ties to the lowest run name. Test seeds are never used.")


class SelectionError(ValueError):
    """A runs folder the rule cannot be applied to: a clear line instead of a traceback."""


def candidates(root: Path) -> list[Path]:
    """The final stages of the candidate runs under `root` that have a model.pt, by run name."""
    if not root.is_dir():
        raise SelectionError(f"no runs folder {root}")
    found = []
    for config_path in sorted(root.glob(f"*/{FINAL_STAGE}/config.json")):
        config = read_json(config_path)
        if all(config.get(k) == v for k, v in CANDIDATE.items()) and (config_path.parent / "model.pt").exists():
            found.append(config_path.parent)
    if not found:
        raise SelectionError(f"no finished Safe SACD (optimisation shield, T_n = 7) run with a {FINAL_STAGE}/model.pt "
                             f"under {root}")
    return found


def validate(stage: Path, episodes: int) -> dict:
    """The stage's model on `episodes` validation episodes per mode: collisions and mean return, per mode and
    in all. Cached in stage/validation.json, keyed by the model's sha256 and the episode count."""
    model = stage / "model.pt"
    digest = hashlib.sha256(model.read_bytes()).hexdigest()
    cache = stage / "validation.json"
    if cache.exists():
        cached = read_json(cache)
        if cached.get("model_sha256") == digest and cached.get("episodes") == episodes:
            return cached
    config = read_json(stage / "config.json")
    policy = checkpoint.load_policy(model)
    modes = {}
    for mode in CURRICULUM:
        spec = EnvSpec(mode, config["shield"], config["horizon"])
        result = evaluate_stream(policy, spec.make, PURPOSE, mode, episodes, EVAL_SEED)
        modes[mode] = {k: result[k] for k in ("episodes", "collisions", "return", "avg_speed", "success_rate",
                                              "seed_stream")}
    summary = {"run": stage.parent.name, "episodes": episodes, "model_sha256": digest,
               "collisions": sum(m["collisions"] for m in modes.values()),
               "return": sum(m["return"] for m in modes.values()) / len(modes),  # equal episodes per mode
               "modes": modes, "provenance": provenance()}
    atomic_write_json(cache, summary)
    return summary


def choose(results: dict[str, dict]) -> str:
    """The rule's pick among {run: validation summary}: no collision first, then return, then name."""
    if not results:
        raise SelectionError("no candidates to choose from")
    return min(results, key=lambda run: (results[run]["collisions"], -results[run]["return"], run))


def select(root: Path, episodes: int = DEFAULT_EPISODES) -> tuple[Path, dict]:
    """Apply the rule to the runs under `root`: (the picked stage, the selection record), also in ROOT/selection.json."""
    if episodes <= 0:
        raise SelectionError(f"--episodes must be positive, got {episodes}")
    stages = {stage.parent.name: stage for stage in candidates(root)}
    results = {run: validate(stage, episodes) for run, stage in stages.items()}
    pick = choose(results)
    record = {"rule": RULE, "episodes_per_mode": episodes, "pick": pick, "model": str(stages[pick] / "model.pt"),
              "candidates": {run: {k: r[k] for k in ("collisions", "return", "model_sha256")}
                             for run, r in results.items()},
              "provenance": provenance()}
    atomic_write_json(root / "selection.json", record)
    return stages[pick], record


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m agents.selection", description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=Path(default_root("issue20")))
    p.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="validation episodes per mode")
    args = p.parse_args(argv)
    try:
        stage, record = select(args.root, args.episodes)
    except (ValueError, OSError) as exc:  # SelectionError, CheckpointError, PolicyError
        print(f"agents.selection: error: {exc}", file=sys.stderr)
        return 2
    for run, r in record["candidates"].items():
        print(f"{run}: {r['collisions']} validation collisions, mean validation return {r['return']:.2f}")
    print(f"pick: {record['pick']} ({stage / 'model.pt'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
