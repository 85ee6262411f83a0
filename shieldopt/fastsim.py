"""The fast simulation path (`fast_simulation=True`): highway-env's physics in plain floats.

The stock path spends most of a step in numpy's dispatch on 2-vectors and
scalars (lane coordinates, `np.clip`, `np.linalg.norm`) and in searches that
test every vehicle against every lane. This module keeps highway-env's objects
as the state and its control logic (`act`, MOBIL, the lane-change rules) as
they are, and replaces only the hot primitives by float versions that perform
the same IEEE operations in the same order, so the episodes are the same:

* lanes: `FastStraightLane` / `FastSineLane` compute local coordinates,
  headings and the lane tests in floats;
* the network: `FastRoadNetwork.get_closest_lane_index` without the argmin
  over a numpy list;
* vehicles: the bicycle-model step, the steering controller and IDM in floats
  (`FastControlledVehicle`, `FastIDMVehicle`);
* the road (`FastRoadMixin`): while every vehicle acts on a frozen state,
  `neighbour_vehicles` reads a per-lane table of who is on the lane, built
  once per simulation step and lane; the collision loop skips pairs whose
  longitudinal distance alone exceeds highway-env's own spherical pre-check.

Where exactness rests on an identity, the code says so. `tests/test_fastsim.py`
runs fast and stock episodes side by side and compares every vehicle at every
step; `benchmarks/bench_env.py` measures both paths on the same states.
"""

from __future__ import annotations

import math
import operator

import numpy as np
from highway_env import utils
from highway_env.road.lane import SineLane, StraightLane
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

TWO_PI = 2 * math.pi
QUARTER_PI = math.pi / 4


# The scalar functions that are numpy's on this machine (`_numpy_valued`), for benchmarks and reports.
NUMPY_VALUED: list[str] = []


def _numpy_valued(name: str, np_f, math_f, samples: list[tuple]):
    """math_f where it returns np_f's values on `samples` (argument tuples of floats) on this machine,
    else np_f on floats, as a float.

    highway-env calls numpy's functions. numpy sends some to its own SIMD code (SVML on CPUs with
    AVX-512), whose results differ from the C library's in the last bit for about 0.1-5% of
    arguments; there math's would change the episodes. 20,000 arguments, in the steering angles'
    range and in a wide one, find such a difference with near certainty.
    """
    if all(np_f(*args) == math_f(*args) for args in samples):
        return math_f
    NUMPY_VALUED.append(name)
    if len(samples[0]) == 2:
        return lambda x, y: float(np_f(x, y))
    return lambda x: float(np_f(x))


_rng = np.random.default_rng(0)
_ANGLES = [(v,) for v in _rng.uniform(-1.0, 1.0, 10_000).tolist() + _rng.uniform(-40.0, 40.0, 10_000).tolist()]
_UNIT = [(v,) for v in _rng.uniform(-1.0, 1.0, 20_000).tolist()]
_IDM_POWERS = [(v, 4.0) for v in _rng.uniform(0.0, 3.0, 20_000).tolist()]  # (v / v0) ** δ, δ = 4
sin = _numpy_valued("sin", np.sin, math.sin, _ANGLES)
cos = _numpy_valued("cos", np.cos, math.cos, _ANGLES)
tan = _numpy_valued("tan", np.tan, math.tan, _ANGLES)
atan = _numpy_valued("atan", np.arctan, math.atan, _ANGLES)
asin = _numpy_valued("asin", np.arcsin, math.asin, _UNIT)
power = _numpy_valued("power", np.power, operator.pow, _IDM_POWERS)
del _rng, _ANGLES, _UNIT, _IDM_POWERS


def wrap_to_pi(x: float) -> float:
    """highway-env's `utils.wrap_to_pi` in floats (Python's % and numpy's agree on floats)."""
    return ((x + math.pi) % TWO_PI) - math.pi


