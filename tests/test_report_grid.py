"""The report on fake run folders: floor rows in Table IV, aggregates, curve bands, revisions, bad input."""

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from agents.aggregate import iqm_ci
from agents.evaluation import summarise
from agents.report import main, write_report

MODES = ("easy", "medium", "hard")


def episode(seed, ret, crashed=False, length=10, speed=25.0):
    return {"seed": seed, "return": ret, "length": length, "avg_speed": speed, "speed_sum": speed * length,
            "crashed": crashed, "success": not crashed, "interventions": 1}


def fake_stage(root, name, mode, algo, shield, horizon, seed, returns, git="abc1234", evals=None):
    stage = root / name / mode
    stage.mkdir(parents=True)
    test = summarise([episode(i, r, crashed=r < 0) for i, r in enumerate(returns)])
    (stage / "test.json").write_text(json.dumps({"run": name, "mode": mode, "algo": algo, "shield": shield,
                                                 "horizon": horizon, "seed": seed, "test": test,
                                                 "provenance": {"git": git}}))
    if evals is not None:
        rows = [{"kind": "train", "step": 5, "episode": 1, "episodes": 1, "return": 0, "length": 5,
                 "avg_speed": 20, "collision_rate": 1.0, "success_rate": 0, "interventions": 0}]
        rows += [{"kind": "eval", "step": s, "episode": "", "episodes": 1, "return": v, "length": "",
                  "avg_speed": 20 + v, "collision_rate": 0, "success_rate": 1, "interventions": 0} for s, v in evals]
        with (stage / "metrics.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return test


# Safe SACD (optimisation shield, T_n = 7), three seeds: test returns per (seed, mode) and eval curves.
RETURNS = {0: (10.0, 20.0, 30.0), 1: (12.0, 18.0, 33.0), 2: (50.0, -5.0, 24.0)}
CURVES = {0: [1.0, 2.0, 3.0], 1: [3.0, 4.0, 5.0], 2: [5.0, 6.0, 10.0]}


def make_root(root):
    for seed, per_mode in RETURNS.items():
        for mode, r in zip(MODES, per_mode):
            fake_stage(root, f"sacd_opt_T7_s{seed}", mode, "sacd", "optimisation", 7, seed, [r, r],
                       evals=list(zip((100, 200, 300), CURVES[seed])))
    for shield in ("none", "optimisation"):
        fake_stage(root, f"floor_idle_{shield}", "hard", "idle", shield, 7, None, [40.0, -200.0, 45.0], git="fff0000")
    return root


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """The fake runs and the report written from them, once for the tests that only read it."""
    tmp = tmp_path_factory.mktemp("report")
    root = make_root(tmp / "runs")
    write_report(root, tmp / "out")
    return root, tmp / "out"


@pytest.fixture
def root(tmp_path):
    return make_root(tmp_path / "runs")


def read_csv(path):
    return list(csv.DictReader(path.open()))


def test_floor_rows_go_into_table4_beside_the_learned_rows(report):
    root, out = report
    rows = {(r["method"], r["mode"]): r for r in read_csv(out / "tables" / "table4.csv")}
    floor = rows[("always-IDLE, no shield", "hard")]
    assert (floor["episodes"], floor["collisions"], floor["seeds"], floor["git"]) == ("3", "1", "1", "fff0000")
    assert float(floor["return"]) == pytest.approx((40 - 200 + 45) / 3)
    assert floor["train_episodes"] == "0"
    assert ("always-IDLE, optimisation shield, T_n=7", "hard") in rows
    learned = rows[("Safe SACD, optimisation shield, T_n=7", "easy")]
    assert (learned["seeds"], learned["episodes"], learned["git"]) == ("3", "6", "abc1234")
    md = (out / "tables" / "table4.md").read_text()
    assert "| always-IDLE, no shield | hard | 1 | 1/3 = 0.333" in md
    assert "Runs at git revision(s): abc1234, fff0000." in md
    assert f"--root {root}" in md


def test_aggregate_is_the_iqm_of_the_seed_scores_with_a_stratified_interval(report):
    agg = {(r["method"], r["metric"]): r for r in read_csv(report[1] / "tables" / "aggregate.csv")}
    r = agg[("Safe SACD, optimisation shield, T_n=7", "return")]
    scores = sorted(v for per_mode in RETURNS.values() for v in per_mode)  # 9 scores: cut 2 each end
    assert float(r["iqm"]) == pytest.approx(np.mean(scores[2:7]))
    by_mode = [[RETURNS[s][m] for s in RETURNS] for m in range(3)]
    assert (float(r["ci_lo"]), float(r["ci_hi"])) == pytest.approx(iqm_ci(by_mode)[1:])
    assert float(r["ci_lo"]) < float(r["iqm"]) < float(r["ci_hi"])
    assert (r["scores"], r["modes"]) == ("9", "3")
    floor = agg[("always-IDLE, no shield", "return")]
    assert float(floor["iqm"]) == float(floor["ci_lo"]) == float(floor["ci_hi"]) == pytest.approx(-115 / 3)


def test_curves_are_the_mean_over_seeds_with_a_t_band(report):
    points = [p for p in read_csv(report[1] / "figures" / "curves_by_method.csv")
              if p["metric"] == "return" and p["mode"] == "hard"]
    assert [int(p["step"]) for p in points] == [100, 200, 300]
    last = points[-1]  # seeds at 3, 5, 10: mean 6, sd √13, half-width 4.303·√13/√3
    assert float(last["mean"]) == pytest.approx(6.0)
    assert float(last["hi"]) - 6.0 == pytest.approx(4.303 * np.sqrt(13) / np.sqrt(3))
    assert last["seeds"] == "3"
    assert (report[1] / "figures" / "curves_by_method.png").stat().st_size > 10_000


@pytest.mark.parametrize("damage, message", [
    (lambda root: (root / "sacd_opt_T7_s1" / "hard" / "test.json").write_text("{truncated"), "unreadable"),
    (lambda root: (root / "sacd_opt_T7_s1" / "hard" / "test.json").write_text('{"algo": "sacd"}'), "not a test.json"),
    (lambda root: (root / "sacd_opt_T7_s1" / "hard" / "metrics.csv").write_bytes(b"\x00kind\n\x00"), "unreadable"),
])
def test_bad_run_folders_are_one_line_errors(root, tmp_path, capsys, damage, message):
    damage(root)
    assert main(["--root", str(root), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1


def test_a_missing_or_empty_runs_folder_is_a_one_line_error(tmp_path, capsys):
    assert main(["--root", str(tmp_path / "nothing"), "--out", str(tmp_path / "out")]) == 2
    assert "no runs folder" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["--root", str(tmp_path / "empty"), "--out", str(tmp_path / "out")]) == 2
    assert "no finished stage" in capsys.readouterr().err


def test_plot_curves_draws_one_band_per_method_from_run_folders(report, tmp_path, monkeypatch, capsys):
    root, _ = report
    for seed in RETURNS:  # the fake stages have no config.json: write what agents.train would
        (root / f"sacd_opt_T7_s{seed}" / "hard" / "config.json").write_text(json.dumps(
            {"algo": "sacd", "shield": "optimisation", "horizon": 7, "mode": "hard", "seed": seed}))
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[1] / "scripts"))
    import plot_curves

    out = tmp_path / "curves.png"
    assert plot_curves.main([str(root / f"sacd_opt_T7_s{s}" / "hard") for s in RETURNS] + ["--out", str(out)]) == 0
    assert out.stat().st_size > 10_000
    assert plot_curves.main([str(root / "floor_idle_none" / "hard"), "--out", str(out)]) == 2  # no config.json
    assert "unreadable" in capsys.readouterr().err


