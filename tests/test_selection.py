"""The shipped-agent rule: the right run on fake data, validation seeds only, never a test seed or test.json."""

import json
import sys
from dataclasses import asdict
from pathlib import Path

import pytest

pytest.importorskip("torch")

import shieldopt.seeds  # noqa: E402

from agents import evaluation, selection  # noqa: E402
from agents.evaluation import EVAL_SEED  # noqa: E402
from agents.selection import RULE, choose, main, select  # noqa: E402

MODES = ("easy", "medium", "hard")


def results(**runs):
    return {name: {"collisions": c, "return": r} for name, (c, r) in runs.items()}


@pytest.mark.parametrize("runs, pick", [
    (results(s0=(0, 5.0), s1=(0, 9.0), s2=(2, 50.0)), "s1"),  # the best return collided: not picked
    (results(s0=(2, 10.0), s1=(1, -5.0), s2=(1, 3.0)), "s2"),  # all collided: fewest, then return
    (results(s1=(0, 5.0), s0=(0, 5.0)), "s0"),  # a tie goes to the lowest name
    (results(s0=(3, 100.0)), "s0"),
])
def test_the_rule_picks_the_collision_free_run_with_the_best_validation_return(runs, pick):
    assert choose(runs) == pick


# Fake grid: (validation collisions, validation return per episode) of each run's final policy.
FAKE = {"sacd_opt_T7_s0": (0, 4.0), "sacd_opt_T7_s1": (0, 7.0), "sacd_opt_T7_s2": (1, 30.0),
        "sacd_heur_T7_s0": (0, 99.0)}  # not a candidate: heuristic shield


def fake_runs(root: Path) -> None:
    for run, (collisions, ret) in FAKE.items():
        stage = root / run / "hard"
        stage.mkdir(parents=True)
        shield = "heuristic" if "heur" in run else "optimisation"
        (stage / "config.json").write_text(json.dumps({"algo": "sacd", "shield": shield, "horizon": 7, "mode": "hard"}))
        (stage / "model.pt").write_bytes(run.encode())
        (stage / "test.json").write_text("{not json: reading it fails the test")
    started = root / "sacd_opt_T7_s3" / "hard"  # a run whose last stage has not finished: no model.pt
    started.mkdir(parents=True)
    (started / "config.json").write_text(json.dumps({"algo": "sacd", "shield": "optimisation", "horizon": 7}))


@pytest.fixture
def fake_validation(monkeypatch):
    """Validation without envs or models: each 'policy' names its run, episodes come from FAKE."""
    calls = []
    real_stream = shieldopt.seeds.stream

    def stream(purpose, mode, seed):
        assert purpose != "test", "the selection touched a test seed stream"
        return real_stream(purpose, mode, seed)

    class Env:
        def close(self):
            pass

    def run_episodes(act, env, seeds):
        run = act(None)
        collisions, ret = FAKE[run]
        calls.append((run, list(seeds)))
        return [{"seed": s, "return": ret, "length": 10, "avg_speed": 20.0, "speed_sum": 200.0,
                 "crashed": i < collisions, "success": i >= collisions, "interventions": 0}
                for i, s in enumerate(seeds)]

    monkeypatch.setattr(shieldopt.seeds, "stream", stream)
    monkeypatch.setattr(evaluation, "run_episodes", run_episodes)
    monkeypatch.setattr(selection.checkpoint, "load_policy", lambda path: lambda env, rng, obs: Path(path).parent.parent.name)
    monkeypatch.setattr(selection, "EnvSpec", lambda mode, shield, horizon: type("Spec", (), {"make": Env})())
    return calls


def test_select_applies_the_rule_on_validation_seeds_only(tmp_path, fake_validation):
    fake_runs(tmp_path)
    stage, record = select(tmp_path, episodes=3)
    assert stage == tmp_path / "sacd_opt_T7_s1" / "hard"  # s2 has the best return but a collision; heur is no candidate
    assert set(record["candidates"]) == {"sacd_opt_T7_s0", "sacd_opt_T7_s1", "sacd_opt_T7_s2"}
    assert record["rule"] == RULE
    assert json.loads((tmp_path / "selection.json").read_text())["pick"] == "sacd_opt_T7_s1"
    validation = {mode: shieldopt.seeds.episode_seeds("eval", mode, EVAL_SEED, 3) for mode in MODES}
    assert len(fake_validation) == 3 * 3
    assert [seeds for _, seeds in fake_validation] == [validation[m] for _ in range(3) for m in MODES]
    saved = json.loads((tmp_path / "sacd_opt_T7_s2" / "hard" / "validation.json").read_text())
    assert (saved["collisions"], saved["return"], saved["episodes"]) == (3, 30.0, 3)  # 1 per mode
    assert saved["modes"]["hard"]["seed_stream"]["purpose"] == "eval"


def test_validation_is_reused_until_the_model_or_the_episode_count_changes(tmp_path, fake_validation):
    fake_runs(tmp_path)
    select(tmp_path, episodes=2)
    assert len(fake_validation) == 9
    select(tmp_path, episodes=2)
    assert len(fake_validation) == 9  # all cached
    (tmp_path / "sacd_opt_T7_s0" / "hard" / "model.pt").write_bytes(b"retrained")
    select(tmp_path, episodes=2)
    assert [run for run, _ in fake_validation[9:]] == ["sacd_opt_T7_s0"] * 3
    select(tmp_path, episodes=4)
    assert len(fake_validation) == 12 + 9


@pytest.mark.parametrize("setup, message", [
    (lambda root: None, "no runs folder"),
    (lambda root: root.mkdir(), "no finished Safe SACD"),
    (lambda root: (fake_runs(root), (root / "sacd_opt_T7_s1" / "hard" / "config.json").write_text("{")), "unreadable"),
])
def test_bad_runs_folders_are_one_line_errors(tmp_path, capsys, setup, message):
    root = tmp_path / "runs"
    setup(root)
    assert main(["--root", str(root), "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow  # real validation episodes under the optimisation shield and an export: about 7 s
def test_ship_default_policy_validates_a_real_model_and_exports_it(tmp_path, monkeypatch):
    import torch

    from agents import checkpoint
    from agents.sacd import SACD, SACDConfig

    torch.manual_seed(0)
    model = SACD(25, 5, SACDConfig())
    stage = tmp_path / "runs" / "sacd_opt_T7_s0" / "hard"
    stage.mkdir(parents=True)
    (stage / "config.json").write_text(json.dumps({"algo": "sacd", "shield": "optimisation", "horizon": 7}))
    checkpoint.save(stage / "model.pt", {"algo": "sacd", "obs_dim": 25, "n_actions": 5,
                                         "config": {"sacd": asdict(SACDConfig())}, "model": model.state_dict()})
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    sys.modules.pop("ship_default_policy", None)
    import ship_default_policy

    out = tmp_path / "shipped.npz"
    assert ship_default_policy.main(["--root", str(tmp_path / "runs"), "--episodes", "1", "--out", str(out),
                                     "--check", "50"]) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["source"] == str(stage / "model.pt") and meta["rule"] == RULE
    assert meta["weights"]["checked_observations"] == 50 and out.stat().st_size > 0
    validation = json.loads((stage / "validation.json").read_text())
    assert {m: v["seed_stream"]["purpose"] for m, v in validation["modes"].items()} == {m: "eval" for m in MODES}
