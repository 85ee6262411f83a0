"""Issue 20's grid: its listing, the evaluation points per stage, the budget guard and resuming a stage."""

import csv
import json
import pytest

pytest.importorskip("torch")

from agents import experiments  # noqa: E402
from agents.experiments import GRIDS, Budget, Run, main, run_chain, stage_status  # noqa: E402
from agents import train as agents_train  # noqa: E402
from agents.train import TrainConfig  # noqa: E402


def test_issue20_grid_has_the_headline_seeds_the_budget_and_20_points_per_stage():
    runs, budget = GRIDS["issue20"]
    names = [r.name for r in runs]
    assert len(names) == len(set(names)) == 9 + 4 + 3 + 3
    for prefix in ("sacd_opt_T7", "sacd_heur_T7", "sacd_none", "sacd_opt_T7_ks"):
        assert {n for n in names if n.startswith(prefix + "_s")} == {f"{prefix}_s{s}" for s in range(3)}
    assert {"sacd_opt_T3_s0", "sacd_heur_T3_s0", "sacd_opt_T9_s0", "sacd_heur_T9_s0",
            "ppo_none_s0", "a2c_none_s0", "acktr_none_s0"} <= set(names)
    for mode in ("easy", "medium", "hard"):
        steps = getattr(budget, mode)
        assert steps >= 100_000
        every = budget.eval_every_steps(mode)
        assert steps // every >= 20  # periodic evaluations at every, 2·every, ... and the final one at `steps`
    assert budget.test_episodes >= 300
    assert {r.teacher for r in runs if "_ks_" in r.name} == {"rule"} and all(not r.teacher for r in runs if "_ks_" not in r.name)
    assert experiments.default_root("issue20") != experiments.default_root("paper")


@pytest.mark.parametrize("steps, points", [(100_000, 25), (310, 20), (100, 30), (7, 20)])
def test_eval_every_steps_gives_at_least_the_points_asked_for(steps, points):
    every = Budget(easy=steps, eval_points=points).eval_every_steps("easy")
    periodic = len(range(every, steps, every))  # TrainConfig.evaluation_due: multiples of `every` below `steps`
    assert periodic + 1 >= min(points, steps)
    assert Budget(easy=steps).eval_every_steps("easy") == 0  # eval_points 0: every 50 episodes, as before


def test_evaluation_due_by_steps_or_by_episodes():
    by_steps = TrainConfig(steps=100, eval_every_steps=25)
    assert [s for s in range(1, 101) if by_steps.evaluation_due(s, 0, False)] == [25, 50, 75]  # 100: the final one
    by_episodes = TrainConfig(steps=100, eval_every_episodes=2)
    assert [e for e in range(1, 7) if by_episodes.evaluation_due(10, e, True)] == [2, 4, 6]
    assert not by_episodes.evaluation_due(10, 2, False)
    with pytest.raises(ValueError, match="eval-every-steps"):
        TrainConfig(eval_every_steps=-1)


def test_listing_prints_every_run_and_its_stages(tmp_path, capsys):
    runs, _ = GRIDS["issue20"]
    assert main(["issue20", "--list", "--root", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "budget" in lines[0] and "'eval_points': 25" in lines[0]
    assert [line.split()[0] for line in lines[1:]] == [r.name for r in runs]
    assert all(line.endswith("easy: to do  medium: to do  hard: to do") for line in lines[1:])


TINY = Budget(easy=120, medium=40, hard=40, eval_episodes=1, test_episodes=1, checkpoint_every=60, eval_points=3)


class Killed(Exception):
    pass


@pytest.mark.slow  # three curriculum stages, each with its evaluation process: about 30 s
def test_an_interrupted_stage_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    """A stage killed just after its checkpoint at step 60 goes on from there, then the chain runs to its end."""
    run = Run("sacd", "none", 7, 0)
    easy = tmp_path / run.name / "easy"
    save = agents_train.Run.save

    def save_then_die(self, extra):
        save(self, extra)
        raise Killed

    monkeypatch.setattr(agents_train.Run, "save", save_then_die)
    with pytest.raises(Killed):
        run_chain(run, TINY, str(tmp_path))
    monkeypatch.setattr(agents_train.Run, "save", save)
    assert not (easy / "model.pt").exists()
    assert stage_status(run, TINY, str(tmp_path)) == {"easy": "started", "medium": "to do", "hard": "to do"}
    assert run_chain(run, TINY, str(tmp_path)) == {"easy": "done", "medium": "done", "hard": "done"}
    config = json.loads((easy / "config.json").read_text())
    assert config["resumed_at_step"] == 60 and config["steps"] == 120
    evals = [int(r["step"]) for r in csv.DictReader((easy / "metrics.csv").open()) if r["kind"] == "eval"]
    assert evals == [40, 80, 120]  # one at 40 before the kill, 80 after it, and the final one
    assert stage_status(run, TINY, str(tmp_path)) == {m: "done" for m in ("easy", "medium", "hard")}
    # A finished stage of another budget stops the grid before it starts, with one line.
    with pytest.raises(experiments.GridError, match="another budget"):
        stage_status(run, Budget(), str(tmp_path))


@pytest.mark.parametrize("content, message", [("{not json", "unreadable"), ('{"budget": {"easy": 1}}', "another budget")])
def test_a_broken_or_stale_stage_is_a_one_line_error(tmp_path, content, message, capsys):
    stage = tmp_path / "sacd_opt_T3_s0" / "easy"
    stage.mkdir(parents=True)
    (stage / "test.json").write_text(content)
    for args in (["smoke", "--root", str(tmp_path)], ["smoke", "--list", "--root", str(tmp_path)]):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "grid_smoke.json").exists()  # stopped before anything ran
