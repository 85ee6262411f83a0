"""The remembered plan (SPEC §6.2): its continuation, the backup, dead ends and their causes."""

import copy
from types import SimpleNamespace

import numpy as np
import pytest

import shieldopt
from shieldopt.model import continue_plan
from shieldopt.plan import stopping_distance
from shieldopt.recheck import LATERAL_TOLERANCE, recheck, simulate_gaps
from shieldopt.shield import Shield
from shieldopt.wrapper import ShieldWrapper

from conftest import move_ego, place

IDLE, FASTER = 1, 3
LOWER = ("a", "b", 1)


@pytest.mark.parametrize("v0, target", [(3.0, 20.0), (12.0, 25.0), (25.0, 30.0), (30.0, 10.0)])
def test_the_continuation_stops_the_ego_where_stopping_distance_says(empty_env, v0, target):
    # highway-env's own ego, driven by the continuation's corrections: its travel to a stop is the
    # stopping distance the terminal condition takes for leaders, and it then stands still.
    ego = move_ego(empty_env, LOWER, 20.0, v0)
    ego.target_speed = target
    shield = Shield("optimisation")
    shield.predictor.bind(empty_env)
    spec, a_min = shield.predictor.spec, shield.settings.a_min
    u = continue_plan(v0, target, [], a_min, spec, steps=40)
    x0 = ego.position[0]
    for k in range(40):
        ego.set_override(float(u[k]))
        for _ in range(spec.steps_per_action):
            ego.act()
            ego.step(spec.dt)
    distance, _ = stopping_distance(v0, a_min, spec)
    assert ego.speed == 0.0
    assert ego.position[0] - x0 == pytest.approx(distance, abs=1e-9)
    # The derivative: the time the car moves, as a finite difference of the distance.
    h = 1e-6
    assert stopping_distance(v0, a_min, spec)[1] == pytest.approx(
        (stopping_distance(v0 + h, a_min, spec)[0] - distance) / h, rel=1e-4)


def _certified_states(seeds, every):
    """(env copy, certificate) at every `every`-th certified decision of hard episodes under the shield."""
    shield = Shield("optimisation", 7)
    found = []

    def keep(env, decision):
        cert = decision.certificate
        if cert.certified and cert.step % every == 0:
            found.append((copy.deepcopy(env.unwrapped), cert.to_dict(), shield))

    env = ShieldWrapper(shieldopt.make_env("hard"), shield, on_decision=keep)
    for seed in seeds:
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        for _ in range(60):
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                break
    return found


@pytest.mark.slow  # about 40 certified states, each run on for 30 s
def test_from_certified_states_the_plan_keeps_every_gap_for_30_s():
    # The certified plan, continuation included, run for 30 s by highway-env's own drivers (the
    # nominal IDM/MOBIL model that the shield's model mirrors), every vehicle on the road moving.
    states = _certified_states(seeds=(11, 12, 13), every=4)
    assert len(states) >= 30
    for env, cert, shield in states:
        spec, s = shield.predictor.spec, shield.settings
        plan = cert["plan"]
        ego = env.vehicle
        steps = int(30.0 * env.config["policy_frequency"])
        # The target speed the plan's action sets, which IDLE then holds.
        target = shield.predictor.snapshot(env).ego_targets[plan["action"]][0]
        u = continue_plan(float(ego.speed), target, plan["correction"], plan["braking"], spec, steps=steps)
        gaps = simulate_gaps(env, plan["action"], u, steps, s.lateral_margin - LATERAL_TOLERANCE,
                             band_margin=s.lateral_margin)
        assert gaps.min() >= s.d_min, (cert["step"], int(np.argmin(gaps)), float(gaps.min()))


def _cruising(env):
    """The ego at 20 m/s on the lower lane; a leader 45 m ahead at 20 m/s."""
    move_ego(env, LOWER, 50.0, 20.0)
    env.unwrapped.vehicle.target_speed = 20.0
    return place(env, LOWER, 95.0, 20.0, enable_lane_change=False, target_speed=20.0)


def _no_candidate_certified(monkeypatch, shield):
    """From now on every candidate of `shield` comes out uncertified, as if none could be."""
    optimisation = shield._optimisation

    def none_certified(snap, proposed, order):
        _, results = optimisation(snap, proposed, order)
        for r in results:
            r.certified = False
        return results[0], results

    monkeypatch.setattr(shield, "_optimisation", none_certified)


