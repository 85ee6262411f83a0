"""shieldopt.claim: a refutation by a driver who broke a rule the bounds declare lies outside the claim;
any other stays a violation, and `shieldopt verify` counts the two apart."""

from shieldopt.claim import outside_claim, rule_breakers
from shieldopt.recheck import DEFAULT_TOLERANCE, recheck
from shieldopt.shield import DRIVER_BOUNDS, Shield
from shieldopt.verify import VerifyConfig, load_policy, replay_decision, run

# The README's verify with family-safe bounds (docs/shield.md, "Safe entries"): easy 5741515530665531126,
# the first episode of verify seed 0, Safe SACD; step 41 claims 7.67 m and the re-check finds 4.09 m. A
# nominal driver slowing towards the merge lane's end changed onto the ego's lane with the ego 0.25 m
# ahead, bumper to bumper: closer than the keeps-clear rule allows.
SEED, STEP = 5741515530665531126, 41


def test_a_driver_changing_in_within_the_keeps_clear_gap_puts_the_refutation_outside_the_claim():
    shield = Shield("optimisation", 7, drivers="family-safe")
    lateral = shield.settings.lateral_margin

    def check(env, cert):
        assert recheck(env, cert, lateral).violated
        assert rule_breakers(env, cert, DRIVER_BOUNDS["family-safe"])
        assert rule_breakers(env, cert, DRIVER_BOUNDS["family-clear"])  # it broke the keeps-clear rule itself
        assert outside_claim(env, cert, DRIVER_BOUNDS["family-safe"], lateral, DEFAULT_TOLERANCE)
        # Bounds that declare no rule (the whole box, or highway-env's driver) leave every driver in the claim.
        assert not rule_breakers(env, cert, DRIVER_BOUNDS["family"])
        assert not outside_claim(env, cert, None, lateral, DEFAULT_TOLERANCE)
        # A claim that an in-claim driver refutes too (inflated past the whole road's gaps) stays a violation.
        inflated = dict(cert, margin=cert["margin"] + 40.0)
        assert recheck(env, inflated, lateral).violated
        assert not outside_claim(env, inflated, DRIVER_BOUNDS["family-safe"], lateral, DEFAULT_TOLERANCE)

    replay_decision("easy", SEED, STEP, shield, load_policy("safe-sacd"), check)


def test_verify_counts_a_refutation_outside_the_claim_apart_and_exits_clean(tmp_path):
    summary = run(VerifyConfig(modes=("easy",), episodes=1, seed=0, bounds="family-safe", out=tmp_path),
                  progress=False)
    assert summary["modes"]["easy"]["episode_seeds"] == [SEED]
    assert summary["refuted_outside_claim"] == 1 and summary["violations"] == 0
