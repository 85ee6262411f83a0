"""scripts/refutation_causes.py: a refutation by a driver who broke the declared keeps-clear rule is outside the claim."""

import sys
from pathlib import Path

import numpy as np

import shieldopt
from shieldopt.recheck import recheck
from shieldopt.shield import Shield
from shieldopt.verify import load_policy
from shieldopt.wrapper import ShieldWrapper

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from refutation_causes import classify  # noqa: E402


def test_a_merging_driver_that_changes_lanes_within_the_keeps_clear_gap_is_outside_the_claim():
    # The README's verify with family-safe bounds (docs/shield.md, "Safe entries"): easy 5741515530665531126,
    # Safe SACD, step 41 claims 7.67 m and the re-check finds 4.09 m. A nominal driver slowing towards the
    # merge lane's end changed onto the ego's lane with the ego 0.25 m ahead, bumper to bumper.
    seed, step = 5741515530665531126, 41
    policy = load_policy("safe-sacd")
    shield = Shield("optimisation", 7, drivers="family-safe")
    found = []

    def on_decision(env, decision):
        cert = decision.certificate.to_dict()
        if cert["step"] == step:
            assert recheck(env, cert, shield.settings.lateral_margin).violated
            found.append(classify(env, shield, cert))

    env = ShieldWrapper(shieldopt.make_env("easy"), shield, on_decision=on_decision)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    while not found:
        obs, _, terminated, truncated, _ = env.step(policy(env, rng, obs))
        assert not (terminated or truncated)
    (row,) = found
    assert row["cause"] == "lane_change" and row["outside_claim"] is True