class FastStraightLane(StraightLane):
    """A `StraightLane` whose geometry is computed in floats.

    `local_coordinates` is the two-term dot product that numpy evaluates, a0·b0 + a1·b1,
    so it is the same number; heading and length are the lane's own values.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._x0, self._y0 = self.start.tolist()
        self._d0, self._d1 = self.direction.tolist()
        self._l0, self._l1 = self.direction_lateral.tolist()
        self._heading = float(self.heading)
        self._length = float(self.length)

    def local_coordinates(self, position) -> tuple[float, float]:
        x, y = position.tolist() if type(position) is np.ndarray else position
        dx, dy = x - self._x0, y - self._y0
        return dx * self._d0 + dy * self._d1, dx * self._l0 + dy * self._l1

    def heading_at(self, longitudinal: float) -> float:
        return self._heading

    def on_lane(self, position, longitudinal: float = None, lateral: float = None, margin: float = 0) -> bool:
        if longitudinal is None or lateral is None:
            longitudinal, lateral = self.local_coordinates(position)
        return (abs(lateral) <= self.width_at(longitudinal) / 2 + margin
                and -self.VEHICLE_LENGTH <= longitudinal < self._length + self.VEHICLE_LENGTH)

    def is_reachable_from(self, position) -> bool:
        if self.forbidden:
            return False
        longitudinal, lateral = self.local_coordinates(position)
        return abs(lateral) <= 2 * self.width_at(longitudinal) and 0 <= longitudinal < self._length + self.VEHICLE_LENGTH

    def after_end(self, position, longitudinal: float = None, lateral: float = None) -> bool:
        if not longitudinal:
            longitudinal, _ = self.local_coordinates(position)
        return longitudinal > self._length - self.VEHICLE_LENGTH / 2

    def distance_with_heading(self, position, heading: float | None, heading_weight: float = 1.0) -> float:
        if heading is None:
            return self.distance(position)
        s, r = self.local_coordinates(position)
        angle = abs(wrap_to_pi(heading - self.heading_at(s)))
        return abs(r) + max(s - self._length, 0) + max(0 - s, 0) + heading_weight * angle


class FastSineLane(FastStraightLane, SineLane):
    """A `SineLane` whose geometry is computed in floats.

    Its sin, cos and atan give numpy's values (`_numpy_valued`); tests/test_fastsim.py checks
    that, and the episodes, on the machine it runs on.
    """

    def local_coordinates(self, position) -> tuple[float, float]:
        longitudinal, lateral = FastStraightLane.local_coordinates(self, position)
        return longitudinal, lateral - self.amplitude * sin(self.pulsation * longitudinal + self.phase)

    def heading_at(self, longitudinal: float) -> float:
        return self._heading + atan(self.amplitude * self.pulsation
                                    * cos(self.pulsation * longitudinal + self.phase))


class FastRoadNetwork(RoadNetwork):
    """A `RoadNetwork` whose closest-lane search is one loop over its lanes in floats."""

    _lanes: list | None = None  # ((from, to, id), lane) in the graph's order, made on first use

    def get_closest_lane_index(self, position, heading: float | None = None, hint=None):
        """highway-env's closest lane: the first lane of least `distance_with_heading`.

        `hint`, a lane likely to be close (a vehicle's current lane), bounds the minimum from
        the start, so that lanes whose lateral offset alone exceeds it are skipped; the other
        terms of the distance are >= 0, and adding them cannot lower a float sum.
        """
        if self._lanes is None:  # the network is complete once the road is built
            self._lanes = [((_from, _to, _id), lane) for _from, to_dict in self.graph.items()
                           for _to, lanes in to_dict.items() for _id, lane in enumerate(lanes)]
        if heading is None or type(position) is not np.ndarray:
            return super().get_closest_lane_index(position, heading)
        x, y = position.tolist()
        bound = math.inf if not isinstance(hint, tuple) else _distance_with_heading(self.get_lane(hint), x, y, position, heading)
        best_index, best = None, math.inf
        for index, lane in self._lanes:
            if type(lane) is FastStraightLane:
                r = (x - lane._x0) * lane._l0 + (y - lane._y0) * lane._l1
                if abs(r) > bound or (best_index is not None and abs(r) >= best):
                    continue
            d = _distance_with_heading(lane, x, y, position, heading)
            if d != d:  # np.argmin picks the first NaN
                return index
            if best_index is None or d < best:  # np.argmin picks the first minimum
                best_index, best = index, d
        return best_index


def _distance_with_heading(lane, x: float, y: float, position, heading: float) -> float:
    """`lane.distance_with_heading(position, heading)`, inlined for a straight lane."""
    if type(lane) is not FastStraightLane:
        return lane.distance_with_heading(position, heading)
    dx, dy = x - lane._x0, y - lane._y0
    s, r = dx * lane._d0 + dy * lane._d1, dx * lane._l0 + dy * lane._l1
    angle = abs(wrap_to_pi(heading - lane._heading))
    return abs(r) + max(s - lane._length, 0) + max(0 - s, 0) + 1.0 * angle


class FastControlledVehicle(ControlledVehicle):
    """highway-env's kinematic step and steering controller, term for term in floats.

    Put it after the behaviour classes among a vehicle's bases, so that it takes
    the place of `Vehicle.step` and `ControlledVehicle.steering_control` in the
    MRO while every subclass's own `step` still runs first.
    """

    def step(self, dt: float) -> None:
        self.clip_actions()
        beta = atan(1 / 2 * tan(self.action["steering"]))
        speed, heading = self.speed, self.heading
        position = self.position  # moved in place, as highway-env does
        position[0] += speed * cos(heading + beta) * dt
        position[1] += speed * sin(heading + beta) * dt
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.heading = heading + speed * sin(beta) / (self.LENGTH / 2) * dt
        self.speed = speed + self.action["acceleration"] * dt
        self.on_state_update()

    def on_state_update(self) -> None:
        # Vehicle.on_state_update, with the current lane as the closest-lane search's hint.
        if self.road:
            self.lane_index = self.road.network.get_closest_lane_index(self.position, self.heading,
                                                                       hint=self.lane_index)
            self.lane = self.road.network.get_lane(self.lane_index)
            if self.road.record_history:
                self.history.appendleft(self.create_from(self))

    def steering_control(self, target_lane_index) -> float:
        # np.clip of a scalar is min(max()); math's asin, atan and tan give numpy's values.
        target_lane = self.road.network.get_lane(target_lane_index)
        s, r = target_lane.local_coordinates(self.position)
        lane_future_heading = target_lane.heading_at(s + self.speed * self.TAU_PURSUIT)
        lateral_speed_command = -self.KP_LATERAL * r
        speed = utils.not_zero(self.speed)
        heading_command = asin(min(max(lateral_speed_command / speed, -1), 1))
        heading_ref = lane_future_heading + min(max(heading_command, -QUARTER_PI), QUARTER_PI)
        heading_rate_command = self.KP_HEADING * wrap_to_pi(heading_ref - self.heading)
        slip_angle = asin(min(max(self.LENGTH / 2 / speed * heading_rate_command, -1), 1))
        steering_angle = atan(2 * tan(slip_angle))
        return float(min(max(steering_angle, -self.MAX_STEERING_ANGLE), self.MAX_STEERING_ANGLE))


class FastIDMVehicle(IDMVehicle, FastControlledVehicle):
    """highway-env's IDM/MOBIL vehicle with its `act`, IDM acceleration and desired gap term for term in floats."""

    def act(self, action=None) -> None:
        # IDMVehicle.act with np.clip of scalars as min(max()).
        if self.crashed:
            return
        action = {}
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        action["steering"] = min(max(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE),
                                 self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        action["acceleration"] = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle,
                                                   rear_vehicle=rear_vehicle)
        if self.lane_index != self.target_lane_index:
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            target_idm_acceleration = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle,
                                                        rear_vehicle=rear_vehicle)
            action["acceleration"] = min(action["acceleration"], target_idm_acceleration)
        action["acceleration"] = min(max(action["acceleration"], -self.ACC_MAX), self.ACC_MAX)
        Vehicle.act(self, action)

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = min(max(ego_target_speed, 0), ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            ratio = self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d)
            acceleration -= self.COMFORT_ACC_MAX * (ratio * ratio)  # numpy's power(x, 2) is x·x
        return acceleration

    def desired_gap(self, ego_vehicle, front_vehicle=None, projected: bool = True) -> float:
        ab = -self.COMFORT_ACC_MAX * self.COMFORT_ACC_MIN
        v = ego_vehicle.speed
        if projected:  # (v_ego − v_front) · direction_ego, the two-term sum numpy's dot makes
            c, s = cos(ego_vehicle.heading), sin(ego_vehicle.heading)
            v_front, h_front = front_vehicle.speed, front_vehicle.heading
            dv = (v * c - v_front * cos(h_front)) * c + (v * s - v_front * sin(h_front)) * s
        else:
            dv = v - front_vehicle.speed
        return self.DISTANCE_WANTED + v * self.TIME_WANTED + v * dv / (2 * math.sqrt(ab))


