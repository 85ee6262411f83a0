"""The two shields: substitution, minimal intervention, the QP, the fallback, determinism."""

import copy
import itertools
import json
from dataclasses import replace

import numpy as np
import pytest

import shieldopt
from shieldopt import scenario
from shieldopt.model import Prediction, braking_plan, ego_final_speed, terminal_speed
from shieldopt.qp import MarginQP
from shieldopt.recheck import recheck
from shieldopt.shield import Shield
from shieldopt.wrapper import ShieldWrapper

from conftest import move_ego, place

LANE_RIGHT, IDLE, FASTER, SLOWER = 2, 1, 3, 4


def slow_leader_state(env):
    """Ego at 25 m/s on the lower lane with a leader at 12 m/s 12 m ahead: FASTER collides."""
    move_ego(env, ("a", "b", 1), 50.0, 25.0)
    place(env, ("a", "b", 1), 50.0 + 5.0 + 12.0, 12.0, enable_lane_change=False, target_speed=12.0)


def boxed_in_state(env):
    """The slow-leader state boxed in: vehicles beside the ego on the upper lane, the leader stopped."""
    slow_leader_state(env)
    for s in (40.0, 50.0, 60.0):
        place(env, ("a", "b", 0), s, 25.0, enable_lane_change=False)
    env.unwrapped.road.vehicles[1].speed = 0.0


@pytest.mark.parametrize("kind", ["heuristic", "optimisation"])
def test_a_safe_action_is_left_unchanged(empty_env, kind):
    move_ego(empty_env, ("a", "b", 1), 50.0, 25.0)
    decision = Shield(kind).certify_action(empty_env, IDLE)
    cert = decision.certificate
    assert decision.action == IDLE and not cert.intervened and cert.certified
    assert decision.correction == 0.0 and decision.braking is None
    assert [c.action for c in cert.candidates] == [IDLE]  # nothing else needed evaluating


@pytest.mark.parametrize("kind", ["heuristic", "optimisation"])
def test_a_predicted_collision_triggers_substitution_with_a_larger_margin(empty_env, kind):
    slow_leader_state(empty_env)
    shield = Shield(kind)
    decision = shield.certify_action(empty_env, FASTER)
    cert = decision.certificate
    proposed = next(c for c in cert.candidates if c.action == FASTER)
    assert proposed.first_violation_step is not None  # FASTER is predicted to collide
    assert cert.intervened
    executed = next(c for c in cert.candidates if c.action == decision.action)
    assert executed.margin > proposed.nominal_margin
    if kind == "optimisation":
        assert cert.certified and cert.margin >= 0.0
        assert decision.correction < 0 or decision.action != FASTER  # brakes, or takes another action


@pytest.mark.parametrize("kind", ["heuristic", "optimisation"])
def test_an_action_with_another_ones_targets_takes_a_copy_of_its_result(empty_env, kind):
    # On the lower through lane LANE_RIGHT leads nowhere: its targets are IDLE's, so are its roll-outs.
    boxed_in_state(empty_env)
    shield = Shield(kind)
    cert = shield.certify_action(empty_env, FASTER).certificate
    by_action = {c.action: c for c in cert.candidates}
    right, idle = by_action[LANE_RIGHT], by_action[IDLE]
    assert right.same_as == IDLE and idle.same_as is None
    assert right.iterations == 0 and right.solve_ms == 0.0
    shared = ("nominal_margin", "margin", "terminal_ok", "status", "optimised_t", "binding",
              "first_violation_step", "correction", "certified")
    assert {f: getattr(right, f) for f in shared} == {f: getattr(idle, f) for f in shared}
    assert right.correction is not idle.correction  # a copy, not the same list
    # Worked out on its own, LANE_RIGHT comes to the same result.
    alone = Shield(kind)
    snap = alone.predictor.snapshot(empty_env)
    if kind == "optimisation":
        own = alone._solve(snap, [LANE_RIGHT])[0]
    else:
        own = alone._candidate(LANE_RIGHT, alone.assess(alone.predictor.predict(snap, [LANE_RIGHT])[0]), "heuristic")
    assert own.margin == pytest.approx(idle.margin, abs=1e-9) and own.status == idle.status
    assert own.correction == pytest.approx(idle.correction, abs=1e-9)


