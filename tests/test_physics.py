"""The drivers' physics (shieldopt.physics): one formula for both sides, and bounds that bound."""

import casadi as ca
import numpy as np
import pytest
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

import shieldopt
from shieldopt import physics
from shieldopt.physics import NUMERIC, SYMBOLIC, Driver, DriverBounds
from shieldopt.predictor import Predictor
from shieldopt.shield import DRIVER_BOUNDS
from shieldopt.traffic import DRIVER_FAMILY

FAMILY = DRIVER_BOUNDS["family"]
SPEED_LIMIT = 30.0


def _states(rng, n=400):
    """(v, d, v_front) over the states IDM meets: slow and fast, near and far, closing and opening."""
    return zip(rng.uniform(0, 32, n), rng.uniform(0.5, 120, n), rng.uniform(0, 32, n))


def _symbolic(fn_of_symbols):
    v, d, vf = ca.SX.sym("v"), ca.SX.sym("d"), ca.SX.sym("vf")
    return ca.Function("f", [v, d, vf], list(fn_of_symbols(v, d, vf)))


def test_numeric_and_symbolic_idm_agree():
    rng = np.random.default_rng(0)
    nominal = _symbolic(lambda v, d, vf: [physics.idm(SYMBOLIC, v, 25.0, d, vf, True)])
    bounds = _symbolic(lambda v, d, vf: physics.idm_bounds(SYMBOLIC, FAMILY, SPEED_LIMIT, v, d, vf, True))
    for v, d, vf in _states(rng):
        assert float(nominal(v, d, vf)) == pytest.approx(physics.idm(NUMERIC, v, 25.0, d, vf, True), rel=1e-13, abs=1e-13)
        lo, hi = (float(x) for x in bounds(v, d, vf))
        lo_n, hi_n = physics.idm_bounds(NUMERIC, FAMILY, SPEED_LIMIT, v, d, vf, True)
        assert (lo, hi) == pytest.approx((lo_n, hi_n), rel=1e-13, abs=1e-13)


def test_idm_is_highway_envs():
    """physics.idm with a driver's parameters is IDMVehicle.acceleration of a vehicle with them."""
    road = Road(RoadNetwork())
    road.network.add_lane("a", "b", StraightLane([0, 0], [1000, 0], speed_limit=SPEED_LIMIT))
    rng = np.random.default_rng(1)
    for v, d, vf in _states(rng, 100):
        me = IDMVehicle(road, [100.0, 0.0], speed=v, target_speed=float(rng.uniform(22, 30)))
        front = IDMVehicle(road, [100.0 + d, 0.0], speed=vf)
        driver = Driver(*(float(rng.uniform(*DRIVER_FAMILY[k])) for k in
                          ("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED")))
        me.COMFORT_ACC_MAX, me.COMFORT_ACC_MIN = driver.comfort_acc_max, driver.comfort_acc_min
        me.DISTANCE_WANTED, me.TIME_WANTED = driver.distance_wanted, driver.time_wanted
        expected = me.acceleration(me, front)
        got = physics.idm(NUMERIC, v, min(me.target_speed, SPEED_LIMIT), d, vf, True, driver=driver)
        assert got == pytest.approx(expected, rel=1e-12, abs=1e-12)


def _drivers(rng, family, n):
    keys = ("COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED", "TIME_WANTED")
    for _ in range(n):
        yield Driver(*(float(rng.uniform(*family[k])) for k in keys)), float(rng.uniform(*family["target_speed"]))


def test_bounds_hold_every_driver_in_the_box():
    rng = np.random.default_rng(2)
    corners = [Driver(a, -b, s0, t) for a in (1.0, 4.0) for b in (1.0, 6.0) for s0 in (7.0, 15.0) for t in (0.5, 2.0)]
    for v, d, vf in _states(rng, 300):
        lo, hi = physics.idm_bounds(NUMERIC, FAMILY, SPEED_LIMIT, v, d, vf, True)
        free_lo, free_hi = physics.idm_bounds(NUMERIC, FAMILY, SPEED_LIMIT, v, d, vf, False)
        drivers = list(_drivers(rng, DRIVER_FAMILY, 20)) + [(c, v0) for c in corners for v0 in (22.0, 30.0)]
        for driver, v0 in drivers:
            acc = physics.idm(NUMERIC, v, min(v0, SPEED_LIMIT), d, vf, True, driver=driver)
            assert lo - 1e-9 <= acc <= hi + 1e-9
            free = physics.idm(NUMERIC, v, min(v0, SPEED_LIMIT), d, vf, False, driver=driver)
            assert free_lo - 1e-9 <= free <= free_hi + 1e-9


