"""The lane-change rules: when a neighbour's MOBIL decides, what it decides, and which other
decisions a cut-in branch makes (SPEC §2, §6.3).

The predictor's main roll-out holds one MOBIL decision per neighbour, evaluated on the state at
the start of the horizon as highway-env's `change_lane_policy` would (`predicted_target_lane`,
with its timer replayed by `mobil_firings`, and highway-env's abort rule `lane_change_conflict`).
Every decision that could go the other way becomes a change in a cut-in branch (`branch_change`,
one rule of BRANCH_RULES each, which the certificate names). With driver bounds (RoadArrays.bounds)
no HDV's own parameter is read: the arrays supply the box's earliest firings, largest braking
limit and most lenient followers. The searches and IDM these rules ask for are RoadArrays'.
"""

from __future__ import annotations

import math

from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle

from shieldopt import scenario
from shieldopt.model import RAMP, Geometry
from shieldopt.snapshot import RoadArrays, along_lane, changing_lanes, is_kind, segment_switch_pending, side_lanes

# Why a neighbour changes lanes in a cut-in branch (branch_change); certificates name them.
BRANCH_RULES = {
    "criterion_may_pass": "at a MOBIL firing in the horizon its safety criterion could pass (possible_cut_ins)",
    "may_abort": "a predicted change that highway-env's abort rule may still undo as a conflict closes in",
    "speed_flips": "another candidate's ego target speed flips its MOBIL decision (mobil_alternatives)",
    "abort_undone": "a predicted change the abort rule undoes: in the branch it goes on",
    "may_stay": "a predicted change still to be decided: in the branch it stays",
    "second_change": "after its predicted change, a further one towards the ego (possible_second_change)",
    "cut_in_then_on": "after a possible cut-in, a further change onto the ego's lane at its next firing",
    "abort_undone_then_on": "after a change the abort rule undoes, gone on with, a further change onto the ego's lane",
}
# The rules whose change is a MOBIL decision still to be taken, which a keeps-clear driver takes only
# when clear of the ego (physics.refuses_change); the others go on with, or undo, one already taken.
FRESH_DECISION_RULES = frozenset({"criterion_may_pass", "speed_flips", "second_change", "cut_in_then_on",
                                  "abort_undone_then_on"})


def kept_firings(arrays: RoadArrays, vehicle, dt: float, n_steps: int) -> list[int]:
    """mobil_firings, kept on the arrays: a snapshot asks for each car's several times, over several
    spans (`may_leave` up to a firing); a shorter span's firings are the first of a longer one's."""
    key = ("firings", id(vehicle), dt)
    kept = arrays._cache.get(key)
    if kept is None or kept[0] < n_steps:
        kept = arrays._cache[key] = (n_steps, mobil_firings(vehicle, dt, n_steps, arrays.lane_change_delay(vehicle)))
    span, fired = kept
    return fired if span == n_steps else [m for m in fired if m < n_steps]


def first_decision_of(arrays: RoadArrays, vehicle, network, dt: float, n_steps: int):
    """first_decision on the vehicle's firings, kept: the same for every target speed tried."""
    return arrays.kept(("first decision", id(vehicle), dt, n_steps),
                       lambda: first_decision(vehicle, network, dt, kept_firings(arrays, vehicle, dt, n_steps)))


def mobil_firings(vehicle, dt: float, n_steps: int, delay: float | None = None) -> list[int]:
    """Simulation steps of the horizon at which `change_lane_policy` evaluates MOBIL.

    Replays the vehicle's timer as highway-env advances it: checked at act(),
    reset to 0 when it fires, advanced by dt at step().
    While `follow_road` has moved the target to the next segment of the vehicle's
    route and the vehicle is not on it yet, `change_lane_policy` returns before
    its timer check: no firing then (at constant speed), and the timer runs on.
    `delay`: the time between evaluations, default the vehicle's LANE_CHANGE_DELAY.
    """
    delay = vehicle.LANE_CHANGE_DELAY if delay is None else delay
    blocked = segment_switch_steps(vehicle, dt)
    timer, firings = vehicle.timer, []
    for m in range(n_steps):
        if m not in blocked and timer > delay:
            firings.append(m)
            timer = 0.0
        timer += dt
    return firings


