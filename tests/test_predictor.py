"""The CasADi predictor against highway-env's own models (SPEC §2)."""

import copy

import casadi as ca
import numpy as np
import pytest

import shieldopt
from shieldopt import physics, scenario
from shieldopt.fidelity import collect, table
from shieldopt.compiled import compile_functions
from shieldopt.model import (EGO_PARAMS, KEEP_CLEAR_GAP_MARGIN, LOWER, NEIGHBOUR_PARAMS, RAMP, UPPER, Geometry, ModelSpec, build_final,
                             VEHICLE_LENGTH, build_rollout, build_sensitivity, build_step, mapped,
                             second_change_columns, slot_size, split_rollouts)
from shieldopt.physics import KEEP_CLEAR_GAP, NUMERIC, SYMBOLIC
from shieldopt.predictor import Predictor, StateError, speed_index
from shieldopt.recheck import simulate_plan
from shieldopt.lane_changes import BRANCH_RULES, mobil_firings, possible_cut_ins, predicted_target_lane
from shieldopt.shield import DRIVER_BOUNDS
from shieldopt.snapshot import RoadArrays, along_lane, crash_push, reachable_from
from shieldopt.traffic import MergeHDV

from conftest import move_ego, place


@pytest.fixture(scope="module")
def samples():
    return collect(states_per_mode=8, horizon=9, seed=3)


def test_ego_prediction_matches_the_simulator(samples):
    rows = {r["step"]: r for r in table(samples)}
    # Target: at most 0.1 m at T_n = 7 when no neighbour changes lane. The ego model is exact.
    assert rows[7]["ego_no_lane_change_p100"] <= 0.1
    assert max(s.ego_error for s in samples) <= 1e-6


def test_neighbour_prediction_is_close_without_lane_changes(samples):
    rows = {r["step"]: r for r in table(samples)}
    assert rows[7]["samples_no_lane_change"] > 20
    assert rows[7]["neighbour_no_lane_change_p50"] <= 0.01
    assert rows[7]["neighbour_no_lane_change_p95"] <= 0.5
    assert rows[1]["neighbour_all_p50"] <= 1e-3


@pytest.mark.parametrize("horizon", [3, 7, 9])
def test_horizons_build_and_predict(horizon):
    env = shieldopt.make_env("medium", seed=1)
    env.reset()
    pred = Predictor(horizon)
    snap = pred.snapshot(env)
    out = pred.predict(snap, [0, 1, 2, 3, 4], jacobians=True)
    assert len(out) == 5
    for p in out:
        objects = pred.n_neighbours + 1  # and the obstacle
        assert p.gaps.shape == (objects, 3 * horizon) and p.jac_gaps.shape == (objects, 3 * horizon, horizon)
        assert np.all(np.isfinite(p.traj)) and np.all(np.isfinite(p.jac_gaps))


def test_the_compiled_model_matches_the_virtual_machine(tmp_path, monkeypatch):
    """C code generation is a speed-up only: the same roll-out and sensitivities, bit for bit."""
    env = shieldopt.make_env("hard", seed=2)
    env.reset()
    spec = ModelSpec(5, 5, 3, 1 / 15)
    geometry = Geometry.from_network(env.unwrapped.road.network)
    step, final, sens = build_step(spec, geometry), build_final(spec, geometry), build_sensitivity(spec, geometry)
    monkeypatch.setenv("SHIELDOPT_CACHE", str(tmp_path))
    compiled_step, compiled_final, compiled_sens = compile_functions([step, final, sens])
    assert compiled_step.is_a("External") and list(tmp_path.glob("model-*.so"))
    pred = Predictor(5, n_neighbours=spec.n_neighbours)
    snap = pred.snapshot(env)
    rng = np.random.default_rng(0)
    z, p, u = snap.z0, snap.candidate_params(3), rng.normal(size=5)
    for vm, c in ((build_rollout(spec, step, final), build_rollout(spec, compiled_step, compiled_final)),
                  (sens, compiled_sens)):
        args = (z, p, u) if vm.name() == "rollout" else (z[:4], p[:2], u)
        for a, b in zip(vm(*args), c(*args)):
            assert np.array_equal(np.asarray(a), np.asarray(b))


