"""The motion model (SPEC §2): a CasADi roll-out of the ego and its neighbours.

One symbolic roll-out covers the ego and its N nearest neighbours over T_n
policy steps, stepped at the simulation rate. It mirrors highway-env's own
models term by term:

* every vehicle: the kinematic bicycle model of `Vehicle.step`, steered by the
  lateral/heading controllers of `ControlledVehicle.steering_control` towards
  its target lane, with `follow_road`'s switch to the next lane segment;
* the ego: `ControlledVehicle.speed_control` towards its target speed, plus a
  correction u_k per policy step (the shield's decision variable);
* the neighbours: IDM (`IDMVehicle.acceleration`) with respect to their
  nearest leader on their lane among the ego, the other neighbours, the
  obstacle and the unmodelled leader found at the start, searched where each
  one is at every step, on the lane segments that `MergeRoad.neighbour_vehicles`
  searches; while changing lanes, the minimum over both lanes (with
  `MergeHDV`'s shorter standstill distance on the merge lane). Their MOBIL
  decision is evaluated once, at the start of the horizon, and held; the
  decisions that could still go the other way form one alternative branch
  (`Snapshot.cut_in_params`). Like highway-env's `MergeHDV`, they never reverse.

Where highway-env goes through angles (steering, slip, the direction of travel, relative
headings), the step takes the same quantities by trigonometric identities: the same results to
about 1e-13, for a third of the trigonometric calls (`_steering_tan`, `_bicycle`).

The roll-out is built once per (geometry, horizon, N) as a `casadi.Function`,
mapped over the candidate actions, and differentiated with respect to u.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Obstacle

from shieldopt import physics, scenario
from shieldopt.compiled import compile_functions
from shieldopt.physics import OWN_STANDSTILL, SYMBOLIC, DriverBounds, refuses_change, refuses_unsafe_entry

# highway-env's controller and IDM constants, read from the installed classes.
KP_A = ControlledVehicle.KP_A
KP_HEADING = ControlledVehicle.KP_HEADING
KP_LATERAL = ControlledVehicle.KP_LATERAL
TAU_PURSUIT = ControlledVehicle.TAU_PURSUIT
MAX_STEERING = ControlledVehicle.MAX_STEERING_ANGLE
IDM_ACC_MAX = IDMVehicle.ACC_MAX
IDM_COMFORT_ACC_MAX = IDMVehicle.COMFORT_ACC_MAX
IDM_COMFORT_ACC_MIN = IDMVehicle.COMFORT_ACC_MIN
IDM_DISTANCE_WANTED = IDMVehicle.DISTANCE_WANTED
IDM_TIME_WANTED = IDMVehicle.TIME_WANTED
IDM_DELTA = IDMVehicle.DELTA
VEHICLE_LENGTH = Vehicle.LENGTH
VEHICLE_WIDTH = Vehicle.WIDTH
LANE_MARGIN = 1.0  # [m] `on_lane(margin=1)` in neighbour searches
LATERAL_MARGIN = 0.5  # [m] default of the shield's lateral_margin: gaps count while the boxes are this near in y
# Default number of neighbours modelled with IDM/MOBIL; the rest fall to the unmodelled bound. 7, not the
# observation's 5: at 5 that bound caused most dead ends (docs/shield.md, "how many neighbours to model").
N_NEIGHBOURS = 7
BIG = 1e9  # [m] a distance that stands for none
# The keeps-clear rule in the model (DriverBounds.keeps_clear): a change the ego refuses, alongside, waits.
# The model refuses only where it is sure highway-env's driver would: the ego's centre this far inside
# the reach of the target lane's neighbour search, and the gap this far inside the refused range [m].
KEEP_CLEAR_LANE_MARGIN = 0.5
KEEP_CLEAR_GAP_MARGIN = 0.25

# Route ids: the upper through lane, the lower through lane, the ramp (straight, sine, merge lane).
UPPER, LOWER, RAMP = 0, 1, 2

# Parameters of each neighbour, in this order.
# `first_route`: the route the car is on at the start, when a branch's first change is already
# under way (a second change: origin_route is the lane the first one leads to); else origin_route.
# `upper`: with driver bounds (ModelSpec.bounds), 1 in the upper world's roll-outs, where every car's
# IDM is at its upper bound over the box, 0 in the lower world's (`driver_idm`); each world has its
# own compiled roll-out, and the predictor sends each column to its world's. Unused without bounds.
# `keeps_clear`: 1 where the change at switch_step is a fresh MOBIL decision of a keeps-clear driver
# (DriverBounds.keeps_clear), which waits while the ego is alongside (build_step). Unused otherwise.
NEIGHBOUR_PARAMS = ("target_speed", "origin_route", "target_route", "switch_step", "length",
                    "present", "crashed", "origin_standstill", "first_route", "first_standstill", "upper",
                    "keeps_clear", "crash_push")
EGO_PARAMS = ("target_speed", "target_route")
# Each neighbour's leader on its origin and on its target lane at the start of the horizon
# (besides the ego, which is always a candidate): a one-hot over the N neighbours and the
# obstacle, or an unmodelled vehicle driving IDM behind its own leader (held at constant speed),
# and, until `external_origin_until` [s], also behind its leader on the lane it is changing off.
SLOT_PARAMS = ("external", "external_x", "external_speed", "external_target_speed",
               "external_has_leader", "external_leader_x", "external_leader_speed",
               "external_origin_until", "external_origin_has_leader", "external_origin_leader_x",
               "external_origin_leader_speed", "external_origin_standstill", "external_origin_x_rate")


def slot_size(n: int) -> int:
    return n + 1 + len(SLOT_PARAMS)


def neighbour_offset(n: int, i):
    """Where neighbour i's block in p starts: its NEIGHBOUR_PARAMS, then its two leader slots."""
    return len(EGO_PARAMS) + i * (len(NEIGHBOUR_PARAMS) + 2 * slot_size(n))


# After the N neighbour blocks: the merge lane's obstacle (or, where there is none, a far-away absent one).
OBSTACLE_PARAMS = ("obstacle_x", "obstacle_y", "obstacle_present")


def obstacle_index(n: int, name: str) -> int:
    """Where the OBSTACLE_PARAMS entry `name` sits in p."""
    return neighbour_offset(n, n) + OBSTACLE_PARAMS.index(name)


def param_size(n: int) -> int:
    return neighbour_offset(n, n) + len(OBSTACLE_PARAMS)


# The terminal vector (build_final): the ego's final speed and x, then per object (the N neighbours,
# then the obstacle) its final speed and its x less the ego's.
def terminal_speed(terminal, j: int):
    """Object j's final speed, from a terminal vector."""
    return terminal[2 + 2 * j]