def test_a_decision_does_not_depend_on_the_ones_before_it():
    # OSQP keeps its step size rho fixed (an adapted rho would carry over to the next solve) and
    # every first solve starts from the same guess: a shield that has decided other states decides
    # each state as a fresh one does. With rho adaptation on, 27 of these 60 decisions differ.
    # The remembered plan, the one thing a decision carries to the next, is for its own road
    # only: these copies never fall back on it (test_backup_plan).
    env = shieldopt.make_env("hard", seed=3)
    env.reset()
    rng = np.random.default_rng(3)
    used = Shield("optimisation")
    for _ in range(60):
        action = int(rng.integers(5))
        state = copy.deepcopy(env.unwrapped)
        after = used.certify_action(state, action).certificate
        fresh = Shield("optimisation").certify_action(state, action).certificate
        assert [(c.action, c.status, c.iterations, c.certified) for c in after.candidates] == [
            (c.action, c.status, c.iterations, c.certified) for c in fresh.candidates]
        for a, b in zip(after.candidates, fresh.candidates):
            assert a.margin == pytest.approx(b.margin, abs=1e-9)
            assert a.correction == pytest.approx(b.correction, abs=1e-9)
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    env.close()


def test_fallback_brakes_when_the_solver_fails(empty_env, monkeypatch):
    boxed_in_state(empty_env)
    # OSQP fails every solve: one iteration, and the status a failure (one iteration does solve
    # a program whose warm-start guess is already optimal).
    solve = MarginQP.solve
    monkeypatch.setattr(MarginQP, "solve", lambda self, **kw: replace(solve(self, **kw), status="maximum iterations reached"))
    shield = Shield("optimisation", osqp_max_iter=1)
    decision = shield.certify_action(empty_env, FASTER)
    cert = decision.certificate
    assert not cert.certified and cert.margin is None
    assert decision.braking == shield.settings.a_min
    assert all(c.status != "solved" for c in cert.candidates if c.status != "not solved")
    assert "no candidate is certified" in cert.reason


def test_a_qp_optimum_below_d_min_ends_the_candidates_sqp_without_a_recheck(empty_env, monkeypatch):
    boxed_in_state(empty_env)
    # Every QP reports an optimum 1 m below d_min.
    solve = MarginQP.solve
    monkeypatch.setattr(MarginQP, "solve", lambda self, **kw: replace(solve(self, **kw), t=-1.0))
    shield = Shield("optimisation")
    shield.predictor.bind(empty_env)
    rechecked = []
    predict = shield.predictor.predict
    monkeypatch.setattr(shield.predictor, "predict", lambda snap, actions, corrections=None, jacobians=False: (
        rechecked.append(corrections is not None and np.any(corrections != 0)), predict(snap, actions, corrections, jacobians))[1])
    cert = shield.certify_action(empty_env, FASTER).certificate
    solved = [c for c in cert.candidates if c.status == "solved"]
    assert solved and all(c.optimised_t == -1.0 and (c.iterations > 0) == (c.same_as is None) for c in solved)
    # No solved candidate's correction was rolled out or kept: the only corrected roll-outs are the braking plans.
    assert all(c.correction == [0.0] * shield.settings.horizon for c in solved if not c.certified)
    assert sum(rechecked) <= 1


def test_a_stopped_ego_is_certified_holding_still(empty_env):
    # Stopped 3.5 m behind the obstacle, a stopped car beside it: every action's nominal roll-out
    # drives into something, and holding still needs u = a_min - KP_A·v_target, far beyond what the
    # ε-penalised QP asks for. The braking plan certifies it, and the re-check agrees.
    ego = move_ego(empty_env, scenario.MERGE_LANE, 73.0, 0.0)
    ego.speed_index = 0  # the lowest target speed: SLOWER changes nothing
    ego.target_speed = ego.index_to_speed(0)
    place(empty_env, ("b", "c", 1), 73.0, 0.0, enable_lane_change=False, target_speed=0.0)
    shield = Shield("optimisation")
    decision = shield.certify_action(empty_env, IDLE)
    cert = decision.certificate
    executed = next(c for c in cert.candidates if c.action == decision.action)
    assert cert.certified and executed.status == "braking plan" and decision.braking is None
    assert decision.correction == pytest.approx(shield.settings.a_min - ego.KP_A * ego.target_speed)
    assert not recheck(empty_env, cert.to_dict(), shield.settings.lateral_margin).violated
    shield_env = ShieldWrapper(empty_env, shield)
    for _ in range(5):
        shield_env.step(IDLE)
    assert ego.speed == 0.0 and not ego.crashed


