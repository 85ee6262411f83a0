"""Env workers and the evaluation worker: the same transitions and results in processes as in this one."""

import ast
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")

from agents.sacd import SACD, SACDConfig  # noqa: E402
from agents.workers import EnvSpec, EnvWorkers, Evaluator, run_episodes  # noqa: E402
from shieldopt import seeds  # noqa: E402

AGENTS = Path(__file__).resolve().parents[1] / "agents"


def _roll(processes: bool, steps: int = 60) -> tuple[list, list[int]]:
    envs = EnvWorkers(EnvSpec("easy", "optimisation", 3), 2, seed=4, processes=processes)
    rng = np.random.default_rng(0)
    try:
        out = [envs.reset()]
        for _ in range(steps):
            envs.step_async(rng.integers(5, size=2))
            for st in envs.step_wait():
                out.append((st.obs, st.reward, st.terminated, st.truncated, st.info["shield"]["executed"],
                            st.reset_obs))
        return out, envs.episodes()
    finally:
        envs.close()


@pytest.mark.slow
def test_workers_in_processes_step_exactly_as_in_this_one():
    local, local_episodes = _roll(False)
    remote, remote_episodes = _roll(True)
    assert local_episodes == remote_episodes and sum(local_episodes) > 2  # some episodes ended and reset
    assert np.array_equal(local[0], remote[0])
    for a, b in zip(local[1:], remote[1:]):
        assert np.array_equal(a[0], b[0]) and a[1:5] == b[1:5]
        assert (a[5] is None) == (b[5] is None) and (a[5] is None or np.array_equal(a[5], b[5]))


def test_fewer_actions_than_workers_step_only_the_first():
    envs = EnvWorkers(EnvSpec("easy"), 2, seed=0, processes=False)
    envs.reset()
    envs.step_async([1])
    assert len(envs.step_wait()) == 1
    envs.close()


@pytest.mark.slow
def test_evaluation_in_its_worker_gives_the_inline_result():
    model = SACD(25, 5, SACDConfig(hidden=16))
    payload = {"algo": "sacd", "obs_dim": 25, "n_actions": 5, "config": {"sacd": {"hidden": 16}},
               "model": model.state_dict()}
    eval_seeds = seeds.episode_seeds("eval", "easy", 0, 2)
    results = []
    for background in (False, True):
        evaluator = Evaluator(EnvSpec("easy"), eval_seeds, background=background)
        evaluator.submit(payload, 10, 1)
        evaluator.submit(payload, 20, 2)
        results.append(evaluator.poll(wait=True))
        assert evaluator.pending() == []
        evaluator.close()
    assert [(s, e) for s, e, _ in results[1]] == [(10, 1), (20, 2)]
    assert results[0] == results[1]