def terminal_offset(terminal, j: int):
    """Object j's final x less the ego's, from a terminal vector."""
    return terminal[3 + 2 * j]


def terminal_offsets(terminal):
    """Every object's final x less the ego's, from a terminal vector (a view)."""
    return terminal[3::2]


def ego_final_speed(terminal):
    """The ego's final speed, from a terminal vector."""
    return terminal[0]


@dataclass(frozen=True)
class Geometry:
    """The lanes of the merging road, as the predictor needs them [m, rad/m, rad]."""

    upper_y: float
    lower_y: float
    ramp_y: float
    sine_x0: float
    sine_x1: float
    sine_mid_y: float
    amplitude: float
    pulsation: float
    phase: float
    merge_y: float
    merge_x0: float
    merge_x1: float
    road_end: float
    lane_width: float
    speed_limit: float
    obstacle_length: float

    @classmethod
    def from_network(cls, network) -> "Geometry":
        ramp = network.get_lane(scenario.RAMP_STRAIGHT)
        sine = network.get_lane(scenario.RAMP_CONVERGING)
        merge = network.get_lane(scenario.MERGE_LANE)
        last = network.get_lane(("c", "d", 1))
        return cls(
            upper_y=float(network.get_lane(("a", "b", 0)).start[1]),
            lower_y=float(network.get_lane(("a", "b", 1)).start[1]),
            ramp_y=float(ramp.start[1]),
            sine_x0=float(sine.start[0]), sine_x1=float(sine.end[0]),
            sine_mid_y=float(sine.start[1]), amplitude=float(sine.amplitude),
            pulsation=float(sine.pulsation), phase=float(sine.phase),
            merge_y=float(merge.start[1]), merge_x0=float(merge.start[0]), merge_x1=float(merge.end[0]),
            road_end=float(last.end[0]), lane_width=float(merge.width),
            speed_limit=float(merge.speed_limit), obstacle_length=float(Obstacle.LENGTH),
        )

    @property
    def on_lane_reach(self) -> float:
        """How far from a lane's centre highway-env counts a car on it (AbstractLane.on_lane(margin=1))."""
        return self.lane_width / 2 + LANE_MARGIN

    @staticmethod
    def route_of(lane_index) -> int:
        """Route id (UPPER, LOWER or RAMP) of a highway-env lane index."""
        if tuple(lane_index) in scenario.RAMP_LANES:
            return RAMP
        return UPPER if lane_index[2] == 0 else LOWER


@dataclass(frozen=True)
class ModelSpec:
    horizon: int  # T_n [policy steps]
    n_neighbours: int  # N
    steps_per_action: int  # simulation steps per policy step
    dt: float  # simulation step [s]
    lateral_margin: float = LATERAL_MARGIN  # the shield's: how near the obstacle's y-range its gap counts [m]
    bounds: DriverBounds | None = None  # the drivers the roll-out bounds; None: highway-env's nominal one

    @property
    def n_steps(self) -> int:
        return self.horizon * self.steps_per_action


# ------------------------------------------------------------------ geometry
def _pick(route, upper, lower, ramp):
    """Select by route id; `route` is a parameter, so only one branch is ever live."""
    return ca.if_else(route > 1.5, ramp, ca.if_else(route > 0.5, lower, upper))


def _ramp_centre_y(g: Geometry, x):
    sine = g.sine_mid_y + g.amplitude * ca.sin(g.pulsation * (x - g.sine_x0) + g.phase)
    return ca.if_else(x < g.sine_x0, g.ramp_y, ca.if_else(x < g.sine_x1, sine, g.merge_y))


def _steer_reference(g: Geometry, x, y, v, route):
    """Lateral offset from the target lane and the lane heading ahead (steering_control).

    On the ramp route the target segment switches where `follow_road` switches it,
    half a vehicle length before each segment's end; after the merge lane it is
    the lower through lane.
    """
    half = VEHICLE_LENGTH / 2
    s = x - g.sine_x0
    sine_lat = y - (g.sine_mid_y + g.amplitude * ca.sin(g.pulsation * s + g.phase))
    sine_heading = ca.atan(g.amplitude * g.pulsation * ca.cos(g.pulsation * (s + v * TAU_PURSUIT) + g.phase))
    on_straight = x <= g.sine_x0 - half
    on_sine = x <= g.sine_x1 - half
    on_merge = x <= g.merge_x1 - half
    ramp_lat = ca.if_else(on_straight, y - g.ramp_y,
                          ca.if_else(on_sine, sine_lat, ca.if_else(on_merge, y - g.merge_y, y - g.lower_y)))
    ramp_heading = ca.if_else(on_straight, 0.0, ca.if_else(on_sine, sine_heading, 0.0))
    return _pick(route, y - g.upper_y, y - g.lower_y, ramp_lat), _pick(route, 0.0, 0.0, ramp_heading)


def _search_window(g: Geometry, x, route):
    """x range of the lane segments that `MergeRoad.neighbour_vehicles` searches from x.

    The segment the vehicle is on, its successor and its predecessor, each
    extended by a vehicle length as `AbstractLane.on_lane` does.
    """
    ext = VEHICLE_LENGTH
    through_lo = ca.if_else(x < g.merge_x1, -ext, g.sine_x1 - ext)
    through_hi = ca.if_else(x < g.sine_x1, g.merge_x1 + ext, g.road_end + ext)
    ramp_lo = ca.if_else(x < g.sine_x1, -ext, g.sine_x0 - ext)
    ramp_hi = ca.if_else(x < g.sine_x0, g.sine_x1 + ext, g.merge_x1 + ext)
    return _pick(route, through_lo, through_lo, ramp_lo), _pick(route, through_hi, through_hi, ramp_hi)


# ------------------------------------------------------------------ dynamics
def _not_zero(v):
    return physics.not_zero(physics.SYMBOLIC, v)


def _clip(v, lo, hi):
    return ca.fmin(ca.fmax(v, lo), hi)


def _asin_clipped(x):
    """asin(clip(x, -1, 1)), with a zero (not infinite) derivative where the clip saturates."""
    return ca.if_else(x >= 1, math.pi / 2, ca.if_else(x <= -1, -math.pi / 2, ca.asin(x)))


def _wrap_to_pi(angle):
    """highway-env's `utils.wrap_to_pi`: ((angle + π) mod 2π) − π, with Python's sign rule for mod."""
    r = ca.fmod(angle + math.pi, 2 * math.pi)
    return ca.if_else(r < 0, r + 2 * math.pi, r) - math.pi