@pytest.mark.parametrize("v0, target", [(0.0, 20.0), (12.0, 30.0), (25.0, 10.0), (3.0, 25.0)])
def test_the_braking_plan_brakes_at_a_min_at_every_policy_step_start(empty_env, v0, target):
    # braking_plan mirrors the roll-out's speed controller; the model's own accelerations must agree.
    move_ego(empty_env, ("a", "b", 1), 50.0, v0)
    shield = Shield("optimisation")
    snap = shield.predictor.snapshot(empty_env)
    spec = shield.predictor.spec
    u = braking_plan(v0, target, shield.settings.a_min, spec)
    snap.ego_targets[IDLE] = (target, *snap.ego_targets[IDLE][1:])
    pred = shield.predictor.predict(snap, [IDLE], u[:, None])[0]
    assert np.allclose(pred.a_ego[::spec.steps_per_action], shield.settings.a_min, atol=1e-9)


def test_under_the_braking_plan_only_the_most_preferred_lane_keeping_action_is_tried(empty_env):
    # The stopped-ego state, with a higher target speed so that IDLE, FASTER and SLOWER all differ.
    ego = move_ego(empty_env, scenario.MERGE_LANE, 73.0, 0.0)
    ego.speed_index = 2
    ego.target_speed = ego.index_to_speed(2)
    place(empty_env, ("b", "c", 1), 73.0, 0.0, enable_lane_change=False, target_speed=0.0)
    shield = Shield("optimisation")
    cert = shield.certify_action(empty_env, IDLE, preference=[SLOWER, IDLE, FASTER]).certificate
    by_action = {c.action: c for c in cert.candidates}
    # IDLE is proposed, so it comes first in the preference order.
    assert cert.certified and cert.executed == IDLE and by_action[IDLE].status == "braking plan"
    assert by_action[FASTER].status != "braking plan" and by_action[SLOWER].status != "braking plan"
    # Tried on its own, FASTER's braking plan drives the same roll-out, to rounding.
    snap = shield.predictor.snapshot(empty_env)
    spec, a_min = shield.predictor.spec, shield.settings.a_min
    plans = shield.predictor.predict(snap, [IDLE, FASTER], np.array(
        [braking_plan(0.0, snap.ego_targets[a][0], a_min, spec) for a in (IDLE, FASTER)]).T)
    assert snap.ego_targets[IDLE][0] != snap.ego_targets[FASTER][0]
    assert np.allclose(plans[0].traj, plans[1].traj, atol=1e-9)
    assert shield.assess(plans[1]).margin == pytest.approx(by_action[IDLE].margin, abs=1e-9)


def test_nan_in_the_state_gives_the_fallback_not_a_crash(empty_env):
    place(empty_env, ("a", "b", 1), 120.0, 25.0)
    empty_env.unwrapped.road.vehicles[1].position[0] = np.nan
    for kind in ("heuristic", "optimisation"):
        decision = Shield(kind).certify_action(empty_env, FASTER)
        assert not decision.certificate.certified and "NaN" in decision.certificate.reason


def test_bad_settings_and_actions_are_value_errors():
    with pytest.raises(ValueError, match="kind"):
        Shield("magic")
    with pytest.raises(ValueError, match="d_mni"):
        Shield("optimisation", d_mni=1.0)
    with pytest.raises(ValueError, match="horizon"):
        Shield("optimisation", horizon=0)
    env = shieldopt.make_env("easy", seed=0)
    env.reset()
    with pytest.raises(ValueError, match="action"):
        Shield().certify_action(env, 7)


def _objective(u, t_cap, eps, rows):
    """max over t of t - eps/2 |u|^2 subject to t <= cap and every active row: brute force."""
    g, J = rows
    return min(t_cap, float(np.min(g + J @ u))) - 0.5 * eps * float(u @ u)


@pytest.mark.parametrize("seed", range(4))
def test_qp_matches_a_brute_force_grid_search(seed):
    rng = np.random.default_rng(seed)
    T, J, eps, t_cap = 2, 2, 0.5, 20.0
    gaps = rng.uniform(2, 15, size=(J, T))
    jac = rng.uniform(-1.5, 1.5, size=(J, T, T))
    active = np.ones((J, T), dtype=bool)
    lo, hi = np.full(T, -4.0), np.full(T, 3.0)
    qp = MarginQP(T, J, T, eps, dict(verbose=False, polishing=True, eps_abs=1e-7, eps_rel=1e-7, max_iter=20000))
    res = qp.solve(gaps=gaps, jac_gaps=jac, active=active, a_lin=np.zeros(T), jac_a=np.eye(T), a_lo=lo, a_hi=hi,
                   t_cap=t_cap, slack=np.zeros(J), jac_slack=np.zeros((J, T)), constrained=np.zeros(J, bool),
                   u_lin=np.zeros(T))
    assert res.status == "solved"
    rows = (gaps.reshape(-1), jac.reshape(-1, T))
    grid = np.linspace(-4, 3, 141)
    best = max(_objective(np.array(u), t_cap, eps, rows) for u in itertools.product(grid, grid))
    got = _objective(res.u, t_cap, eps, rows)
    assert got == pytest.approx(best, abs=2e-2)
    assert got >= best - 2e-2 and np.all(res.u >= lo - 1e-4) and np.all(res.u <= hi + 1e-4)