def test_a_driver_outside_the_box_can_fall_outside_its_bounds():
    """The negative control: the bounds are the box's, not any driver's."""
    rng = np.random.default_rng(3)
    outside = Driver(comfort_acc_max=1.0, comfort_acc_min=-1.0, distance_wanted=30.0, time_wanted=4.0)
    below = sum(physics.idm(NUMERIC, v, 25.0, d, vf, True, driver=outside)
                < physics.idm_bounds(NUMERIC, FAMILY, SPEED_LIMIT, v, d, vf, True)[0] - 1e-9
                for v, d, vf in _states(rng, 200))
    assert below > 0


def test_a_fixed_standstill_and_a_known_desired_speed():
    lo, hi = physics.idm_bounds(NUMERIC, FAMILY, SPEED_LIMIT, 5.0, 8.0, 0.0, True, standstill=6.0, desired=(20.0, 20.0))
    driver = Driver(comfort_acc_max=2.0, comfort_acc_min=-3.0, distance_wanted=6.0, time_wanted=1.0)
    assert lo <= physics.idm(NUMERIC, 5.0, 20.0, 8.0, 0.0, True, driver=driver) <= hi


def test_the_family_box_is_the_samplers_and_bad_boxes_are_refused():
    assert FAMILY.to_dict()["time_wanted"] == list(DRIVER_FAMILY["TIME_WANTED"])
    env = shieldopt.make_env("hard", drivers="family")
    env.reset(seed=3)
    hdvs = [v for v in env.unwrapped.road.vehicles if v is not env.unwrapped.vehicle]
    assert hdvs and all(FAMILY.contains(v) for v in hdvs)
    with pytest.raises(ValueError, match="time_wanted"):
        DriverBounds.of({**DRIVER_FAMILY, "TIME_WANTED": (2.0, 1.0)})


@pytest.mark.parametrize("seed", [3, 11])
def test_the_two_worlds_bracket_family_drivers(seed):
    """With family bounds, every same-lane neighbour's x in highway-env's own roll-out of the sampled
    drivers lies between its lower-world and upper-world predictions (IDLE, no correction)."""
    env = shieldopt.make_env("hard", drivers="family")
    env.reset(seed=seed)
    predictor, nominal = Predictor(5, bounds=FAMILY), Predictor(5)
    checked = nominal_off = 0
    done = False
    for _ in range(4):  # a few decisions into the episode
        if done:
            break
        snap, nominal_snap = predictor.snapshot(env), nominal.snapshot(env)
        spec = predictor.spec
        still = np.zeros((spec.horizon, 1))
        guess = nominal._rollouts(nominal_snap.z0, nominal_snap.candidate_params(1)[:, None], still)[0]
        lower = predictor._rollouts(snap.z0, snap.candidate_params(1)[:, None], np.zeros((spec.horizon, 1)))[0]
        upper = predictor._rollouts(snap.z0, snap.upper_world(snap.candidate_params(1))[:, None],
                                    np.zeros((spec.horizon, 1)))[0]
        lanes = {id(v): (tuple(v.lane_index), tuple(v.target_lane_index)) for v in snap.neighbours if v is not None}
        for k in range(spec.horizon):
            _, _, terminated, truncated, _ = env.step(1)
            done = terminated or truncated
            if done:
                break
            m = (k + 1) * spec.steps_per_action
            for j, v in enumerate(snap.neighbours):
                if (v is None or v.crashed or lanes[id(v)][1] != tuple(v.target_lane_index)
                        or lanes[id(v)][0][2] != v.lane_index[2]):
                    continue  # lane changes are the branches' business
                x = float(v.position[0])
                assert lower.traj[1 + j, 0, m] - 1e-6 <= x <= upper.traj[1 + j, 0, m] + 1e-6, (seed, k, j)
                checked += 1
                nominal_off += abs(guess.traj[1 + j, 0, m] - x) > 0.01  # the negative control
    assert checked > 20 and nominal_off > 0  # the nominal model, which reads each HDV's own target speed, misses


def test_bounds_are_attained_by_drivers_of_the_box():
    """Exact, not merely sound: a grid of drivers in the box comes close to each bound (the grid's
    spacing is what is left), where the old interval estimate missed by metres per second squared."""
    rng = np.random.default_rng(4)
    grid = [Driver(a, b, s0, t) for a in np.linspace(1.0, 4.0, 31) for b in np.linspace(-6.0, -1.0, 5)
            for s0 in np.linspace(7.0, 15.0, 5) for t in np.linspace(0.5, 2.0, 4)]
    misses = []
    for v, d, vf in _states(rng, 25):
        lo, hi = physics.idm_bounds(NUMERIC, FAMILY, SPEED_LIMIT, v, d, vf, True)
        values = [physics.idm(NUMERIC, v, v0, d, vf, True, driver=driver) for driver in grid for v0 in (22.0, 30.0)]
        misses.append(max(min(values) - lo, hi - max(values)))
    assert max(misses) < 0.1 and np.median(misses) < 0.02