def _steering_tan(g, x, y, psi, v, route):
    """tan of the steering angle that `ControlledVehicle.steering_control` commands.

    highway-env goes slip = asin(clip(z)), δ = clip(atan(2·tan(slip)), ±δ_max), and the
    bicycle model then takes tan δ. The same value without the round trip through angles:
    tan δ = clip(2z/√(1 − z²), ±tan δ_max), as atan is monotone; |z| ≥ 1 is a full slip,
    which saturates. Trigonometric functions are most of the compiled roll-out's time.
    """
    lat, lane_heading = _steer_reference(g, x, y, v, route)
    heading_cmd = _asin_clipped(-KP_LATERAL * lat / _not_zero(v))
    heading_ref = lane_heading + _clip(heading_cmd, -math.pi / 4, math.pi / 4)
    rate_cmd = KP_HEADING * _wrap_to_pi(heading_ref - psi)
    z = VEHICLE_LENGTH / 2 / _not_zero(v) * rate_cmd
    tan_max = math.tan(MAX_STEERING)
    full_slip = ca.if_else(z >= 0, tan_max, -tan_max)
    return ca.if_else(ca.fabs(z) < 1, _clip(2 * z / ca.sqrt(1 - z * z), -tan_max, tan_max), full_slip)


def _bicycle(state, trig, tan_delta, acc, dt):
    """`Vehicle.step`'s kinematic bicycle model; trig = (cos, sin) of the heading, tan_delta = tan δ.

    With tan β = tan δ / 2: cos β = 1/√(1 + tan²β), sin β = tan β · cos β, and the
    heading's angle-sum identities give the direction of travel.
    """
    x, y, psi, v = state
    c, s = trig
    tan_beta = 0.5 * tan_delta
    cos_beta = 1 / ca.sqrt(1 + tan_beta * tan_beta)
    sin_beta = tan_beta * cos_beta
    return (x + v * (c * cos_beta - s * sin_beta) * dt,
            y + v * (s * cos_beta + c * sin_beta) * dt,
            psi + v * sin_beta / (VEHICLE_LENGTH / 2) * dt,
            v + acc * dt)


def _trig(psi):
    return ca.cos(psi), ca.sin(psi)


def _extents(length, width, heading):
    """Half extents along x and y of a length × width rectangle turned by `heading`."""
    c, s = ca.fabs(ca.cos(heading)), ca.fabs(ca.sin(heading))
    return length / 2 * c + width / 2 * s, length / 2 * s + width / 2 * c


def _swept_gap(d, v_rel, half_extents, dt):
    """Gap |d| − half_extents between two boxes along one axis, less what one step closes of it.

    d: the object's offset from the ego; v_rel: its velocity relative to the ego.
    """
    closing = ca.if_else(d >= 0, -v_rel, v_rel)
    return ca.fabs(d) - half_extents - ca.fmax(closing, 0.0) * dt


def _rectangle_reach_in_band(x, y, psi, half_length, half_width, y_lo, y_hi):
    """(frontmost x, rearmost x) of a rectangle turned by psi, over its part within y_lo <= y <= y_hi.

    On a convex polygon cut by a band both lie at a corner inside the band or where an edge
    crosses one of its two lines. (-BIG, BIG) where no part of the rectangle is in the band.
    `shieldopt.recheck.rectangle_reach_in_band` is the same, written for highway-env's floats.
    """
    c, s = ca.cos(psi), ca.sin(psi)
    corners = [(x + i * half_length * c - j * half_width * s, y + i * half_length * s + j * half_width * c)
               for i, j in ((1, 1), (1, -1), (-1, -1), (-1, 1))]  # in order round the rectangle
    candidates = [(cx, ca.logic_and(cy >= y_lo, cy <= y_hi)) for cx, cy in corners]
    for (px, py), (qx, qy) in zip(corners, corners[1:] + corners[:1]):
        dy = qy - py
        crosses_somewhere = ca.fabs(dy) > 1e-9  # an edge along x has its corners for ends
        safe_dy = ca.if_else(crosses_somewhere, dy, 1.0)
        for line in (y_lo, y_hi):
            on_edge = ca.logic_and(crosses_somewhere, (line - py) * (line - qy) <= 0)
            candidates.append((px + (line - py) / safe_dy * (qx - px), on_edge))
    front, rear = ca.SX(-BIG), ca.SX(BIG)
    for cx, valid in candidates:
        front = ca.if_else(valid, ca.fmax(front, cx), front)
        rear = ca.if_else(valid, ca.fmin(rear, cx), rear)
    return front, rear


def _obstacle_gap(ego, ego_velocity, obs_x, obs_y, half, margin, dt):
    """The gap along x between the ego's turned rectangle and the obstacle's box, less one step's closing.

    The axis-aligned box of a turned ego reaches well past its rectangle: turning out of the
    merge lane from a standstill near its end, the box hits the obstacle where the car clears
    it. So this gap takes the ego's rectangle as it is, over the part of it within `margin` of
    the obstacle's y-range (plus the step's y-motion, for highway-env's one-step look-ahead);
    an ego that is not turned gets the box gap (`_swept_gap`) exactly.
    """
    vx, vy = ego_velocity
    reach = half + margin + ca.fabs(vy) * dt
    front, rear = _rectangle_reach_in_band(ego[0], ego[1], ego[2], VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2,
                                           obs_y - reach, obs_y + reach)
    behind = (obs_x - half) - front - ca.fmax(vx, 0.0) * dt
    ahead = rear - (obs_x + half) - ca.fmax(-vx, 0.0) * dt
    return ca.if_else(obs_x >= ego[0], behind, ahead)


def _idm(me, v0, leader_d, leader_v_along, has_leader, standstill=IDM_DISTANCE_WANTED):
    """IDMVehicle.acceleration of highway-env's nominal driver (`physics.idm`).

    `standstill` replaces DISTANCE_WANTED (MergeHDV's shorter distance on the lane it merges off).
    """
    return physics.idm(physics.SYMBOLIC, me[3], v0, leader_d, leader_v_along, has_leader, standstill)


