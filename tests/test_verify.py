"""`shieldopt verify` and the independent re-check of certificates."""

import json
import subprocess
import sys

import numpy as np
import pytest

import shieldopt
from shieldopt import verify as verify_mod
from shieldopt.cli import main
from shieldopt.recheck import RecheckResult, recheck
from shieldopt.shield import Shield

SUMMARY_KEYS = {"episodes", "collisions", "collision_rate", "collision_ci95", "avg_speed", "decisions",
                "interventions", "certified", "violations", "min_margin", "solve_ms_p50", "solve_ms_p99"}


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "shieldopt.cli", *args], capture_output=True, text=True)


def test_verify_json_shape_and_files(tmp_path):
    out = run_cli("verify", "--mode", "easy", "--episodes", "1", "--out", str(tmp_path), "--json")
    assert out.returncode in (0, 1), out.stderr
    summary = json.loads(out.stdout)
    assert {"shield", "horizon", "policy", "seed", "modes", "violations"} <= set(summary)
    assert SUMMARY_KEYS <= set(summary["modes"]["easy"])
    assert out.returncode == (1 if summary["violations"] else 0)
    lines = (tmp_path / "certificates.jsonl").read_text().splitlines()
    assert len(lines) == summary["modes"]["easy"]["decisions"] > 0
    row = json.loads(lines[0])
    assert {"proposed", "executed", "intervened", "certified", "margin", "candidates", "solve_ms", "recheck"} <= set(row)
    assert json.loads((tmp_path / "summary.json").read_text())["modes"]["easy"]["episodes"] == 1


def test_small_sample_has_no_refuted_certificates(tmp_path):
    cfg = verify_mod.VerifyConfig(modes=("easy", "medium", "hard"), episodes=2, seed=7, policy="random",
                                  out=tmp_path)
    summary = verify_mod.run(cfg, progress=False)
    assert sum(m["certified"] for m in summary["modes"].values()) > 100
    assert summary["violations"] == 0


def test_a_violated_certificate_exits_1(tmp_path, monkeypatch):
    monkeypatch.setattr(verify_mod, "recheck", lambda env, cert, margin, tol: RecheckResult(-1.0, 1, True))
    assert main(["verify", "--mode", "easy", "--episodes", "1", "--out", str(tmp_path)]) == 1


@pytest.mark.parametrize("args, fragment", [
    (["--mode", "extreme"], "invalid choice"),
    (["--episodes", "0"], "positive"),
    (["--horizon", "-3"], "positive"),
    (["--policy", "no/such/file.pt"], "no such file"),
    (["--shield", "magic"], "invalid choice"),
    (["--tolerance", "nan"], "tolerance"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, fragment):
    out = run_cli("verify", "--out", str(tmp_path), *args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0] and "Traceback" not in out.stderr


def test_a_corrupt_policy_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "policy.pt"
    bad.write_bytes(b"\x00not a checkpoint")
    out = run_cli("verify", "--policy", str(bad), "--out", str(tmp_path / "o"))
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1


def test_recheck_refutes_an_inflated_claim_and_accepts_an_honest_one():
    env = shieldopt.make_env("hard", seed=3)
    env.reset()
    decision = Shield("optimisation").certify_action(env, 1)
    cert = decision.certificate.to_dict()
    assert cert["certified"]
    honest = recheck(env, cert, 0.5)
    assert not honest.violated
    inflated = dict(cert, margin=honest.min_gap + 5.0)
    assert recheck(env, inflated, 0.5).violated
    assert np.isfinite(honest.min_gap)


def test_unshielded_verify_reports_collisions(tmp_path):
    cfg = verify_mod.VerifyConfig(modes=("hard",), episodes=3, seed=0, shield="none", policy="faster", out=tmp_path)
    m = verify_mod.run(cfg, progress=False)["modes"]["hard"]
    assert m["decisions"] == 0 and m["episodes"] == 3
    assert 0 <= m["collision_ci95"][0] <= m["collision_rate"] <= m["collision_ci95"][1] <= 1


def test_the_default_policy_is_the_shipped_agent(tmp_path, monkeypatch):
    assert verify_mod.VerifyConfig().policy == verify_mod.DEFAULT_POLICY == "safe-sacd"
    assert callable(verify_mod.load_policy("safe-sacd"))  # the checkpoint ships with the package
    monkeypatch.setitem(verify_mod.SHIPPED_POLICIES, "safe-sacd", tmp_path / "gone.pt")
    with pytest.raises(ValueError, match="missing from the installation"):
        verify_mod.load_policy("safe-sacd")


@pytest.mark.parametrize("seed, step", [(1100098, 75), (1100002, 31)])
def test_a_traced_refutation_holds_now(seed, step):
    # Two certificates of the 300-episode re-check (hard mode, random policy), refuted at the
    # session's starting code (762954f) and traced with scripts/trace_decision.py:
    # * 1100098/75 (2.40 m claimed, 0.43 m simulated): the ego's leader may leave once the ego has
    #   turned back (branches), and its unmodelled leader, merging off a queue, creeps (model);
    # * 1100002/31 (7.76 m against 6.79 m): a second change's branch brakes for the merge lane
    #   the car is still leaving.
    from shieldopt.wrapper import ShieldWrapper
    policy = verify_mod.load_policy("random")
    shield = Shield("optimisation", 7)
    checked = []

    def on_decision(env, decision):
        cert = decision.certificate.to_dict()
        if cert["step"] == step:
            checked.append((cert, recheck(env, cert, shield.settings.lateral_margin)))

    env = ShieldWrapper(shieldopt.make_env("hard"), shield, on_decision=on_decision)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    while not checked:
        obs, _, terminated, truncated, _ = env.step(policy(env, rng, obs))
        assert not (terminated or truncated)
    cert, result = checked[0]
    assert cert["certified"] and not result.violated
