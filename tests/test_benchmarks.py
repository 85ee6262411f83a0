"""The benchmark scripts run and report what they claim, on tiny sizes."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_bench_env_prints_json():
    out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_env.py"), "--states", "9",
                          "--steps", "5", "--json"], capture_output=True, text=True, check=True)
    result = json.loads(out.stdout)
    assert result["observation"]["states"] == 9
    assert result["observation"]["max_abs_diff"] <= 1e-6
    assert set(result["env_steps"]) == {"easy", "medium", "hard"}
    assert all(v["steps_per_s"] > 0 for v in result["env_steps"].values())
    assert result["provenance"]["command"].startswith("python ")