def driver_idm(spec: "ModelSpec", g: Geometry, upper: bool):
    """The neighbours' IDM: (me, v0, d, v_front, has_leader, standstill) -> acceleration.

    Without driver bounds, highway-env's nominal driver. With `spec.bounds`, the lower bound of IDM
    over every driver in the box, or with `upper` its upper bound (then v0 is the box's, and a
    standstill of OWN_STANDSTILL the box's range). With every vehicle on its lower bound, the
    roll-out bounds every driver's position and speed from below (IDM's acceleration rises with
    its leader's position and speed); with every one on its upper bound, from above.
    """
    if spec.bounds is None:
        return _idm
    side = 1 if upper else 0  # only that bound is built: the other would cost as much again

    def bounded(me, v0, leader_d, leader_v_along, has_leader, standstill=OWN_STANDSTILL):
        return physics.idm_bounds(physics.SYMBOLIC, spec.bounds, g.speed_limit, me[3], leader_d, leader_v_along,
                                  has_leader, standstill, side=side)
    return bounded


def _slot_candidate(slot, external_state, neighbours, trig, ramp_y, nb, obstacle, me_trig, upper: bool = False):
    """The leader candidate that a slot selects, as `_leader` takes candidates.

    A slot selects at most one object (a one-hot), so the sums pick that one's values:
    its speed along my heading, v·cos(ψ − ψ_me), from the headings' cosines and sines, and
    the ramp's centre y at its x (`ramp_y`, per neighbour; the obstacle's is its fourth entry).
    With `upper` (the upper world's roll-out), an unmodelled leader still changing onto the lane
    (`external_origin_until` > 0) is no leader: highway-env counts it only once it is on the lane,
    which may come later than the model knows, and without it the car is never slower.
    """
    n = len(neighbours)
    w, external = slot[:n + 1], slot[n + 1]
    if upper:
        until = slot[n + 1 + SLOT_PARAMS.index("external_origin_until")]
        external = external * ca.if_else(until > 0, 0.0, 1.0)
    ext_x, ext_v = external_state
    obs_x, obs_y, obs_present, obs_ramp_y = obstacle
    c_me, s_me = me_trig
    x = sum(w[j] * neighbours[j][0] for j in range(n)) + w[n] * obs_x + external * ext_x
    y = sum(w[j] * neighbours[j][1] for j in range(n)) + w[n] * obs_y
    along = (sum(w[j] * neighbours[j][3] * (trig[j][0] * c_me + trig[j][1] * s_me) for j in range(n))
             + external * ext_v * c_me)  # an unmodelled leader drives along x
    present = sum(w[j] * nb[j]["present"] for j in range(n)) + w[n] * obs_present + external
    ramp = sum(w[j] * ramp_y[j] for j in range(n)) + w[n] * obs_ramp_y
    # An unmodelled leader stays on the lane where it was found: it is always on the searched route.
    return x, y, present, along, external, ramp


def _external_step(slot, state, t, g: Geometry, dt: float, idm=_idm):
    """An unmodelled leader drives IDM along its lane behind its own leader, held at constant speed.

    While it is still on the lane it changes off, MergeHDV.act takes the lower of IDM there
    (with its standstill distance) and IDM on its new lane: a car merging off a queue creeps,
    and, turned and steering hard, gains along x only `external_origin_x_rate` of its speed.
    """
    n1 = slot.numel() - len(SLOT_PARAMS)
    q = dict(zip(SLOT_PARAMS, (slot[n1 + k] for k in range(len(SLOT_PARAMS)))))
    x, v = state
    me = (x, 0.0, 0.0, v)
    v0 = ca.fmin(q["external_target_speed"], g.speed_limit)
    lead_v, origin_v = q["external_leader_speed"], q["external_origin_leader_speed"]
    acc = idm(me, v0, q["external_leader_x"] + lead_v * t - x, lead_v, q["external_has_leader"] > 0.5)
    acc_origin = idm(me, v0, q["external_origin_leader_x"] + origin_v * t - x, origin_v,
                      q["external_origin_has_leader"] > 0.5, standstill=q["external_origin_standstill"])
    on_origin = t < q["external_origin_until"]
    acc = _clip(ca.if_else(on_origin, ca.fmin(acc, acc_origin), acc), -IDM_ACC_MAX, IDM_ACC_MAX)
    return x + v * ca.if_else(on_origin, q["external_origin_x_rate"], 1.0) * dt, ca.fmax(v + acc * dt, 0.0)


def _leader(g, me, candidates, route):
    """Nearest candidate ahead on `route` within the search window: (distance, speed along me, found)."""
    x = me[0]
    lo, hi = _search_window(g, x, route)
    ahead_from = ca.fmax(lo, x)  # ahead of me and within the window
    reach = g.on_lane_reach
    best_d, best_v = ca.SX(BIG), ca.SX(0.0)
    for cx, cy, present, along, pinned, ramp_y in candidates:  # ramp_y: the ramp's centre y at cx
        on_route = ca.logic_or(ca.fabs(cy - _pick(route, g.upper_y, g.lower_y, ramp_y)) <= reach, pinned > 0.5)
        valid = ca.logic_and(ca.logic_and(present > 0.5, on_route), ca.logic_and(cx >= ahead_from, cx < hi))
        d = cx - x
        better = ca.logic_and(valid, d <= best_d)  # ties go to the later object, as in highway-env
        best_v = ca.if_else(better, along, best_v)
        best_d = ca.if_else(better, d, best_d)
    return best_d, best_v, best_d < BIG  # every distance on the road is far below BIG