def test_learners_are_set_against_the_floors_under_the_same_shield_episode_by_episode(report):
    """Seeds are averaged per test episode, then paired with the floor's return on that episode."""
    _, out = report
    rows = {(r["method"], r["mode"]): r for r in read_csv(out / "tables" / "vs_floors.csv")}
    hard = rows[("Safe SACD, optimisation shield, T_n=7", "hard")]
    mean_over_seeds = np.mean([per_mode[2] for per_mode in RETURNS.values()])  # 29, on test episodes 0 and 1
    assert float(hard["return"]) == pytest.approx(mean_over_seeds) and hard["seeds"] == "3"
    diffs = [mean_over_seeds - 40.0, mean_over_seeds + 200.0]  # the floor's episodes 0 and 1 (its 2 is unshared)
    assert float(hard["minus_idle"]) == pytest.approx(np.mean(diffs))
    assert min(diffs) <= float(hard["minus_idle_lo"]) <= float(hard["minus_idle_hi"]) <= max(diffs)
    assert hard["minus_rule"] == ""  # no rule-based floor under this shield in these runs
    assert ("Safe SACD, optimisation shield, T_n=7", "easy") in rows  # a mode without floors keeps its row
    md = (out / "tables" / "vs_floors.md").read_text()
    assert "| Safe SACD, optimisation shield, T_n=7 | hard | 3 | 29.0 | +109.0 [" in md and "| – |" in md