class FastRoadMixin:
    """`MergeRoad`'s neighbour search and collision loop, with the same answers and fewer tests.

    During `act` every vehicle decides on the same frozen state, so the objects
    along each searched lane, with their longitudinal coordinates, are worked
    out once per lane and simulation step (`_along`); a search then scans one
    short list instead of testing every object against every lane. Outside
    `act` (observation, reward, shield) the stock search runs.
    """

    _along: dict | None = None  # lane index -> [(order, object, s)] while vehicles act
    _occupancy: dict | None = None  # id(lane) -> [(order, object, s)] of the objects on it
    _placed: list | None = None  # (order, object, x, y) of every non-landmark object

    def act(self) -> None:
        self._along, self._occupancy = {}, {}
        self._placed = [(order, v, *v.position.tolist()) for order, v in enumerate(self.vehicles + self.objects)
                        if not isinstance(v, Landmark)]
        try:
            for vehicle in self.vehicles:
                vehicle.act()
        finally:
            self._along = self._occupancy = self._placed = None

    def _on_lane(self, lane) -> list:
        """(order, object, s) of every object that `lane.on_lane(margin=1)` accepts, in the stock loop's order."""
        found = self._occupancy.get(id(lane))
        if found is None:
            x_lo, x_hi, y_lo, y_hi = self._box(lane)
            found = []
            for order, v, x, y in self._placed:
                if x_lo <= x <= x_hi and y_lo <= y <= y_hi:
                    s_v, lat_v = lane.local_coordinates((x, y))
                    if lane.on_lane(None, s_v, lat_v, margin=1):
                        found.append((order, v, s_v))
            self._occupancy[id(lane)] = found
        return found

    def _along_lane(self, lane_index) -> list:
        """(order, object, s + offset) of each object on the first searched lane it is on, in the stock loop's order."""
        key = tuple(lane_index)
        along = self._along.get(key)
        if along is None:
            first: dict[int, tuple] = {}
            for search_lane, offset in self.searched_lanes(lane_index):
                for order, v, s_v in self._on_lane(search_lane):
                    if order not in first:
                        first[order] = (order, v, s_v + offset)
            along = self._along[key] = [first[order] for order in sorted(first)]
        return along

    def neighbour_vehicles(self, vehicle, lane_index=None):
        if self._along is None:
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        s = self.network.get_lane(lane_index).local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        for _, v, s_v in self._along_lane(lane_index):
            if v is vehicle:
                continue
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front, v_front = s_v, v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear, v_rear = s_v, v
        return v_front, v_rear

    def step(self, dt: float) -> None:
        for vehicle in self.vehicles:
            vehicle.step(dt)
        others = self.vehicles + self.objects
        xs = [o.position[0] for o in others]
        diagonals = [o.diagonal for o in others]
        boxes: list[tuple | None] = [None] * len(others)
        for i, vehicle in enumerate(self.vehicles):
            x, diagonal, travel = xs[i], diagonals[i], vehicle.speed * dt
            for j in range(i + 1, len(others)):
                # highway-env's spherical pre-check skips a pair farther apart than this bound, and
                # their distance is at least |Δx| (sqrt(Δx²) is |Δx| exactly; Δy² cannot lower it).
                if abs(xs[j] - x) > (diagonal + diagonals[j]) / 2 + travel:
                    continue
                for k in (i, j):
                    if boxes[k] is None:
                        boxes[k] = _swept_box(others[k], dt)
                if _apart(boxes[i], boxes[j]):
                    continue
                self.collide(vehicle, others[j], dt)


