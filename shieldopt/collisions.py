"""What the ego hit: classify an ego collision from the state at the crash."""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.objects import Obstacle

SIDE_SWIPE_DY = 1.0  # [m] a lateral offset above this at impact counts as a side-swipe
CHANGING_DY = 0.3  # [m] off its lane's centre by more than this: changing lanes (or turning back)


def classify_collision(env) -> str | None:
    """"obstacle", "side-swipe", "hit the leader" or "rear-ended"; None if the ego has not crashed."""
    ego = env.unwrapped.vehicle
    if not ego.crashed:
        return None
    partner = _partner(env)
    if partner is None:
        return "unknown"
    if isinstance(partner, Obstacle):
        return "obstacle"
    dx, dy = partner.position - ego.position
    if abs(dy) > SIDE_SWIPE_DY:
        return "side-swipe"
    return "hit the leader" if dx > 0 else "rear-ended"


def lane_changer(env) -> str | None:
    """Who was changing lanes at the ego's crash with a vehicle: "hdv" (the nearest other vehicle), "ego",
    "both" or "neither"; None if the ego has not crashed, or crashed into an obstacle.

    A vehicle is changing lanes while its target lane is not its lane, or while it is more than CHANGING_DY
    off its lane's centre (an HDV that aborts a change half-way keeps its offset). An HDV that cuts into the
    ego's box is, typically, the family's soft driver of `scripts/family_cut_ins.py`: no plan of the ego's
    escapes it once it is alongside.
    """
    ego = env.unwrapped.vehicle
    partner = _partner(env) if ego.crashed else None
    if partner is None or isinstance(partner, Obstacle):
        return None
    ego_changing = _changing(ego)
    hdv_changing = _changing(partner)
    return {(True, True): "both", (True, False): "hdv", (False, True): "ego"}.get((hdv_changing, ego_changing),
                                                                                 "neither")


def _partner(env):
    """The object nearest the ego (vehicle or obstacle), or None if the ego is alone."""
    base = env.unwrapped
    ego = base.vehicle
    others = [o for o in base.road.vehicles + base.road.objects if o is not ego]
    return min(others, key=lambda o: np.linalg.norm(o.position - ego.position)) if others else None


def _changing(vehicle) -> bool:
    _, lateral = vehicle.road.network.get_lane(vehicle.lane_index).local_coordinates(vehicle.position)
    return tuple(vehicle.lane_index) != tuple(vehicle.target_lane_index) or abs(lateral) > CHANGING_DY
