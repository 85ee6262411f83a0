"""A numpy view of the road at one instant, for the predictor's Python side.

The predictor needs, at the start of each horizon, every neighbour's current
leader and its MOBIL decision. highway-env computes both through
`Road.neighbour_vehicles`, which loops over all vehicles in Python and costs
tens of microseconds a call; a MOBIL decision needs four such calls. Here the
same searches run on arrays of the road's state. They follow the rules of
`shieldopt.road.MergeRoad.neighbour_vehicles` (lane segments searched, 1 m
lateral margin) and of `IDMVehicle.acceleration` / `IDMVehicle.mobil`;
`tests/test_predictor.py` checks them against highway-env on sampled states.
The MOBIL rules that use them (timing, decisions, cut-in branches) are `shieldopt.lane_changes`'.
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass

import numpy as np
from highway_env.road.lane import SineLane, StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from shieldopt import physics
from shieldopt.model import LOWER, RAMP, UPPER, VEHICLE_LENGTH, Geometry


def centre_y(g: Geometry, x: float, route: int) -> float:
    """The centreline's y of `route` at x."""
    if route == UPPER:
        return g.upper_y
    if route == LOWER:
        return g.lower_y
    if x < g.sine_x0:
        return g.ramp_y
    if x < g.sine_x1:
        return g.sine_mid_y + g.amplitude * math.sin(g.pulsation * (x - g.sine_x0) + g.phase)
    return g.merge_y


def search_window(g: Geometry, x: float, route: int) -> tuple[float, float]:
    """x range of the lane segments `MergeRoad.neighbour_vehicles` searches from x (see predictor)."""
    ext = VEHICLE_LENGTH
    if route == RAMP:
        return (-ext if x < g.sine_x1 else g.sine_x0 - ext,
                g.sine_x1 + ext if x < g.sine_x0 else g.merge_x1 + ext)
    return (-ext if x < g.merge_x1 else g.sine_x1 - ext,
            g.merge_x1 + ext if x < g.sine_x1 else g.road_end + ext)


_KINDS: dict = {}


def is_kind(obj, cls) -> bool:
    """isinstance(obj, cls), kept per type: highway-env's vehicles are ABCs, slow to check."""
    key = (type(obj), cls)
    if key not in _KINDS:
        _KINDS[key] = isinstance(obj, cls)
    return _KINDS[key]


_SIDE_LANES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def side_lanes(network, lane_index) -> list:
    """`network.side_lanes(lane_index)`, kept per network: the road's lanes never change."""
    per_network = _SIDE_LANES.setdefault(network, {})
    key = tuple(lane_index)
    if key not in per_network:
        per_network[key] = network.side_lanes(key)
    return per_network[key]


_FRAMES: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def _frame(lane) -> tuple:
    """(x0, y0, dx, dy, lateral dx, lateral dy) of a straight or sine lane, kept per lane."""
    if lane not in _FRAMES:
        _FRAMES[lane] = (*lane.start.tolist(), *lane.direction.tolist(), *lane.direction_lateral.tolist())
    return _FRAMES[lane]


def along_lane(lane):
    """`lambda x, y: lane.local_coordinates((x, y))[0]`: in plain floats for a straight or sine
    lane (whose longitudinal coordinate is the straight one's), a tenth of the time."""
    if not isinstance(lane, StraightLane):
        return lambda x, y: float(lane.local_coordinates(np.array([x, y]))[0])
    x0, y0, dx, dy, _, _ = _frame(lane)
    return lambda x, y: (x - x0) * dx + (y - y0) * dy


def reachable_from(lane, x: float, y: float) -> bool:
    """`lane.is_reachable_from((x, y))`, in plain floats for a straight or sine lane (of constant width)."""
    if type(lane) not in (StraightLane, SineLane):
        return bool(lane.is_reachable_from(np.array([x, y])))
    if lane.forbidden:
        return False
    x0, y0, dx, dy, lx, ly = _frame(lane)
    longitudinal = (x - x0) * dx + (y - y0) * dy
    lateral = (x - x0) * lx + (y - y0) * ly
    if type(lane) is SineLane:
        lateral -= lane.amplitude * np.sin(lane.pulsation * longitudinal + lane.phase)
    return bool(abs(lateral) <= 2 * lane.width and 0 <= longitudinal < lane.length + lane.VEHICLE_LENGTH)