def segment_switch_steps(vehicle, dt: float) -> range:
    """The act() steps, at constant speed, at which the target is the next segment and the vehicle not on it yet.

    `follow_road` moves the target once the vehicle is within half its length of
    its segment's end; the vehicle's lane becomes the next segment past that end.
    """
    if segment_switch_pending(vehicle):
        return range(0, steps_to_next_segment(vehicle, dt))
    network = vehicle.road.network
    lane_index = tuple(vehicle.lane_index)
    if tuple(vehicle.target_lane_index) != lane_index or not network.graph.get(lane_index[1]):
        return range(0)  # changing lanes, or on the last segment
    lane = network.get_lane(lane_index)
    s = along_lane(lane)(*vehicle.position.tolist())
    ds = max(vehicle.speed * dt, 1e-6)
    start = max(0, math.floor((lane.length - vehicle.LENGTH / 2 - s) / ds) + 1)
    return range(start, max(start, math.floor((lane.length - s) / ds) + 1))


def steps_to_next_segment(vehicle, dt: float) -> int:
    """Simulation steps until the vehicle reaches the start of its target lane, at constant speed."""
    s = along_lane(vehicle.road.network.get_lane(vehicle.target_lane_index))(*vehicle.position.tolist())
    if s >= 0:
        return 0
    return int(math.ceil(-s / max(vehicle.speed * dt, 1e-6)))


def lane_change_conflict(vehicle, target, objects, targets: dict, within: float, arrays=None) -> bool:
    """Whether another vehicle changing into `target` is ahead within `within` × IDM's desired gap.

    With within = 1 this is `IDMVehicle.change_lane_policy`'s rule for aborting a
    lane change under way; `targets` maps id(vehicle) to its predicted target lane
    (vehicles not in it keep their current one). With `arrays`, its `desired_gap` (the box's
    largest under driver bounds).
    """
    if vehicle.lane_index[:2] != tuple(target)[:2] or tuple(target) == tuple(vehicle.lane_index):
        return False
    for v in objects:
        if v is vehicle or not is_kind(v, ControlledVehicle) or v.lane_index == target:
            continue
        if tuple(targets.get(id(v), v.target_lane_index)) == tuple(target):
            d = vehicle.lane_distance_to(v)
            gap = vehicle.desired_gap(vehicle, v) if arrays is None else arrays.desired_gap(vehicle, v)
            if 0 < d < within * gap:
                return True
    return False


def lane_at(vehicle, network, t: float):
    """The lane a vehicle will be on t seconds on, at constant speed, and its position there.

    Within a horizon, only the ramp's converging segment leads onto a lane that
    has a side lane (the merge lane); on every other lane the vehicle stays.
    """
    if tuple(vehicle.lane_index) != scenario.RAMP_CONVERGING:
        return vehicle.lane_index, vehicle.position
    lane = network.get_lane(vehicle.lane_index)
    s = along_lane(lane)(*vehicle.position.tolist()) + vehicle.speed * t
    if s < lane.length:
        return vehicle.lane_index, vehicle.position
    return scenario.MERGE_LANE, network.get_lane(scenario.MERGE_LANE).position(s - lane.length, 0.0)


def first_decision(vehicle, network, dt: float, firings: list[int]):
    """The first MOBIL firing in the horizon with a side lane to decide on: (step, lane, position), or None.

    The timer fires whether or not there is a side lane, so a ramp vehicle's first
    real decision is the first firing after it has entered the merge lane.
    """
    for fire in firings:  # mobil_firings
        lane_index, position = lane_at(vehicle, network, fire * dt)
        if side_lanes(network, lane_index):
            return fire, lane_index, position
    return None


