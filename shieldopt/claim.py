"""Whether a refuted certificate was refuted by a driver its claim leaves out.

A certificate holds for the drivers its bounds declare (shieldopt.certificate). With keeps-clear
bounds every such driver changes lanes only with more than KEEP_CLEAR_GAP to the ego
(physics.refuses_change), and with safe-entry bounds only where braking can stop both cars in time
(physics.refuses_unsafe_entry). highway-env's nominal MOBIL knows neither rule: near the merge
lane's end it may change in right beside the ego. When the re-check (shieldopt.recheck) refutes a
certificate, `outside_claim` replays the plan under highway-env's models and asks whether every
vehicle whose gap fell short changed onto the ego's lane in breach of such a rule, judged on the
positions and speeds at the simulation step where its MOBIL decided. Then the certificate made no
claim for that driver, and `shieldopt verify` counts the refutation apart, as it counts apart the
collisions of late brakers (shieldopt.collisions).
"""

from __future__ import annotations

import numpy as np

from shieldopt.model import Geometry
from shieldopt.physics import NUMERIC, refuses_change, refuses_unsafe_entry
from shieldopt.recheck import LATERAL_TOLERANCE, RELATIVE_TOLERANCE, overlap_gap, simulate_plan


def broke_declared_rule(bounds, road, vehicle, ego, before: tuple) -> bool:
    """Whether `vehicle`, whose target lane has just become the ego's, broke a rule `bounds` declare
    against the ego. `before`: (vehicle position, vehicle speed, ego position, ego speed) where its MOBIL
    decided, the step before."""
    if bounds is None or not bounds.keeps_clear:
        return False
    x_v, v_v, x_e, v_e = before
    lane = road.network.get_lane(vehicle.target_lane_index)
    along = lane.local_coordinates(x_e)[0] - lane.local_coordinates(x_v)[0]  # as lane_distance_to
    broke = refuses_change(NUMERIC, along, vehicle.LENGTH, ego.LENGTH)
    if bounds.safe_entries:
        broke = broke or refuses_unsafe_entry(NUMERIC, along, vehicle.LENGTH, ego.LENGTH, max(v_v, 0.0), max(v_e, 0.0))
    return bool(broke)


def rule_breakers(env, certificate: dict, bounds) -> set[int]:
    """Indices into env's road.vehicles of the vehicles that, in the re-check's roll-out of the
    certified plan, changed onto the ego's lane in breach of a rule `bounds` declare."""
    base = env.unwrapped
    if bounds is None or not bounds.keeps_clear:
        return set()

    def state(v, ego):  # copied: highway-env updates positions in place
        return np.array(v.position, dtype=float), float(v.speed), np.array(ego.position, dtype=float), float(ego.speed)

    ego_index = base.road.vehicles.index(base.vehicle)
    start = {i: Geometry.route_of(v.target_lane_index) for i, v in enumerate(base.road.vehicles) if i != ego_index}
    before = {i: state(base.road.vehicles[i], base.vehicle) for i in start}
    breakers, decided = set(), set()
    for _, road, ego in simulate_plan(env, certificate["executed"], certificate["correction"],
                                      certificate["horizon"], certificate.get("braking")):
        for i in start:
            if i in decided:
                continue
            v = road.vehicles[i]
            target = Geometry.route_of(v.target_lane_index)
            if target == start[i]:
                before[i] = state(v, ego)
                continue
            decided.add(i)  # its first change in the roll-out
            if target == Geometry.route_of(ego.lane_index) and broke_declared_rule(bounds, road, v, ego, before[i]):
                breakers.add(i)
    return breakers


def outside_claim(env, certificate: dict, bounds, lateral_margin: float, tolerance: float) -> bool:
    """Whether a refuted certificate's refutation lies outside its claim: every object whose re-checked
    gap fell short of the claim (as shieldopt.recheck.recheck judges it, from env's current, pre-step
    state) is a vehicle that broke a rule the bounds declare. An obstacle or an in-claim driver among
    them makes it a true refutation."""
    breakers = rule_breakers(env, certificate, bounds)
    if not breakers:
        return False
    base = env.unwrapped
    claimed = certificate["margin"]
    short_of = claimed - max(tolerance, RELATIVE_TOLERANCE * claimed)
    dt = 1.0 / base.config["simulation_frequency"]
    lateral = lateral_margin - LATERAL_TOLERANCE
    short: set = set()
    for _, road, ego in simulate_plan(env, certificate["executed"], certificate["correction"],
                                      certificate["horizon"], certificate.get("braking")):
        for i, v in enumerate(road.vehicles):
            if v is not ego and overlap_gap(ego, v, lateral, dt, band_margin=lateral_margin) < short_of:
                short.add(i)
        for o in road.objects:
            if overlap_gap(ego, o, lateral, dt, band_margin=lateral_margin) < short_of:
                return False
    return bool(short) and short <= breakers