def build_step(spec: ModelSpec, g: Geometry, second_changes: bool = True, upper: bool = False) -> ca.Function:
    """step(s, p, u_m, m) -> (s_next, gaps, dy, a_ego): one simulation step of the roll-out.

    s: the vehicles' states [x, y, heading, speed], the ego then each neighbour
    (4·(N+1)), then the unmodelled leaders' [x, speed], two slots per neighbour
    (4·N). u_m: the ego's correction during this step; m: the step's index.
    It does not depend on the horizon, so one compiled step serves every T_n.
    Without `second_changes`, it ignores `first_route` and `first_standstill`: the
    same results wherever every first_route equals its origin_route, for less work. With driver
    bounds, `upper` builds the upper world's step, else the lower world's (driver_idm).
    With keeps-clear bounds (`keeps_clear_model`), s ends with one more entry per neighbour: 1 once
    its change has started (it starts at the first step from switch_step at which the ego is not
    alongside on the target lane, physics.refuses_change).
    """
    n, dt = spec.n_neighbours, spec.dt
    n_nb, n_slot = len(NEIGHBOUR_PARAMS), slot_size(n)
    n_p = param_size(n)
    keeps_clear = keeps_clear_model(spec)
    s_sym = ca.SX.sym("s", state_size(spec))
    p_sym = ca.SX.sym("p", n_p)
    u_m, m = ca.SX.sym("u_m"), ca.SX.sym("m")

    ego_vt, ego_route = p_sym[0], p_sym[1]
    nb, slots = [], []
    for i in range(n):
        base = neighbour_offset(n, i)
        nb.append(dict(zip(NEIGHBOUR_PARAMS, [p_sym[base + k] for k in range(n_nb)])))
        slots.append([p_sym[base + n_nb + r * n_slot: base + n_nb + (r + 1) * n_slot] for r in range(2)])
    obs_x, obs_y, obs_present = (p_sym[obstacle_index(n, name)] for name in OBSTACLE_PARAMS)
    obstacle = (obs_x, obs_y, obs_present, _ramp_centre_y(g, obs_x))

    states = [tuple(s_sym[4 * i + k] for k in range(4)) for i in range(n + 1)]
    e0 = 4 * (n + 1)
    externals = [[(s_sym[e0 + 4 * i + 2 * r], s_sym[e0 + 4 * i + 2 * r + 1]) for r in range(2)] for i in range(n)]

    ego = states[0]
    # Ego: speed controller towards the target speed, plus the shield's correction.
    acc_e = KP_A * (ego_vt - ego[3]) + u_m
    trig = [_trig(st[2]) for st in states]  # each vehicle's heading, once
    ramp_y = [_ramp_centre_y(g, st[0]) for st in states]  # the ramp's centre y at each vehicle's x
    x, y, psi, v = _bicycle(ego, trig[0], _steering_tan(g, *ego, ego_route), acc_e, dt)
    new_states = [(x, y, psi, ca.fmax(v, 0.0))]  # MergeEgo brakes to a stop, never reverses
    idm_world = driver_idm(spec, g, upper)
    started_flags = []
    for i in range(n):
        me, q, idm = states[1 + i], nb[i], idm_world
        started = m >= q["switch_step"]
        if keeps_clear:  # the change waits while the ego, on the target lane, is alongside
            ego_on_target = (ca.fabs(ego[1] - _route_centre_y(g, ego[0], q["target_route"]))
                             < g.on_lane_reach - KEEP_CLEAR_LANE_MARGIN)
            too_near = refuses_change(SYMBOLIC, ego[0] - me[0], q["length"], VEHICLE_LENGTH, KEEP_CLEAR_GAP_MARGIN)
            if spec.bounds.safe_entries:  # nor where braking could not stop the one behind in time
                too_near = ca.logic_or(too_near, refuses_unsafe_entry(
                    SYMBOLIC, ego[0] - me[0], q["length"], VEHICLE_LENGTH, ca.fmax(me[3], 0.0), ca.fmax(ego[3], 0.0),
                    KEEP_CLEAR_GAP_MARGIN))
            refused = ca.logic_and(ca.logic_and(q["keeps_clear"] > 0.5, ego_on_target), too_near)
            started = ca.logic_or(s_sym[e0 + 4 * n + i] > 0.5, ca.logic_and(started, ca.logic_not(refused)))
            started_flags.append(ca.if_else(started, 1.0, 0.0))
        target = ca.if_else(started, q["target_route"], q["origin_route"])
        c_me, s_me = trig[1 + i]
        # IDM's `projected` relative speeds, v·cos(ψ − ψ_me), by the angle-difference identity.
        along = [st[3] * (c * c_me + sn * s_me) for st, (c, sn) in zip(states, trig)]
        ego_cand = (ego[0], ego[1], ca.SX(1.0), along[0], ca.SX(0.0), ramp_y[0])
        slot_cands = [_slot_candidate(slot, ext, states[1:], trig[1:], ramp_y[1:], nb, obstacle, trig[1 + i], upper)
                      for slot, ext in zip(slots[i], externals[i])]
        # The other modelled vehicles and the obstacle are leader candidates too, found where they
        # are at each step: a car that merges into a lane during the horizon becomes a leader there.
        others = [(o[0], o[1], nb[j]["present"], along[1 + j], ca.SX(0.0), ramp_y[1 + j])
                  for j, o in enumerate(states[1:]) if j != i]
        others.append((obs_x, obs_y, obs_present, ca.SX(0.0), ca.SX(0.0), obstacle[3]))
        v0 = ca.fmin(q["target_speed"], g.speed_limit)
        origin_leader = _leader(g, me, [ego_cand, slot_cands[0]] + others, q["origin_route"])
        acc_keep = idm(me, v0, *origin_leader)  # before its change starts: IDM on its own lane
        acc_target = idm(me, v0, *_leader(g, me, [ego_cand, slot_cands[1]] + others, q["target_route"]))
        own = _lane_distances(g, me)
        # A second change's first one is under way from the start: until the car is nearer the lane
        # it heads for, it also brakes for the leader on the lane it is leaving (ego, neighbours, obstacle).
        if second_changes:
            first_leader = _leader(g, me, [ego_cand] + others, q["first_route"])
            still_first = ca.logic_and(ca.fabs(q["first_route"] - q["origin_route"]) > 0.5,
                                       _pick(q["first_route"], *own) < _pick(q["origin_route"], *own))
            acc_keep = ca.if_else(still_first, ca.fmin(acc_keep, idm(me, v0, *first_leader,
                                                                      standstill=q["first_standstill"])), acc_keep)
        # Until it is nearer the target lane than the origin lane, a lane-changing vehicle
        # also brakes for the origin lane's leader, at its own standstill distance there.
        nearer_target = _pick(q["target_route"], *own) <= _pick(q["origin_route"], *own)
        acc_origin = idm(me, v0, *origin_leader, standstill=q["origin_standstill"])
        acc_change = ca.if_else(nearer_target, acc_target, ca.fmin(acc_target, acc_origin))
        acc = ca.if_else(started, acc_change, acc_keep)
        acc = _clip(acc, -IDM_ACC_MAX, IDM_ACC_MAX)
        tan_delta = _steering_tan(g, *me, target)
        crashed = q["crashed"] > 0.5  # Vehicle.clip_actions: a crashed vehicle brakes, straight
        x, y, psi, v = _bicycle(me, trig[1 + i], ca.if_else(crashed, 0.0, tan_delta),
                                ca.if_else(crashed, -me[3], acc), dt)
        new_states.append((x, y, psi, ca.fmax(v, 0.0)))  # MergeHDV stops, never reverses
    new_externals = [_external_step(slot, ext, m * dt, g, dt, idm_world) for i in range(n)
                     for slot, ext in zip(slots[i], externals[i])]
    ego = new_states[0]
    # Gaps between the axis-aligned boxes of the (rotated) vehicles: a lane-changing car's
    # corners reach further along x and y than its length and width do. highway-env declares a
    # crash one step early, when the boxes moved on by their velocities over one step would
    # intersect (`are_polygons_intersecting`), so each gap also loses that step's closing.
    ex_e, ey_e = _extents(VEHICLE_LENGTH, VEHICLE_WIDTH, ego[2])
    ego_velocity = (ego[3] * ca.cos(ego[2]), ego[3] * ca.sin(ego[2]))
    row_gap, row_clear = [], []
    for i, o in enumerate(new_states[1:]):
        ex, ey = _extents(nb[i]["length"], VEHICLE_WIDTH, o[2])
        # A crashed car may still be pushed by another (snapshot.crash_push): its box grows by that reach.
        ex, ey = ex + nb[i]["crash_push"], ey + nb[i]["crash_push"]
        row_gap.append(_swept_gap(o[0] - ego[0], o[3] * ca.cos(o[2]) - ego_velocity[0], ex_e + ex, dt))
        row_clear.append(_swept_gap(o[1] - ego[1], o[3] * ca.sin(o[2]) - ego_velocity[1], ey_e + ey, dt))
    # The obstacle (static, a square): its gap from the ego's own rectangle, its clearance the boxes'.
    half = g.obstacle_length / 2
    row_gap.append(_obstacle_gap(ego, ego_velocity, obs_x, obs_y, half, spec.lateral_margin, dt))
    row_clear.append(_swept_gap(obs_y - ego[1], 0.0 - ego_velocity[1], ey_e + half, dt))
    s_next = ca.vertcat(*[c for st in new_states for c in st], *[c for ext in new_externals for c in ext],
                        *started_flags)
    return ca.Function(("step" if second_changes else "step_one_change") + ("_upper" if upper else ""),
                       [s_sym, p_sym, u_m, m],
                       [ca.densify(o) for o in (s_next, ca.vertcat(*row_gap), ca.vertcat(*row_clear), acc_e)],
                       ["s", "p", "u_m", "m"], ["s_next", "gaps", "dy", "a_ego"], {"cse": True})