def test_without_a_compiler_the_model_stays_in_the_virtual_machine(tmp_path, monkeypatch):
    monkeypatch.setenv("SHIELDOPT_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "/nonexistent/cc")
    fn = ca.Function("twice", [x := ca.SX.sym("x")], [2 * x])
    with pytest.warns(RuntimeWarning, match="virtual machine"):
        (out,) = compile_functions([fn])
    assert out is fn


def test_gap_jacobian_matches_finite_differences():
    env = shieldopt.make_env("hard", seed=4)
    env.reset()
    pred = Predictor(7)
    snap = pred.snapshot(env)
    u = np.full((7, 1), -0.5)
    (p,) = pred.predict(snap, [1], u, jacobians=True)
    h = 1e-4
    for k in (0, 3, 6):
        du = u.copy()
        du[k] += h
        (q,) = pred.predict(snap, [1], du)
        fd_ego_x = (q.traj[0, 0, 1:] - p.traj[0, 0, 1:]) / h
        # The obstacle is static, so its gap Jacobian is exactly -sign(dx) * d x_ego / du.
        assert np.allclose(-np.sign(p.terminal[-1]) * fd_ego_x, p.jac_gaps[-1, :, k], atol=1e-4)


def test_neighbour_search_and_mobil_match_highway_env():
    env = shieldopt.make_env("hard", seed=8)
    env.reset()
    rng = np.random.default_rng(8)
    checked = 0
    for _ in range(40):
        base = env.unwrapped
        arrays = RoadArrays.of(base.road, Geometry.from_network(base.road.network))
        for i, v in enumerate(base.road.vehicles):
            lanes = [v.lane_index] + base.road.network.side_lanes(v.lane_index)
            for lane in lanes:
                front, rear = base.road.neighbour_vehicles(v, lane)
                f, r = arrays.neighbours(i, Geometry.route_of(lane))
                assert (arrays.objects[f] if f is not None else None) is front
                assert (arrays.objects[r] if r is not None else None) is rear
                if isinstance(v, MergeHDV) and lane != v.lane_index:
                    assert arrays.mobil(i, Geometry.route_of(v.lane_index), Geometry.route_of(lane), v) == v.mobil(lane)
                checked += 1
        _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        if terminated or truncated:
            env.reset()
    assert checked > 500


def test_the_plain_float_lane_coordinates_and_speed_index_match_highway_env():
    env = shieldopt.make_env("hard", seed=4)
    env.reset()
    ego, network = env.unwrapped.vehicle, env.unwrapped.road.network
    rng = np.random.default_rng(4)
    for lane in network.lanes_list():  # straight and sine lanes
        for x, y in rng.uniform((-50.0, -10.0), (700.0, 20.0), size=(50, 2)):
            assert along_lane(lane)(x, y) == lane.local_coordinates(np.array([x, y]))[0]
            assert reachable_from(lane, x, y) == lane.is_reachable_from(np.array([x, y]))
            s, _ = lane.local_coordinates(np.array([x, y]))  # and near the ends, where it flips
            for end in (0.0, lane.length + lane.VEHICLE_LENGTH):
                ex, ey = lane.position(end + s * 1e-9, 0.0).tolist()
                assert reachable_from(lane, ex, ey) == lane.is_reachable_from(np.array([ex, ey]))
    for speed in list(rng.uniform(-5.0, 45.0, size=200)) + [float(s) for s in ego.target_speeds]:
        ego.speed = speed  # including exact target speeds and the half-way points between them
        assert speed_index(ego) == int(ego.speed_to_index(ego.speed))
        ego.speed = speed + 0.5 * (ego.target_speeds[1] - ego.target_speeds[0])
        assert speed_index(ego) == int(ego.speed_to_index(ego.speed))


def assert_predicted_exactly(env, vehicle, horizon: int = 7):
    """IDLE for `horizon` policy steps: the model's path of `vehicle` is highway-env's to 1e-6 m.

    Returns the vehicle's simulated copy at the end of the horizon.
    """
    predictor = Predictor(horizon)
    snap = predictor.snapshot(env)
    pred = predictor.predict(snap, [1])[0]
    row, i = snap.neighbours.index(vehicle) + 1, env.unwrapped.road.vehicles.index(vehicle)
    for m, road, _ in simulate_plan(env, 1, None, horizon):
        assert np.linalg.norm(road.vehicles[i].position - pred.traj[row, :2, m]) < 1e-6
    return road.vehicles[i]


def test_prediction_follows_a_car_creeping_off_the_merge_lane(empty_env):
    # MergeHDV's shorter standstill distance on the lane it merges off is in the model:
    # a car stopped 10 m behind the obstacle is predicted as it creeps into its lane change.
    env = empty_env
    move_ego(env, ("b", "c", 1), 100.0, 25.0)  # in sight, driving away on the lane the car merges into
    car = place(env, scenario.MERGE_LANE, 70.0, 0.0, target_speed=25.0)
    for _ in range(3):  # it starts its lane change
        env.step(1)
    assert car.target_lane_index != car.lane_index
    simulated = assert_predicted_exactly(env, car)
    assert abs(simulated.position[1] - car.position[1]) > 0.5  # it did move sideways


def test_a_car_merging_in_front_becomes_a_leader_in_the_prediction(empty_env):
    # At the start the merging car is not on the lower lane, so it is no one's leader there; the
    # model searches leaders where every vehicle is at each step, as highway-env does.
    env = empty_env
    move_ego(env, ("b", "c", 0), 20.0, 25.0)
    merging = place(env, scenario.MERGE_LANE, 30.0, 18.0, target_speed=18.0)
    merging.target_lane_index = ("b", "c", 1)
    follower = place(env, ("b", "c", 1), 12.0, 25.0, target_speed=25.0, enable_lane_change=False)
    assert assert_predicted_exactly(env, follower).speed < 24.0  # it did brake for the merging car


def test_a_ramp_vehicle_decides_on_the_merge_lane_it_is_about_to_enter(empty_env):
    # On the ramp's last segment there is no side lane; MOBIL's timer still fires there. The first
    # firing after the car has entered the merge lane is its real decision.
    env = empty_env
    move_ego(env, ("b", "c", 1), 40.0, 25.0)  # ahead on the lane the car merges into
    network = env.unwrapped.road.network
    converging = network.get_lane(scenario.RAMP_CONVERGING)
    car = place(env, scenario.RAMP_CONVERGING, converging.length - 10.0, 20.0, target_speed=20.0)
    dt = 1.0 / env.unwrapped.config["simulation_frequency"]
    car.timer = car.LANE_CHANGE_DELAY - 9.5 * dt  # fires at step 10, 0.67 s on: on the merge lane by then
    arrays = RoadArrays.of(env.unwrapped.road, Geometry.from_network(network))
    target, step = predicted_target_lane(car, arrays, arrays.index(car), network, dt, 21)
    assert (tuple(target), step) == (("b", "c", 1), 10)
    car.timer = car.LANE_CHANGE_DELAY - 1.5 * dt  # fires at step 2, on the ramp, and next at step 17
    arrays = RoadArrays.of(env.unwrapped.road, Geometry.from_network(network))  # arrays keep their state's answers
    target, step = predicted_target_lane(car, arrays, arrays.index(car), network, dt, 15)
    assert tuple(target) == scenario.RAMP_CONVERGING and step == 15  # no decision within 15 steps


def neighbour_params(snap, vehicle, branch=None) -> dict:
    """The model parameters of `vehicle` in the snapshot (or in one version of its branch)."""
    n = len(snap.neighbours)
    j = snap.neighbours.index(vehicle)
    base = len(EGO_PARAMS) + j * (len(NEIGHBOUR_PARAMS) + 2 * slot_size(n))
    params = snap.params if branch is None else branch
    return dict(zip(NEIGHBOUR_PARAMS, params[base:base + len(NEIGHBOUR_PARAMS)]))


def test_mobil_firings_wait_for_the_segment_switch_within_the_horizon(empty_env):
    # Within half a length of its segment's end, follow_road moves the car's target to the next
    # segment at its first act(); MOBIL's timer check then waits until the car is on it.
    env = empty_env
    move_ego(env, ("b", "c", 0), 200.0, 25.0)
    network = env.unwrapped.road.network
    converging = network.get_lane(scenario.RAMP_CONVERGING)
    car = place(env, scenario.RAMP_CONVERGING, converging.length - 2.0, 13.0, target_speed=13.0)
    dt = 1.0 / env.unwrapped.config["simulation_frequency"]
    car.timer = car.LANE_CHANGE_DELAY - 1.5 * dt  # the timer alone would fire at step 2
    simulated = copy.deepcopy(car, memo={id(network): network, id(env.unwrapped.road): env.unwrapped.road})
    fired = []
    for m in range(21):
        before = simulated.timer
        simulated.act()
        if simulated.timer < before:
            fired.append(m)
        simulated.step(dt)
    assert fired[0] == 3  # on the merge lane from step 3
    assert mobil_firings(car, dt, 21) == fired


def test_a_change_is_not_predicted_aborted_for_a_car_that_changes_only_later(empty_env):
    # change_lane_policy aborts a change when a car heading for the same lane is just ahead. A
    # stopped car ahead that will retry its merge only at step 5 is not heading there at step 1.
    env = empty_env
    move_ego(env, ("b", "c", 0), 0.0, 14.0)
    merging = place(env, scenario.MERGE_LANE, 30.0, 14.0, target_speed=25.0)
    stopped = place(env, scenario.MERGE_LANE, 70.0, 0.0, target_speed=25.0)  # 10 m behind the obstacle
    dt = 1.0 / env.unwrapped.config["simulation_frequency"]
    merging.timer = merging.LANE_CHANGE_DELAY + dt  # decides at step 0
    stopped.timer = merging.LANE_CHANGE_DELAY - 4.5 * dt  # decides at step 5
    snap = Predictor(7).snapshot(env)
    assert neighbour_params(snap, stopped)["switch_step"] == 5
    assert (neighbour_params(snap, merging)["target_route"], neighbour_params(snap, merging)["switch_step"]) == (LOWER, 0)
    for _, road, _ in simulate_plan(env, 1, None, 7):
        pass
    assert tuple(road.vehicles[env.unwrapped.road.vehicles.index(merging)].target_lane_index) == ("b", "c", 1)


def test_a_second_lane_change_towards_the_ego_is_in_the_branch(empty_env):
    # A car leaving the merge lane may change again, onto the ego's lane, at its next MOBIL firing.
    env = empty_env
    ego = move_ego(env, ("b", "c", 0), 0.0, 20.0)
    ego.target_speed = 20.0
    car = place(env, scenario.MERGE_LANE, 70.0, 20.0, target_speed=25.0)
    car.target_lane_index = ("b", "c", 1)  # already changing off the merge lane
    car.timer = car.LANE_CHANGE_DELAY - 5.5 / env.unwrapped.config["simulation_frequency"]  # fires at step 6
    snap = Predictor(7).snapshot(env)
    assert neighbour_params(snap, car)["target_route"] == LOWER
    second = neighbour_params(snap, car, snap.cut_in_params)
    assert (second["origin_route"], second["target_route"], second["switch_step"]) == (LOWER, UPPER, 6)


@pytest.mark.parametrize("follower_can_leave", [True, False])
def test_a_follower_that_may_leave_no_longer_blocks_a_possible_cut_in(empty_env, follower_can_leave):
    # A fast follower on the lower lane vetoes the merge by MOBIL's safety criterion, unless it may
    # have changed lanes itself by the time the merging car decides.
    env = empty_env
    ego = move_ego(env, scenario.MERGE_LANE, 20.0, 12.0)  # behind the merging car, on the ramp
    car = place(env, scenario.MERGE_LANE, 40.0, 12.0, target_speed=12.0)
    follower = place(env, ("b", "c", 1), 20.0, 25.0, target_speed=25.0, enable_lane_change=follower_can_leave)
    dt = 1.0 / env.unwrapped.config["simulation_frequency"]
    car.timer = car.LANE_CHANGE_DELAY - 9.5 * dt  # decides at step 10
    follower.timer = follower.LANE_CHANGE_DELAY - 4.5 * dt  # decides at step 5
    geometry = Geometry.from_network(env.unwrapped.road.network)
    arrays = RoadArrays.of(env.unwrapped.road, geometry)
    i, ego_i = arrays.index(car), arrays.index(ego)
    assert arrays.follower_at(i, LOWER, 10 * dt)[0] == arrays.index(follower)
    cut_ins = possible_cut_ins(car, arrays, i, env.unwrapped.road.network, dt, 21, ego_i, {RAMP}, car.lane_index)
    assert bool(cut_ins) == follower_can_leave


def test_a_gap_counts_the_step_highway_env_looks_ahead(empty_env):
    # highway-env declares a crash when the boxes moved on by one step would intersect, before they
    # touch. A follower 0.25 m behind, closing at 3 m/s: positive bumper gap after the first
    # simulation step, a crash all the same; the model's gap is already negative there.
    env = empty_env
    ego = move_ego(env, ("b", "c", 1), 100.0, 20.0)
    ego.target_speed = 20.0
    follower = place(env, ("b", "c", 1), 100.0 - ego.LENGTH - 0.25, 23.0, target_speed=23.0, enable_lane_change=False)
    predictor = Predictor(1)
    snap = predictor.snapshot(env)
    (pred,) = predictor.predict(snap, [1])
    j = snap.neighbours.index(follower)
    bumper = pred.traj[0, 0, 1] - pred.traj[1 + j, 0, 1] - ego.LENGTH  # after the first step
    assert bumper > 0 > pred.gaps[j, 0]
    env.step(1)
    assert ego.crashed


def test_an_unmodelled_car_merging_ahead_is_a_leader_of_the_modelled_car_behind_it(empty_env):
    # One modelled neighbour: the car ahead of the ego. An unmodelled car, slow, changing from the
    # merge lane into their lane ahead of it becomes its leader a few steps on; the model counts
    # it from the start, so the modelled car brakes in the prediction too.
    env = empty_env
    move_ego(env, ("b", "c", 1), 10.0, 8.0)
    ahead = place(env, ("b", "c", 1), 20.0, 8.0, target_speed=25.0, enable_lane_change=False)
    merging = place(env, scenario.MERGE_LANE, 45.0, 1.3, target_speed=25.0)
    merging.target_lane_index = ("b", "c", 1)
    predictor = Predictor(7, n_neighbours=1)
    snap = predictor.snapshot(env)
    assert snap.neighbours == [ahead]
    (pred,) = predictor.predict(snap, [1])
    i = env.unwrapped.road.vehicles.index(ahead)
    for _, road, _ in simulate_plan(env, 1, None, 7):
        pass
    simulated = road.vehicles[i]
    assert simulated.speed < 7.0  # it did brake for the merging car (free, it would speed up)
    # Counted from the start, the merging car makes the model brake earlier than highway-env: the
    # car ahead ends nearer the ego than it does, never further (without it, 1.9 m further).
    assert pred.traj[1, 0, -1] <= simulated.position[0]


def test_a_branch_has_its_candidates_ego_roll_out_and_sides_so_shares_its_jacobians():
    # Predictor.attach_jacobians gives a branch its candidate's gap Jacobians: d gap/du is the
    # ego's sensitivity times the side each object starts on (attach_sensitivities). That holds
    # if the branch has the same ego roll-out, the same start and the obstacle on the same side.
    predictor = Predictor(7)
    checked = 0
    for mode, seed in (("hard", 5), ("medium", 6)):
        env = shieldopt.make_env(mode, seed=seed)
        env.reset()
        rng = np.random.default_rng(seed)
        for _ in range(40):
            snap = predictor.snapshot(env)
            corrections = rng.uniform(-3.0, 1.0, size=(7, 5))
            for pred in predictor.predict(snap, list(range(5)), corrections, jacobians=True):
                for b in pred.branches:
                    assert np.array_equal(b.traj[0], pred.traj[0])  # the ego's roll-out
                    assert np.array_equal(b.traj[:, :, 0], pred.traj[:, :, 0])
                    assert np.sign(b.terminal[-1]) == np.sign(pred.terminal[-1])
                    assert b.jac_gaps is pred.jac_gaps and b.jac_a is pred.jac_a
                    checked += 1
            _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                env.reset()
    assert checked > 20


def test_nan_in_the_state_is_a_clear_error():
    env = shieldopt.make_env("easy", seed=0)
    env.reset()
    env.unwrapped.road.vehicles[1].speed = float("nan")
    pred = Predictor(7)
    with pytest.raises(StateError, match="NaN"):
        pred.snapshot(env)


def test_a_late_cut_in_gets_a_branch_of_its_own(empty_env):
    # A fast car behind on the next lane whose MOBIL timer fires twice within the horizon: a cut-in
    # at the second firing comes closer (the car has caught up) than one at the first, where the
    # car has the time to brake behind the ego. The first-firing branch alone would miss it.
    from shieldopt.shield import Shield
    env = empty_env
    ego = move_ego(env, ("b", "c", 1), 150.0, 9.0)
    ego.target_speed = 10.0
    car = place(env, ("b", "c", 0), 120.0, 23.0, target_speed=25.0)
    car.timer = car.LANE_CHANGE_DELAY - 1.5 / env.unwrapped.config["simulation_frequency"]  # fires at steps 2, 18
    shield = Shield("optimisation", 7, drivers="nominal")
    shield.predictor.bind(env)
    snap = shield.predictor.snapshot(env)
    steps = [neighbour_params(snap, car, snap.branch(False, late)[0])["switch_step"] for late in (False, True)]
    assert steps == [2, 18]
    (pred,) = shield.predictor.predict(snap, [1])  # IDLE
    assert len(pred.branches) == 2
    both = shield.assess(pred)
    pred.branches = pred.branches[:1]
    first_only = shield.assess(pred)
    assert both.margin < first_only.margin - 3.0  # 4.8 m against 10.5 m


def test_the_unmodelled_bound_counts_the_step_highway_env_looks_ahead(empty_env):
    # The bound on an unmodelled vehicle loses one step of its fastest closing, as the modelled
    # gaps do: here a stopped car ahead of the ego at 20 m/s, every vehicle unmodelled.
    env = empty_env
    ego = move_ego(env, ("b", "c", 1), 100.0, 20.0)
    ego.target_speed = 20.0
    place(env, ("b", "c", 1), 140.0, 0.0, target_speed=0.0)
    predictor = Predictor(7, n_neighbours=0)
    snap = predictor.snapshot(env)
    (pred,) = predictor.predict(snap, [1])
    lo, half, v_lo = snap.unmodelled.lo, snap.unmodelled.half, snap.unmodelled.v_lo
    x_e, v_e = pred.traj[0, 0, 1], pred.traj[0, 3, 1]
    assert v_lo[0, 0] == 0.0
    expected = lo[0, 0] - x_e - half[0] - VEHICLE_LENGTH / 2 - v_e * predictor.spec.dt
    assert pred.unmodelled_gap[0] == pytest.approx(expected, abs=1e-9)


def test_a_leader_may_leave_once_an_ego_turning_back_has_left_its_lane(empty_env):
    # The ego is halfway into the upper lane, close behind a slower car on its own lane. highway-env
    # counts the ego on both lanes (within a metre of the edge), so today MOBIL's safety criterion
    # bars the car from moving up in front of it. An ego that turns back (LANE_RIGHT) has left the
    # upper lane by the car's next firing, and the car may go: turning, its box reaches further back
    # along x (hard seed 1100098, decision 75, refuted for want of this branch).
    from shieldopt.shield import Shield
    env = empty_env
    ego = move_ego(env, ("b", "c", 1), 30.0, 8.4)
    ego.position = ego.position + np.array([0.0, -1.9])
    ego.heading = -0.2
    ego.on_state_update()
    ego.target_lane_index = ("b", "c", 0)
    ego.target_speed = 10.0
    assert tuple(ego.lane_index) == ("b", "c", 1)
    car = place(env, ("b", "c", 1), 39.5, 7.1, target_speed=25.0)
    car.timer = car.LANE_CHANGE_DELAY - 10 / env.unwrapped.config["simulation_frequency"]  # fires once, mid-horizon
    shield = Shield("optimisation", 7, drivers="nominal")
    shield.predictor.bind(env)
    snap = shield.predictor.snapshot(env)
    slot = snap.neighbours.index(car)
    keeps_route, slots_keeping = snap.branch(False)  # LANE_RIGHT: back to the ego's lane
    _, slots_leaving = snap.branch(True)  # the other candidates: on into the upper lane
    assert slot in slots_keeping and slot not in slots_leaving
    spec = shield.predictor.spec
    assert neighbour_params(snap, car, keeps_route)["switch_step"] == mobil_firings(car, spec.dt, spec.n_steps)[0]


def test_an_unmodelled_car_merging_off_a_queue_still_brakes_for_it(empty_env):
    # The car merging ahead of the modelled one is still on the merge lane, a stopped car just ahead
    # of it there: MergeHDV.act takes the lower of IDM on both lanes, so it creeps until it is over
    # the lane line. Were it free to speed up, the modelled car behind it would brake too little
    # in the model (hard seed 1100098, decision 75: 0.55 m too far ahead after 1.4 s). Here 0.57 m
    # without it; 0.11 m with it, from the relative speed IDM projects on the turned car's heading.
    env = empty_env
    move_ego(env, ("b", "c", 1), 10.0, 8.0)
    ahead = place(env, ("b", "c", 1), 20.0, 7.0, target_speed=25.0, enable_lane_change=False)
    merging = place(env, scenario.MERGE_LANE, 40.0, 1.3, target_speed=25.0)
    merging.position = merging.position + np.array([0.0, -1.0])
    merging.heading = -0.5
    merging.target_lane_index = ("b", "c", 1)
    place(env, scenario.MERGE_LANE, 47.0, 0.0, target_speed=0.0, enable_lane_change=False)  # the queue
    predictor = Predictor(7, n_neighbours=1)
    snap = predictor.snapshot(env)
    assert snap.neighbours == [ahead]
    (pred,) = predictor.predict(snap, [1])
    i = env.unwrapped.road.vehicles.index(ahead)
    errors = [abs(pred.traj[1, 0, m] - road.vehicles[i].position[0]) for m, road, _ in simulate_plan(env, 1, None, 7)]
    assert max(errors) < 0.15


def test_a_second_change_branch_brakes_for_the_lane_its_first_change_leaves(empty_env):
    # A car changing off the merge lane close behind the obstacle: highway-env brakes it for the
    # obstacle until it is over the lane line. A branch that gives it a second change heads for
    # the lower lane from the start (origin_route) and must still brake for the merge lane it is
    # on (first_route; hard seed 1100002, decision 31: 7.76 m claimed, 6.79 m simulated).
    env = empty_env
    move_ego(env, ("b", "c", 0), 10.0, 8.0)
    car = place(env, scenario.MERGE_LANE, 66.0, 6.0, target_speed=25.0)
    car.target_lane_index = ("b", "c", 1)
    predictor = Predictor(7, n_neighbours=1)
    snap = predictor.snapshot(env)
    assert snap.neighbours == [car]
    q = neighbour_params(snap, car)
    assert q["origin_route"] == q["first_route"] == RAMP
    base = len(EGO_PARAMS)
    branch = snap.params.copy()
    # The second change's parameters, its own change put past the horizon: only the first one runs.
    for name, value in (("origin_route", LOWER), ("target_route", UPPER), ("switch_step", predictor.spec.n_steps)):
        branch[base + NEIGHBOUR_PARAMS.index(name)] = value
    i = env.unwrapped.road.vehicles.index(car)
    simulated = [road.vehicles[i].position[0] for _, road, _ in simulate_plan(env, 1, None, 7)]

    def worst_error(params):
        snap.params = params
        (pred,) = predictor.predict(snap, [1])
        return max(abs(pred.traj[1, 0, m + 1] - x) for m, x in enumerate(simulated))

    assert worst_error(branch) < 0.05
    without = branch.copy()
    without[base + NEIGHBOUR_PARAMS.index("first_route")] = LOWER  # as before: no braking for the merge lane
    assert worst_error(without) > 0.5


def test_the_one_change_roll_out_matches_the_full_one_where_no_car_changes_twice():
    # Columns whose neighbours change lanes at most once run on the cheaper roll-out
    # (Predictor._rollouts); on those it must give the full roll-out's results, bit for bit.
    env = shieldopt.make_env("hard", seed=5)
    env.reset(seed=5)
    rng = np.random.default_rng(5)
    predictor = Predictor(7, 5)
    predictor.bind(env)
    n, m = predictor.n_neighbours, predictor.spec.n_steps
    compared = 0
    for _ in range(25):
        snap = predictor.snapshot(env)
        columns = [snap.candidate_params(a) for a in scenario.ACTIONS]
        columns += [b for a in scenario.ACTIONS for b in snap.branches(a)]
        p = np.array(columns).T
        k = p.shape[1]
        z, u = np.repeat(snap.z0[:, None], k, axis=1), rng.normal(0.0, 2.0, size=(7, k))
        full = split_rollouts(mapped(predictor.fns, "rollout", k)(z, p, u), k, n + 1, m)
        cheap = split_rollouts(mapped(predictor.fns, "rollout_one_change", k)(z, p, u), k, n + 1, m)
        for c in np.flatnonzero(~second_change_columns(p, n)):
            for field in ("traj", "gaps", "dy", "a_ego", "terminal", "dy_target"):
                assert np.array_equal(getattr(full[c], field), getattr(cheap[c], field))
            compared += 1
        env.step(int(rng.integers(5)))
    assert compared > 100


def _brute_reach(x, y, psi, a, b, y_lo, y_hi):
    """Frontmost and rearmost x of a turned rectangle within a band, by dense sampling."""
    s, t = np.meshgrid(np.linspace(-a, a, 401), np.linspace(-b, b, 161))
    px = x + s * np.cos(psi) - t * np.sin(psi)
    py = y + s * np.sin(psi) + t * np.cos(psi)
    inside = (py >= y_lo) & (py <= y_hi)
    return (px[inside].max(), px[inside].min()) if inside.any() else (-np.inf, np.inf)


def test_the_turned_rectangles_reach_in_a_band_matches_sampling_in_the_model_and_the_recheck():
    from shieldopt.model import BIG, _rectangle_reach_in_band
    from shieldopt.recheck import rectangle_reach_in_band
    sym = ca.SX.sym("q", 7)
    model = ca.Function("reach", [sym], [ca.vertcat(*_rectangle_reach_in_band(*[sym[k] for k in range(7)]))])
    rng = np.random.default_rng(0)
    for _ in range(200):
        pose = (rng.uniform(-5, 5), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi), 2.5, 1.0)
        lo = rng.uniform(-4, 3)
        band = (lo, lo + rng.uniform(0.2, 3.0))
        front, rear = _brute_reach(*pose, *band)
        ours = rectangle_reach_in_band(*pose, *band)
        theirs = np.array(model(np.array(pose + band))).ravel()
        if np.isfinite(front):
            # Sampling lands within a grid step of the true extreme.
            assert ours == pytest.approx((front, rear), abs=0.02) and theirs == pytest.approx((front, rear), abs=0.02)
        else:
            assert ours == (-np.inf, np.inf) and tuple(theirs) == (-BIG, BIG)