def test_with_no_candidate_certified_the_backup_plan_takes_over(empty_env, monkeypatch):
    _cruising(empty_env)
    shield = Shield("optimisation")
    env = ShieldWrapper(empty_env, shield)
    _, _, _, _, info = env.step(FASTER)
    first = info["shield"]
    assert first["outcome"] == "certified" and first["plan"]["certified_at"] == 0
    _no_candidate_certified(monkeypatch, shield)
    before = copy.deepcopy(empty_env.unwrapped)
    _, _, _, _, info = env.step(FASTER)
    cert = info["shield"]
    assert not any(c["certified"] for c in cert["candidates"])
    assert cert["outcome"] == "backup" and cert["certified"] and cert["executed"] == IDLE
    assert cert["margin"] == cert["backup"]["margin"] >= shield.settings.d_min
    # The plan one step on: its remaining corrections, then the continuation's braking.
    plan = cert["plan"]
    assert (plan["certified_at"], plan["shift"]) == (0, 1)
    assert plan["correction"] == cert["correction"] == cert["backup"]["correction"]
    assert cert["correction"][:-1] == pytest.approx(first["plan"]["correction"][1:], abs=1e-12)
    spec = shield.predictor.spec
    ego = before.vehicle
    expected = continue_plan(float(ego.speed), float(ego.target_speed), first["plan"]["correction"][1:],
                             shield.settings.a_min, spec)
    assert cert["correction"] == pytest.approx(expected.tolist(), abs=1e-12)
    assert cert["correction"][-1] < 0  # the continuation brakes
    # What ran is what was certified, and highway-env agrees with the claim.
    cert_before = dict(cert)
    assert not recheck(before, cert_before, shield.settings.lateral_margin).violated
    # The backup is remembered in turn: the next decision falls back on it, one more step on.
    _, _, _, _, info = env.step(FASTER)
    assert info["shield"]["outcome"] == "backup" and info["shield"]["plan"]["shift"] == 2


@pytest.mark.parametrize("known", [True, False])
def test_with_neither_a_candidate_nor_the_backup_certified_the_decision_is_a_dead_end(empty_env, known):
    # After a certified decision, a stopped car appears 9 m ahead of the ego: nothing can stop in
    # time. Either the plan's own leader (known) jumped there, a wrong prediction of a vehicle
    # the plan modelled, or a car the plan never saw.
    leader = _cruising(empty_env)
    shield = Shield("optimisation")
    env = ShieldWrapper(empty_env, shield)
    _, _, _, _, info = env.step(IDLE)
    assert info["shield"]["outcome"] == "certified"
    ego = empty_env.unwrapped.vehicle
    if known:
        blocker = leader
        blocker.position = ego.position + np.array([14.0, 0.0])
        blocker.speed = blocker.target_speed = 0.0
    else:
        blocker = place(empty_env, LOWER, float(ego.position[0]) + 14.0, 0.0, enable_lane_change=False,
                        target_speed=0.0)
    _, _, _, _, info = env.step(IDLE)
    cert = info["shield"]
    assert cert["outcome"] == "dead_end" and not cert["certified"] and cert["margin"] is None
    assert not any(c["certified"] for c in cert["candidates"]) and not cert["backup"]["certified"]
    # The plan still runs, uncertified, in lane.
    assert cert["executed"] == IDLE and cert["braking"] is None
    assert cert["correction"] == cert["plan"]["correction"] == cert["backup"]["correction"]
    assert cert["plan"]["shift"] == 1 and cert["correction"][-1] < 0  # the continuation begins
    cause = cert["dead_end"]
    if known:
        assert cause["cause"] == "prediction" and "vehicle 0 of the plan" in cause["detail"]
        assert cause["vehicle_error"] > 10.0  # it was predicted some 40 m further on
    else:
        assert cause["cause"] == "unmodelled"
    # The next decision falls back on the same plan, one more step on.
    _, _, _, _, info = env.step(IDLE)
    assert info["shield"]["outcome"] in ("backup", "dead_end") and info["shield"]["plan"]["shift"] == 2


def test_a_state_that_cannot_be_predicted_after_a_certified_one_is_a_dead_end(empty_env):
    leader = _cruising(empty_env)
    shield = Shield("optimisation")
    env = ShieldWrapper(empty_env, shield)
    env.step(IDLE)
    leader.position[0] = np.nan
    cert = shield.certify_action(empty_env, IDLE).certificate
    assert cert.outcome == "dead_end" and cert.dead_end["cause"] == "bad_state" and cert.braking == shield.settings.a_min
    assert not shield._plan.followed  # braking, not the plan, runs now