def _certificates(seed, kind):
    env = ShieldWrapper(shieldopt.make_env("hard", seed=seed), Shield(kind))
    env.reset()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(25):
        _, _, terminated, truncated, info = env.step(int(rng.integers(5)))
        c = dict(info["shield"])
        c.pop("solve_ms")
        for cand in c["candidates"]:
            cand.pop("solve_ms")
        out.append(c)
        if terminated or truncated:
            break
    return out


@pytest.mark.parametrize("kind", ["heuristic", "optimisation"])
def test_same_seed_gives_identical_certificates(kind):
    assert _certificates(5, kind) == _certificates(5, kind)


def test_wrapper_puts_a_json_certificate_in_info():
    env = ShieldWrapper(shieldopt.make_env("medium", seed=2), Shield("optimisation"))
    env.reset()
    _, _, _, _, info = env.step(FASTER)
    cert = info["shield"]
    json.dumps(cert)
    assert {"proposed", "executed", "intervened", "certified", "margin", "candidates", "solve_ms"} <= set(cert)
    assert {"action", "margin", "status"} <= set(cert["candidates"][0])


@pytest.mark.parametrize("horizon", [3, 9])
def test_other_horizons_certify(horizon):
    env = ShieldWrapper(shieldopt.make_env("hard", seed=1), Shield("optimisation", horizon))
    env.reset()
    certified = []
    for _ in range(5):
        _, _, _, _, info = env.step(FASTER)
        cert = info["shield"]
        assert cert["horizon"] == horizon and len(cert["correction"]) == horizon
        if cert["certified"]:
            assert cert["margin"] >= cert["d_min"] and len(cert["plan"]["correction"]) == horizon
            certified.append(cert["outcome"] == "certified")
    assert sum(certified) >= 4  # fresh certificates, not only backups


def test_sb3_trains_through_the_wrapper_unchanged():
    sb3 = pytest.importorskip("stable_baselines3")
    decisions = []
    env = ShieldWrapper(shieldopt.make_env("easy", seed=0), Shield("heuristic"),
                        on_decision=lambda _env, decision: decisions.append(decision))
    model = sb3.PPO("MlpPolicy", env, n_steps=32, batch_size=16, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=64)
    assert model.num_timesteps == 64 and len(decisions) >= 64  # every env step SB3 took went through the shield
    action, _ = model.predict(env.reset()[0], deterministic=True)
    _, _, _, _, info = env.step(action)
    assert info["shield"]["proposed"] == int(action)
    assert info["shield"]["executed"] == decisions[-1].action and info["action"] == decisions[-1].action


@pytest.mark.parametrize("envelope", [True, False])
def test_certificates_bound_the_unmodelled_vehicles(envelope, monkeypatch):
    """With no modelled neighbour in hard traffic every vehicle is unmodelled: without their
    reachable-set bound the certificates are refuted (the negative control), with it they hold."""
    from shieldopt.predictor import Predictor
    from shieldopt.recheck import recheck

    if not envelope:
        monkeypatch.setattr(Predictor, "unmodelled_envelope", lambda self, *args: None)
    shield = Shield("optimisation", 7, n_neighbours=0)
    verdicts = []

    def on_decision(env, decision):
        cert = decision.certificate.to_dict()
        if cert["certified"]:
            verdicts.append(recheck(env, cert, shield.settings.lateral_margin).violated)

    env = ShieldWrapper(shieldopt.make_env("hard"), shield, on_decision=on_decision)
    for seed in range(2):
        env.reset(seed=seed)
        for t in range(30):
            _, _, terminated, truncated, _ = env.step(3 if t % 3 else 1)
            if terminated or truncated:
                break
    assert len(verdicts) > 20
    if envelope:
        assert not any(verdicts)
    else:
        assert sum(verdicts) > 5


def _assess_one(env, action: int, vehicle):
    """The optimisation shield (T_n = 7) on env's state: the shield, its main prediction of `action`,
    that prediction's assessment, and `vehicle`'s index among the modelled objects."""
    shield = Shield("optimisation", 7)
    shield.predictor.bind(env)
    snap = shield.predictor.snapshot(env)
    (pred,) = shield.predictor.predict(snap, [action])
    return shield, pred, shield.assess(pred), snap.neighbours.index(vehicle)