def crash_push(vehicle, road) -> float:
    """How far, at most, highway-env may still push a crashed vehicle [m]: 0 for one that is not crashed.

    Crashed vehicles that intersect are pushed apart each step (`Vehicle.handle_collisions`:
    half the translation that separates their boxes after the step's motion, `impact`; all
    of it against an obstacle), and a crashed car sliding against another can be pushed across
    a lane line (hard 5814502206369462575, safe-sacd, nominal drivers: one slid 1.9 m sideways
    into the ego's lane). The bound: the push pending now, plus, for each crashed vehicle or
    obstacle it can still touch, the travel the pair has left (half of it against a vehicle).
    A crashed vehicle brakes at its own speed per second, so it has speed × 1 s to go, and no
    step's push exceeds the pair's relative displacement.
    """
    if not vehicle.crashed:
        return 0.0
    impact = getattr(vehicle, "impact", None)
    push = 0.0 if impact is None else float(math.hypot(*impact))
    speed, reach = max(float(vehicle.speed), 0.0), math.hypot(vehicle.LENGTH, vehicle.WIDTH) / 2
    xy = vehicle.position.tolist()
    # (other, the pair's remaining travel, the share of it that pushes this vehicle)
    partners = [(o, speed + max(float(o.speed), 0.0), 0.5) for o in road.vehicles if o is not vehicle and o.crashed]
    partners += [(o, speed, 1.0) for o in road.objects]
    for other, travel, share in partners:
        if math.dist(xy, other.position.tolist()) - reach - math.hypot(other.LENGTH, other.WIDTH) / 2 <= travel:
            push += share * travel
    return push