def build_final(spec: ModelSpec, g: Geometry) -> ca.Function:
    """final(z, p) -> (terminal, dy_target, moving, lane_y, ego_lane_y, heading_to_ego_route) at the end of the horizon.

    moving: (N+1,) 1 for a neighbour that is present and not crashed (a crashed one never
    moves again), 0 for the obstacle; lane_y: (N+1,) the centre y of each neighbour's target
    lane at its x (the obstacle's own y); ego_lane_y: that of the ego's target route;
    heading_to_ego_route: (N+1,) 1 for a neighbour that starts a lane change onto the ego's
    target route within the horizon, 0 for the obstacle.
    """
    n = spec.n_neighbours
    z, p = ca.SX.sym("z", 4 * (n + 1)), ca.SX.sym("p", param_size(n))
    ego_route = p[EGO_PARAMS.index("target_route")]
    obs_x, obs_y = p[obstacle_index(n, "obstacle_x")], p[obstacle_index(n, "obstacle_y")]
    states = [tuple(z[4 * i + k] for k in range(4)) for i in range(n + 1)]
    ego = states[0]
    terminal = [ego[3], ego[0]]
    dy_target, moving, lane_y, heading = [], [], [], []
    for i, o in enumerate(states[1:]):
        terminal += [o[3], o[0] - ego[0]]
        dy_target.append(o[1] - _route_centre_y(g, o[0], ego_route))
        base = neighbour_offset(n, i)
        present, crashed, origin, target, switch = (
            p[base + NEIGHBOUR_PARAMS.index(k)]
            for k in ("present", "crashed", "origin_route", "target_route", "switch_step"))
        moving.append(ca.if_else(ca.logic_and(present > 0.5, crashed < 0.5), 1.0, 0.0))
        lane_y.append(_route_centre_y(g, o[0], target))
        changes_onto = ca.logic_and(ca.logic_and(ca.eq(target, ego_route), ca.ne(origin, target)),
                                    ca.logic_and(switch < spec.n_steps, present > 0.5))
        heading.append(ca.if_else(changes_onto, 1.0, 0.0))
    terminal += [ca.SX(0.0), obs_x - ego[0]]
    dy_target.append(obs_y - _route_centre_y(g, obs_x, ego_route))
    moving.append(ca.SX(0.0))
    lane_y.append(obs_y)
    heading.append(ca.SX(0.0))
    outs = [terminal, dy_target, moving, lane_y, [_route_centre_y(g, ego[0], ego_route)], heading]
    return ca.Function("final", [z, p], [ca.densify(ca.vertcat(*o)) for o in outs], ["z", "p"],
                       ["terminal", "dy_target", "moving", "lane_y", "ego_lane_y", "heading_to_ego_route"],
                       {"cse": True})


def keeps_clear_model(spec: ModelSpec) -> bool:
    """Whether the roll-out applies the keeps-clear rule (the bounds' drivers keep clear)."""
    return spec.bounds is not None and spec.bounds.keeps_clear and spec.n_neighbours > 0


def state_size(spec: ModelSpec) -> int:
    """Entries of build_step's state s: the vehicles', the unmodelled leaders', and with the
    keeps-clear rule each neighbour's started flag."""
    n = spec.n_neighbours
    return 4 * (n + 1) + 4 * n + (n if keeps_clear_model(spec) else 0)


def external_indices(n: int) -> list[int]:
    """Where in p each unmodelled leader's starting [x, speed] sits, in the step state's order."""
    n_nb, n_slot = len(NEIGHBOUR_PARAMS), slot_size(n)
    idx = []
    for i in range(n):
        for r in range(2):
            slot = neighbour_offset(n, i) + n_nb + r * n_slot
            idx += [slot + n + 1 + SLOT_PARAMS.index(name) for name in ("external_x", "external_speed")]
    return idx