def test_the_obstacle_gap_is_the_box_gap_for_an_ego_that_is_not_turned(empty_env):
    ego = move_ego(empty_env, scenario.MERGE_LANE, 60.0, 8.0)
    obstacle = empty_env.unwrapped.road.objects[0]
    predictor = Predictor(1)
    (pred,) = predictor.predict(predictor.snapshot(empty_env), [1])
    bumper = obstacle.position[0] - obstacle.LENGTH / 2 - (pred.traj[0, 0, 1] + ego.LENGTH / 2)
    closing = pred.traj[0, 3, 1] * predictor.spec.dt
    assert pred.gaps[-1, 0] == pytest.approx(bumper - closing, abs=1e-9)


def test_a_turned_ego_near_the_merge_lane_end_is_not_held_to_its_box_against_the_obstacle(empty_env):
    # Slow, turned out of the merge lane and halfway across its line, 6 m behind the obstacle: the
    # box of the turned ego reaches 1.6 m past its rectangle towards the obstacle. The model and the
    # re-check both take the rectangle.
    from shieldopt.recheck import clearances, obstacle_gap
    obstacle = empty_env.unwrapped.road.objects[0]
    ego = move_ego(empty_env, scenario.MERGE_LANE, 60.0, 3.0)
    ego.position = np.array([obstacle.position[0] - 6.0, 6.0])
    ego.heading = -0.6
    ego.on_state_update()
    dt = 1 / 15
    box_gap, clear = clearances(ego, obstacle, dt)
    own_gap = obstacle_gap(ego, obstacle, 0.5, dt)
    assert clear < 0 and own_gap > box_gap + 1.0  # overlapping in y, and far less near in x
    predictor = Predictor(1)
    (pred,) = predictor.predict(predictor.snapshot(empty_env), [1])
    ego_box_reach = 2.5 * np.cos(0.6) + 1.0 * np.sin(0.6)
    box_after_first_step = obstacle.position[0] - 1.0 - (pred.traj[0, 0, 1] + ego_box_reach)
    assert pred.gaps[-1, 0] > box_after_first_step + 0.5


