"""The declared family of human drivers (SPEC §6.3): `drivers="family"` samples each HDV's parameters."""

from __future__ import annotations

import numpy as np
import pytest

import shieldopt
from shieldopt.traffic import DRIVER_FAMILY, HDV_PARAMETERS

NAMES = list(DRIVER_FAMILY)


def _parameters(env) -> np.ndarray:
    return np.array([[getattr(v, name) for name in NAMES] for v in env.unwrapped.road.vehicles[1:]])


def _placement(env) -> np.ndarray:
    return np.array([[*v.position, v.speed] for v in env.unwrapped.road.vehicles])


def test_family_parameters_lie_in_their_ranges_and_vary():
    env = shieldopt.make_env("hard", seed=0, drivers="family")
    rows = []
    for _ in range(20):
        env.reset()
        rows.append(_parameters(env))
    params = np.vstack(rows)
    lo, hi = np.array([DRIVER_FAMILY[n] for n in NAMES]).T
    assert np.all(params >= lo) and np.all(params <= hi)
    # uniform over each range: every decile of every parameter is hit over ~280 draws
    deciles = np.floor((params - lo) / (hi - lo) * 10).clip(0, 9)
    assert all(len(np.unique(deciles[:, k])) == 10 for k in range(len(NAMES)))


def test_family_parameters_follow_the_env_seed():
    a, b, c = (shieldopt.make_env("medium", seed=s, drivers="family") for s in (5, 5, 6))
    for env in (a, b, c):
        env.reset()
    np.testing.assert_array_equal(_parameters(a), _parameters(b))
    assert _parameters(a).shape != _parameters(c).shape or not np.array_equal(_parameters(a), _parameters(c))


def test_family_drivers_meet_the_same_traffic_as_nominal_ones():
    family, nominal = (shieldopt.make_env("hard", seed=9, drivers=d) for d in ("family", "nominal"))
    for env in (family, nominal):
        env.reset()
    np.testing.assert_array_equal(_placement(family), _placement(nominal))


def test_nominal_drivers_keep_highway_envs_parameters():
    env = shieldopt.make_env("hard", seed=1)
    env.reset()
    for v in env.unwrapped.road.vehicles[1:]:
        for name, value in HDV_PARAMETERS.items():
            assert getattr(v, name) == value
        assert "TIME_WANTED" not in vars(v)


@pytest.mark.parametrize("fast", [True, False])
def test_family_drivers_act_on_their_own_parameters(fast):
    """A patient driver (long headway) keeps a larger gap than an impatient one behind the same leader."""
    gaps = []
    for time_wanted in (0.5, 2.0):
        env = shieldopt.make_env("easy", seed=2, hdv_count=2, drivers="family", fast_simulation=fast)
        env.reset()
        road = env.unwrapped.road
        ego, leader, follower = road.vehicles
        lane = road.network.get_lane(("a", "b", 1))
        ego.position = road.network.get_lane(("a", "b", 0)).position(10.0, 0.0)
        leader.position, follower.position = lane.position(100.0, 0.0), lane.position(60.0, 0.0)
        leader.lane_index = follower.lane_index = leader.target_lane_index = follower.target_lane_index = ("a", "b", 1)
        leader.lane = follower.lane = lane
        leader.speed = follower.speed = 25.0
        leader.target_speed, follower.target_speed = 20.0, 30.0
        follower.TIME_WANTED = time_wanted
        for v in (leader, follower):
            v.enable_lane_change = False
        for _ in range(30):
            env.step(1)
        gaps.append(follower.lane_distance_to(leader))
    assert gaps[1] > gaps[0] + 10.0


