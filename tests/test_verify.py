"""`shieldopt verify` and the independent re-check of certificates."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium
import numpy as np
import pytest

import shieldopt
from shieldopt import verify as verify_mod
from shieldopt.cli import main
from shieldopt.policy import MLPPolicy
from shieldopt.recheck import RecheckResult, recheck
from shieldopt.shield import Shield

SUMMARY_KEYS = {"episodes", "collisions", "collision_rate", "collision_ci95", "avg_speed", "decisions",
                "interventions", "certified", "violations", "min_margin", "solve_ms_p50", "solve_ms_p99",
                "outcomes", "backups", "dead_ends", "dead_end_causes", "step_limit_episodes",
                "step_limit_episodes_after_hdv_crashes", "collision_lane_changers"}


def one_error_line(capsys) -> str:
    """The single stderr line of a failed command (and no traceback)."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_verify_json_shape_and_files(tmp_path, capsys):
    code = main(["verify", "--mode", "easy", "--episodes", "1", "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert {"shield", "horizon", "policy", "seed", "modes", "violations"} <= set(summary)
    assert SUMMARY_KEYS <= set(summary["modes"]["easy"])
    assert code == (1 if summary["violations"] else 0)
    lines = (tmp_path / "certificates.jsonl").read_text().splitlines()
    assert len(lines) == summary["modes"]["easy"]["decisions"] > 0
    row = json.loads(lines[0])
    assert {"proposed", "executed", "intervened", "certified", "margin", "candidates", "solve_ms", "recheck"} <= set(row)
    easy = json.loads((tmp_path / "summary.json").read_text())["modes"]["easy"]
    assert easy["episodes"] == 1
    assert easy["seed_stream"]["purpose"] == "verify" and easy["seed_stream"]["first"] == easy["episode_seeds"][0]


@pytest.mark.slow  # runs git
def test_the_default_output_is_git_ignored():
    root = Path(__file__).resolve().parents[1]
    assert verify_mod.VerifyConfig().out == verify_mod.DEFAULT_OUT
    probe = verify_mod.DEFAULT_OUT / "summary.json"
    out = subprocess.run(["git", "check-ignore", "-q", str(probe)], cwd=root)
    if out.returncode == 128:
        pytest.skip("not a git checkout")
    assert out.returncode == 0, f"{probe} is not git-ignored"


@pytest.mark.slow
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
    (["--drivers", "aggressive"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, args, fragment):
    assert main(["verify", "--out", str(tmp_path), *args]) == 2
    assert fragment in one_error_line(capsys)


@pytest.mark.parametrize("name, data", [("policy.pt", b"\x00not a checkpoint"), ("policy.npz", b"PK\x03\x04junk")])
def test_a_corrupt_policy_file_is_one_line_and_exit_2(tmp_path, capsys, name, data):
    bad = tmp_path / name
    bad.write_bytes(data)
    assert main(["verify", "--mode", "easy", "--episodes", "1", "--policy", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert str(bad) in one_error_line(capsys)


class _NaNAfter(gymnasium.Wrapper):
    """An env whose observations turn NaN after a few steps, as a broken one's would."""

    def __init__(self, env, after: int = 2) -> None:
        super().__init__(env)
        self.after, self.n = after, 0

    def step(self, action):
        obs, *rest = self.env.step(action)
        self.n += 1
        return (obs * np.nan if self.n >= self.after else obs), *rest


@pytest.mark.parametrize("policy", ["safe-sacd", "idle"])
def test_a_nan_observation_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch, policy):
    monkeypatch.setattr(verify_mod, "make_env", lambda mode, **kw: _NaNAfter(shieldopt.make_env(mode, **kw)))
    assert main(["verify", "--mode", "easy", "--episodes", "1", "--policy", policy, "--out", str(tmp_path)]) == 2
    assert "NaN" in one_error_line(capsys)


def test_verify_episodes_are_their_own_seed_stream():
    from shieldopt import seeds

    others = {s for purpose in ("train", "eval", "test") for mode in seeds.MODES for base in range(10)
              for s in seeds.episode_seeds(purpose, mode, base, 2000)}
    mine = [s for mode in seeds.MODES for base in range(10) for s in verify_mod.episode_seeds(base, mode, 200)]
    assert len(set(mine)) == len(mine) and not others & set(mine)


def test_recheck_refutes_an_inflated_claim_and_accepts_an_honest_one():
    env = shieldopt.make_env("hard", seed=3)
    env.reset()
    decision = Shield("optimisation", drivers="nominal").certify_action(env, 1)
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
    assert m["collisions"] > 0  # always FASTER, unshielded, in hard traffic
    assert 0 <= m["collision_ci95"][0] <= m["collision_rate"] <= m["collision_ci95"][1] <= 1


def test_the_default_policy_is_the_shipped_agent(tmp_path, monkeypatch):
    assert verify_mod.VerifyConfig().policy == verify_mod.DEFAULT_POLICY == "safe-sacd"
    policy = verify_mod.load_policy("safe-sacd")  # the weights ship with the package
    assert isinstance(policy, MLPPolicy) and (policy.obs_dim, policy.n_actions) == (25, 5)
    monkeypatch.setitem(verify_mod.SHIPPED_POLICIES, "safe-sacd", tmp_path / "gone.npz")
    with pytest.raises(ValueError, match="missing from the installation"):
        verify_mod.load_policy("safe-sacd")


def test_the_default_policy_runs_without_torch(tmp_path, monkeypatch):
    # None in sys.modules makes any import of the name fail, as in an environment without it.
    for name in ("torch", "agents", "agents.checkpoint", "agents.sacd"):
        monkeypatch.setitem(sys.modules, name, None)
    cfg = verify_mod.VerifyConfig(modes=("easy",), episodes=1, out=tmp_path, recheck=False)
    summary = verify_mod.run(cfg, progress=False)
    assert summary["policy"] == "safe-sacd" and summary["modes"]["easy"]["decisions"] > 0


def test_a_training_checkpoint_without_torch_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    for name in ("torch", "agents", "agents.checkpoint"):
        monkeypatch.setitem(sys.modules, name, None)
    ckpt = tmp_path / "model.pt"
    ckpt.write_bytes(b"any")
    assert main(["verify", "--policy", str(ckpt), "--out", str(tmp_path / "o")]) == 2
    assert "agents extra" in one_error_line(capsys)


@pytest.mark.slow
def test_the_console_command_gives_one_line_errors(tmp_path):
    out = subprocess.run([sys.executable, "-m", "shieldopt.cli", "verify", "--mode", "extreme"],
                         capture_output=True, text=True)
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1 and "Traceback" not in out.stderr


@pytest.mark.parametrize("seed, step", [(1100098, 75), (1100002, 31)])
def test_a_traced_refutation_holds_now(seed, step):
    # Two certificates of a random-policy re-check that were once refuted (scripts/trace_decision.py
    # traces one): the replayed decision must be certified and its re-check must hold.
    shield = Shield("optimisation", 7, drivers="nominal")
    cert, result = verify_mod.replay_decision(
        "hard", seed, step, shield, verify_mod.load_policy("random"),
        lambda env, cert: (cert, recheck(env, cert, shield.settings.lateral_margin)))
    assert cert["certified"] and not result.violated


def test_outcome_counts_count_backups_and_dead_ends_by_cause():
    rows = [{"outcome": "certified"}, {"outcome": "backup"}, {"outcome": "backup"},
            {"outcome": "dead_end", "dead_end": {"cause": "neighbour_error"}},
            {"outcome": "dead_end", "dead_end": {"cause": "neighbour_error"}},
            {"outcome": "dead_end", "dead_end": {"cause": "bad_state"}}, {"outcome": "uncertified"}]
    counts = verify_mod.outcome_counts(rows)
    assert counts["backups"] == 2 and counts["dead_ends"] == 3
    assert counts["dead_end_causes"] == {"neighbour_error": 2, "bad_state": 1}
    assert counts["outcomes"] == {"certified": 1, "backup": 2, "dead_end": 3, "uncertified": 1}


def test_verify_drives_among_the_family_when_asked(tmp_path, capsys, monkeypatch):
    made = []

    def recording_make_env(mode, **config):
        env = shieldopt.make_env(mode, **config)
        made.append(env)
        return env

    monkeypatch.setattr(verify_mod, "make_env", recording_make_env)
    code = main(["verify", "--mode", "easy", "--episodes", "1", "--policy", "idle", "--drivers", "family",
                 "--out", str(tmp_path), "--json"])
    summary = json.loads(capsys.readouterr().out)
    assert code in (0, 1) and summary["drivers"] == "family"
    hdvs = made[0].unwrapped.road.vehicles[1:]
    assert hdvs and all("TIME_WANTED" in vars(v) for v in hdvs)  # each HDV drew its own parameters


@pytest.mark.parametrize("step", [20, pytest.param(23, marks=pytest.mark.xfail(
    strict=True, reason="issue 17: the safe-entry refusal is judged world by world"))])
def test_a_family_safe_drivers_refutation_holds(step):
    # Hard 846418117432031291, always-IDLE, family-safe drivers: a car ahead on the next lane changed onto
    # the ego's lane mid-horizon, where the lower world's roll-out (the car slower and nearer) still held
    # the change back by the safe-entry rule and the upper world let it start sooner, further ahead: claimed
    # 29.4 and 28.2 m, re-checked 26.5 and 23.8 m. Refusing only in the world where a refusal holds for
    # every driver between the worlds makes these hold, at several times the dead ends (issue 17's note).
    # Step 20 holds since the two-lane crossing (below) is modelled: a merge-lane car's crossing binds its margin
    # at 22.95 m. The world-by-world refusal itself is unchanged, and step 23 is still refuted.
    shield = Shield("optimisation", 7)
    cert, result = verify_mod.replay_decision(
        "hard", 846418117432031291, step, shield, verify_mod.load_policy("idle"),
        lambda env, cert: (cert, recheck(env, cert, shield.settings.lateral_margin)), drivers="family-safe")
    assert cert["certified"] and not result.violated


def test_an_unmodelled_car_still_merging_is_no_leader_in_the_upper_world():
    # Hard 4622274347131956968, Safe SACD, family-safe drivers, step 56: the binding car (model slot 0) follows
    # 19.6 m behind the ego on the next lane; in front of it a nearly stopped car merges off the merge lane,
    # which highway-env counts as its leader only from simulation step 15, once it is on the lane. Both worlds
    # made it a leader from the start and braked the follower at 6 m/s²: claimed 14.6 m, re-checked 11.8 m.
    shield = Shield("optimisation", 7)

    def check(env, cert):
        snap = shield.predictor.snapshot(env)
        (pred,) = shield.predictor.predict(snap, [cert["executed"]], np.asarray(cert["correction"], float)[:, None])
        (lo, up), *_ = shield._versions(pred)
        return cert, recheck(env, cert, shield.settings.lateral_margin), lo.gaps[0, -1], up.gaps[0, -1]

    cert, result, gap_lo, gap_up = verify_mod.replay_decision(
        "hard", 4622274347131956968, 56, shield, verify_mod.load_policy("safe-sacd"), check, drivers="family-safe")
    assert gap_up < gap_lo - 3.0  # the upper world's follower no longer brakes for the merging car
    assert cert["certified"] and not result.violated


def test_a_merge_lane_car_may_cross_two_lanes_in_one_horizon():
    # A merge-lane car's MOBIL fires again as soon as it counts as on the middle lane, so it can go on onto
    # the ego's lane within the horizon (hard 3234874812794419118 and 8640320926743586487 under the patches of
    # results/shield/experiments/issue17_world_refusal). The first cut-in version makes both changes.
    shield = Shield("optimisation", 7)
    cert = verify_mod.replay_decision("hard", 846418117432031291, 20, shield, verify_mod.load_policy("idle"),
                                      lambda env, cert: cert, drivers="family-safe")
    onward = [c for v in cert["branches"]["cut_ins"] if v["version"] == "first" for c in v["changes"]
              if c["rule"] == "cut_in_then_on"]
    assert onward
    assert all(c["from_lane"][2] == 1 and c["lane"][2] == 0 for c in onward)  # on from the middle lane


def test_a_merge_lane_car_whose_abort_is_undone_may_go_on_onto_the_ego_lane():
    # Hard 3379014224970656694, step 77, nominal drivers, idle: a merge-lane car 13 m behind the ego is
    # changing onto the middle lane; the main roll-out has the abort rule undo it and the branch had it go
    # on only that far. On the road it went on, then onto the ego's lane: claimed 30 m, re-checked 16.8 m.
    shield = Shield("optimisation", 7)

    def check(env, cert):
        return cert, recheck(env, cert, shield.settings.lateral_margin)

    cert, result = verify_mod.replay_decision("hard", 3379014224970656694, 77, shield, verify_mod.load_policy("idle"),
                                              check, drivers="nominal")
    onward = [c for v in cert["branches"]["cut_ins"] for c in v["changes"] if c["rule"] == "abort_undone_then_on"]
    assert onward and all(c["from_lane"][2] == 1 and c["lane"][2] == 0 for c in onward)
    assert cert["certified"] and not result.violated