def test_each_branch_names_the_rule_that_made_it():
    from shieldopt.shield import DRIVER_BOUNDS
    env = shieldopt.make_env("hard", seed=3, drivers="family")
    env.reset()
    snap = Predictor(7, bounds=DRIVER_BOUNDS["family"]).snapshot(env)
    record = snap.branch_record(1)
    assert record["worlds"] == ["lower", "upper"]
    changes = [c for version in record["cut_ins"] for c in version["changes"]]
    assert changes and all(c["rule"] in BRANCH_RULES for c in changes)
    assert {c["vehicle"] for c in changes} <= {j for j, v in enumerate(snap.neighbours) if v is not None}
    assert Predictor(7).snapshot(env).branch_record(1)["worlds"] == ["nominal"]


def _egos_lanes(snap, ego) -> set[int]:
    """The lane numbers of the ego's lane and of every lane its candidates lead to."""
    return {scenario.lane_number(t[2]) for t in snap.ego_targets.values()} | {scenario.lane_number(ego.lane_index)}


def _along_egos_lane(ego, v) -> float:
    return ego.lane.local_coordinates(v.position)[0]


def _nearest_ahead(env, keep):
    """The nearest vehicle ahead of the ego along its lane, within the perception distance, that `keep`
    accepts; None if there is none."""
    base = env.unwrapped
    ego = base.vehicle
    s_e = _along_egos_lane(ego, ego)
    ahead = [v for v in base.road.vehicles if v is not ego and keep(v) and _along_egos_lane(ego, v) >= s_e
             and np.linalg.norm(v.position - ego.position) < base.PERCEPTION_DISTANCE]
    return min(ahead, key=lambda v: _along_egos_lane(ego, v)) if ahead else None