def predicted_target_lane(vehicle, arrays: RoadArrays, i: int, network, dt: float, n_steps: int):
    """The target lane a neighbour holds over the horizon, and the step from which it holds it.

    A lane change under way is kept from step 0. Otherwise MOBIL is evaluated
    on the current state, as `change_lane_policy` would at its first firing that
    has a side lane to decide on; if that is within the horizon and MOBIL
    recommends a side lane, the change starts at that step.
    """
    if not is_kind(vehicle, IDMVehicle) or changing_lanes(vehicle):
        return vehicle.target_lane_index, 0
    if not vehicle.enable_lane_change:
        return vehicle.lane_index, n_steps
    decision = first_decision_of(arrays, vehicle, network, dt, n_steps)
    if decision is None:
        return vehicle.lane_index, n_steps
    fire, lane_then, position = decision
    own_route = Geometry.route_of(lane_then)
    target = vehicle.lane_index
    stopped_on_merge_lane = (tuple(lane_then) == scenario.MERGE_LANE
                             and getattr(vehicle, "retry_stopped_merge", False))
    for lane_index in side_lanes(network, lane_then):
        if not arrays.reachable(network, lane_index, position):
            continue
        if abs(vehicle.speed) < 1 and not stopped_on_merge_lane:
            continue
        if arrays.mobil(i, own_route, Geometry.route_of(lane_index), vehicle):
            target = lane_index
    return target, (fire if target != vehicle.lane_index else n_steps)


def mobil_weighs(vehicle, arrays: RoadArrays, i: int, j: int, network, dt: float, n_steps: int) -> bool:
    """Whether object j's own IDM acceleration enters i's MOBIL decision in predicted_target_lane.

    It does only where j is i's follower on i's lane or on a lane it weighs; otherwise the
    decision does not depend on j's target speed.
    """
    if not is_kind(vehicle, IDMVehicle) or changing_lanes(vehicle) or not vehicle.enable_lane_change:
        return False
    decision = first_decision_of(arrays, vehicle, network, dt, n_steps)
    if decision is None:
        return False
    lanes = [decision[1]] + list(side_lanes(network, decision[1]))
    return any(arrays.neighbours(i, Geometry.route_of(lane))[1] == j for lane in lanes)


