"""The benchmark scripts run and report what they claim, on tiny sizes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # every test runs a benchmark script in a subprocess

ROOT = Path(__file__).resolve().parents[1]


def test_bench_env_prints_json():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_env.py"), "--states", "9",
                          "--steps", "5", "--sim-steps", "6", "--json"], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    for sim in result["simulation"].values():  # both paths, same states, the same episodes
        assert sim["steps"] == 6 and sim["fast_step_ms_p50"] > 0 and sim["stock_step_ms_p50"] > 0
        assert sim["max_abs_state_diff"] <= 1e-9 and sim["steps_with_different_flags"] == 0
    assert result["observation"]["states"] == 9
    assert result["observation"]["max_abs_diff"] <= 1e-6
    assert set(result["env_steps"]) == {"easy", "medium", "hard"}
    assert all(v["steps_per_s"] > 0 for v in result["env_steps"].values())
    assert result["provenance"]["command"].startswith("python ")


def test_bench_shield_prints_json():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_shield.py"), "--states", "4",
                          "--steps", "6", "--json"], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    assert set(result["latency"]) == {"shielded_states", "unshielded_states"}
    for latency in result["latency"].values():
        assert set(latency) == {f"{k}_T{h}" for k in ("heuristic", "optimisation") for h in (3, 7, 9)}
        assert all(r["decision_ms_p50"] > 0 for r in latency.values())
        for r in latency.values():  # every decision falls in exactly one path
            assert sum(b["decisions"] for b in r["by_path"].values()) == 4
            assert set(r["by_path"]) <= {"nominal", "proposed_corrected", "other_action", "uncertified"}
    assert result["step_cost_T7"]["optimisation"]["ratio_p50"] > 0


def test_bench_shield_compares_with_a_reference_checkout():
    # This checkout against itself: every configuration, and the same decisions in both.
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_shield.py"), "--reference", str(ROOT),
                          "--states", "4", "--chunk", "3", "--json"], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    assert len(result["latency"]) == 12 and result["reference"]["path"] == str(ROOT.resolve())
    for r in result["latency"].values():
        assert r["current_ms_p50"] > 0 and r["reference_ms_p50"] > 0 and r["ratio_p50"] > 0
        assert r["with_dict_ratio_p50"] > 0 and r["paths_differ"] == 0


def test_bench_model_prints_json():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_model.py"), "--states", "4", "--json"],
                         capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    for k in ("columns_1", "columns_10"):
        assert result["rollout"][k]["compiled_ms"] > 0 and result["rollout"][k]["vm_ms"] > 0
        assert result["rollout"][k]["compiled_one_change_ms"] > 0
    assert result["snapshot_ms_p50"] > 0


def test_bench_sacd_update_prints_json():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_sacd_update.py"), "--batch-sizes", "8,16",
                          "--repeats", "12", "--json"], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    assert set(result["batch_sizes"]) == {"8", "16"} and result["obs_dim"] > 0
    for r in result["batch_sizes"].values():
        assert 0 < r["update_ms_p50"] <= r["update_ms_p90"]
        assert r["ms_per_env_step_at_default_interval"] == pytest.approx(
            r["update_ms_p50"] * result["gradient_steps"] / result["update_every"])
    bad = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_sacd_update.py"), "--batch-sizes", "x"],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
