"""Collision attribution: what the ego hit, and who was changing lanes at the crash."""

from __future__ import annotations

import numpy as np

import shieldopt
from shieldopt.collisions import classify_collision, lane_changer


def _crash(hdv_offset: float, hdv_target_lane: int, ego_offset: float = 0.0):
    """The ego crashed on a through lane beside an HDV `hdv_offset` m to the side of the ego's lane centre."""
    env = shieldopt.make_env("easy", seed=0)
    env.reset(seed=3)
    base = env.unwrapped
    ego = base.vehicle
    lane = base.road.network.get_lane(("b", "c", 0))
    ego.position = lane.position(100.0, ego_offset)
    ego.lane_index = ego.target_lane_index = ("b", "c", 0)
    ego.lane = lane
    hdv = base.road.vehicles[1]
    hdv.position = lane.position(101.0, hdv_offset)
    hdv.lane_index = ("b", "c", 1) if abs(hdv_offset) > 2 else ("b", "c", 0)
    hdv.target_lane_index = ("b", "c", hdv_target_lane)
    for v in base.road.vehicles[2:]:
        v.position = v.position + np.array([5000.0, 0.0])  # out of the way
    ego.crashed = hdv.crashed = True
    return env


def test_an_hdv_cutting_in_is_told_from_the_ego_changing_lanes():
    lane_y = 4.0  # ("b", "c", 1) is 4 m to the side of ("b", "c", 0)
    cut_in = _crash(hdv_offset=lane_y - 1.8, hdv_target_lane=0)  # 1.8 m into its change onto lane 0
    assert classify_collision(cut_in) == "side-swipe"
    assert lane_changer(cut_in) == "hdv"
    # the ego half-way to lane 1, the HDV on lane 1's centre, heading nowhere else
    ego_change = _crash(hdv_offset=lane_y, hdv_target_lane=1, ego_offset=1.5)
    ego_change.unwrapped.vehicle.target_lane_index = ("b", "c", 1)
    assert lane_changer(ego_change) == "ego"
    steady = _crash(hdv_offset=0.0, hdv_target_lane=0)
    assert classify_collision(steady) == "hit the leader" and lane_changer(steady) == "neither"


def test_no_lane_changer_without_a_crash():
    env = shieldopt.make_env("easy", seed=0)
    env.reset(seed=3)
    assert classify_collision(env) is None and lane_changer(env) is None