SEPARATION_MARGIN = 1e-6  # [m] a pair is skipped only when separated by this much more than rounding could blur


def _swept_box(o, dt: float) -> tuple:
    """Centre, axes, half extents and one step's displacement of a road object's rectangle."""
    x, y = o.position.tolist()
    c, s = cos(o.heading), sin(o.heading)
    return x, y, c, s, o.LENGTH / 2, o.WIDTH / 2, o.speed * c * dt, o.speed * s * dt


def _apart(a: tuple, b: tuple) -> bool:
    """Whether highway-env's collision test of the pair surely finds neither an intersection nor one to come.

    `are_polygons_intersecting` projects both rectangles on the four axes of their
    edges and widens A's interval by the projection of the relative displacement;
    the pair is clear as soon as one axis separates them. This checks the same four
    axes in closed form and asks for a clear gap of SEPARATION_MARGIN on one of them.
    """
    xa, ya, ca, sa, la, wa, dxa, dya = a
    xb, yb, cb, sb, lb, wb, dxb, dyb = b
    dx, dy = xb - xa, yb - ya
    rx, ry = dxa - dxb, dya - dyb
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        extent_a = la * abs(nx * ca + ny * sa) + wa * abs(ny * ca - nx * sa)
        extent_b = lb * abs(nx * cb + ny * sb) + wb * abs(ny * cb - nx * sb)
        if abs(nx * dx + ny * dy) - extent_a - extent_b - abs(nx * rx + ny * ry) > SEPARATION_MARGIN:
            return True
    return False