@dataclass
class RoadArrays:
    """State of every vehicle and object on the road, as arrays indexed like `objects`."""

    objects: list
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    target_speed: np.ndarray
    is_vehicle: np.ndarray
    geometry: Geometry
    # The human drivers the predictions hold for: None, each HDV's own parameters (highway-env's
    # nominal drivers); a box, then no HDV's own parameter is read (`driver`, `lane_change_delay`,
    # `braking_limit`, the MOBIL criterion's followers at their most lenient).
    bounds: physics.DriverBounds | None = None

    @classmethod
    def of(cls, road, geometry: Geometry, bounds: physics.DriverBounds | None = None) -> "RoadArrays":
        objects = list(road.vehicles) + list(road.objects)
        pos = np.array([o.position for o in objects], dtype=float).reshape(-1, 2)
        is_vehicle = np.array([is_kind(o, Vehicle) for o in objects])
        if bounds is None:
            desired = [getattr(o, "target_speed", 0.0) for o in objects]
        else:  # every human (IDM) driver at the representative desired speed; the ego's is known
            desired = [physics.representative_speed(bounds) if is_kind(o, IDMVehicle) else getattr(o, "target_speed", 0.0)
                       for o in objects]
        return cls(
            objects=objects, x=pos[:, 0].copy(), y=pos[:, 1].copy(),
            heading=np.array([o.heading for o in objects], dtype=float),
            speed=np.array([o.speed if v else 0.0 for o, v in zip(objects, is_vehicle)], dtype=float),
            target_speed=np.array(desired, dtype=float), is_vehicle=is_vehicle, geometry=geometry, bounds=bounds)

    def finite(self) -> bool:
        """Whether every position, heading and speed is finite."""
        return bool(np.isfinite(np.stack((self.x, self.y, self.heading, self.speed))).all())

    def __post_init__(self) -> None:
        g = self.geometry
        reach = g.on_lane_reach
        self._x, self._y = self.x.tolist(), self.y.tolist()
        on_route = {r: [abs(y - centre) <= reach for y in self._y]  # straight routes: centre_y is constant
                    for r, centre in ((UPPER, g.upper_y), (LOWER, g.lower_y))}
        on_route[RAMP] = [abs(y - centre_y(g, x, RAMP)) <= reach for x, y in zip(self._x, self._y)]
        # (index, x) of the objects on each route, in index order: what the searches loop over.
        self._members = {r: [(k, x) for k, (x, on) in enumerate(zip(self._x, flags)) if on]
                         for r, flags in on_route.items()}
        self._vx = (self.speed * np.cos(self.heading)).tolist()  # constant-speed extrapolation
        self._vy = (self.speed * np.sin(self.heading)).tolist()
        self._speed, self._heading = self.speed.tolist(), self.heading.tolist()
        self._is_vehicle = self.is_vehicle.tolist()
        self._target_speed = self.target_speed.tolist()
        # Positions never change after construction, so the searches keep; IDM accelerations keep
        # with the target speed they were computed for; MOBIL firings with the vehicle.
        self._cache: dict = {}

    def driver(self, vehicle):
        """Whose MOBIL parameters (POLITENESS, LANE_CHANGE_MIN_ACC_GAIN, LANE_CHANGE_MAX_BRAKING_IMPOSED)
        the main prediction takes for `vehicle`: its own, or with driver bounds highway-env's defaults
        (the box holds them); the branches cover the decisions other drivers would take."""
        return vehicle if self.bounds is None else IDMVehicle

    def lane_change_delay(self, vehicle) -> float:
        """The time between a vehicle's MOBIL evaluations: its own, or the box's shortest (the earliest
        and most frequent firings any driver of the box has)."""
        return vehicle.LANE_CHANGE_DELAY if self.bounds is None else self.bounds.lane_change_delay[0]

    def braking_limit(self, vehicle) -> float:
        """The most braking a lane change may impose on the new follower, for MOBIL's safety criterion
        to pass: the vehicle's own, or the box's largest."""
        if self.bounds is None:
            return vehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED
        return self.bounds.lane_change_max_braking_imposed[1]

    def desired_gap(self, vehicle, front) -> float:
        """`vehicle.desired_gap(vehicle, front)`, or with driver bounds the largest over the box."""
        if self.bounds is None:
            return vehicle.desired_gap(vehicle, front)
        dv = float(np.dot(vehicle.velocity - front.velocity, vehicle.direction))
        return physics.largest_desired_gap(self.bounds, max(float(vehicle.speed), 0.0), dv)

    def follower_idm(self, v: float, target_speed: float, d: float, v_front: float, known_speed: bool) -> float:
        """A follower's IDM acceleration as MOBIL's safety criterion computes it (with the deciding
        driver's parameters): nominal, or with driver bounds the highest over the box, so that
        the criterion passes wherever it could for some driver. `known_speed`: the follower's desired
        speed is `target_speed` (the ego's), not the box's."""
        if self.bounds is None:
            return self.idm_of(v, target_speed, d, v_front)
        return physics.idm_bounds(physics.NUMERIC, self.bounds, self.geometry.speed_limit, v, d, v_front, True,
                                  desired=(target_speed, target_speed) if known_speed else None, side=1)

    def idm_behind(self, rear: int | None, i: int, d: float | None = None) -> float:
        """`follower_idm` of object `rear` behind object i, `d` metres behind it (default: as they are,
        then kept as `idm` keeps it without driver bounds); 0 for none or a static object."""
        if rear is None or not self._is_vehicle[rear]:
            return 0.0
        if d is None:
            if self.bounds is None:
                return self.idm(rear, i)
            d = self._x[i] - self._x[rear]
        v_front = self._speed[i] * math.cos(self._heading[i] - self._heading[rear])
        return self.follower_idm(self._speed[rear], self._target_speed[rear], d, v_front,
                                 known_speed=not is_kind(self.objects[rear], IDMVehicle))

    def set_target_speed(self, i: int, value: float) -> None:
        """Change object i's target speed (what-if evaluations of MOBIL)."""
        self.target_speed[i] = value
        self._target_speed[i] = float(value)

    def kept(self, key, compute):
        """compute(), kept under `key` for the life of these arrays (the state they hold never changes)."""
        if key not in self._cache:
            self._cache[key] = compute()
        return self._cache[key]

    def reachable(self, network, lane_index, position) -> bool:
        """`network.get_lane(lane_index).is_reachable_from(position)`, kept."""
        x, y = float(position[0]), float(position[1])
        return self.kept(("reachable", lane_index, x, y), lambda: reachable_from(network.get_lane(lane_index), x, y))

    def index(self, obj) -> int:
        return next(k for k, o in enumerate(self.objects) if o is obj)

    def neighbours(self, i: int, route: int, exclude: tuple[int, ...] = ()) -> tuple[int | None, int | None]:
        """Indices of the leader and follower of object i on `route`, as MergeRoad finds them."""
        key = ("search", i, route, exclude)  # the commonest lookup: kept without kept()'s lambda
        found = self._cache.get(key)
        if found is None:
            found = self._cache[key] = self._search(i, route, exclude)
        return found

    def _search(self, i: int, route: int, exclude: tuple[int, ...]) -> tuple[int | None, int | None]:
        # A plain loop: on a road's 10-30 objects it is several times faster than numpy's masks.
        x_i = self._x[i]
        lo, hi = search_window(self.geometry, x_i, route)
        front = rear = None
        x_front = x_rear = 0.0
        for k, x in self._members[route]:
            if k == i or k in exclude or x < lo or x >= hi:
                continue
            if x >= x_i:
                if front is None or x <= x_front:  # ties go to the later object, as highway-env's `s_v <= s_front`
                    front, x_front = k, x
            elif rear is None or x > x_rear:
                rear, x_rear = k, x
        return front, rear

    def leader_on(self, i: int, route: int, exclude: tuple[int, ...] = ()) -> int | None:
        """i's leader on `route` as MergeRoad finds it, or a nearer car ahead already changing onto it.

        A car changing lanes becomes a leader on its new lane once it is within a metre of it;
        counting it from the start keeps an unmodelled one (the model's leader slots are fixed
        at the start) from being missed.
        """
        front, _ = self.neighbours(i, route, exclude)
        for k in self.merging_onto(route):
            if (k != i and k not in exclude and self._x[k] >= self._x[i]
                    and (front is None or self._x[k] < self._x[front])):
                front = k
        return front

    def merging_onto(self, route: int) -> list[int]:
        """Indices of the vehicles changing lanes onto `route` from another route."""
        key = ("merging", route)
        found = self._cache.get(key)
        if found is None:
            found = self._cache[key] = [
                k for k, o in enumerate(self.objects) if is_kind(o, ControlledVehicle) and changing_lanes(o)
                and Geometry.route_of(o.target_lane_index) == route and Geometry.route_of(o.lane_index) != route]
        return found

    def follower_at(self, i: int, route: int, t: float, exclude=()) -> tuple[int | None, float]:
        """i's follower on `route` and its IDM acceleration behind i, with everyone at constant speed for t s.

        Objects in `exclude` are not on `route` by then. (None, 0) if there is no
        follower; the acceleration is 0 behind a static object.
        """
        rear, x_i, x_rear = self.kept(("follower", i, route, t, tuple(sorted(exclude))),
                                      lambda: self._follower_at(i, route, t, exclude))
        return rear, self.idm_behind(rear, i, x_i - x_rear)

    def _follower_at(self, i: int, route: int, t: float, exclude) -> tuple[int | None, float, float]:
        """The follower's index, and i's and its x at t."""
        g = self.geometry
        reach = g.on_lane_reach
        x_i = self._x[i] + self._vx[i] * t
        lo, _ = search_window(g, x_i, route)
        rear, x_rear = None, 0.0
        for k, (x0, y0, vx, vy) in enumerate(zip(self._x, self._y, self._vx, self._vy)):
            if k == i or k in exclude:
                continue
            x = x0 + vx * t
            if x < lo or x >= x_i or (rear is not None and x <= x_rear):
                continue
            # On the route by then: a car finishing a lane change has left it.
            if abs(y0 + vy * t - centre_y(g, x, route)) <= reach:
                rear, x_rear = k, x
        return rear, x_i, x_rear

    def idm(self, i: int | None, front: int | None) -> float:
        """IDMVehicle.acceleration of object i behind `front` (0 for a missing or static object)."""
        if i is None or not self._is_vehicle[i]:
            return 0.0
        key = ("idm", i, front, self._target_speed[i])  # only i's own target speed enters
        if key not in self._cache:
            if front is None:
                self._cache[key] = self.idm_of(self._speed[i], self._target_speed[i])
            else:
                v_front = self._speed[front] * math.cos(self._heading[front] - self._heading[i])
                self._cache[key] = self.idm_of(self._speed[i], self._target_speed[i], self._x[front] - self._x[i],
                                               v_front)
        return self._cache[key]

    def idm_of(self, v: float, target_speed: float, d: float | None = None, v_front: float = 0.0) -> float:
        """IDM acceleration at speed v behind a leader d metres ahead (centre to centre) at v_front."""
        v0 = min(max(target_speed, 0.0), self.geometry.speed_limit)
        return physics.idm(physics.NUMERIC, v, v0, 0.0 if d is None else d, v_front, d is not None)

    def mobil(self, i: int, own_route: int, new_route: int, vehicle: IDMVehicle) -> bool:
        """IDMVehicle.mobil for object i (no route plan), on these arrays, with `driver(vehicle)`'s parameters."""
        vehicle = self.driver(vehicle)
        new_front, new_rear = self.neighbours(i, new_route)
        new_rear_a = self.idm(new_rear, new_front)
        new_rear_pred_a = self.idm(new_rear, i)
        if new_rear_pred_a < -vehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED:
            return False
        old_front, old_rear = self.neighbours(i, own_route)
        gain = self.idm(i, new_front) - self.idm(i, old_front)
        gain += vehicle.POLITENESS * (new_rear_pred_a - new_rear_a
                                      + self.idm(old_rear, old_front) - self.idm(old_rear, i))
        return gain >= vehicle.LANE_CHANGE_MIN_ACC_GAIN


def segment_switch_pending(vehicle) -> bool:
    """Whether the vehicle's target is the next segment of its own route, not another lane."""
    return (tuple(vehicle.lane_index) != tuple(vehicle.target_lane_index)
            and Geometry.route_of(vehicle.lane_index) == Geometry.route_of(vehicle.target_lane_index))


def changing_lanes(vehicle) -> bool:
    """Whether a lane change is under way: a target on another lane, not the next segment of its own."""
    return tuple(vehicle.lane_index) != tuple(vehicle.target_lane_index) and not segment_switch_pending(vehicle)