def possible_cut_ins(vehicle, arrays: RoadArrays, i: int, network, dt: float, n_steps: int, ego_i: int,
                    ego_routes: set[int], predicted_lane, ego_braking: float = 6.0, ego_leaves: bool = False,
                    leaving: dict | None = None) -> list[tuple]:
    """Side lanes that the neighbour's next MOBIL decisions could still choose, onto or off the ego's lanes.

    MOBIL is evaluated on the state when the timer fires, which the model only
    knows at the start of the horizon. A lane change onto or off a lane the ego
    uses or may use is kept as a possibility when MOBIL's safety criterion (the braking
    it imposes on its new follower) could pass, whatever its incentive says:
    with everyone driven on at constant speed to the firing step, or, at the
    first firing, on today's state. When today's follower is the ego, whose
    plan decides the gap, the ego may also have yielded by then: braking at
    `ego_braking` [m/s²] while the neighbour holds its speed. A ramp vehicle
    decides once it has entered the merge lane (`lane_at`). The ego is no
    follower on a route its plans do not end on: with `ego_leaves` (the plans
    that change route) the route it is on and the ones no plan targets, else
    every route but its own; `leaving` maps the objects predicted to change route to the route they
    leave, where they are no followers at a later firing.
    A follower that could itself have changed lanes by the firing (`may_leave`)
    may be gone: then the criterion is also judged on the one behind it.
    Returns (lane index, step) for the first and the last firing where the criterion could pass
    (one if they are the same; a late cut-in can be the worse one: the car has come closer by then).
    """
    if (not is_kind(vehicle, IDMVehicle) or not vehicle.enable_lane_change or changing_lanes(vehicle)
            or predicted_lane != vehicle.lane_index):
        return []
    # A decision at step 0 is taken on the very state the model starts from: no doubt about it,
    # for a known driver; with driver bounds, its outcome is as open as a later one's.
    firings = [m for m in kept_firings(arrays, vehicle, dt, n_steps) if m > 0 or arrays.bounds is not None]
    # MOBIL skips a stopped car, except one stopped on the merge lane, which retries its merge
    # (traffic.MergeHDV; hard 5765944965020759936/29: one crept off the queue into an ego changing beside it).
    stopped_merge = tuple(vehicle.lane_index) == scenario.MERGE_LANE and getattr(vehicle, "retry_stopped_merge", False)
    if not firings or (abs(vehicle.speed) < 1 and not stopped_merge):
        return []
    if arrays.bounds is not None:
        # Every step from the box's earliest firing on is a firing of some driver in the box (its
        # delay anywhere in the box's range): hard 5765944965020759936/29, a queue car's nominal
        # MOBIL passed one step after a box-earliest firing at which it failed.
        firings = list(range(firings[0], n_steps))
    # Every firing in the horizon counts: one that fails the criterion now may pass a second later.
    # The criterion is judged two ways, and either passing keeps the branch: on today's state, and
    # with everyone driven on at constant speed to the firing (a follower may have passed by then).
    first = next((fire for fire in firings if side_lanes(network, lane_at(vehicle, network, fire * dt)[0])), None)

    def passing(fire):  # the side lane onto which the criterion could pass at this firing, or None
        lane_then, position = lane_at(vehicle, network, fire * dt)
        for lane_index in side_lanes(network, lane_then):
            route = Geometry.route_of(lane_index)
            # Onto a route the ego uses, or off one: a car leaving the ego's lane turns (its box
            # reaches further along x) and brakes for its new lane's leader as it goes.
            if ((route not in ego_routes and Geometry.route_of(lane_then) not in ego_routes)
                    or not arrays.reachable(network, lane_index, position)):
                continue
            if _criterion_may_pass(vehicle, arrays, i, route, fire, dt, ego_i, ego_routes, ego_braking, ego_leaves,
                                   leaving, today=fire == first):
                return lane_index
        return None

    # The branches take the first and the last (branch_change): search from each end. Where the
    # first search finds none, no firing passes, and the last is not looked for again.
    found = []
    for fire in firings:
        lane = passing(fire)
        if lane is not None:
            found.append((lane, fire))
            break
    if not found:
        return found
    for fire in reversed(firings):
        if fire <= found[0][1]:
            break
        lane = passing(fire)
        if lane is not None:
            found.append((lane, fire))
            break
    return found


def possible_second_change(vehicle, arrays: RoadArrays, i: int, network, dt: float, n_steps: int, ego_i: int,
                           ego_routes: set[int], predicted_lane, switch: int, ego_braking: float = 6.0,
                           ego_leaves: bool = False, leaving: dict | None = None):
    """A further change, off the lane a predicted change leads to, that a later MOBIL firing could choose.

    The model holds one lane change per neighbour; a car that merges off the
    merge lane may change again, towards the ego, at its next firing (once it is
    on its new lane, `change_lane_policy` decides again). The next firing after
    `switch` is taken as the car's first one on its new lane. MOBIL's safety
    criterion is judged as in `possible_cut_ins`. Returns (lane index, step) or None.
    """
    if not is_kind(vehicle, IDMVehicle) or not vehicle.enable_lane_change:
        return None
    if tuple(predicted_lane) == tuple(vehicle.lane_index) or Geometry.route_of(predicted_lane) == RAMP:
        return None
    later = [m for m in kept_firings(arrays, vehicle, dt, n_steps) if m > switch]
    if not later:
        return None
    fire = later[0]
    origin = Geometry.route_of(vehicle.lane_index)
    for lane_index in side_lanes(network, tuple(predicted_lane)):  # through lanes: side by side to the end
        route = Geometry.route_of(lane_index)
        if route not in ego_routes or route == origin:
            continue
        if _criterion_may_pass(vehicle, arrays, i, route, fire, dt, ego_i, ego_routes, ego_braking, ego_leaves,
                               leaving, today=False):
            return lane_index, fire
    return None


