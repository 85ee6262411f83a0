# The sim side of hard 4622274347131956968, step 56 (Safe SACD, family-safe drivers): each re-check step of road vehicle 12, its leader and the ego.
# Run from the repository root: python results/shield/experiments/issue17_world_refusal/trace_follower.py
import numpy as np
from shieldopt.shield import Shield
from shieldopt.recheck import simulate_plan
from shieldopt.verify import load_policy, replay_decision

def check(env, cert):
    base = env.unwrapped
    vehicles = list(base.road.vehicles)
    ego = base.vehicle
    car = vehicles[12]
    print("ego", ego.lane_index, round(ego.position[0], 1), round(ego.speed, 2), "car12", car.lane_index, round(car.position[0], 1), round(car.speed, 2))
    for i, v in enumerate(vehicles):
        if abs(v.position[0] - car.position[0]) < 60 and i != 12:
            print("  veh", i, v.lane_index, v.target_lane_index, round(v.position[0] - car.position[0], 1), round(v.speed, 2))
    for k, road, e in simulate_plan(env, cert["executed"], cert["correction"], cert["horizon"], cert.get("braking")):
        vs = list(road.vehicles)
        c = vs[12]
        front, rear = road.neighbour_vehicles(c, c.lane_index)
        fi = vs.index(front) if front in vs else None
        print(k, "car12", c.lane_index, c.target_lane_index, "x-ego", round(c.position[0] - e.position[0], 2), "v", round(c.speed, 2),
              "front", fi, None if front is None else (front.lane_index, round(front.position[0] - c.position[0], 1), round(front.speed, 2)),
              "ego v", round(e.speed, 2))
    return None

shield = Shield("optimisation", 7)
replay_decision("hard", 4622274347131956968, 56, shield, load_policy("safe-sacd"), check, drivers="family-safe")