@pytest.mark.parametrize("follower_behind, terminal_ok", [(40.0, False), (120.0, True)])
def test_a_lane_change_must_leave_the_new_follower_room_to_stop(empty_env, follower_behind, terminal_ok):
    # Slow ego moving into the upper lane in front of a faster car: at the end of the horizon the
    # car must be able to stop behind the ego braking hard (it was not behind the ego at the start).
    env = empty_env
    ego = move_ego(env, ("b", "c", 1), 100.0, 5.0)
    ego.target_speed = 5.0
    follower = place(env, ("b", "c", 0), 100.0 - follower_behind, 25.0, target_speed=25.0,
                     enable_lane_change=False)
    shield, pred, assessment, j = _assess_one(env, 0, follower)  # LANE_LEFT
    assert assessment.constrained[j] and assessment.margin > 0  # no predicted contact either way
    assert assessment.terminal_ok == terminal_ok


@pytest.mark.parametrize("speed, constrained", [(0.0, False), (2.0, True)])
def test_a_standing_ego_ends_on_the_lane_where_it_stands_not_on_its_target_lane(empty_env, speed, constrained):
    # The ego on the lower lane with LANE_LEFT pending and a car passing fast on the upper lane:
    # standing, the ego never moves again, so the car cannot reach it; moving, its continuation
    # steers it onto the upper lane, where the car must have room to stop behind it
    # (hard 1443022666294150772: standing at the merge lane's end, 22 dead ends on such cars).
    env = empty_env
    ego = move_ego(env, ("b", "c", 1), 150.0, speed)
    ego.target_speed = speed
    ego.target_lane_index = ("b", "c", 0)
    passing = place(env, ("b", "c", 0), 120.0, 25.0, target_speed=25.0, enable_lane_change=False)
    shield, pred, assessment, j = _assess_one(env, IDLE, passing)
    assert ego_final_speed(pred.terminal) == pytest.approx(speed, abs=0.5)
    assert assessment.constrained[j] == constrained
    assert assessment.certifies(shield.settings.d_min) == (not constrained)


@pytest.mark.parametrize("follower_behind, speed, terminal_ok", [(30.0, 28.0, False), (90.0, 24.0, True)])
def test_a_follower_already_on_the_egos_lane_needs_its_room_to_stop_too(empty_env, follower_behind, speed,
                                                                         terminal_ok):
    # A slow ego with a much faster car behind on its own lane (overlapping from the start): a plan
    # that ends braking hard in front of it is rear-ended on its continuation, whatever IDM does,
    # since IDM brakes no harder than b_f (hard 2193789665498817013, always-FASTER, nominal drivers).
    env = empty_env
    ego = move_ego(env, ("b", "c", 0), 150.0, 12.0)
    ego.target_speed = 12.0
    follower = place(env, ("b", "c", 0), 150.0 - follower_behind, speed, target_speed=speed,
                     enable_lane_change=False)
    shield, pred, assessment, j = _assess_one(env, IDLE, follower)
    assert assessment.overlap[j, 0] and assessment.constrained[j]
    assert assessment.margin > 0 and assessment.terminal_ok == terminal_ok
    # The slack is the stopping-distance comparison at the end, gap_T - (v_j²/2b_f - v_e²/2b_e), on the
    # main roll-out (the box's lower world), the only one that holds a follower already behind to it.
    slack, constrained = shield.terminal_slack(pred, pred.dy < shield.settings.lateral_margin)
    v_e, v_j = ego_final_speed(pred.terminal), terminal_speed(pred.terminal, j)
    assert constrained[j] and slack[j] == pytest.approx(pred.gaps[j, -1] - (v_j ** 2 - v_e ** 2) / 12.0)
    assert assessment.slack[j] == slack[j]


@pytest.mark.parametrize("heading_in", [False, True])
def test_a_car_starting_a_change_onto_the_ego_lane_late_is_held_to_the_terminal_condition(empty_env, heading_in):
    # A fast car 6 m behind, in the next lane at the end of the horizon (4 m from the ego's
    # target route), whose lane change onto it starts late in the horizon: it is not near by its
    # position yet, but the next decision's horizon sees it cut in behind the slow ego.
    # (Medium env seed 1200049, decision 33: certified, and at the next decision nothing was.)
    m = 35
    pred = Prediction(traj=np.zeros((2, 4, m + 1)), gaps=np.full((2, m), 5.0), dy=np.full((2, m), 2.0),
                      a_ego=np.zeros(m), terminal=np.array([15.0, 0.0, 24.0, -6.0, 0.0, 80.0]),
                      dy_target=np.array([-3.75, 50.0]), heading_to_ego_route=np.array([heading_in, False]))
    shield = Shield("optimisation")
    shield.predictor.bind(empty_env)  # the leaders' stopping distance follows the env's clock
    overlap = pred.dy < shield.settings.lateral_margin
    slack, constrained = shield.terminal_slack(pred, overlap)
    assert constrained[0] == heading_in and not constrained[1]
    # It must have room to stop behind the ego braking hard: 5 - (24²/12 - 15²/12) < 0.
    assert slack[0] == pytest.approx(5.0 - (24.0 ** 2 - 15.0 ** 2) / 12.0)