def may_leave(vehicle, arrays: RoadArrays, before: int, dt: float) -> bool:
    """Whether a vehicle could have left its lane before step `before`: changing lanes, or a MOBIL firing by then."""
    if not is_kind(vehicle, IDMVehicle) or not vehicle.enable_lane_change:
        return False
    if changing_lanes(vehicle):
        return True
    network = vehicle.road.network
    return abs(vehicle.speed) >= 1 and any(side_lanes(network, lane_at(vehicle, network, m * dt)[0])
                                           for m in kept_firings(arrays, vehicle, dt, before))


def _criterion_may_pass(vehicle, arrays: RoadArrays, i: int, route: int, fire: int, dt: float, ego_i: int,
                        ego_routes: set[int], ego_braking: float, ego_leaves: bool, leaving: dict | None,
                        today: bool) -> bool:
    """Whether MOBIL's safety criterion for i's change onto `route` at step `fire` could pass (see possible_cut_ins)."""
    t = fire * dt
    # Who is no follower on this route at the firing: those predicted to leave it, and the ego
    # if its plans do not end there (then not even today). highway-env counts a car on a lane
    # within a metre of its edge, so an ego turning back from a half-made change is still on
    # the lane it leaves; by the firing it may not be, and the change can pass (hard 1100098/75).
    ego_route = Geometry.route_of(arrays.objects[ego_i].lane_index)
    plan_routes = (ego_routes - {ego_route}) if ego_leaves else {ego_route}
    ego_gone = route not in plan_routes
    gone = [k for k, r in (leaving or {}).items() if r == route] + ([ego_i] if ego_gone else [])
    limit = -arrays.braking_limit(vehicle)
    # The criterion passes if any of the followers' accelerations below is within the limit: each is
    # looked at only while none before it was. A NaN passes nothing, and a NaN first one fails it all.
    rear_then, braking = arrays.follower_at(i, route, t, exclude=gone)
    if braking >= limit or braking != braking:
        return braking == braking
    if rear_then is not None and rear_then != ego_i and may_leave(arrays.objects[rear_then], arrays, fire, dt):
        if arrays.follower_at(i, route, t, exclude=gone + [rear_then])[1] >= limit:
            return True
    _, new_rear = arrays.neighbours(i, route, exclude=(ego_i,) if ego_gone else ())
    if new_rear == ego_i:  # or after the ego's most yielding plan
        v_e = arrays.speed[ego_i]
        t_brake = min(t, v_e / ego_braking)
        x_e = arrays.x[ego_i] + v_e * t_brake - 0.5 * ego_braking * t_brake ** 2
        return arrays.follower_idm(v_e - ego_braking * t_brake, arrays.target_speed[ego_i],
                                   arrays.x[i] + arrays.speed[i] * t - x_e, arrays.speed[i], True) >= limit
    return today and arrays.idm_behind(new_rear, i) >= limit