def test_the_leader_on_each_of_the_egos_lanes_is_always_modelled():
    """However many cars are nearer beside, the nearest one ahead on the ego's lane and on every lane
    its candidates lead to is one of the modelled neighbours (it would otherwise have no terminal
    condition). Hard traffic, with two modelled neighbours so that the rule has to bite."""
    env = shieldopt.make_env("hard", seed=2)
    env.reset()
    predictor = Predictor(7, n_neighbours=2)
    bit = 0
    for _ in range(25):
        snap = predictor.snapshot(env)
        ego = env.unwrapped.vehicle
        for lane in _egos_lanes(snap, ego):
            leader = _nearest_ahead(env, lambda v: scenario.lane_number(v.lane_index) == lane)
            if leader is not None:
                assert any(v is leader for v in snap.neighbours)
                s_e = _along_egos_lane(ego, ego)
                nearest = sorted((v for v in env.unwrapped.road.vehicles if v is not ego),
                                 key=lambda v: abs(_along_egos_lane(ego, v) - s_e))[:2]
                bit += not any(v is leader for v in nearest)
        _, _, terminated, truncated, _ = env.step(1)
        if terminated or truncated:
            break
    assert bit > 0  # some leader was not among the two nearest, and was modelled all the same


def test_the_nearest_car_changing_onto_each_of_the_egos_lanes_is_modelled():
    """A car ahead changing onto the ego's lane, or a lane its candidates lead to, will be a leader
    there: it is modelled, so that it has a terminal condition (traced: a car creeping off the
    merge-lane queue into the lane ahead, left out for nearer cars, was side-swiped by a plan that
    drove past it; hard mode, nominal drivers, verify seed 15)."""
    env = shieldopt.make_env("hard", seed=2, drivers="family")  # the family's drivers change lanes more often
    env.reset()
    predictor = Predictor(7, n_neighbours=5)
    checked = 0
    for _ in range(200):
        snap = predictor.snapshot(env)
        for lane in _egos_lanes(snap, env.unwrapped.vehicle):
            nearest = _nearest_ahead(env, lambda v: scenario.lane_number(v.target_lane_index) == lane
                                     != scenario.lane_number(v.lane_index))
            if nearest is not None:
                assert any(v is nearest for v in snap.neighbours)
                checked += 1
        _, _, terminated, truncated, _ = env.step(1)
        if terminated or truncated:
            env.reset()
    assert checked > 0  # some car was changing onto one of the ego's lanes ahead


