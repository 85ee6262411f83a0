import os

import numpy as np
import pytest

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

import shieldopt  # noqa: E402
from shieldopt.traffic import MergeHDV  # noqa: E402


def place(env, lane_index, longitudinal, speed, cls=MergeHDV, **kwargs):
    """Add a vehicle of `cls` on `lane_index` at `longitudinal`, heading along the lane."""
    base = env.unwrapped
    lane = base.road.network.get_lane(lane_index)
    v = cls(base.road, lane.position(longitudinal, 0.0), heading=lane.heading_at(longitudinal),
            speed=speed, **kwargs)
    base.road.vehicles.append(v)
    return v


def move_ego(env, lane_index, longitudinal, speed):
    """Put the ego at `longitudinal` on `lane_index` with `speed`, target lane and speed to match."""
    ego = env.unwrapped.vehicle
    lane = env.unwrapped.road.network.get_lane(lane_index)
    ego.position = lane.position(longitudinal, 0.0)
    ego.heading = lane.heading_at(longitudinal)
    ego.speed = speed
    ego.on_state_update()
    ego.target_lane_index = ego.lane_index
    return ego


@pytest.fixture
def empty_env():
    """A hard-mode env with no HDVs, reset with seed 0, for hand-made states."""
    env = shieldopt.make_env("hard", seed=0, hdv_count=0)
    env.reset()
    yield env
    env.close()


@pytest.fixture
def rng():
    return np.random.default_rng(0)
