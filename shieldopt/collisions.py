"""What the ego hit: classify an ego collision from the state at the crash."""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.objects import Obstacle

SIDE_SWIPE_DY = 1.0  # [m] a lateral offset above this at impact counts as a side-swipe


def classify_collision(env) -> str | None:
    """"obstacle", "side-swipe", "hit the leader" or "rear-ended"; None if the ego has not crashed."""
    base = env.unwrapped
    ego = base.vehicle
    if not ego.crashed:
        return None
    others = [o for o in base.road.vehicles + base.road.objects if o is not ego]
    if not others:
        return "unknown"
    partner = min(others, key=lambda o: np.linalg.norm(o.position - ego.position))
    if isinstance(partner, Obstacle):
        return "obstacle"
    dx, dy = partner.position - ego.position
    if abs(dy) > SIDE_SWIPE_DY:
        return "side-swipe"
    return "hit the leader" if dx > 0 else "rear-ended"