def test_heading_to_ego_route_flags_changes_onto_the_target_route_within_the_horizon(empty_env):
    move_ego(empty_env, ("a", "b", 1), 50.0, 20.0)
    onto = place(empty_env, ("a", "b", 0), 30.0, 25.0, enable_lane_change=False)
    onto.target_lane_index = ("a", "b", 1)  # changing onto the ego's lane from the start
    place(empty_env, ("a", "b", 0), 90.0, 25.0, enable_lane_change=False)  # staying on its lane
    shield = Shield("optimisation")
    shield.predictor.bind(empty_env)
    snap = shield.predictor.snapshot(empty_env)
    (pred,) = shield.predictor.predict(snap, [IDLE])
    flags = {v: bool(pred.heading_to_ego_route[j]) for j, v in enumerate(snap.neighbours) if v is not None}
    assert flags[onto] and sum(flags.values()) == 1 and not pred.heading_to_ego_route[-1]


@pytest.mark.parametrize("ego_y, heading, flagged", [
    (3.12, 0.61, True),  # centre past lane 0's reach (3 m), a corner deep in lane 0: unseen and in its way
    (2.9, 0.61, False),  # centre still on lane 0 for its IDM: seen, it brakes
    (4.0, 0.0, False),  # straight on lane 1: unseen by lane 0, but clear of it
])
def test_the_ego_may_not_stop_turned_across_the_lane_line_of_a_follower_blind_to_it(empty_env, ego_y, heading, flagged):
    # Hard env seed 100055: the ego stopped mid lane change, turned 0.61 rad, centre at y = 3.12;
    # a car creeping up lane 0 behind it did not count it as its leader and hit its rear corner.
    ego = move_ego(empty_env, ("a", "b", 1), 100.0, 0.0)
    ego.position = np.array([100.0, ego_y])
    ego.heading = heading
    ego.target_speed = 0.0  # IDLE holds it still
    follower = place(empty_env, ("a", "b", 0), 85.0, 3.0, enable_lane_change=False)
    shield = Shield("optimisation")
    shield.predictor.bind(empty_env)
    snap = shield.predictor.snapshot(empty_env)
    (pred,) = shield.predictor.predict(snap, [IDLE])
    j = snap.neighbours.index(follower)
    assessment = shield.assess(pred)
    assert shield.stops_unseen(pred)[j] == flagged
    # Within the horizon the creeping car stays clear: only the new terminal rule fails the stop.
    assert assessment.collision_free(shield.settings.d_min)
    assert assessment.terminal_ok == (not flagged)


@pytest.mark.parametrize("speed, flagged", [(0.0, True), (25.0, False)])
def test_a_fast_lane_change_is_not_held_to_the_unseen_stop_rule(empty_env, speed, flagged):
    # The ego, turned 0.4 rad towards lane 1 (centre y = 4), centre at y = 7.2: off lane 1 for its
    # IDM (more than 3 m from the centre), but with a corner within the margin of the follower's
    # lane. Stopped there, the follower 10 m behind would not brake for it; at 25 m/s its stop
    # takes it onto lane 1, where the follower sees it (medium env seed 200000's merges at speed).
    m = 21
    traj = np.zeros((2, 4, m + 1))
    traj[0, :, -1] = (100.0, 7.2, -0.4, speed)
    traj[1, :, -1] = (90.0, 4.0, 0.0, 20.0)
    pred = Prediction(traj=traj, gaps=np.full((2, m), 5.0), dy=np.full((2, m), 2.0), a_ego=np.zeros(m),
                      terminal=np.array([speed, 100.0, 20.0, -10.0, 0.0, 80.0]), dy_target=np.zeros(2),
                      moving=np.array([True, False]), lane_y=np.array([4.0, 0.0]), ego_lane_y=4.0)
    shield = Shield("optimisation")
    shield.predictor.bind(empty_env)
    assert shield.stops_unseen(pred).tolist() == [flagged, False]


