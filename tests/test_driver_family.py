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
