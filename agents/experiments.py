"""Experiment grids: methods × shields × T_n × seeds, each run a curriculum easy → medium → hard.

    python -m agents.experiments GRID [--jobs 2] [--ray] [--root ROOT] [--list] [--shields none heuristic ...]
                                      [--runs NAME ...]

A run lives in ROOT/<run>/<mode>/: agents.train's files plus test.json, the
SPEC §1 test metrics of that stage's final policy. A stage with test.json is
skipped and one with a checkpoint resumes, so the same command picks up an
interrupted grid; a stage finished under another budget stops the grid before
it starts (use another ROOT). `--list` prints each run's stages as done,
started or to do. The medium and hard stages start from the weights of the
stage before (--init-from). Runs are independent chains: they go to a process
pool of --jobs workers, or to a Ray cluster with --ray.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from shieldopt.io import atomic_write_json, read_json
from shieldopt.provenance import provenance

CURRICULUM = ("easy", "medium", "hard")
SHIELDS = ("none", "heuristic", "optimisation")


@dataclass(frozen=True)
class Budget:
    """Env steps per curriculum stage and episodes per evaluation: the one place a grid's budget is set."""

    easy: int = 20_000
    medium: int = 10_000
    hard: int = 10_000
    eval_episodes: int = 10  # per evaluation, on the fixed validation ("eval") seeds
    test_episodes: int = 100  # SPEC §1: at least 100 per mode
    checkpoint_every: int = 2_000
    # Evaluations per stage, evenly spaced in env steps (the last one at the stage's end); 0 evaluates
    # every 50 training episodes as the paper does, whose count per stage depends on episode lengths.
    eval_points: int = 0

    def eval_every_steps(self, mode: str) -> int:
        """agents.train's --eval-every-steps for a stage: at least `eval_points` evaluations in it, 0 for off."""
        return max(1, getattr(self, mode) // self.eval_points) if self.eval_points else 0


@dataclass(frozen=True)
class Run:
    algo: str
    shield: str  # none | heuristic | optimisation
    horizon: int
    seed: int
    teacher: str = ""  # kickstarted by this driver (agents.workers.TEACHERS); "" for none, the paper's

    @property
    def name(self) -> str:
        shield = {"none": "none", "heuristic": f"heur_T{self.horizon}", "optimisation": f"opt_T{self.horizon}"}[self.shield]
        return f"{self.algo}_{shield}{'_ks' if self.teacher else ''}_s{self.seed}"


# A kickstarted stage's teacher weight, constant (chosen on validation episodes only,
# results/runs_issue20_tuning/README.md: one falling to 0 over a stage let the policy fall back, and a
# constant 1 imitated the rule more closely and earned less than 0.2).
KICKSTART_WEIGHT = 0.2


def _seeds(*runs_of_seed) -> list[Run]:
    return [run for group in runs_of_seed for run in group]


# Headline rows (SPEC: at least 3 seeds): Safe SACD at T_n = 7 with both shields, and SAC-Discrete.
# Listed seed by seed so that an interrupted grid has every headline method at seed 0 first.
HEADLINE = _seeds(*[[Run("sacd", "optimisation", 7, s), Run("sacd", "heuristic", 7, s), Run("sacd", "none", 7, s)]
                    for s in range(3)])
TABLE3 = HEADLINE + [Run("sacd", shield, h, 0) for h in (3, 9) for shield in ("optimisation", "heuristic")]
BASELINES = [Run(algo, "none", 7, 0) for algo in ("ppo", "a2c", "acktr")]
TABLE4 = [r for r in HEADLINE if r.shield != "heuristic"] + BASELINES
PAPER_RUNS = HEADLINE + TABLE3[len(HEADLINE):] + BASELINES  # both tables, each run once
# Safe SACD (optimisation shield, T_n = 7) kickstarted by the rule-based driver: the tuned setting.
KICKSTARTED = [Run("sacd", "optimisation", 7, s, teacher="rule") for s in range(3)]

GRIDS: dict[str, tuple[list[Run], Budget]] = {
    "table3": (TABLE3, Budget()),
    "table4": (TABLE4, Budget()),
    # Both tables; runs they share (SAC-Discrete, Safe SACD T_n = 7) are trained once.
    "paper": (PAPER_RUNS, Budget()),
    # Safe SACD with the optimisation shield at T_n = 7 alone: the headline row, to re-train after a
    # change of the shield without the rest of the grid.
    "safe_sacd": ([r for r in HEADLINE if r.shield == "optimisation"], Budget()),
    # Issue 20: the paper grid at one revision and a real budget. The headline rows (SAC-Discrete and
    # Safe SACD with both shields at T_n = 7) have 3 seeds and every other row 1; 300 test episodes
    # per mode (SPEC §1 asks for 100; issue 20 for 300 in the headline rows); 25 evaluation points per stage.
    # The kickstarted Safe SACD rows (the setting tuned on validation episodes) come after the paper's.
    "issue20": (PAPER_RUNS + KICKSTARTED,
                Budget(easy=100_000, medium=100_000, hard=100_000, eval_episodes=10, test_episodes=300,
                       checkpoint_every=5_000, eval_points=25)),
    # A few hundred steps per stage, for the tests and for trying the runner out.
    "smoke": ([Run("sacd", "optimisation", 3, 0), Run("sacd", "none", 7, 0)],
              Budget(easy=300, medium=150, hard=150, eval_episodes=1, test_episodes=2, checkpoint_every=100)),
}
# Where a grid's runs go unless --root says otherwise. Issue 20's grid has a folder of its own, so that
# its stages are never mixed with (or skipped for) the older grid's in results/runs.
ROOTS = {"issue20": "results/runs_issue20"}
DEFAULT_ROOT = "results/runs"


def default_root(grid: str) -> str:
    return ROOTS.get(grid, DEFAULT_ROOT)


class GridError(ValueError):
    """A finished stage that the grid cannot go on from: made with another budget, or without one recorded."""


def stage_status(run: Run, budget: Budget, root: str) -> dict[str, str]:
    """{mode: 'done' | 'started' | 'to do'} of one run's stages; GridError if a finished one used another budget."""
    status = {}
    for mode in CURRICULUM:
        stage = Path(root) / run.name / mode
        test = stage / "test.json"
        if test.exists():
            try:
                recorded = read_json(test)["budget"]  # an unreadable file: read_json's ValueError
            except (KeyError, TypeError):
                raise GridError(f"{test}: no budget recorded; delete it to redo the stage") from None
            # Fields added to Budget since a stage ran take their defaults, which keep the old behaviour.
            if {**asdict(Budget()), **recorded} != asdict(budget):
                raise GridError(f"{test} was made with another budget ({recorded}); use another --root")
            status[mode] = "done"
        else:
            status[mode] = "started" if (stage / "checkpoint.pt").exists() or (stage / "model.pt").exists() else "to do"
    return status


def run_chain(run: Run, budget: Budget, root: str, workers: int = 1) -> dict:
    """Train and test the stages of one run that are not done yet; returns {mode: 'done'|'trained'|'skipped'}.

    `workers` env processes per run: run_grid gives each of its parallel runs its share of the cores.
    """
    import torch

    from agents.evaluation import test_policy
    from agents.sacd import SACDConfig
    from agents.train import TrainConfig, make, train

    torch.set_num_threads(1)  # the machine's cores go to the parallel runs and their env workers
    status, previous = {}, None
    for mode in CURRICULUM:
        out = Path(root) / run.name / mode
        # A curriculum stage starts from trained weights: act with them at once, no uniform warm-up.
        sacd = SACDConfig() if previous is None else replace(SACDConfig(), start_steps=0)
        if run.teacher:
            sacd = replace(sacd, teacher=run.teacher, teacher_weight=KICKSTART_WEIGHT)
        cfg = TrainConfig(algo=run.algo, shield=run.shield, horizon=run.horizon, mode=mode,
                          steps=getattr(budget, mode), seed=run.seed, out=str(out),
                          init_from=None if previous is None else str(previous / "model.pt"),
                          eval_episodes=budget.eval_episodes, eval_every_steps=budget.eval_every_steps(mode),
                          checkpoint_every=budget.checkpoint_every,
                          workers=workers, sacd=sacd)
        previous = out
        if (out / "test.json").exists():
            status[mode] = "skipped"
            continue
        t0 = time.perf_counter()
        if not (out / "model.pt").exists():
            train(cfg, resume=(out / "checkpoint.pt").exists(), progress=False)
        trained_s = time.perf_counter() - t0
        # The test episodes go to as many processes as the run trained with: the same records, sooner.
        result = test_policy(out / "model.pt", lambda: make(cfg), budget.test_episodes, mode, workers=workers)
        atomic_write_json(out / "test.json", {"run": run.name, "mode": mode, **asdict(run), "budget": asdict(budget),
                                              "train_s": trained_s, "test_s": time.perf_counter() - t0 - trained_s,
                                              "test": result, "provenance": provenance()})
        # A tested stage never resumes: its checkpoint (about 12 MB at 10⁵ steps, most of it the replay
        # buffer) goes, so that a grid's folder can be committed whole between sittings, the checkpoints
        # of the stages still training included.
        (out / "checkpoint.pt").unlink(missing_ok=True)
        status[mode] = "done"
        print(f"{time.strftime('%H:%M:%S')} {run.name}/{mode}: trained {trained_s:.0f} s, tested {budget.test_episodes} "
              f"episodes: {result['collisions']} collisions, {result['avg_speed']:.2f} m/s", flush=True)
    return status


def _worker(run: Run, budget: Budget, root: str, workers: int = 1) -> tuple[str, dict | str]:
    try:
        return run.name, run_chain(run, budget, root, workers)
    except Exception:  # one failed run must not stop the grid; its traceback goes to the log
        return run.name, "failed:\n" + traceback.format_exc()


def run_grid(name: str, root: str, jobs: int = 2, use_ray: bool = False, shields: list[str] | None = None,
             names: list[str] | None = None) -> int:
    """Run the grid's chains; with `shields`, only the runs under those shields, in that order of shields;
    with `names`, only the runs of those names, in that order."""
    grid, budget = GRIDS[name]
    runs = grid if shields is None else [r for shield in shields for r in grid if r.shield == shield]
    if names is not None:
        by_name = {r.name: r for r in runs}
        unknown = [n for n in names if n not in by_name]
        if unknown:
            raise GridError(f"no run {', '.join(unknown)} in grid {name}" + (" under those shields" if shields else ""))
        runs = [by_name[n] for n in names]
    for run in grid:  # before anything starts: a stale or broken stage would otherwise fail hours in
        stage_status(run, budget, root)
    Path(root).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(root) / f"grid_{name}.json", {"grid": name, "budget": asdict(budget),
                                                          "runs": [{"name": r.name, **asdict(r)} for r in grid],
                                                          "provenance": provenance()})
    if use_ray:
        import ray

        ray.init(address=os.environ.get("RAY_ADDRESS"), ignore_reinit_error=True)
        remote = ray.remote(num_cpus=1)(_worker)
        results = ray.get([remote.remote(r, budget, root) for r in runs])
    else:
        from agents.workers import cpu_count

        workers = max(1, cpu_count() // jobs)  # env processes per run
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = [pool.submit(_worker, r, budget, root, workers) for r in runs]
            results = []
            for future in as_completed(futures):
                results.append(future.result())
                print(f"{time.strftime('%H:%M:%S')} {results[-1][0]}: {results[-1][1]}", flush=True)
    failed = [n for n, s in results if isinstance(s, str)]
    if use_ray:
        for n, s in results:
            print(f"{n}: {s}")
    print(f"grid {name}: {len(runs) - len(failed)} of {len(runs)} runs complete" +
          (f"; failed: {', '.join(failed)}" if failed else ""), flush=True)
    return 1 if failed else 0


def main(argv=None) -> int:
    class Parser(argparse.ArgumentParser):
        def error(self, message):
            self.exit(2, f"agents.experiments: error: {message}\n")

    p = Parser(prog="python -m agents.experiments", description=__doc__.splitlines()[0])
    p.add_argument("grid", help=" | ".join(GRIDS))
    p.add_argument("--root", help=f"folder that holds one sub-folder per run (default {DEFAULT_ROOT}, "
                                  f"for issue20 {ROOTS['issue20']})")
    p.add_argument("--jobs", type=int, default=2, help="runs in parallel on this machine")
    p.add_argument("--ray", action="store_true", help="run on the Ray cluster at $RAY_ADDRESS (or a local one)")
    p.add_argument("--list", action="store_true", help="print the grid's runs and budget, run nothing")
    p.add_argument("--shields", nargs="+", choices=SHIELDS,
                   help="run only the runs under these shields, in this order (for example the unshielded "
                        "rows first, which no change to the shields or to shielded learning can alter)")
    p.add_argument("--runs", nargs="+", metavar="NAME",
                   help="run only these runs (names as --list prints them), in this order")
    args = p.parse_args(argv)
    if args.grid not in GRIDS:
        p.error(f"unknown grid {args.grid!r}; expected one of {list(GRIDS)}")
    if args.jobs <= 0:
        p.error(f"--jobs must be positive, got {args.jobs}")
    runs, budget = GRIDS[args.grid]
    root = args.root or default_root(args.grid)
    try:
        if args.list:
            print(f"grid {args.grid}: {len(runs)} runs in {root}; budget: {asdict(budget)}")
            for r in runs:
                status = stage_status(r, budget, root)
                print(f"{r.name:<24} " + "  ".join(f"{mode}: {s}" for mode, s in status.items()))
            return 0
        if args.ray:
            try:
                import ray  # noqa: F401
            except ImportError:
                p.error("--ray needs Ray: pip install 'ray[default]'")
        return run_grid(args.grid, root, args.jobs, args.ray, args.shields, args.runs)
    except ValueError as exc:  # GridError, or a stage's unreadable test.json
        print(f"agents.experiments: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