def test_an_episode_that_stood_at_the_merge_lane_end_now_merges():
    # Medium, random policy, env seed 3200051 (the seed-3 safety run): with the turned ego's box
    # against the obstacle, no merge was ever certified from where the ego stopped, and it stood
    # there until the step limit. With its own rectangle, it merges and finishes.
    from shieldopt.verify import load_policy
    policy = load_policy("random")
    env = ShieldWrapper(shieldopt.make_env("medium"), Shield("optimisation", 7))
    rng = np.random.default_rng(3200051)
    obs, _ = env.reset(seed=3200051)
    for _ in range(200):
        obs, _, terminated, truncated, info = env.step(policy(env, rng, obs))
        if terminated or truncated:
            break
    assert terminated and not info["crashed"]
    assert env.unwrapped.vehicle.lane_index not in scenario.RAMP_LANES
    env.close()


def test_a_certificate_names_whom_it_holds_for_and_what_it_was_checked_on():
    from shieldopt.lane_changes import BRANCH_RULES
    env = shieldopt.make_env("hard", seed=3, drivers="family")
    env.reset()
    family, nominal = Shield("optimisation"), Shield("optimisation", drivers="nominal")
    cert = family.certify_action(env, 1).certificate.to_dict()
    assert cert["drivers"] == scenario.DEFAULT_BOUNDS and cert["branches"]["worlds"] == ["lower", "upper"]  # the default
    assert all(c["rule"] in BRANCH_RULES for v in cert["branches"]["cut_ins"] for c in v["changes"])
    bounds = family.describe()["driver_bounds"]
    assert bounds["time_wanted"] == [0.5, 2.0] and bounds["keeps_clear"] is True
    assert Shield("optimisation", drivers="family").describe()["driver_bounds"]["keeps_clear"] is False
    other = nominal.certify_action(env, 1).certificate.to_dict()
    assert other["drivers"] == "nominal" and other["branches"]["worlds"] == ["nominal"]
    assert nominal.describe()["driver_bounds"] is None
    with pytest.raises(ValueError, match="drivers"):
        Shield("optimisation", drivers="aggressive")


@pytest.mark.parametrize("terminal", [True, False])
def test_a_plan_ending_in_front_of_an_unmodelled_follower_needs_its_room_to_stop(empty_env, terminal, monkeypatch):
    # The ego at 15 m/s changes left in front of a car 35 m behind at 25 m/s on that lane, which the
    # model leaves out (N = 0): its gap bound holds over the horizon, but the car cannot stop behind
    # an ego braking after it (hard 8484470947389959503/21, rule policy: side-swiped at the merge
    # lane's end). The terminal condition on unmodelled vehicles refuses the plan; staying in lane,
    # beside the car's lane, it does not apply. Without it (the negative control) the change passes.
    import shieldopt.predictor as predictor_module
    if not terminal:
        monkeypatch.setattr(predictor_module, "unmodelled_end", lambda *args, **kwargs: None)
    move_ego(empty_env, ("b", "c", 1), 60.0, 15.0)
    place(empty_env, ("b", "c", 0), 25.0, 25.0, enable_lane_change=False, target_speed=25.0)
    shield = Shield("optimisation", 7, n_neighbours=0)
    snap = shield.predictor.snapshot(empty_env)
    left, idle = (shield.assess(p) for p in shield.predictor.predict(snap, [0, 1]))
    assert left.collision_free(shield.settings.d_min) and idle.certifies(shield.settings.d_min)
    assert left.terminal_ok != terminal
    assert (left.unmodelled_slack < 0) == terminal


def _world(gap: float, dy: float, lane_y: float, m: int = 21) -> Prediction:
    """A one-neighbour roll-out (the neighbour, then the obstacle far away) with a constant gap and clearance."""
    return Prediction(traj=np.zeros((2, 4, m + 1)), gaps=np.array([[gap] * m, [1e9] * m]),
                      dy=np.array([[dy] * m, [5.0] * m]), a_ego=np.zeros(m),
                      terminal=np.array([0.0, 0.0, 0.0, gap + 5.0, 0.0, 1e9]), dy_target=np.array([0.0, 50.0]),
                      moving=np.array([True, False]), lane_y=np.array([lane_y, 8.0]), ego_lane_y=0.0)


@pytest.mark.parametrize("drivers, waiting, constrained", [("family-clear", True, True), ("family-safe", True, False),
                                                          ("family-safe", False, True)])