def test_a_family_driver_cuts_into_the_egos_box_where_the_nominal_driver_does_not():
    """SPEC §6.3's family holds drivers whose MOBIL (highway-env's own) changes lanes onto the ego with the
    two boxes overlapping: a soft driver's IDM desired gap s0 + v·T + v·Δv/(2√(ab)) for the ego behind it
    is near 0 when it is about 2 m/s faster than a 15 m/s ego, so the ego's braking it imposes is small at
    any distance. No plan of the ego's is safe against such a driver beside it (scripts/family_cut_ins.py)."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.controller import ControlledVehicle

    from shieldopt.traffic import MergeHDV

    road = Road(network=RoadNetwork.straight_road_network(lanes=2, length=1000), np_random=np.random.default_rng(0))
    lane0, lane1 = (road.network.get_lane(("0", "1", k)) for k in (0, 1))
    ego = ControlledVehicle(road, lane0.position(300.0, 0.0), speed=15.0, target_speed=25.0)
    driver = MergeHDV(road, lane1.position(301.0, 0.0), speed=17.0, target_speed=26.0)  # 1 m ahead: side by side
    slow_leader = IDMVehicle(road, lane1.position(330.0, 0.0), speed=12.0)  # the incentive to change
    road.vehicles.extend([ego, driver, slow_leader])
    soft = {"TIME_WANTED": 0.5, "DISTANCE_WANTED": 7.0, "COMFORT_ACC_MAX": 1.0, "COMFORT_ACC_MIN": -1.0,
            "POLITENESS": 0.0, "LANE_CHANGE_MIN_ACC_GAIN": 0.0, "LANE_CHANGE_MAX_BRAKING_IMPOSED": 5.0}
    assert all(DRIVER_FAMILY[name][0] <= value <= DRIVER_FAMILY[name][1] for name, value in soft.items())
    assert driver.mobil(ego.lane_index) is False  # highway-env's nominal driver: the ego would brake too hard
    for name, value in soft.items():
        setattr(driver, name, value)
    assert abs(driver.position[0] - ego.position[0]) < ControlledVehicle.LENGTH  # the boxes overlap along x
    assert driver.mobil(ego.lane_index) is True
    driver.keeps_clear = True  # drivers="family-clear": the same driver, who also keeps a bumper gap
    assert driver.mobil(ego.lane_index) is False


def test_a_safe_entry_driver_refuses_a_cut_in_it_could_not_stop_from():
    # A soft driver at 25 m/s, 20 m behind a slow ego on the next lane, closing on a slower car: MOBIL
    # and the keeps-clear rule let it change behind the ego, where it would need 25²/12 − 10²/12 = 44 m
    # to stop if the ego braked hard. A safe-entry driver (drivers="family-safe") refuses.
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle
    from highway_env.vehicle.controller import ControlledVehicle

    from shieldopt.traffic import MergeHDV

    road = Road(network=RoadNetwork.straight_road_network(lanes=2, length=1000), np_random=np.random.default_rng(0))
    lane0, lane1 = (road.network.get_lane(("0", "1", k)) for k in (0, 1))
    ego = ControlledVehicle(road, lane0.position(320.0, 0.0), speed=10.0, target_speed=10.0)
    driver = MergeHDV(road, lane1.position(300.0, 0.0), speed=25.0, target_speed=28.0)
    slow_leader = IDMVehicle(road, lane1.position(312.0, 0.0), speed=5.0)  # braking hard for it: MOBIL gains by changing
    road.vehicles.extend([ego, driver, slow_leader])
    soft = {"TIME_WANTED": 0.5, "DISTANCE_WANTED": 7.0, "COMFORT_ACC_MAX": 1.0, "COMFORT_ACC_MIN": -1.0,
            "POLITENESS": 0.0, "LANE_CHANGE_MIN_ACC_GAIN": 0.0, "LANE_CHANGE_MAX_BRAKING_IMPOSED": 5.0}
    for name, value in soft.items():
        setattr(driver, name, value)
    driver.keeps_clear = True
    assert driver.mobil(ego.lane_index) is True  # family-clear: a length and KEEP_CLEAR_GAP apart is enough
    driver.safe_entries = True
    assert driver.mobil(ego.lane_index) is False


def test_family_safe_drivers_are_the_family_drivers_entering_safely():
    clear, safe = (shieldopt.make_env("hard", seed=4, drivers=kind) for kind in ("family-clear", "family-safe"))
    for env in (clear, safe):
        env.reset()
    np.testing.assert_array_equal(_parameters(clear), _parameters(safe))
    assert all(v.keeps_clear and v.safe_entries for v in safe.unwrapped.road.vehicles[1:])
    assert not any(v.safe_entries for v in clear.unwrapped.road.vehicles[1:])


def test_family_clear_drivers_are_the_family_drivers_keeping_clear():
    family, clear = (shieldopt.make_env("hard", seed=4, drivers=kind) for kind in ("family", "family-clear"))
    for env in (family, clear):
        env.reset()
    np.testing.assert_array_equal(_parameters(family), _parameters(clear))
    np.testing.assert_array_equal(_placement(family), _placement(clear))
    assert all(v.keeps_clear for v in clear.unwrapped.road.vehicles[1:])
    assert not any(v.keeps_clear for v in family.unwrapped.road.vehicles[1:])



# The driver behind the family-clear collision of results/shield/guarantee.md (hard 4403055138419980030).
GUARANTEE_CRASH_DRIVER = {"COMFORT_ACC_MAX": 1.5383792856042346, "COMFORT_ACC_MIN": -3.56102420165363,
                          "DISTANCE_WANTED": 7.690667546765029, "TIME_WANTED": 0.7317163912031353,
                          "target_speed": 29.598091427860425}


def test_a_family_corner_driver_rear_ends_a_standing_car_where_the_nominal_driver_stops():
    """SPEC §6.3's box holds IDM drivers that brake too late for a standing car: with a small a and a
    large b the braking term a·(s*/d)² grows late and highway-env's ACC_MAX clip caps it. While the ego
    stands in the merge lane's queue no plan of its keeps such a follower off it
    (scripts/standing_car.py). highway-env's own IDM, alone on a straight lane."""
    from shieldopt.collisions import LATE_BRAKER_GAP, standing_car_gap

    late = {"COMFORT_ACC_MAX": 1.0, "COMFORT_ACC_MIN": -6.0, "DISTANCE_WANTED": 7.0, "TIME_WANTED": 0.5,
            "target_speed": 22.0}
    assert all(DRIVER_FAMILY[name][0] <= value <= DRIVER_FAMILY[name][1] for name, value in late.items())
    assert standing_car_gap(late, 0.0) <= 0.0  # touches it, from rest 400 m behind
    assert standing_car_gap({"target_speed": 26.0}, 0.0) > 3.0  # the nominal driver stops well short
    # The driver of the family-clear collision stops a hand's width short; on the merge road it touched.
    assert 0.0 < standing_car_gap(GUARANTEE_CRASH_DRIVER, 20.0) < LATE_BRAKER_GAP


def test_a_standing_ego_rear_ended_by_a_late_braker_is_named_so():
    from shieldopt.collisions import classify_collision, rear_ended_by_a_late_braker

    env = shieldopt.make_env("hard", seed=3, drivers="family")
    env.reset(seed=3)
    base = env.unwrapped
    ego = base.vehicle
    follower = min((v for v in base.road.vehicles if v is not ego), key=lambda v: abs(v.position[1] - ego.position[1]))
    base.road.vehicles = [ego, follower]
    follower.position = ego.position - np.array([4.9, 0.0])  # touching it from behind
    ego.speed, follower.speed, ego.crashed = 0.0, 2.0, True
    assert classify_collision(env) == "rear-ended"
    for name, value in GUARANTEE_CRASH_DRIVER.items():
        setattr(follower, name, value)
    assert rear_ended_by_a_late_braker(env)
    follower.COMFORT_ACC_MIN = -2.0  # the same driver, braking early: it stops well short of a standing car
    assert not rear_ended_by_a_late_braker(env)
    follower.COMFORT_ACC_MIN, ego.speed = GUARANTEE_CRASH_DRIVER["COMFORT_ACC_MIN"], 5.0  # the ego was moving
    assert not rear_ended_by_a_late_braker(env)
