"""scripts/trace_decision.py: it prints every roll-out a certificate was judged on, in both worlds."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import trace_decision  # noqa: E402


def test_the_trace_shows_each_version_in_both_worlds(capsys):
    # The traced refutation of results/shield/experiments/issue17_world_refusal (hard 4622274347131956968,
    # step 56): the binding follower's upper world is the one that tells it apart, so it must be printed.
    code = trace_decision.main(["--mode", "hard", "--seed", "4622274347131956968", "--step", "56",
                                "--policy", "safe-sacd", "--drivers", "family-safe"])
    out = capsys.readouterr().out
    assert code == 0 and out.startswith("certificate: ")
    header = next(line for line in out.splitlines() if line.strip().startswith("step"))
    assert all(name in header for name in ("main lo", "main up", "first lo", "first up"))


def test_a_trace_of_nominal_bounds_has_one_world(capsys):
    code = trace_decision.main(["--mode", "easy", "--seed", "5741515530665531126", "--step", "3",
                                "--policy", "idle", "--bounds", "nominal"])
    header = next(line for line in capsys.readouterr().out.splitlines() if line.strip().startswith("step"))
    assert code == 0 and "main" in header and " lo" not in header and " up" not in header
