"""The pandas-free observation equals highway-env's own."""

import numpy as np
import pytest
from highway_env.envs.common.observation import KinematicObservation

import shieldopt
from shieldopt.observation import FastKinematicObservation


@pytest.mark.parametrize("mode", ["easy", "medium", "hard"])
def test_fast_observation_equals_highway_env(mode):
    env = shieldopt.make_env(mode, seed=5)
    base = env.unwrapped
    rng = np.random.default_rng(5)
    env.reset()
    assert isinstance(base.observation_type, FastKinematicObservation)
    checked, saw_obstacle, saw_padding = 0, False, False
    for _ in range(300):
        reference = KinematicObservation(base, **base.observation_settings()).observe()
        fast = base.observation_type.observe()
        assert fast.dtype == reference.dtype and fast.shape == reference.shape == (5, 5)
        assert np.max(np.abs(fast - reference)) <= 1e-6
        checked += 1
        saw_padding |= bool((fast[:, 0] == 0).any())
        saw_obstacle |= any(o in base.road.objects for o in base.road.close_objects_to(
            base.vehicle, base.PERCEPTION_DISTANCE, count=4))
        _, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
        if terminated or truncated:
            env.reset()
    assert checked == 300 and saw_obstacle


def test_observation_layout_ego_absolute_others_relative():
    env = shieldopt.make_env("hard", seed=2)
    obs, _ = env.reset()
    base = env.unwrapped
    ego = base.vehicle
    fr = base.config["features_range"]
    assert obs[0, 0] == 1.0
    assert obs[0, 1] == pytest.approx(np.clip(-1 + (ego.position[0] - fr["x"][0]) * 2 / (fr["x"][1] - fr["x"][0]), -1, 1), abs=1e-6)
    neighbours = base.road.close_objects_to(ego, base.PERCEPTION_DISTANCE, count=4)
    first = neighbours[0]
    dx = first.position[0] - ego.position[0]
    assert obs[1, 1] == pytest.approx(-1 + (dx - fr["x"][0]) * 2 / (fr["x"][1] - fr["x"][0]), abs=1e-6)
    assert env.observation_space.contains(obs)


def test_pandas_observation_can_be_selected():
    env = shieldopt.make_env("easy", seed=0, fast_observation=False)
    env.reset()
    assert type(env.unwrapped.observation_type) is KinematicObservation