def _upper_branch_roll_out(predictor, snap, action=1):
    """The upper world's roll-out of the first version of the cut-in branch for `action` (no correction)."""
    p = snap.branch(snap.leaves_route(action))[0].copy()
    p[0], p[1] = snap.ego_targets[action][:2]
    return predictor._rollouts(snap.z0, snap.upper_world(p)[:, None], np.zeros((predictor.spec.horizon, 1)))[0]


def test_a_keeps_clear_driver_waits_to_cut_in_until_clear_of_the_ego(empty_env):
    # A faster car beside the ego, 4 m ahead centre to centre: the box holds soft drivers whose MOBIL
    # would change onto the ego's lane now (results/shield/family_cut_ins.md). With family bounds
    # the branch's change starts at its firing, into the ego's side; with family-clear bounds it
    # waits until the car (in the upper world, pulling ahead) is more than a length and
    # KEEP_CLEAR_GAP ahead, then goes on.
    env = empty_env
    move_ego(env, ("b", "c", 1), 100.0, 15.0)
    car = place(env, ("b", "c", 0), 104.0, 21.0, target_speed=21.0)
    dt = 1.0 / env.unwrapped.config["simulation_frequency"]
    car.timer = car.LANE_CHANGE_DELAY - 1.5 * dt  # fires at step 2 (with bounds, the box's shortest delay: at once)
    rolls = {}
    for bounds in ("family", "family-clear"):
        predictor = Predictor(7, bounds=DRIVER_BOUNDS[bounds])
        snap = predictor.snapshot(env)
        change = neighbour_params(snap, car, snap.branch(False)[0])
        assert (change["target_route"], change["keeps_clear"]) == (LOWER, float(bounds == "family-clear"))
        rolls[bounds] = _upper_branch_roll_out(predictor, snap)
    j = 1 + snap.neighbours.index(car)
    ys = {b: r.traj[j, 1] for b, r in rolls.items()}  # the car's y; the ego's lane is at y = 4
    ahead = rolls["family-clear"].traj[j, 0] - rolls["family-clear"].traj[0, 0]
    alongside = np.abs(ahead) <= VEHICLE_LENGTH + KEEP_CLEAR_GAP - KEEP_CLEAR_GAP_MARGIN
    first_clear = int(np.argmin(alongside))
    assert 2 < first_clear < predictor.spec.n_steps - 3  # alongside at the firing, clear within the horizon
    assert not alongside[first_clear:].any()
    assert ys["family"][first_clear] > 0.05  # the whole box's driver is turning into the ego by then
    assert np.all(np.abs(ys["family-clear"][:first_clear + 1]) < 1e-9)  # the keeps-clear one has waited
    assert ys["family-clear"][-1] > 0.05  # and then changes