def test_the_first_decision_without_a_certified_candidate_has_no_plan_to_fall_back_on(empty_env, monkeypatch):
    _cruising(empty_env)
    shield = Shield("optimisation")
    env = ShieldWrapper(empty_env, shield)
    _no_candidate_certified(monkeypatch, shield)
    _, _, _, _, info = env.step(IDLE)
    cert = info["shield"]
    assert cert["outcome"] == "uncertified" and cert["backup"] is None and cert["dead_end"] is None
    assert "no plan is remembered" in cert["reason"]


def test_reset_and_copies_forget_the_plan(empty_env, monkeypatch):
    # A plan belongs to its episode's road: a reset forgets it, and a copy of the state (another
    # road) never falls back on it, so a decision on a copy does not depend on the ones before it.
    _cruising(empty_env)
    shield = Shield("optimisation")
    env = ShieldWrapper(empty_env, shield)
    env.step(IDLE)
    assert shield._plan is not None
    state = copy.deepcopy(empty_env.unwrapped)
    _no_candidate_certified(monkeypatch, shield)
    assert shield.certify_action(state, IDLE).certificate.outcome == "uncertified"
    assert shield.certify_action(empty_env, IDLE).certificate.outcome == "backup"
    env.reset(seed=0)
    assert shield._plan is None


def test_a_dead_end_plan_does_not_speed_up(empty_env):
    # The plan's first step carries no correction, so its speed controller would accelerate the ego
    # towards a target speed above its own; in a dead end the step holds the speed instead (hard
    # 1379436248322278097: a dead-end plan sped up from 2 to 9 m/s into a car creeping off the queue).
    from shieldopt.model import KP_A
    _cruising(empty_env)
    shield = Shield("optimisation")
    env = ShieldWrapper(empty_env, shield)
    _, _, _, _, info = env.step(IDLE)
    assert info["shield"]["outcome"] == "certified"
    ego = empty_env.unwrapped.vehicle
    ego.speed = 15.0  # below its 20 m/s target
    place(empty_env, LOWER, float(ego.position[0]) + 12.0, 0.0, enable_lane_change=False, target_speed=0.0)
    _, _, _, _, info = env.step(IDLE)
    cert = info["shield"]
    assert cert["outcome"] == "dead_end" and cert["dead_end"].get("held_speed") is True
    target = 20.0
    assert KP_A * (target - 15.0) + cert["correction"][0] == pytest.approx(0.0, abs=1e-9)
    assert cert["correction"] == cert["plan"]["correction"] == cert["backup"]["correction"]


# A Safe SACD training episode (issue 20's grid, sacd_opt_T7_s0's hard stage, crashes.json): stopped on the
# merge lane, the ego was certified across the through lane in front of a car 10 m/s faster; in the
# dead ends that followed, the plan held its speed at 7.6 m/s half-way across and was side-swiped.
SIDE_SWIPED_IN_TRAINING = (6263587088982152794,
                           "333333333333313113344433141114431443344431111113000000000030000134434303440")


def test_a_dead_end_plan_speeds_up_only_where_holding_its_speed_collides_sooner():
    from shieldopt.shield import _speeding_up_is_better

    def judged(first_violation, margin):
        return SimpleNamespace(first_violation=first_violation, margin=margin)

    assert _speeding_up_is_better(judged(None, -0.5), judged(12, -1.0))  # no violation beats one
    assert _speeding_up_is_better(judged(20, -1.0), judged(12, -1.0))  # a later one beats a sooner one
    assert not _speeding_up_is_better(judged(12, 3.0), judged(20, -5.0))
    assert _speeding_up_is_better(judged(None, 2.0), judged(None, 1.0))  # neither: the larger gap
    assert not _speeding_up_is_better(judged(None, 1.0), judged(None, 1.0))  # a tie holds the speed


@pytest.mark.slow
def test_the_side_swiped_training_episode_is_certified_throughout():
    # In its dead ends the ego stood at the merge lane's end with LANE_LEFT pending (it was side-swiped
    # before the dead-end plan could speed up); a standing ego ends on the lane where it stands, so the
    # cars passing on its target lane no longer fail the terminal condition.
    from agents.crashes import replay
    from agents.workers import EnvSpec

    seed, actions = SIDE_SWIPED_IN_TRAINING
    for bounds in ("family-clear", "family-safe"):
        result = replay(EnvSpec("hard", "optimisation", 7, bounds=bounds), seed, [int(a) for a in actions], last=0)
        assert not result["crashed"]
        assert not [d for d in result["decisions"] if d["outcome"] == "dead_end"]