def _imports(path: Path) -> set[str]:
    """Modules of `agents` that a file imports, at module level or inside functions."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        else:
            continue
        found |= {n.split(".")[1] for n in names if n.startswith("agents.") and (AGENTS / f"{n.split('.')[1]}.py").exists()}
    return found


def test_test_episodes_shared_out_to_processes_give_the_records_of_one():
    from agents.evaluation import evaluate_stream
    from shieldopt.drivers import rule_based

    spec = EnvSpec("easy", "heuristic", 7)
    one = evaluate_stream(rule_based, spec.make, "test", "easy", 3, seed=5)
    shared = evaluate_stream(rule_based, spec.make, "test", "easy", 3, seed=5, workers=2)
    assert shared == one and [e["seed"] for e in one["per_episode"]] == seeds.episode_seeds("test", "easy", 5, 3)


def test_the_agents_modules_import_no_cycle():
    graph = {p.stem: _imports(p) - {p.stem} for p in AGENTS.glob("*.py")}
    done, visiting = set(), []

    def visit(module):
        assert module not in visiting, f"import cycle: {' -> '.join(visiting + [module])}"
        if module in done:
            return
        visiting.append(module)
        for dep in graph.get(module, ()):
            visit(dep)
        visiting.pop()
        done.add(module)

    for module in graph:
        visit(module)
    assert "train" not in graph["checkpoint"] and "checkpoint" not in graph["policies"]


def test_a_collision_in_training_is_recorded_with_what_replays_it(tmp_path):
    from agents.crashes import main as crashes_main
    from agents.crashes import replay
    from agents.workers import EnvSpec, _Local

    assert _Local(EnvSpec("easy", "heuristic"), 0, 0, 1, 0).record_crashes  # a shielded run's collisions
    spec = EnvSpec("hard")  # unshielded always-FASTER crashes in most hard episodes: a quick collision
    worker = _Local(spec, 0, 0, 1, 0)
    assert not worker.record_crashes
    worker.record_crashes = True
    worker.reset()
    record = None
    for _ in range(2000):
        step = worker.step(3)
        if "crash_replay" in step.info:
            record = step.info["crash_replay"]
            break
    assert record is not None and len(record["actions"]) > 0 and set(record["actions"]) == {3}
    result = replay(spec, record["seed"], record["actions"])
    assert result["crashed"] and result["steps"] == len(record["actions"]) and result["collision"]
    worker.close()
    (tmp_path / "config.json").write_text(json.dumps({"mode": "hard", "shield": "none", "horizon": 7,
                                                       "bounds": "family-clear"}))
    (tmp_path / "crashes.json").write_text(json.dumps([{"step": 1, "episode": 1, **record}]))
    assert crashes_main([str(tmp_path)]) == 0
    with pytest.raises(SystemExit) as bad:
        crashes_main([str(tmp_path / "missing")])
    assert bad.value.code == 2


@pytest.mark.slow
def test_a_shielded_episode_replays_decision_for_decision():
    # crashes.json's promise: seed and proposed actions replay a shielded episode exactly, in a fresh
    # env, even after the worker's shield has solved other episodes' QPs (warm starts) before it.
    from agents.crashes import replay
    from agents.workers import _Local

    spec = EnvSpec("easy", "optimisation", 7)
    worker = _Local(spec, 0, 0, 1, 0)
    worker.reset()
    rng = np.random.default_rng(0)
    executed, actions, seed, episodes = [], [], None, 0
    while episodes < 2:
        if episodes == 1 and seed is None:
            seed = worker.env.current_seed
        action = int(rng.integers(5))
        step = worker.step(action)
        if episodes == 1:
            executed.append(step.info["shield"]["executed"])
            actions.append(action)
        if step.reset_obs is not None:
            episodes += 1
    worker.close()
    result = replay(spec, seed, actions, last=0)
    assert [d["executed"] for d in result["decisions"]] == executed


def test_run_episodes_shows_every_step_to_its_hook():
    """run_episodes' on_step sees each step's action and info: as many calls as the records' lengths."""
    env = EnvSpec("easy").make()
    seen = []
    records = run_episodes(lambda obs: 3, env, [11, 12], on_step=lambda action, info: seen.append((action, info["speed"])))
    env.close()
    assert len(seen) == sum(r["length"] for r in records) > 0
    assert {a for a, _ in seen} == {3}
    assert sum(v for _, v in seen) == pytest.approx(sum(r["speed_sum"] for r in records))


def test_a_rollout_with_a_teacher_records_its_action_in_the_state_the_step_left():
    """Each transition's info["teacher"] is the rule's action in the state before the step (none without one)."""
    from shieldopt import drivers

    envs = EnvWorkers(EnvSpec("hard", "heuristic", 7), 1, seed=3, processes=False)
    local = envs.workers[0]
    try:
        envs.reset()
        for _ in range(40):
            expected = drivers.rule_based(local.env, None, local.obs)
            envs.rollout_async([1], [None], True, "rule")
            (_, step), = envs.rollout_wait()[0]
            assert step.info["teacher"] == expected
        envs.rollout_async([1], [None], True)
        (_, step), = envs.rollout_wait()[0]
        assert "teacher" not in step.info
    finally:
        envs.close()