def test_the_keeps_clear_rule_is_the_same_in_the_model_and_in_traffic():
    # physics.refuses_change serves MergeHDV.clear_of (numeric) and the roll-out (symbolic).
    along = ca.SX.sym("along")
    symbolic = ca.Function("refuses", [along], [physics.refuses_change(SYMBOLIC, along, 5.0, 5.0, 0.25)])
    for d in np.linspace(-8.0, 8.0, 321):
        assert bool(float(symbolic(d))) == physics.refuses_change(NUMERIC, d, 5.0, 5.0, 0.25)
        assert physics.refuses_change(NUMERIC, d, 5.0, 5.0) == (abs(d) <= 5.0 + KEEP_CLEAR_GAP)


def test_the_safe_entry_rule_is_the_same_in_the_model_and_in_traffic():
    # physics.refuses_unsafe_entry serves MergeHDV.clear_of (numeric) and the roll-out (symbolic).
    along, v_me, v_other = ca.SX.sym("along"), ca.SX.sym("v_me"), ca.SX.sym("v_other")
    symbolic = ca.Function("refuses", [along, v_me, v_other],
                           [physics.refuses_unsafe_entry(SYMBOLIC, along, 5.0, 5.0, v_me, v_other, 0.25)])
    rng = np.random.default_rng(3)
    refused = 0
    for d, a, b in zip(rng.uniform(-60, 60, 2000), rng.uniform(0, 32, 2000), rng.uniform(0, 32, 2000)):
        numeric = physics.refuses_unsafe_entry(NUMERIC, d, 5.0, 5.0, a, b, 0.25)
        assert bool(float(symbolic(d, a, b))) == numeric
        refused += numeric
    assert 0 < refused < 2000
    # Behind a car as fast, KEEP_CLEAR_GAP is all it asks; behind a standing one, its own braking distance.
    assert not physics.refuses_unsafe_entry(NUMERIC, 5.0 + KEEP_CLEAR_GAP + 0.01, 5.0, 5.0, 20.0, 20.0)
    assert physics.refuses_unsafe_entry(NUMERIC, 5.0 + 30.0, 5.0, 5.0, 20.0, 0.0)  # 20²/12 = 33.3 m needed
    # In front of a faster follower, that one's braking distance at ENTRY_FOLLOWER_BRAKING.
    assert physics.refuses_unsafe_entry(NUMERIC, -(5.0 + 10.0), 5.0, 5.0, 15.0, 25.0)