def build_rollout(spec: ModelSpec, step: ca.Function, final: ca.Function, name: str = "rollout") -> ca.Function:
    """rollout(z0, p, u) -> (traj, gaps, dy, a_ego, then `final`'s outputs), `step` applied M times.

    z0: [x, y, heading, speed] of the ego, then of each neighbour: (4·(N+1),).
    p:  EGO_PARAMS, then NEIGHBOUR_PARAMS for each neighbour, then the
        obstacle's x, y and presence.
    u:  the ego's acceleration correction at each policy step: (T_n,) [m/s²].

    traj: (4·(N+1), M+1) states over the M = 3·T_n simulation steps;
    gaps: (N+1, M) bumper gaps along x to each neighbour, then to the obstacle,
    after each simulation step, between the axis-aligned boxes of the turned
    vehicles (|Δx| − (L_e + L_j)/2 when both drive straight); dy: the same shape,
    lateral clearances between those boxes; a_ego: (M,) ego accelerations applied;
    terminal: final ego speed and x, then each object's final speed and x_j − x_e;
    dy_target: (N+1,) each object's final lateral offset from the ego's target route;
    moving, lane_y, ego_lane_y, heading_to_ego_route: see build_final; waiting: (N+1,) 1 for a
    neighbour whose change onto the ego's route is still held back by the keeps-clear rule at the end.
    """
    n, T, M = spec.n_neighbours, spec.horizon, spec.n_steps
    nz = 4 * (n + 1)
    z0, p, u = ca.MX.sym("z0", nz), ca.MX.sym("p", param_size(n)), ca.MX.sym("u", T)
    s = ca.vertcat(z0, p[external_indices(n)]) if n else z0
    if keeps_clear_model(spec):
        s = ca.vertcat(s, ca.DM.zeros(n))  # no change has started
    traj, gaps, dys, a_ego = [z0], [], [], []
    for m in range(M):
        s, gap, dy, acc = step(s, p, u[m // spec.steps_per_action], m)
        traj.append(s[:nz])
        gaps.append(gap)
        dys.append(dy)
        a_ego.append(acc)
    ends = final(s[:nz], p)
    # The changes onto the ego's route still waiting at the end (the keeps-clear rule holds them back).
    if keeps_clear_model(spec):
        heading = ends[final.name_out().index("heading_to_ego_route")]
        waiting = ca.vertcat(heading[:n] * (1 - s[nz + 4 * n:nz + 5 * n]), 0.0)
    else:
        waiting = ca.DM.zeros(n + 1)
    return ca.Function(name, [z0, p, u],
                       [ca.horzcat(*traj), ca.horzcat(*gaps), ca.horzcat(*dys), ca.vertcat(*a_ego), *ends,
                        ca.densify(waiting)],
                       ["z0", "p", "u"], ["traj", "gaps", "dy", "a_ego"] + final.name_out() + ["waiting"])


def _lane_distances(g: Geometry, state):
    """|lateral offset| of a vehicle from the upper, lower and ramp centrelines [m]."""
    x, y = state[0], state[1]
    return ca.fabs(y - g.upper_y), ca.fabs(y - g.lower_y), ca.fabs(y - _ramp_centre_y(g, x))


def _route_centre_y(g: Geometry, x, route):
    return _pick(route, g.upper_y, g.lower_y, _ramp_centre_y(g, x))


# ------------------------------------------------------------- Python side
def build_sensitivity(spec: ModelSpec, g: Geometry) -> ca.Function:
    """sensitivity(z_ego, p_ego, u) -> (x_ego, a_ego, v_final, dx/du, da/du, dv_final/du).

    The ego part of the roll-out alone, and its derivatives with respect to u.
    The QP linearises the gaps with these, holding the neighbours on their
    predicted paths (their IDM reaction to u is left to the nonlinear re-check).
    """
    T, M, dt = spec.horizon, spec.n_steps, spec.dt
    z = ca.SX.sym("z_ego", 4)
    p = ca.SX.sym("p_ego", len(EGO_PARAMS))
    u = ca.SX.sym("u", T)
    state = tuple(z[k] for k in range(4))
    xs, accs = [], []
    for m in range(M):
        acc = KP_A * (p[0] - state[3]) + u[m // spec.steps_per_action]
        x, y, psi, v = _bicycle(state, _trig(state[2]), _steering_tan(g, *state, p[1]), acc, dt)
        state = (x, y, psi, ca.fmax(v, 0.0))
        xs.append(state[0])
        accs.append(acc)
    x_e, a_e = ca.vertcat(*xs), ca.vertcat(*accs)
    outs = [x_e, a_e, state[3], ca.jacobian(x_e, u), ca.jacobian(a_e, u), ca.jacobian(state[3], u)]
    # Dense outputs: BufferedFunction reads raw memory, which for a sparse output holds only its nonzeros.
    return ca.Function("sensitivity", [z, p, u], [ca.densify(o) for o in outs], {"cse": True})


def braking_plan(v0: float, target_speed: float, a_total: float, spec: ModelSpec) -> np.ndarray:
    """(T,): the corrections u that make the ego's total acceleration `a_total` at the start of
    every policy step, from speed `v0` (`continue_plan` with nothing before the braking)."""
    return continue_plan(v0, target_speed, (), a_total, spec)


def continue_plan(v0: float, target_speed: float, prefix, a_total: float, spec: ModelSpec,
                  steps: int | None = None) -> np.ndarray:
    """(steps,), default T: the corrections `prefix` (one per policy step), then those that make the
    ego's total acceleration `a_total` at the start of every later policy step: a plan and its
    braking continuation (shieldopt.plan), from speed `v0`.

    The roll-out's own speed update (build_step, build_sensitivity): the speed controller's
    output KP_A·(target − v) plus u, held over the policy step while v moves, v never below 0.
    Within a braking step the controller's output rises as v falls: the total acceleration is
    a_total + KP_A·(v_start − v), which does not depend on the target speed.
    """
    n = spec.horizon if steps is None else steps
    u = np.empty(n)
    v = v0
    for j in range(n):
        u[j] = prefix[j] if j < len(prefix) else a_total - KP_A * (target_speed - v)
        for _ in range(spec.steps_per_action):
            v = max(v + (KP_A * (target_speed - v) + u[j]) * spec.dt, 0.0)
    return u


@dataclass(frozen=True)
class Functions:
    rollout: ca.Function  # (z0, p, u) -> traj, gaps, dy, a_ego, terminal, dy_target
    rollout_one_change: ca.Function  # the same for columns without a second lane change (build_step)
    sensitivity: ca.Function  # (z_ego, p_ego, u) -> ego x, a, final v, and their Jacobians
    maps: dict  # (name, K) -> the function mapped over K candidates
    # With driver bounds, the two above are the lower world's, and these the upper world's.
    rollout_upper: ca.Function | None = None
    rollout_one_change_upper: ca.Function | None = None


@lru_cache(maxsize=16)
def functions(spec: ModelSpec, geometry: Geometry) -> Functions:
    """Build (once per process and configuration) the roll-outs and the ego sensitivities."""
    # The whole roll-out loop in C, not only its step: CasADi's virtual machine would otherwise
    # run the loop around the compiled step, at a cost per call.
    final = build_final(spec, geometry)
    worlds = (False, True) if spec.bounds is not None else (False,)
    rollouts = compile_functions([
        build_rollout(spec, build_step(spec, geometry, second, upper), final,
                      name=("rollout" if second else "rollout_one_change") + ("_upper" if upper else ""))
        for upper in worlds for second in (True, False)])
    (sensitivity,) = compile_functions([build_sensitivity(spec, geometry)])
    upper = dict(rollout_upper=rollouts[2], rollout_one_change_upper=rollouts[3]) if spec.bounds is not None else {}
    return Functions(rollouts[0], rollouts[1], sensitivity, {}, **upper)


def neighbour_rows(p: np.ndarray, n: int, name: str) -> np.ndarray:
    """(N, K): the NEIGHBOUR_PARAMS entry `name` of every neighbour, from p (n_p, K)."""
    return p[neighbour_rows_index(n, name)]


@lru_cache(maxsize=64)
def neighbour_rows_index(n: int, name: str) -> np.ndarray:
    index = neighbour_offset(n, np.arange(n)) + NEIGHBOUR_PARAMS.index(name)
    index.flags.writeable = False  # shared by every caller
    return index


def second_change_columns(p: np.ndarray, n: int) -> np.ndarray:
    """Which columns of p (n_p, K) make some neighbour change lanes twice (first_route != origin_route)."""
    return np.any(neighbour_rows(p, n, "first_route") != neighbour_rows(p, n, "origin_route"), axis=0)


class BufferedFunction:
    """Calls a casadi.Function through preallocated numpy buffers.

    The ordinary call converts every output through a DM, which costs more than
    evaluating this model; the buffer interface writes straight into numpy.
    """

    def __init__(self, fn: ca.Function) -> None:
        if not all(fn.sparsity_out(i).is_dense() for i in range(fn.n_out())):
            raise ValueError(f"{fn.name()}: BufferedFunction needs dense outputs")
        self.fn = fn
        self._buf, self._trigger = fn.buffer()
        self._in = [np.zeros(fn.size_in(i), order="F") for i in range(fn.n_in())]
        self._out = [np.zeros(fn.size_out(i), order="F") for i in range(fn.n_out())]
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a.reshape(-1, order="F")))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a.reshape(-1, order="F")))

    def __call__(self, *args) -> list[np.ndarray]:
        """Evaluate; each argument has the input's shape, or broadcasts to it (a column for every candidate)."""
        for dst, src in zip(self._in, args):
            dst[...] = np.reshape(src, dst.shape, order="F") if np.ndim(src) < 2 else src
        self._trigger()
        return [a.copy() for a in self._out]


