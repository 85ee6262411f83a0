"""scripts/refutation_causes.py: a refutation by a driver who broke the declared keeps-clear rule is outside the claim."""

import sys
from pathlib import Path

from shieldopt.recheck import recheck
from shieldopt.shield import Shield
from shieldopt.verify import load_policy, replay_decision

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
from refutation_causes import classify  # noqa: E402


def test_a_merging_driver_that_changes_lanes_within_the_keeps_clear_gap_is_outside_the_claim():
    # The README's verify with family-safe bounds (docs/shield.md, "Safe entries"): easy 5741515530665531126,
    # Safe SACD, step 41 claims 7.67 m and the re-check finds 4.09 m. A nominal driver slowing towards the
    # merge lane's end changed onto the ego's lane with the ego 0.25 m ahead, bumper to bumper.
    seed, step = 5741515530665531126, 41
    shield = Shield("optimisation", 7, drivers="family-safe")

    def check(env, cert):
        assert recheck(env, cert, shield.settings.lateral_margin).violated
        return classify(env, shield, cert)

    row = replay_decision("easy", seed, step, shield, load_policy("safe-sacd"), check)
    assert row["cause"] == "lane_change" and row["outside_claim"] is True
