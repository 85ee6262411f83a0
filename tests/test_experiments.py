"""The experiment runner (curriculum chains, skip and resume) and the report built from its runs."""

import csv
import json
import subprocess
import sys

import pytest

pytest.importorskip("torch")

from agents.experiments import GRIDS, KICKSTART_WEIGHT, Budget, Run, run_chain  # noqa: E402
from agents.report import write_report  # noqa: E402

TINY = Budget(easy=200, medium=100, hard=100, eval_episodes=1, test_episodes=2, checkpoint_every=100)
RUNS = [Run("sacd", "optimisation", 3, 0), Run("sacd", "none", 7, 0), Run("sacd", "optimisation", 7, 0, teacher="rule")]


@pytest.fixture(scope="module")
def grid_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    for run in RUNS:
        assert run_chain(run, TINY, str(root)) == {"easy": "done", "medium": "done", "hard": "done"}
    return root


def test_a_chain_trains_every_stage_from_the_one_before(grid_root):
    for run in RUNS:
        for mode, previous in (("easy", None), ("medium", "easy"), ("hard", "medium")):
            stage = grid_root / run.name / mode
            config = json.loads((stage / "config.json").read_text())
            assert config["mode"] == mode and config["steps"] == getattr(TINY, mode)
            # a kickstarted stage has the grid's constant teacher weight
            assert config["sacd"]["teacher"] == run.teacher
            assert config["sacd"]["teacher_weight"] == (KICKSTART_WEIGHT if run.teacher else 0.0) and KICKSTART_WEIGHT > 0
            assert config["sacd"]["teacher_decay_steps"] == 0
            assert config["init_from"] == (None if previous is None else str(grid_root / run.name / previous / "model.pt"))
            test = json.loads((stage / "test.json").read_text())
            assert test["test"]["episodes"] == TINY.test_episodes == len(test["test"]["per_episode"])
            assert test["shield"] == run.shield and test["budget"]["easy"] == TINY.easy
            assert not (stage / "checkpoint.pt").exists()  # a tested stage keeps its model, not its checkpoint


def test_finished_stages_are_skipped_and_a_lost_stage_is_redone(grid_root):
    run = RUNS[0]
    hard = grid_root / run.name / "hard"
    before = (grid_root / run.name / "easy" / "test.json").stat().st_mtime_ns
    (hard / "test.json").unlink()
    (hard / "model.pt").unlink()
    assert run_chain(run, TINY, str(grid_root)) == {"easy": "skipped", "medium": "skipped", "hard": "done"}
    assert (grid_root / run.name / "easy" / "test.json").stat().st_mtime_ns == before
    assert (hard / "model.pt").exists()


def test_report_pools_the_test_episodes(grid_root, tmp_path):
    write_report(grid_root, tmp_path)
    rows = list(csv.DictReader((tmp_path / "tables" / "table3.csv").open()))
    assert {(r["method"], r["mode"]) for r in rows} == {
        (m, mode) for m in ("SAC-Discrete", "Safe SACD, optimisation shield, T_n=3") for mode in ("easy", "medium", "hard")}
    for r in rows:
        name = "sacd_none_s0" if r["method"] == "SAC-Discrete" else "sacd_opt_T3_s0"
        test = json.loads((grid_root / name / r["mode"] / "test.json").read_text())["test"]
        assert int(r["collisions"]) == test["collisions"] and int(r["episodes"]) == test["episodes"]
        assert float(r["avg_speed"]) == pytest.approx(test["avg_speed"])
    assert "| SAC-Discrete | easy | 1 |" in (tmp_path / "tables" / "table3.md").read_text()
    table4 = {r["method"] for r in csv.DictReader((tmp_path / "tables" / "table4.csv").open())}
    assert "Safe SACD, optimisation shield, T_n=7, kickstarted by the rule driver" in table4
    assert (tmp_path / "figures" / "curves_by_horizon.png").stat().st_size > 10_000
    comparison = (tmp_path / "tables" / "paper_comparison.md").read_text()
    easy = json.loads((grid_root / "sacd_none_s0" / "easy" / "test.json").read_text())["test"]
    lo, hi = easy["collision_ci95"]
    cell = f"{easy['collisions']}/2 = {easy['collision_rate']:.3f} [{lo:.3f}, {hi:.3f}] / {easy['avg_speed']:.1f}"
    assert f"| SAC-Discrete | {cell} |" in comparison and "0.17 / 25.35" in comparison


def test_grids_hold_three_seeds_of_the_headline_rows():
    runs, _ = GRIDS["paper"]
    names = [r.name for r in runs]
    assert len(names) == len(set(names))
    for prefix in ("sacd_opt_T7", "sacd_heur_T7", "sacd_none"):
        assert {f"{prefix}_s{s}" for s in range(3)} <= set(names)


def test_a_grid_can_run_only_the_runs_under_some_shields(tmp_path, monkeypatch):
    from agents import experiments

    ran = []
    monkeypatch.setattr(experiments, "_worker", lambda run, *a: (ran.append(run.name), (run.name, {}))[1])
    monkeypatch.setattr(experiments, "ProcessPoolExecutor", _InlineExecutor)
    assert experiments.run_grid("paper", str(tmp_path), jobs=1, shields=["none", "heuristic"]) == 0
    runs = GRIDS["paper"][0]
    assert ran == [r.name for r in runs if r.shield == "none"] + [r.name for r in runs if r.shield == "heuristic"]
    recorded = json.loads((tmp_path / "grid_paper.json").read_text())["runs"]
    assert [r["name"] for r in recorded] == [r.name for r in runs]  # the grid itself, not the subset


def test_a_grid_can_run_named_runs_in_the_order_given(tmp_path, monkeypatch):
    from agents import experiments

    ran = []
    monkeypatch.setattr(experiments, "_worker", lambda run, *a: (ran.append(run.name), (run.name, {}))[1])
    monkeypatch.setattr(experiments, "ProcessPoolExecutor", _InlineExecutor)
    order = ["sacd_heur_T7_s1", "sacd_opt_T7_s0"]
    assert experiments.run_grid("paper", str(tmp_path), jobs=1, names=order) == 0
    assert ran == order


class _InlineExecutor:
    """ProcessPoolExecutor's interface, running each job at once in this process."""

    def __init__(self, max_workers):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn, *args):
        from concurrent.futures import Future

        future = Future()
        future.set_result(fn(*args))
        return future


@pytest.mark.parametrize("args, message", [(["nogrid"], "unknown grid"), (["smoke", "--jobs", "0"], "--jobs"),
                                           (["smoke", "--shields", "magic"], "--shields"),
                                           (["smoke", "--runs", "sacd_none_s9"], "no run sacd_none_s9")])
def test_bad_arguments_exit_2(args, message):
    proc = subprocess.run([sys.executable, "-m", "agents.experiments", *args], capture_output=True, text=True)
    assert proc.returncode == 2 and message in proc.stderr and "Traceback" not in proc.stderr


def test_the_grid_runs_through_ray_when_it_is_installed(tmp_path, monkeypatch):
    pytest.importorskip("ray")
    from agents import experiments

    monkeypatch.setitem(experiments.GRIDS, "tiny", ([Run("sacd", "none", 7, 0)], TINY))
    assert experiments.run_grid("tiny", str(tmp_path), use_ray=True) == 0
    assert all((tmp_path / "sacd_none_s0" / mode / "test.json").exists() for mode in ("easy", "medium", "hard"))