def mapped(fns: Functions, name: str, k: int) -> BufferedFunction:
    key = (name, k)
    if key not in fns.maps:
        fn = getattr(fns, name)
        fns.maps[key] = BufferedFunction(fn if k == 1 else fn.map(k))
    return fns.maps[key]


@dataclass
class Prediction:
    """Roll-out of one candidate: arrays over the M simulation steps of the horizon."""

    traj: np.ndarray  # (N+1, 4, M+1): x, y, heading, speed of the ego then each neighbour
    gaps: np.ndarray  # (N+1, M): bumper gaps to each neighbour then the obstacle [m]
    dy: np.ndarray  # (N+1, M): lateral clearance between the ego's box and each object's [m]
    a_ego: np.ndarray  # (M,) ego accelerations [m/s²]
    terminal: np.ndarray  # final ego speed, ego x, then (speed, x_j - x_ego) per object
    dy_target: np.ndarray  # (N+1,) final lateral offsets from the ego's target route [m]
    heading_to_ego_route: np.ndarray | None = None  # (N+1,) changing onto the ego's target route (build_final)
    waiting: np.ndarray | None = None  # (N+1,) of those, the ones the keeps-clear rule still holds back (build_rollout)
    moving: np.ndarray | None = None  # (N+1,) present, uncrashed neighbours (build_final)
    lane_y: np.ndarray | None = None  # (N+1,) centre y of each neighbour's target lane at the end (build_final)
    ego_lane_y: float = 0.0  # centre y of the ego's target route at the end
    jac_gaps: np.ndarray | None = None  # (N+1, M, T_n) d gap / d u, neighbours held on their paths
    jac_a: np.ndarray | None = None  # (M, T_n)
    jac_v_ego: np.ndarray | None = None  # (T_n,) d final ego speed / d u
    branches: list = field(default_factory=list)  # the same candidate with possible cut-ins made (Snapshot.branches)
    unmodelled_gap: np.ndarray | None = None  # (M,) lower bound on the gap to any unmodelled vehicle [m]
    unmodelled_end: object = None  # predictor.UnmodelledEnd: those the terminal condition applies to


def split_rollouts(outs, k: int, n_objects: int, m: int) -> list[Prediction]:
    traj, gaps, dy, a_ego, terminal, dy_target, moving, lane_y, ego_lane_y, heading, waiting = (np.asarray(o) for o in outs)
    return [Prediction(traj=traj[:, c * (m + 1):(c + 1) * (m + 1)].reshape(n_objects, 4, m + 1),
                       gaps=gaps[:, c * m:(c + 1) * m], dy=dy[:, c * m:(c + 1) * m],
                       a_ego=a_ego[:, c], terminal=terminal[:, c], dy_target=dy_target[:, c],
                       moving=moving[:, c] > 0.5, lane_y=lane_y[:, c], ego_lane_y=float(ego_lane_y[0, c]),
                       heading_to_ego_route=heading[:, c] > 0.5, waiting=waiting[:, c] > 0.5)
            for c in range(k)]


def attach_sensitivities(preds: list[Prediction], outs, t: int) -> None:
    """Gap Jacobians from the ego sensitivities: d gap/du = −s·dx_e/du, s the side the object starts on.

    Column c of `outs` belongs to preds[c]. The side is taken at the start, not along the roll-out: where the nominal
    roll-out drives through an object, the gap must grow by staying behind (or
    ahead of) it, not by going further through. The certified margins come from
    the nonlinear re-check, so this only steers the search.
    """
    jx, ja, jv = (np.asarray(o) for o in outs[3:])
    for c, p in enumerate(preds):
        dx_du = jx[:, c * t:(c + 1) * t]  # (M, T)
        signs = np.empty(p.traj.shape[0])  # the neighbours' sides, then the obstacle's
        signs[:-1] = np.sign(p.traj[1:, 0, 0] - p.traj[0, 0, 0])
        signs[-1] = np.sign(terminal_offset(p.terminal, len(signs) - 1))  # the obstacle's
        p.jac_gaps = -signs[:, None, None] * dx_du[None, :, :]
        p.jac_a = ja[:, c * t:(c + 1) * t]
        p.jac_v_ego = jv[:, c * t:(c + 1) * t].reshape(-1)
