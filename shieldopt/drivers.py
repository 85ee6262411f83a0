"""Simple built-in driving policies: observation-free rules that read the env state.

They exist to exercise the scenario and the shield (`shieldopt demo`,
`shieldopt verify --policy ...`); none of them is a learned agent.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from shieldopt import scenario

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)

Policy = Callable[[object, np.random.Generator, np.ndarray], int]
"""policy(env, rng, obs) -> action; trained agents read obs, the rules below read the env."""


def idle(env, rng, obs=None) -> int:
    return IDLE


def faster(env, rng, obs=None) -> int:
    return FASTER


def random_action(env, rng, obs=None) -> int:
    return int(rng.integers(len(scenario.ACTIONS)))


def _gaps(road, ego, lane_index) -> tuple[float, float]:
    """Bumper gaps to the leader and the follower of `ego` projected on `lane_index` [m]."""
    lane = road.network.get_lane(lane_index)
    front, rear = road.neighbour_vehicles(ego, lane_index)
    s = lane.local_coordinates(ego.position)[0]
    front_gap = (lane.local_coordinates(front.position)[0] - s - (ego.LENGTH + front.LENGTH) / 2
                 if front else np.inf)
    rear_gap = (s - lane.local_coordinates(rear.position)[0] - (ego.LENGTH + rear.LENGTH) / 2
                if rear else np.inf)
    return front_gap, rear_gap


def rule_based(env, rng, obs=None, headway_time: float = 1.2, cruise_speed: float = 25.0) -> int:
    """Merge when the gap on the through lane allows it; otherwise keep a time headway."""
    base = env.unwrapped
    ego, road = base.vehicle, base.road
    v = max(ego.speed, 1.0)
    if tuple(ego.lane_index) == scenario.MERGE_LANE and ego.target_lane_index == ego.lane_index:
        target = (*scenario.MERGE_LANE[:2], scenario.MERGE_LANE[2] - 1)
        front_gap, rear_gap = _gaps(road, ego, target)
        if front_gap > 0.6 * v and rear_gap > 0.8 * v:
            return LANE_LEFT
    front_gap, _ = _gaps(road, ego, ego.lane_index)
    if front_gap < headway_time * v:
        return SLOWER
    if ego.target_speed < cruise_speed and front_gap > 2 * headway_time * v:
        return FASTER
    return IDLE


POLICIES: dict[str, Policy] = {
    "idle": idle,
    "faster": faster,
    "random": random_action,
    "rule": rule_based,
}
