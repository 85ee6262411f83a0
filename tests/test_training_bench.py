"""benchmarks/bench_training.py: today's defaults beside the baseline's code, in one run, as JSON."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_bench_training_compares_the_defaults_with_the_baseline():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_training.py"), "--steps", "16",
                          "--only", "sacd_baseline", "sacd", "sacd_eval", "--json"],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    result = json.loads(out.stdout)
    assert set(result["steps_per_s"]) == {"sacd_baseline", "sacd", "sacd_eval"}
    assert all(v > 0 for v in result["steps_per_s"].values()) and all(v > 0 for v in result["cpu_ms_per_step"].values())
    assert result["sacd_speedup"] > 0 and "wait_s_per_evaluation" in result["sacd_eval_cost"]
    assert all(r["steps"] == 16 for runs in result["runs"].values() for r in runs)


def test_a_bad_baseline_ref_is_a_one_line_error():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_training.py"), "--baseline", "no-such-ref",
                          "--steps", "16", "--only", "sacd"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "no-such-ref" in out.stderr and "Traceback" not in out.stderr


@pytest.mark.slow
def test_bench_training_runs_each_configuration_beside_a_reference_checkout():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_training.py"), "--steps", "16",
                          "--only", "sacd", "--reference", str(ROOT), "--json"],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    result = json.loads(out.stdout)
    assert set(result["steps_per_s"]) == {"sacd", "sacd@reference"}
    assert result["sacd_vs_reference"]["steps_per_s_ratio"] > 0 and result["reference"]["commit"]


def test_a_reference_that_is_no_checkout_is_a_one_line_error(tmp_path):
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_training.py"), "--reference", str(tmp_path),
                          "--steps", "16", "--only", "sacd"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 2 and "--reference" in out.stderr and "Traceback" not in out.stderr
