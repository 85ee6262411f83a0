"""Floor rows of Table IV: drivers that do not learn, under each shield, tested as the learned agents are.

    python -m agents.floors [--root results/runs_issue20] [--episodes 300] [--jobs 1]
                            [--drivers idle faster rule] [--shields none heuristic optimisation]
                            [--modes easy medium hard]

always-IDLE, always-FASTER and the rule-based driver (`shieldopt.drivers`) under no
shield and under both shields at T_n = 7, on the SPEC §1 test episodes of each mode:
the first --episodes seeds of the same "test" stream (base seed TEST_SEED) that every
learned run's test.json uses. Each (driver, shield, mode) goes to
ROOT/floor_<driver>_<shield>/<mode>/test.json in the learned stages' format, so that
`agents.report` reads it into Table IV beside them: a learned agent has to beat these.
A cell whose test.json already holds --episodes episodes is skipped.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from shieldopt.drivers import POLICIES
from shieldopt.io import atomic_write_json, read_json
from shieldopt.provenance import provenance

from agents.evaluation import TEST_SEED, evaluate_stream
from agents.experiments import CURRICULUM, default_root
from agents.workers import EnvSpec

DRIVERS = ("idle", "faster", "rule")  # names in shieldopt.drivers.POLICIES
SHIELDS = ("none", "heuristic", "optimisation")
HORIZON = 7  # T_n of the headline rows the floors stand beside
DEFAULT_EPISODES = 300  # per mode: issue 20's count for the headline rows


@dataclass(frozen=True)
class Floor:
    driver: str
    shield: str
    mode: str

    @property
    def name(self) -> str:
        return f"floor_{self.driver}_{self.shield}"

    def path(self, root: Path) -> Path:
        return Path(root) / self.name / self.mode / "test.json"


def done(floor: Floor, root: Path, episodes: int) -> bool:
    """Whether the floor's test.json holds `episodes` episodes; ValueError if it is unreadable."""
    path = floor.path(root)
    if not path.exists():
        return False
    try:
        return read_json(path)["test"]["episodes"] == episodes
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: unreadable (no {exc}); delete it to redo the row") from None


def run_floor(floor: Floor, root: Path, episodes: int) -> str:
    """Test one driver under one shield in one mode; writes its test.json, returns a one-line summary."""
    t0 = time.perf_counter()
    spec = EnvSpec(floor.mode, floor.shield, HORIZON)
    result = evaluate_stream(POLICIES[floor.driver], spec.make, "test", floor.mode, episodes, TEST_SEED)
    atomic_write_json(floor.path(root), {
        "run": floor.name, "mode": floor.mode, "algo": floor.driver, "shield": floor.shield, "horizon": HORIZON,
        "seed": None, "floor": True, "test_s": time.perf_counter() - t0, "test": result, "provenance": provenance()})
    return (f"{floor.name}/{floor.mode}: {episodes} episodes, {result['collisions']} collisions, "
            f"{result['avg_speed']:.2f} m/s")


def main(argv=None) -> int:
    class Parser(argparse.ArgumentParser):
        def error(self, message):
            self.exit(2, f"agents.floors: error: {message}\n")

    p = Parser(prog="python -m agents.floors", description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=Path(default_root("issue20")), help="the grid's runs folder")
    p.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="test episodes per mode")
    p.add_argument("--drivers", nargs="+", default=list(DRIVERS), choices=DRIVERS)
    p.add_argument("--shields", nargs="+", default=list(SHIELDS), choices=SHIELDS)
    p.add_argument("--modes", nargs="+", default=list(CURRICULUM), choices=CURRICULUM)
    p.add_argument("--jobs", type=int, default=1, help="floors tested in parallel")
    args = p.parse_args(argv)
    if args.episodes <= 0 or args.jobs <= 0:
        p.error(f"--episodes and --jobs must be positive, got {args.episodes} and {args.jobs}")
    floors = [Floor(d, s, m) for d in args.drivers for s in args.shields for m in args.modes]
    try:
        todo = [f for f in floors if not done(f, args.root, args.episodes)]
    except ValueError as exc:
        print(f"agents.floors: error: {exc}", file=sys.stderr)
        return 2
    print(f"{len(floors) - len(todo)} of {len(floors)} floor cells done; testing {len(todo)}", flush=True)
    if args.jobs == 1:
        for floor in todo:
            print(run_floor(floor, args.root, args.episodes), flush=True)
        return 0
    with ProcessPoolExecutor(max_workers=args.jobs) as pool:
        for line in pool.map(run_floor, todo, [args.root] * len(todo), [args.episodes] * len(todo)):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