def test_the_safe_entry_rule_covers_the_egos_braking_continuation(empty_env):
    # A family-safe change that starts in front of the ego leaves it the gap its braking continuation
    # needs behind a leader braking at ACC_MAX (the terminal condition's, Shield.terminal_slack), so a
    # change still held back at the end of the horizon needs no terminal condition of its own.
    from shieldopt.plan import stopping_distance
    predictor = Predictor(7)
    predictor.bind(empty_env)
    spec = predictor.spec
    for v in np.linspace(0.01, 40.0, 2000):
        allowed = v * v / (2 * physics.ENTRY_FOLLOWER_BRAKING) + KEEP_CLEAR_GAP - KEEP_CLEAR_GAP_MARGIN
        assert stopping_distance(v, -6.0, spec)[0] < allowed


def test_a_safe_entry_driver_waits_to_cut_in_behind_the_ego_until_it_could_stop(empty_env):
    # A car 20 m behind the ego on the next lane at 25 m/s, the ego at 10: behind it on the ego's lane
    # it would need 25²/12 − 10²/12 = 44 m to stop if the ego braked hard. A family-clear driver
    # changes (more than a length and KEEP_CLEAR_GAP apart); a family-safe one waits, and its change
    # is still held back at the end of the horizon (Prediction.waiting).
    env = empty_env
    move_ego(env, ("b", "c", 1), 100.0, 10.0)
    car = place(env, ("b", "c", 0), 80.0, 25.0, target_speed=25.0)
    rolls = {}
    for bounds in ("family-clear", "family-safe"):
        predictor = Predictor(7, bounds=DRIVER_BOUNDS[bounds])
        snap = predictor.snapshot(env)
        change = neighbour_params(snap, car, snap.branch(False)[0])
        assert (change["target_route"], change["keeps_clear"]) == (LOWER, 1.0)
        rolls[bounds] = _upper_branch_roll_out(predictor, snap)
    j = snap.neighbours.index(car)
    ys = {b: r.traj[1 + j, 1] for b, r in rolls.items()}  # the car's y; the ego's lane is at y = 4
    assert ys["family-clear"][-1] > 0.05 and not rolls["family-clear"].waiting[j]
    assert np.all(np.abs(ys["family-safe"]) < 1e-9) and rolls["family-safe"].waiting[j]
    assert rolls["family-safe"].heading_to_ego_route[j]


@pytest.mark.parametrize("lane, bounds", [(("b", "c", 0), True), (scenario.MERGE_LANE, False)])
def test_the_unmodelled_bound_counts_only_where_the_vehicle_can_reach_the_egos_side(empty_env, lane, bounds):
    # A stopped car 30 m ahead, unmodelled: on the ego's lane it bounds the gap; in the merge lane's
    # queue two lanes over (beside the lane the ego may change to) it cannot drive 4 m sideways
    # within the horizon, and does not.
    env = empty_env
    move_ego(env, ("b", "c", 0), 100.0, 20.0)
    place(env, lane, 130.0, 0.0, target_speed=0.0)
    predictor = Predictor(7, n_neighbours=0)
    snap = predictor.snapshot(env)
    assert snap.unmodelled is not None and snap.unmodelled.drift[0, -1] < 4.0
    (pred,) = predictor.predict(snap, [1])
    assert np.isfinite(pred.unmodelled_gap).all() == bounds
    assert np.isinf(pred.unmodelled_gap).all() == (not bounds)


@pytest.mark.parametrize("retries", [True, False])
def test_a_car_stopped_on_the_merge_lane_may_still_cut_in(empty_env, retries):
    # MOBIL skips a stopped car, but MergeHDV retries its merge when stopped on the merge lane: with
    # driver bounds that retry is a possible cut-in onto the lane beside (hard 5765944965020759936/29,
    # a queue car crept off into an ego changing beside it). A car that does not retry has none.
    env = empty_env
    ego = move_ego(env, ("b", "c", 1), 20.0, 10.0)
    car = place(env, scenario.MERGE_LANE, 45.0, 0.0, target_speed=0.0)
    car.retry_stopped_merge = retries
    geometry = Geometry.from_network(env.unwrapped.road.network)
    arrays = RoadArrays.of(env.unwrapped.road, geometry, DRIVER_BOUNDS["family-clear"])
    dt = 1.0 / env.unwrapped.config["simulation_frequency"]
    found = possible_cut_ins(car, arrays, arrays.index(car), env.unwrapped.road.network, dt, 21, arrays.index(ego),
                             {LOWER}, car.lane_index)
    assert bool(found) == retries
    assert all(tuple(lane) == ("b", "c", 1) for lane, _ in found)


def test_a_crashed_car_that_another_may_still_push_gets_that_reach(empty_env, monkeypatch):
    # Two crashed cars sliding against each other beside the ego: highway-env pushes them apart each
    # step (`impact`), and one slid 1.9 m sideways into the ego's lane (hard 5814502206369462575,
    # safe-sacd, nominal drivers). Each gets half the pair's remaining travel (speed x 1 s each).
    env = empty_env
    road = env.unwrapped.road
    move_ego(env, ("b", "c", 0), 100.0, 10.0)
    sliding = place(env, ("b", "c", 1), 125.0, 6.0, enable_lane_change=False)
    other = place(env, ("b", "c", 1), 130.0, 2.0, enable_lane_change=False)
    assert crash_push(sliding, road) == 0.0  # nothing has crashed
    sliding.crashed = True
    assert crash_push(sliding, road) == 0.0  # the other is not crashed: touching it is a new crash
    other.crashed = True
    assert crash_push(sliding, road) == pytest.approx((6.0 + 2.0) / 2)
    other.position = other.position + np.array([40.0, 0.0])  # out of reach of each other
    assert crash_push(sliding, road) == 0.0
    other.position = other.position - np.array([40.0, 0.0])
    # The model widens the crashed car's box by that reach: the lateral clearance shrinks by it.
    predictor = Predictor(7, 5)
    predictor.bind(env)
    (pred,) = predictor.predict(predictor.snapshot(env), [1])
    j = 0 if pred.traj[1, 0, 0] == pytest.approx(sliding.position[0]) else 1
    monkeypatch.setattr("shieldopt.predictor.crash_push", lambda v, road: 0.0)
    (unpushed,) = predictor.predict(predictor.snapshot(env), [1])
    assert unpushed.dy[j, 0] - pred.dy[j, 0] == pytest.approx(4.0)