def test_a_change_held_back_beside_the_ego_is_judged_by_its_rule(drivers, waiting, constrained):
    # Hard 2665429834613058534, step 8 (rule-based driver): a car beside the ego, 0.2 m ahead and slower,
    # changing onto the ego's lane in a cut-in branch, held back by the keeps-clear rule. Judged as a
    # leader already in the lane, its bumper gap of -5 m fails the terminal condition: a dead end.
    # A family-safe driver starts the change only where braking can stop both cars in time
    # (physics.refuses_unsafe_entry), so while it waits it asks nothing; once started it counts.
    shield = Shield("optimisation", drivers=drivers)
    m = 21
    pred = Prediction(traj=np.zeros((2, 4, m + 1)), gaps=np.array([[-5.0] * m, [1e9] * m]),
                      dy=np.array([[2.0] * m, [5.0] * m]), a_ego=np.zeros(m),
                      terminal=np.array([19.0, 0.0, 16.4, 0.2, 0.0, 1e9]), dy_target=np.array([-4.0, 50.0]),
                      moving=np.array([True, False]), lane_y=np.array([4.0, 8.0]), ego_lane_y=4.0,
                      heading_to_ego_route=np.array([True, False]), waiting=np.array([waiting, False]))
    overlap = pred.dy < shield.settings.lateral_margin
    slack, near = shield.terminal_slack(pred, overlap, stop_lead=37.9)  # the continuation's from 19 m/s
    assert bool(near[0]) == constrained
    assert slack[0] < -10  # what the leader's condition would ask


@pytest.mark.parametrize("decided_by_the_version", [False, True])
def test_a_lane_change_under_way_counts_the_nearer_world_where_either_world_overlaps(empty_env, decided_by_the_version):
    # README verify at N = 7, hard 8891217028645005422, step 113: a car standing in a queue, turned
    # towards the ego's lane. The lower world keeps it standing, near but laterally clear; the
    # upper world pulls it across, overlapping but further ahead. The nominal driver pulled out
    # between them, as near as the one and as far across as the other, and refuted a 2.6 m margin
    # at 1.5 m. Where a cut-in version sends the car to another lane than the main roll-out has it
    # on (a MOBIL decision, which the worlds may take differently), the worlds stay apart.
    shield = Shield("optimisation")
    shield.predictor.bind(empty_env)
    assert shield.predictor.bounds is not None
    if decided_by_the_version:  # lower worlds, then upper worlds: main version far off, cut-in version near
        far = _world(9.0, 5.0, 0.0)
        pred = replace(far, branches=[_world(1.0, 0.8, 4.0), _world(9.0, 5.0, 0.0), _world(2.6, 0.0, 4.0)])
    else:
        pred = replace(_world(1.0, 0.8, 0.0), branches=[_world(2.6, 0.0, 0.0)])
    assert shield.assess(pred).margin == pytest.approx(2.6 if decided_by_the_version else 1.0)


def _rechecked_safe_sacd_decisions(mode: str, seed: int, decisions: int) -> list[tuple[dict, object]]:
    """The shipped Safe SACD's first decisions of an episode under the optimisation shield at N = 7, as
    `shieldopt verify` ran it when these episodes were traced (family-clear bounds, the default then;
    the family-safe default drives them another way): each certificate with its re-check on
    highway-env's own models."""
    from shieldopt.verify import load_policy
    policy = load_policy("safe-sacd")
    shield = Shield("optimisation", 7, n_neighbours=7, drivers="family-clear")
    margin = shield.settings.lateral_margin
    checked = []
    env = ShieldWrapper(shieldopt.make_env(mode), shield, on_decision=lambda env, d: checked.append(
        (d.certificate.to_dict(), recheck(env, d.certificate.to_dict(), margin))))
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    while len(checked) < decisions:
        obs, _, terminated, truncated, _ = env.step(policy(env, rng, obs))
        assert not (terminated or truncated)
    return checked


def test_the_car_pulling_out_of_the_queue_no_longer_refutes_a_certificate_at_seven_neighbours():
    certificates = _rechecked_safe_sacd_decisions("hard", 8891217028645005422, 117)
    checked = [(c, r) for c, r in certificates[113:117] if c["certified"]]
    assert checked and not any(r.violated for _, r in checked)


def test_a_car_leaving_the_merge_lane_may_change_on_towards_the_ego_lane():
    # Hard 2255378350361712636 (verify seed 26, Safe SACD, N = 7), steps 88-90: a car behind came off
    # the merge lane at 3 m/s onto lane 1 and at once changed on towards lane 0, the ego's. Its
    # branch alternative was an abort back to the merge lane, where no plan of the ego goes, so its
    # second change was never made in a branch: the certificates claimed the 30 m cap and the
    # re-check found 23.3 m.
    checked = _rechecked_safe_sacd_decisions("hard", 2255378350361712636, 91)
    assert not any(r.violated for _, r in checked[88:91])