def branch_change(v, arrays: RoadArrays, i, ego_i, ego_routes, target_lane, switch, targets, alternatives,
                  aborted, leaving, ego_leaves, late, *, dt: float, n_steps: int, ego_braking: float):
    """The lane change (lane, step, origin lane, rule) that neighbour v makes in the alternative branch, or None.

    The origin lane is v's own, except for a second change: then it is the lane the first leads to.
    With `late`, a possible cut-in comes at the last firing where it could. The rules, first
    match (earliest change) wins, as BRANCH_RULES names them.
    """
    passable = arrays.kept(("cut-ins", i, ego_leaves), lambda: possible_cut_ins(
        v, arrays, i, v.road.network, dt, n_steps, ego_i, ego_routes, target_lane, ego_braking,
        ego_leaves=ego_leaves, leaving=leaving))
    cut_in = (passable[-1] if late else passable[0]) if passable else None
    rule = "criterion_may_pass" if cut_in is not None else None
    # The change may still be aborted as the conflict closes in. An abort takes the car back to the
    # lane it leaves: where no plan of the ego goes, that is no threat, and the change onward, towards
    # the ego (second_change, below), is the one to fear (hard 2255378350361712636, step 88).
    if (cut_in is None and tuple(target_lane) != tuple(v.lane_index) and Geometry.route_of(v.lane_index) in ego_routes
            and lane_change_conflict(v, target_lane, arrays.objects, targets, within=2.0, arrays=arrays)):
        cut_in, rule = (v.lane_index, 0), "may_abort"
    for other, name in ((alternatives, "speed_flips"), (aborted, "abort_undone")):
        if id(v) in other and (cut_in is None or other[id(v)][1] < cut_in[1]):
            cut_in, rule = other[id(v)], name  # the earlier change is the one to fear
    # (a decision at step 0 is certain only for a known driver: with driver bounds it may go either way)
    undecided = 0 < switch or (arrays.bounds is not None and switch == 0)
    if (cut_in is None and undecided and switch < n_steps and tuple(target_lane) != tuple(v.lane_index)
            and Geometry.route_of(v.lane_index) in ego_routes):
        cut_in, rule = (v.lane_index, n_steps), "may_stay"  # a decision still to come may go the other way
    # A merge-lane car can cross two lanes in one horizon: its MOBIL fires again as soon as it counts
    # as on the middle lane (hard 3234874812794419118, step 23), after a cut-in or after a change under
    # way that the main roll-out has the abort rule undo (hard 3379014224970656694, step 77, nominal
    # drivers). In the model the first change then starts at once (a second change's first leg is under
    # way from the start). An undone abort's change is at step 0 in both versions, so both make it.
    onward_from = {"criterion_may_pass": not late, "abort_undone": True}
    if (cut_in is not None and onward_from.get(rule, False) and not ego_leaves
            and Geometry.route_of(v.lane_index) == RAMP):
        onward = possible_second_change(v, arrays, i, v.road.network, dt, n_steps, ego_i, ego_routes, cut_in[0],
                                        cut_in[1], ego_braking, ego_leaves=ego_leaves, leaving=leaving)
        ego_route = Geometry.route_of(arrays.objects[ego_i].lane_index)
        if onward is not None and Geometry.route_of(onward[0]) == ego_route:
            return (*onward, cut_in[0], "cut_in_then_on" if rule == "criterion_may_pass" else "abort_undone_then_on")
    if cut_in is not None:
        return (*cut_in, v.lane_index, rule)
    second = possible_second_change(v, arrays, i, v.road.network, dt, n_steps, ego_i, ego_routes,
                                    target_lane, switch, ego_braking, ego_leaves=ego_leaves, leaving=leaving)
    # In the branch the car heads for its first target lane from the start, then changes again.
    return None if second is None else (*second, target_lane, "second_change")

def mobil_alternatives(neighbours, predicted, arrays: RoadArrays, index_of, ego_i, ego_targets, network,
                       dt: float, n_steps: int) -> dict:
    """MOBIL decisions that another candidate's ego target speed would change.

    highway-env's MOBIL weighs the ego's IDM acceleration as a follower, and
    the ego's act() sets its new target speed before the others act. The
    shared snapshot uses today's target speed; where a candidate's speed
    flips a neighbour's decision, that decision becomes its cut-in branch.
    """
    current = arrays.target_speed[ego_i]
    speeds = sorted({t[0] for t in ego_targets.values()} - {current})
    swayed = [v for v in neighbours
              if v is not None and mobil_weighs(v, arrays, index_of[id(v)], ego_i, network, dt, n_steps)]
    alternatives = {}
    try:
        for speed in speeds if swayed else []:
            arrays.set_target_speed(ego_i, speed)
            for v in swayed:
                if id(v) in alternatives:
                    continue
                alt = predicted_target_lane(v, arrays, index_of[id(v)], network, dt, n_steps)
                if tuple(alt[0]) != tuple(predicted[id(v)][0]):
                    alternatives[id(v)] = alt
    finally:
        arrays.set_target_speed(ego_i, current)
    return alternatives
