"""Training throughput: env steps per second of whole training runs, today's defaults against a baseline.

    python benchmarks/bench_training.py [--steps N] [--repeats R] [--baseline REF] [--reference DIR] [--json] [--out FILE]

Every configuration trains on hard mode under the optimisation shield at
T_n = 7 (the headline Safe SACD setting) for N env steps, each in a fresh
process, in rotating order over R repeats, so that all see the same machine
load. The rate is N over the wall time of `train()`, worker start-up and the final
evaluation included; the steady rate leaves them out (from metrics.csv's `wall_s`:
the training episodes that end after the first fifth of the run; a long run's rate,
and null for code that does not log `wall_s`). The CPU time per step (learner and
workers together) is reported beside them, since on a shared machine it is the
steadier measure.

  sacd_baseline, ppo_baseline   agents/ as committed at REF (default: the commit
                                before env workers), on today's env: one env in
                                the learner's process, the paper's SAC-Discrete
                                update cost
  sacd, ppo                     today's defaults (`python -m agents.train` without flags)
  sacd_b128                     today's defaults with half the paper's minibatch (--batch-size 128)
  sacd_w3                       today's defaults with a third env worker (--workers 3)
  sacd_r1                       today's defaults acting with the latest actor at every step
                                (--rollout-steps 1, the paper's); not run on a --reference
  sacd_single                   today's code on the old path: --workers 1 --eval-inline
  sacd_eval, sacd_eval_inline   today's defaults with periodic evaluation, in its
                                worker and inline: 2 evaluation episodes every 10
                                training episodes, the paper's ratio of evaluation
                                to training episodes (10 every 50)

The runs without "eval" in their name evaluate only once, at the end (one episode).

`--reference DIR` (another checkout, say a `git worktree` of an older commit) also
runs every chosen configuration on DIR's code, shieldopt and agents/ both (a baseline
configuration: the baseline's agents/ on DIR's shieldopt), as `NAME@reference`, in the
same rotation, and reports each configuration's rate and CPU per step against it.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from shieldopt.io import atomic_write_json  # noqa: E402
from shieldopt.provenance import provenance  # noqa: E402

BASELINE_REF = "0df55a6"  # agents/ before env workers, evaluation worker and update knobs
COMMON = {"shield": "optimisation", "horizon": 7, "mode": "hard", "seed": 0, "eval_episodes": 1,
          "eval_every_episodes": 10**9, "checkpoint_every": 10**9}
CONFIGS = {
    "sacd_baseline": ("baseline", {"algo": "sacd"}, {}),
    "sacd": ("current", {"algo": "sacd"}, {}),
    "sacd_b128": ("current", {"algo": "sacd"}, {"sacd": {"batch_size": 128}}),
    "sacd_w3": ("current", {"algo": "sacd", "workers": 3}, {}),
    "sacd_r1": ("current", {"algo": "sacd"}, {"sacd": {"rollout_steps": 1}}),
    "sacd_single": ("current", {"algo": "sacd", "workers": 1, "eval_in_worker": False}, {}),
    "sacd_eval": ("current", {"algo": "sacd", "eval_every_episodes": 10, "eval_episodes": 2}, {}),
    "sacd_eval_inline": ("current", {"algo": "sacd", "eval_every_episodes": 10, "eval_episodes": 2,
                                     "eval_in_worker": False}, {}),
    "ppo_baseline": ("baseline", {"algo": "ppo"}, {}),
    "ppo": ("current", {"algo": "ppo"}, {}),
}

# Configurations of knobs that older checkouts lack: not run on a --reference.
CURRENT_ONLY = {"sacd_r1"}

# Run in a fresh process by `--one`: builds the TrainConfig of whichever agents/ is on the path.
DRIVER = """
import csv, json, os, sys, time
from dataclasses import replace
from agents import sacd as sacd_module
from agents.train import TrainConfig, train
if __name__ == "__main__":  # not in the spawned env workers, which import this file too
    spec = json.loads(sys.argv[1])
    sacd = replace(sacd_module.SACDConfig(), start_steps=spec.pop("start_steps"), **spec.pop("sacd", {}))
    cfg = TrainConfig(**spec, sacd=sacd)
    t0, c0 = time.perf_counter(), os.times()
    result = train(cfg, progress=False)
    seconds, c1 = time.perf_counter() - t0, os.times()
    # CPU time of the learner and of every worker it started and joined: the cost on any machine.
    cpu = sum(getattr(c1, f) - getattr(c0, f) for f in ("user", "system", "children_user", "children_system"))
    rows = list(csv.DictReader(open(cfg.out + "/metrics.csv")))
    evals = sum(r["kind"] == "eval" for r in rows)
    # The steady rate: env steps per second between the first training episode to end after a fifth of
    # the run and the last one, so start-up and the final evaluation are left out.
    ends = [(int(r["step"]), float(r["wall_s"])) for r in rows if r["kind"] == "train" and r.get("wall_s")]
    ends = [e for e in ends if e[0] >= result["step"] // 5]
    steady = (ends[-1][0] - ends[0][0]) / (ends[-1][1] - ends[0][1]) if len(ends) > 2 else None
    print(json.dumps({"steps": result["step"], "seconds": seconds, "cpu_seconds": cpu, "evaluations": evals,
                      "steady_steps_per_s": steady,
                      "eval_wait_s": result.get("eval_wait_s"), "eval_drain_s": result.get("eval_drain_s"),
                      "periodic_evaluations": result.get("periodic_evaluations"),
                      "episodes": result["episode"]}))
"""


def export_baseline(ref: str, into: Path) -> Path:
    """agents/ as committed at `ref`, in a folder of its own, to run against today's shieldopt."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "agents"], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return into


REFERENCE = "@reference"  # suffix of the runs on the --reference checkout


def run_one(name: str, steps: int, baseline_dir: Path, reference: Path | None = None) -> dict:
    """One run of configuration `name`; a name ending in REFERENCE runs on the `reference` checkout's code."""
    code = ROOT
    if name.endswith(REFERENCE):
        name, code = name[:-len(REFERENCE)], reference
    where, fields, extra = CONFIGS[name]
    with tempfile.TemporaryDirectory() as out:
        spec = {**COMMON, **fields, **extra, "steps": steps, "out": out, "start_steps": min(256, steps // 4)}
        path = [str(baseline_dir if where == "baseline" else code), str(code)]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(path)}
        driver = Path(out) / "driver.py"
        driver.write_text(DRIVER)
        proc = subprocess.run([sys.executable, str(driver), json.dumps(spec)], capture_output=True, text=True,
                              env=env, cwd=out)
        if proc.returncode:
            raise RuntimeError(f"{name} failed: {proc.stderr.strip().splitlines()[-1]}")
        result = json.loads(proc.stdout.strip().splitlines()[-1])
    return {**result, "steps_per_s": result["steps"] / result["seconds"],
            "cpu_ms_per_step": 1000 * result["cpu_seconds"] / result["steps"]}


def _commit(checkout: Path) -> str | None:
    proc = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True)
    return proc.stdout.strip() or None


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--baseline", default=BASELINE_REF, help="git ref of the baseline's agents/")
    parser.add_argument("--only", nargs="+", choices=list(CONFIGS), help="a subset of the configurations")
    parser.add_argument("--reference", type=Path, help="another checkout to run every configuration on as well")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args(argv)
    if args.steps < 8 or args.repeats < 1:
        parser.error("--steps must be at least 8 and --repeats positive")
    names = args.only or list(CONFIGS)
    if args.reference is not None:
        if not (args.reference / "shieldopt" / "__init__.py").exists():
            parser.error(f"--reference {args.reference} is not a checkout of this project")
        args.reference = args.reference.resolve()
        # each beside its reference run
        names = [m for n in names for m in ((n,) if n in CURRENT_ONLY else (n, n + REFERENCE))]
    runs: dict[str, list[dict]] = {n: [] for n in names}
    tmp = Path(tempfile.mkdtemp(prefix="bench_training_"))
    try:
        try:
            baseline_dir = export_baseline(args.baseline, tmp)
        except subprocess.CalledProcessError:
            parser.error(f"cannot export agents/ at git ref {args.baseline!r}")
        for r in range(args.repeats):
            for name in names[r % len(names):] + names[:r % len(names)]:
                t0 = time.perf_counter()
                runs[name].append(run_one(name, args.steps, baseline_dir, args.reference))
                print(f"{name}: {runs[name][-1]['steps_per_s']:.1f} steps/s, steady "
                      f"{runs[name][-1].get('steady_steps_per_s') or float('nan'):.1f} ({time.perf_counter() - t0:.0f} s)",
                      file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    rate = {n: float(np.median([x["steps_per_s"] for x in v])) for n, v in runs.items()}
    cpu = {n: float(np.median([x["cpu_ms_per_step"] for x in v])) for n, v in runs.items()}
    steady = {n: float(np.median(found)) for n, v in runs.items()
              if (found := [x["steady_steps_per_s"] for x in v if x.get("steady_steps_per_s")])}
    result = {"steps": args.steps, "repeats": args.repeats, "baseline_ref": args.baseline,
              "setting": "hard mode, optimisation shield, T_n = 7", "cpus": os.cpu_count(),
              "load_average_at_end": os.getloadavg()[0], "steps_per_s": rate, "steady_steps_per_s": steady,
              "cpu_ms_per_step": cpu,
              "runs": runs}
    for algo in ("sacd", "ppo"):
        if algo in rate and f"{algo}_baseline" in rate:
            result[f"{algo}_speedup"] = rate[algo] / rate[f"{algo}_baseline"]
    if "sacd" in rate:
        for name in ("sacd_eval", "sacd_eval_inline"):
            if name in rate:
                # Throughput and CPU per step lost to evaluating 2 episodes every 10 training episodes, and
                # the time training waited for each evaluation (the stall).
                result[f"{name}_cost"] = {
                    "throughput_loss": 1 - rate[name] / rate["sacd"],
                    "extra_cpu_ms_per_step": cpu[name] - cpu["sacd"],
                    "wait_s_per_evaluation": float(np.median([r["eval_wait_s"] / max(1, r["periodic_evaluations"])
                                                              for r in runs[name]]))}
    if args.reference is not None:
        result["reference"] = {"path": str(args.reference), "commit": _commit(args.reference)}
        for n in rate:
            if not n.endswith(REFERENCE) and n + REFERENCE in rate:
                result[f"{n}_vs_reference"] = {"steps_per_s_ratio": rate[n] / rate[n + REFERENCE],
                                               "cpu_ms_per_step_ratio": cpu[n] / cpu[n + REFERENCE]}
                if n in steady and n + REFERENCE in steady:
                    result[f"{n}_vs_reference"]["steady_steps_per_s_ratio"] = steady[n] / steady[n + REFERENCE]
    result["provenance"] = provenance()
    if args.out:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for n, v in rate.items():
            print(f"{n:>27}: {v:.1f} steps/s ({steady[n]:.1f} steady), {cpu[n]:.1f} CPU ms per step" if n in steady
                  else f"{n:>27}: {v:.1f} steps/s, {cpu[n]:.1f} CPU ms per step")
        for n in rate:
            if f"{n}_vs_reference" in result:
                r = result[f"{n}_vs_reference"]
                print(f"{n:>27}: {r['steps_per_s_ratio']:.2f}x the reference's steps/s, "
                      f"{r['cpu_ms_per_step_ratio']:.2f}x its CPU per step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
