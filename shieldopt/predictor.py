"""The motion predictor: reads the state from the environment and rolls the model out.

`Predictor.snapshot(env)` turns the highway-env state into the model's inputs
(the ego, its N nearest neighbours with their leaders and held MOBIL
decisions, the obstacle); `Predictor.predict` evaluates the CasADi roll-out
for a batch of candidate actions and acceleration corrections in one call.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from shieldopt import scenario
from shieldopt.model import (EGO_PARAMS, IDM_DISTANCE_WANTED, LATERAL_MARGIN, N_NEIGHBOURS, NEIGHBOUR_PARAMS, RAMP,
                             VEHICLE_LENGTH, VEHICLE_WIDTH, Geometry, ModelSpec, Prediction, attach_sensitivities, functions,
                             OBSTACLE_PARAMS, mapped, neighbour_offset, neighbour_rows, neighbour_rows_index, obstacle_index,
                             param_size, second_change_columns,
                             slot_size, split_rollouts)
from shieldopt.physics import OWN_STANDSTILL, DriverBounds
from shieldopt.lane_changes import (FRESH_DECISION_RULES, branch_change, lane_change_conflict, mobil_alternatives,
                                    predicted_target_lane)
from shieldopt.snapshot import (RoadArrays, along_lane, centre_y, changing_lanes, crash_push, is_kind,
                                reachable_from)
from shieldopt.traffic import MERGE_STANDSTILL_DISTANCE, MergeHDV

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
ABSENT_OFFSET = 1000.0  # [m] where a missing neighbour is parked, far from every lane


class StateError(ValueError):
    """The environment's state cannot be predicted (for example NaN or inf in it)."""


@dataclass
class Snapshot:
    """The model's inputs at one decision, shared by all candidate actions."""

    z0: np.ndarray  # (4·(N+1),)
    params: np.ndarray  # (n_p,) with the ego's entries still to be set per candidate
    neighbours: list  # the N modelled vehicles (None where fewer are near)
    obstacle: object | None
    ego_targets: dict[int, tuple[float, int, tuple]]  # action -> (target speed, route, target lane)
    digest: str  # hash of the inputs, for certificates
    ego_route: int  # the route the ego is on
    # Vehicles near the ego's lanes that the model leaves out: where each could be, per simulation
    # step, under any acceleration IDM can command (Predictor.unmodelled_envelope).
    unmodelled: UnmodelledEnvelope | None = None
    # The cut-in branches, built on first use: the nominal path needs the proposed action's alone.
    # (ego_leaves, late, unless) -> (params or None, slots of the neighbours it changes, the changes)
    branch_builder: object = None
    _branches: dict = field(default_factory=dict)  # (ego_leaves, late) -> what branch_builder gave
    # With driver bounds: where the neighbours' `upper` flags sit in params. Every roll-out is
    # then made twice, each neighbour's IDM at its lower bound over the box (params as they
    # are) and at its upper bound (`upper_world`); None without bounds.
    upper_rows: np.ndarray | None = None

    def branch(self, ego_leaves: bool, late: bool = False) -> tuple[np.ndarray | None, list[int]]:
        """The model's inputs with every possible cut-in made and every lane change still to be
        decided undone (None if there is neither): the branch whose gaps count where they are
        worse. One version for the candidates that keep the ego's route (`ego_leaves` False),
        one for those that leave it. With `late`, each possible cut-in comes at the last MOBIL
        firing where it could instead of the first (None where that changes nothing)."""
        key = (ego_leaves, late)
        if key not in self._branches:
            if self.branch_builder is None:
                self._branches[key] = (None, [], ())
            else:
                early = None
                if late:  # a late version that makes the same changes adds nothing
                    self.branch(ego_leaves)
                    early = self._branches[(ego_leaves, False)][2]
                self._branches[key] = self.branch_builder(ego_leaves, late, unless=early)
        return self._branches[key][:2]

    def branches(self, action: int) -> list[np.ndarray]:
        """The parameters of every branch an action's roll-out is checked on, besides the main one:
        the cut-in branches, and with driver bounds each world's upper copy (`upper_world`)."""
        leaves = self.leaves_route(action)
        lower = [b for b in (self.branch(leaves)[0], self.branch(leaves, late=True)[0]) if b is not None]
        if self.upper_rows is None:
            return lower
        key = ("upper", leaves)
        if key not in self._branches:
            self._branches[key] = [self.upper_world(p) for p in [self.params] + lower]
        return lower + self._branches[key]

    def branch_record(self, action: int) -> dict:
        """What an action's roll-out was checked on besides its main branch, for its certificate: the
        worlds (with driver bounds), and each cut-in branch's changes with the rule that made them."""
        leaves = self.leaves_route(action)
        versions = []
        for late in (False, True):
            if self.branch(leaves, late)[0] is None:
                continue
            versions.append({"version": "late" if late else "first", "changes": [
                {"vehicle": j, "lane": list(lane), "step": int(step), "from_lane": list(origin), "rule": rule}
                for j, lane, step, origin, rule in self._branches[(leaves, late)][2]]})
        return {"worlds": ["lower", "upper"] if self.upper_rows is not None else ["nominal"], "cut_ins": versions}

    def upper_world(self, p: np.ndarray) -> np.ndarray:
        """p with every neighbour's IDM at its upper bound over the driver box."""
        q = p.copy()
        q[self.upper_rows] = 1.0
        return q

    @property
    def cut_in_params(self) -> np.ndarray | None:
        return self.branch(False)[0]

    @property
    def cut_in_params_leaving(self) -> np.ndarray | None:
        return self.branch(True)[0]

    @property
    def cut_ins(self) -> list[int]:
        """Indices of the neighbours that some version of the branch changes."""
        return sorted({j for leaves in (False, True) for late in (False, True) for j in self.branch(leaves, late)[1]})

    def leaves_route(self, action: int) -> bool:
        return self.ego_targets[action][1] != self.ego_route

    def candidate_params(self, action: int) -> np.ndarray:
        p = self.params.copy()
        p[0], p[1] = self.ego_targets[action][:2]
        return p


def ego_targets_of(ego, network) -> dict[int, tuple[float, tuple]]:
    """Per action, the target speed and lane that MDPVehicle.act(action) would set.

    As in ControlledVehicle.act, `follow_road` runs first: near a segment's end
    the target moves to the next segment, whose lanes may not be reachable yet.
    """
    lane = ego.target_lane_index
    if network.get_lane(lane).after_end(ego.position):
        lane = network.next_lane(lane, route=None, position=ego.position)
    _from, _to, _id = lane
    n_lanes = len(network.graph[_from][_to])
    index = speed_index(ego)
    speed = float(ego.target_speed)
    targets = {}
    for action in scenario.ACTIONS:
        target_lane, target_speed = lane, speed
        if action in (LANE_LEFT, LANE_RIGHT):
            candidate = (_from, _to, min(max(int(_id) + (1 if action == LANE_RIGHT else -1), 0), n_lanes - 1))
            if reachable_from(network.get_lane(candidate), *ego.position.tolist()):
                target_lane = candidate
        if action in (FASTER, SLOWER):
            i = min(max(index + (1 if action == FASTER else -1), 0), ego.target_speeds.size - 1)
            target_speed = float(ego.index_to_speed(i))
        targets[action] = (target_speed, target_lane)
    return targets


def speed_index(ego) -> int:
    """`MDPVehicle.speed_to_index(ego.speed)` in plain floats (numpy's scalars cost more than the
    sum): the nearest of the evenly spaced target speeds, half-way rounding to even as np.round."""
    speeds = ego.target_speeds
    if len(speeds) < 2:
        return 0
    x = (float(ego.speed) - float(speeds[0])) / (float(speeds[-1]) - float(speeds[0]))
    return min(max(round(x * (len(speeds) - 1)), 0), len(speeds) - 1)


def _standstill_off(v, lane_index) -> float:
    """IDM's standstill distance for v while it changes lanes off `lane_index` (MergeHDV's is shorter off the merge lane)."""
    return v.standstill_changing_off(lane_index) if is_kind(v, MergeHDV) else IDM_DISTANCE_WANTED


def _lanes_beside(lanes: set[int]) -> set[int]:
    """The lane numbers `lanes` and the ones next to them."""
    return {k for lane in lanes for k in (lane - 1, lane, lane + 1)}


def _leader_entries(arrays, k: int | None) -> tuple[float, float, float]:
    """(present, x, speed) of a leader of an unmodelled vehicle, held at constant speed."""
    return (0.0, 0.0, 0.0) if k is None else (1.0, arrays.x[k], arrays.speed[k])


def half_extents(psi: float, length: float = VEHICLE_LENGTH, width: float = VEHICLE_WIDTH) -> tuple[float, float]:
    """Half the x- and the y-extent of a rectangle turned by psi (a vehicle's box, the ego's by default)."""
    c, s = abs(math.cos(psi)), abs(math.sin(psi))
    return length / 2 * c + width / 2 * s, length / 2 * s + width / 2 * c


class UnmodelledEnvelope(NamedTuple):
    """Where each vehicle near the ego's lanes that the model leaves out could be, per simulation step."""

    lo: np.ndarray  # (n_u, M) its lowest x [m]
    hi: np.ndarray  # (n_u, M) its highest x [m]
    half: np.ndarray  # (n_u,) half its widest extent at any heading [m]
    v_lo: np.ndarray  # (n_u, M) its lowest speed [m/s]
    v_hi: np.ndarray  # (n_u, M) its highest speed [m/s]
    y: np.ndarray  # (n_u,) its y at the start [m]
    drift: np.ndarray  # (n_u, M) the farthest it can have moved in y: the farthest it can have driven [m]
    lane_y: np.ndarray  # (n_u, 2) the centre y of its lane and of its target lane, at its x [m]
    half_y: np.ndarray  # (n_u,) half its box's extent in y at the start, as it is turned [m]


def unmodelled_gaps(ego_traj: np.ndarray, envelope: UnmodelledEnvelope | None, dt: float,
                    lateral_margin: float = LATERAL_MARGIN) -> np.ndarray:
    """(K, M): per roll-out and simulation step, a lower bound on the gap to any unmodelled
    vehicle (inf if there is none); `ego_traj` (K, 4, M+1): the roll-outs' ego trajectories.

    Like the modelled gaps, it loses what one step (`dt`) closes of it at the most the vehicle's
    speed bounds allow: highway-env declares a crash when the boxes, moved on by one step, would
    intersect. Like them, it counts only while the boxes can be within `lateral_margin` in y (the
    certificate's margin is over such pairs): no vehicle moves further sideways than it drives, nor
    reaches further than half its diagonal (a car stopped in a queue two lanes away does not).
    """
    k, m = ego_traj.shape[0], ego_traj.shape[2] - 1
    if envelope is None:
        return np.full((k, m), np.inf)
    lo, hi, half, v_lo, v_hi = envelope.lo, envelope.hi, envelope.half, envelope.v_lo, envelope.v_hi
    # (K, 1, M) against the vehicles' (n_u, M): every roll-out in one pass.
    x_e, psi, v_e = ego_traj[:, None, 0, 1:], ego_traj[:, None, 2, 1:], ego_traj[:, None, 3, 1:]
    cos_psi = np.cos(psi)
    half_e = VEHICLE_LENGTH / 2 * np.abs(cos_psi) + VEHICLE_WIDTH / 2 * np.abs(np.sin(psi))
    # Distance from the ego's x to the interval the vehicle can reach; 0 inside it.
    ahead, behind = lo - x_e, x_e - hi
    reach = np.maximum(np.maximum(ahead, behind), 0.0)
    vx_e = v_e * cos_psi
    closing = np.where(ahead >= behind, vx_e - v_lo, v_hi - vx_e)
    gaps = reach - half[:, None] - half_e - np.maximum(closing, 0.0) * dt
    # The lateral clearance it can reach, one step's sideways travel early, as the gaps above.
    half_e_y = VEHICLE_LENGTH / 2 * np.abs(np.sin(psi)) + VEHICLE_WIDTH / 2 * np.abs(cos_psi)
    y_e = ego_traj[:, None, 1, 1:]
    clear_y = np.abs(y_e - envelope.y[:, None]) - envelope.drift - v_hi * dt - half[:, None] - half_e_y
    return np.where(clear_y < lateral_margin, gaps, np.inf).min(axis=1)


class UnmodelledEnd(NamedTuple):
    """The unmodelled vehicles at the end of a roll-out, for the terminal condition (Shield.assess).

    Only those the condition applies to, as to a modelled object held on its lane (the modelled
    ones' later lane changes are beyond the horizon too): on the ego's target lane (by its lane or
    its target lane) or beside the ego where it ends; ahead, or behind without having been beside
    the ego at the start (one behind on its lane is IDM's business, as on any road). Each at its
    worst end of the envelope.
    """

    gap_ahead: np.ndarray  # bumper gap from the ego to the vehicle's lowest x (inf where it cannot be ahead) [m]
    gap_behind: np.ndarray  # from its highest x to the ego (inf where it cannot be behind, or is IDM's business) [m]
    v_lo: np.ndarray  # its lowest speed at the end [m/s]
    v_hi: np.ndarray  # its highest speed at the end [m/s]


def unmodelled_end(ego_traj: np.ndarray, ego_lane_y: float, envelope: UnmodelledEnvelope | None,
                   lateral_margin: float = LATERAL_MARGIN) -> UnmodelledEnd | None:
    """The unmodelled vehicles that a roll-out's terminal condition applies to (UnmodelledEnd), or None;
    `ego_traj` (4, M+1): its ego trajectory, `ego_lane_y`: the centre y of its target lane at the end."""
    if envelope is None:
        return None
    x_e, y_e, psi_e = ego_traj[0, -1], ego_traj[1, -1], ego_traj[2, -1]
    half, y0 = envelope.half, envelope.y
    lo, hi = envelope.lo[:, -1], envelope.hi[:, -1]
    half_e, half_e_y = half_extents(psi_e)
    half_0_y = half_extents(ego_traj[2, 0])[1]
    # As Shield.terminal_slack's `near`: on the ego's target lane, or its box within the margin of the ego's.
    near = ((np.abs(envelope.lane_y - ego_lane_y) < 0.5).any(axis=1)
            | (np.abs(y0 - y_e) - envelope.half_y - half_e_y < lateral_margin))
    beside_at_start = np.abs(y0 - ego_traj[1, 0]) - envelope.half_y - half_0_y < lateral_margin
    gap_ahead = np.where(near & (hi > x_e), lo - x_e - half - half_e, np.inf)
    gap_behind = np.where(near & (lo < x_e) & ~beside_at_start, x_e - hi - half - half_e, np.inf)
    if not (np.isfinite(gap_ahead).any() or np.isfinite(gap_behind).any()):
        return None
    return UnmodelledEnd(gap_ahead, gap_behind, envelope.v_lo[:, -1], envelope.v_hi[:, -1])


class Predictor:
    """Predicts the ego's N nearest neighbours and the ego over `horizon` policy steps."""

    def __init__(self, horizon: int = 7, n_neighbours: int = N_NEIGHBOURS, ego_braking: float = 6.0,
                 bound_unmodelled: bool = True, lateral_margin: float = LATERAL_MARGIN,
                 bounds: DriverBounds | None = None) -> None:
        """`ego_braking` [m/s²]: the hardest the ego can brake, for judging possible cut-ins;
        `lateral_margin` [m]: the shield's (ModelSpec); `bounds`: the human drivers the predictions
        hold for, None for highway-env's nominal ones (whose own parameters are then read)."""
        if horizon < 1 or n_neighbours < 0:
            raise ValueError(f"horizon must be >= 1 and n_neighbours >= 0, got {horizon}, {n_neighbours}")
        self.horizon = horizon
        self.n_neighbours = n_neighbours
        self.ego_braking = ego_braking
        self.lateral_margin = lateral_margin
        self.bound_unmodelled = bound_unmodelled  # whether snapshots bound the unmodelled vehicles
        self.bounds = bounds
        self._env_key = None

    def bind(self, env) -> None:
        """Build (or reuse) the model for this env's road and clock; the first call takes about a second."""
        base = env.unwrapped
        c = base.config
        key = (id(base.road.network), c["simulation_frequency"], c["policy_frequency"])
        if key != self._env_key:
            self.geometry = Geometry.from_network(base.road.network)
            steps = c["simulation_frequency"] // c["policy_frequency"]
            self.spec = ModelSpec(self.horizon, self.n_neighbours, steps, 1.0 / c["simulation_frequency"],
                                  self.lateral_margin, self.bounds)
            self.fns = functions(self.spec, self.geometry)
            self._step_times = np.arange(1, self.spec.n_steps + 1) * self.spec.dt
            self._env_key = key

    def snapshot(self, env) -> Snapshot:
        self.bind(env)
        base = env.unwrapped
        road, ego, network = base.road, base.vehicle, base.road.network
        n, g, spec = self.n_neighbours, self.geometry, self.spec
        arrays = RoadArrays.of(road, g, self.bounds)
        if not arrays.finite():
            raise StateError("the environment state holds NaN or inf")
        lane_of = [scenario.lane_number(v.lane_index) for v in road.vehicles]  # vehicles come first in arrays
        ego_targets = {action: (speed, Geometry.route_of(lane), tuple(lane))
                       for action, (speed, lane) in ego_targets_of(ego, network).items()}
        ego_i = arrays.index(ego)
        lanes = {scenario.lane_number(t[2]) for t in ego_targets.values()} | {lane_of[ego_i]}  # now and targeted
        neighbours = self.select_neighbours(base, lanes, arrays, lane_of, ego_i)
        obstacle = road.objects[0] if road.objects else None
        index_of = {id(o): k for k, o in enumerate(arrays.objects)}
        slot_of = {index_of[id(v)]: j for j, v in enumerate(neighbours) if v is not None}
        if obstacle is not None:
            slot_of[index_of[id(obstacle)]] = n

        z0 = np.zeros(4 * (n + 1))
        z0[:4] = (ego.position[0], ego.position[1], ego.heading, ego.speed)
        params = np.zeros(param_size(n))
        n_nb, n_slot = len(NEIGHBOUR_PARAMS), slot_size(n)
        ego_route = Geometry.route_of(ego.lane_index)
        ego_routes = {t[1] for t in ego_targets.values()} | {ego_route}
        ego_can_leave = any(t[1] != ego_route for t in ego_targets.values())
        # Predicted targets first: whether a lane change goes on depends on the others' targets.
        predicted = {id(v): predicted_target_lane(v, arrays, index_of[id(v)], network, spec.dt, spec.n_steps)
                     for v in neighbours if v is not None}
        targets = {k: lane for k, (lane, _) in predicted.items()}
        before_abort = dict(predicted)  # what mobil_alternatives compares against
        aborted = {}  # predicted changes the abort rule undoes: the branch keeps them
        for v in neighbours:
            if v is None or tuple(targets[id(v)]) == tuple(v.lane_index):
                continue
            # change_lane_policy aborts a change on its next act() when another vehicle heading for the
            # same lane is just ahead; a change that one is predicted to start only later does not count.
            first_check = predicted[id(v)][1] + 1
            heading_there = {k: lane for k, (lane, step) in predicted.items() if step <= first_check}
            if lane_change_conflict(v, targets[id(v)], arrays.objects, heading_there, within=1.0, arrays=arrays):
                aborted[id(v)] = predicted[id(v)]
                predicted[id(v)] = (v.lane_index, 0)
        # Neighbours on their way to another route: by a later MOBIL firing they follow no one there.
        leaving = {index_of[id(v)]: Geometry.route_of(v.lane_index) for v in neighbours
                   if v is not None and Geometry.route_of(predicted[id(v)][0]) != Geometry.route_of(v.lane_index)}
        modelled = []  # (slot, parameter offset, vehicle, road index, target lane, switch step)
        for j, v in enumerate(neighbours):
            base_p = neighbour_offset(n, j)
            if v is None:
                z0[4 * (j + 1):4 * (j + 2)] = (ego.position[0] - ABSENT_OFFSET, ABSENT_OFFSET, 0.0, 0.0)
                params[base_p + NEIGHBOUR_PARAMS.index("switch_step")] = spec.n_steps
                continue
            i = index_of[id(v)]
            z0[4 * (j + 1):4 * (j + 2)] = (v.position[0], v.position[1], v.heading, v.speed)
            target_lane, switch = predicted[id(v)]
            block = params[base_p:base_p + n_nb + 2 * n_slot]
            self._fill_neighbour(block, v, arrays, i, ego_i, slot_of, target_lane, switch,
                                 fresh=not changing_lanes(v))
            modelled.append((j, base_p, v, i, target_lane, switch))
        if obstacle is not None:
            obstacle_entries = (obstacle.position[0], obstacle.position[1], 1.0)
        else:
            obstacle_entries = (ego.position[0] - ABSENT_OFFSET, ABSENT_OFFSET, 0.0)
        for name, value in zip(OBSTACLE_PARAMS, obstacle_entries):
            params[obstacle_index(n, name)] = value
        if not (np.all(np.isfinite(z0)) and np.all(np.isfinite(params))):
            raise StateError("the environment state holds NaN or inf")
        alternatives = []  # mobil_alternatives, worked out with the first version of the branch

        def build_branch(ego_leaves: bool, late: bool, unless=None):
            """One version of the branch: for the candidates that keep the ego's route, or for
            those that leave it (then the ego is no follower there for MOBIL to spare); with
            possible cut-ins at their first firing, or with `late` at their last. Returns
            (params, changed slots, the changes); no params if the changes are `unless`."""
            if ego_leaves and not ego_can_leave:
                return None, [], ()
            if not alternatives:
                alternatives.append(mobil_alternatives(neighbours, before_abort, arrays, index_of, ego_i, ego_targets,
                                                       network, spec.dt, spec.n_steps))
            changes = []
            for j, base_p, v, i, target_lane, switch in modelled:
                cut_in = branch_change(v, arrays, i, ego_i, ego_routes, target_lane, switch, targets,
                                       alternatives[0], aborted, leaving, ego_leaves, late, dt=spec.dt,
                                       n_steps=spec.n_steps, ego_braking=self.ego_braking)
                if cut_in is not None:
                    changes.append((j, base_p, v, i, cut_in))
            signature = tuple((j, tuple(lane), step, tuple(origin), rule)
                              for j, _, _, _, (lane, step, origin, rule) in changes)
            if not changes or signature == unless:
                return None, [], signature
            b = params.copy()
            for j, base_p, v, i, (lane, step, origin, rule) in changes:
                block = b[base_p:base_p + n_nb + 2 * n_slot]
                block[:] = 0.0
                self._fill_neighbour(block, v, arrays, i, ego_i, slot_of, lane, step, origin,
                                     fresh=rule in FRESH_DECISION_RULES)
            return b, [j for j, *_ in changes], signature

        digest = hashlib.sha256(z0.tobytes() + params.tobytes()).hexdigest()[:16]
        return Snapshot(z0, params, neighbours, obstacle, ego_targets, digest, ego_route,
                        self.unmodelled_envelope(base, neighbours, lanes, lane_of) if self.bound_unmodelled else None,
                        build_branch, upper_rows=None if self.bounds is None else neighbour_rows_index(n, "upper"))

    def unmodelled_envelope(self, base, neighbours, lanes: set[int], lane_of: list[int]):
        """Reachable x-intervals and speed bounds of the vehicles on or beside the ego's lanes that are not modelled.

        The model predicts N neighbours; a certificate must not claim a gap that
        an unmodelled vehicle could close. Each one is bounded by its hardest
        braking (ACC_MAX, or its speed per second once crashed, as highway-env
        stops a crashed vehicle) and its IDM maximum acceleration (COMFORT_ACC_MAX; with driver
        bounds, the box's highest).
        `lane_of`: each road vehicle's `scenario.lane_number`, in road order.
        """
        ego, modelled = base.vehicle, {id(v) for v in neighbours if v is not None}
        near_lanes = _lanes_beside(lanes)
        others = [v for v, lane in zip(base.road.vehicles, lane_of) if lane in near_lanes and v is not ego
                  and id(v) not in modelled]
        if not others:
            return None
        t = self._step_times
        rows = []
        for v in others:
            speed = float(v.speed)
            a_up = getattr(v, "COMFORT_ACC_MAX", 3.0) if self.bounds is None else self.bounds.comfort_acc_max[1]
            rows.append((float(v.position[0]), max(speed, 0.0), a_up,
                         max(getattr(v, "ACC_MAX", 6.0), speed if v.crashed else 0.0),
                         math.hypot(v.LENGTH, v.WIDTH) / 2))  # the widest x-extent at any heading
        x0, v0, a_up, a_down, half = np.array(rows).T
        x0, v0, a_up, a_down = x0[:, None], v0[:, None], a_up[:, None], a_down[:, None]
        vt, t2 = v0 * t, t ** 2
        lo = x0 + np.where(t < v0 / a_down, vt - 0.5 * a_down * t2, v0 ** 2 / (2 * a_down))
        drift = vt + 0.5 * a_up * t2  # its path is no longer than its fastest drive
        y0 = np.array([float(v.position[1]) for v in others])
        g = self.geometry
        lane_y = np.array([[centre_y(g, float(v.position[0]), Geometry.route_of(lane))
                            for lane in (v.lane_index, v.target_lane_index)] for v in others])
        push = np.array([crash_push(v, base.road) for v in others])  # a crashed car may still be pushed
        half = half + push
        half_y = np.array([half_extents(v.heading, v.LENGTH, v.WIDTH)[1] for v in others]) + push
        return UnmodelledEnvelope(lo, x0 + drift, half, np.maximum(v0 - a_down * t, 0.0), v0 + a_up * t, y0, drift,
                                  lane_y, half_y)

    def _fill_neighbour(self, block, v, arrays, i, ego_i, slot_of, target_lane, switch, origin_lane=None,
                        fresh: bool = False) -> None:
        """Write one neighbour's parameters: its targets, and its leaders on both lanes (not the ego).

        `origin_lane` (default: v's lane) is the lane it changes off at `switch`; `fresh`: the change is
        a MOBIL decision still to be taken, which a keeps-clear driver delays while the ego is alongside.
        """
        n, n_nb, n_slot = self.n_neighbours, len(NEIGHBOUR_PARAMS), slot_size(self.n_neighbours)
        origin_lane = v.lane_index if origin_lane is None else origin_lane
        origin, target = Geometry.route_of(origin_lane), Geometry.route_of(target_lane)
        # A change off the ramp route is a change off the merge lane, even if the car is not on it yet.
        changing_off = scenario.MERGE_LANE if origin == RAMP and target != RAMP else origin_lane
        first = Geometry.route_of(v.lane_index)  # differs from origin in a second change only
        leaving_first = scenario.MERGE_LANE if first == RAMP else v.lane_index
        # With driver bounds the model takes the box's desired speeds: no HDV's own is written.
        block[:n_nb] = (v.target_speed if self.bounds is None else 0.0, origin, target, switch, v.LENGTH, 1.0,
                        float(v.crashed), self._standstill_off(v, changing_off), first,
                        self._standstill_off(v, leaving_first), 0.0,
                        float(fresh and self.bounds is not None and self.bounds.keeps_clear),
                        crash_push(v, v.road))
        for r, route in enumerate((origin, target)):
            front = arrays.leader_on(i, route, exclude=(ego_i,))
            slot = block[n_nb + r * n_slot: n_nb + (r + 1) * n_slot]
            if front is None:
                continue
            if front in slot_of:
                slot[slot_of[front]] = 1.0
            else:  # an unmodelled leader: IDM behind its own leader, held at constant speed
                ahead, _ = arrays.neighbours(front, route)
                slot[n + 1:] = (1.0, arrays.x[front], arrays.speed[front], arrays.target_speed[front],
                                *_leader_entries(arrays, ahead), *self._origin_entries(arrays, front, route))

    def _origin_entries(self, arrays, k: int, route: int) -> tuple:
        """An unmodelled leader's origin-lane entries (SLOT_PARAMS): how long [s] it stays on the
        lane it is changing off, at its lateral speed; its leader and standstill distance there;
        and its speed's share along x meanwhile, with the bicycle model's slip angle at its last
        steering (held: a slow car turning off a queue steers hard for a second or more)."""
        v = arrays.objects[k]
        origin = Geometry.route_of(v.lane_index)
        if not changing_lanes(v) or origin == route:
            return (0.0, 0.0, 0.0, 0.0, IDM_DISTANCE_WANTED if self.bounds is None else OWN_STANDSTILL, 1.0)
        g, x, y = self.geometry, arrays.x[k], arrays.y[k]
        slip = math.atan(0.5 * math.tan(float(getattr(v, "action", {}).get("steering", 0.0))))
        course = arrays.heading[k] + slip  # the bicycle model's direction of travel
        toward = math.copysign(1.0, centre_y(g, x, Geometry.route_of(v.target_lane_index)) - centre_y(g, x, origin))
        # highway-env moves it to the new lane once nearer that lane's centre: half a lane width out.
        to_go = g.lane_width / 2 - toward * (y - centre_y(g, x, origin))
        v_lat = toward * arrays.speed[k] * math.sin(course)
        horizon_s = self.spec.n_steps * self.spec.dt
        until = min(to_go / v_lat, horizon_s) if v_lat > 1e-6 else horizon_s
        ahead, _ = arrays.neighbours(k, origin)
        return (max(until, 0.0), *_leader_entries(arrays, ahead), self._standstill_off(v, v.lane_index),
                math.cos(course))

    def _standstill_off(self, v, lane_index) -> float:
        """IDM's standstill distance for v while it changes lanes off `lane_index` (MergeHDV's is shorter
        off the merge lane). With driver bounds, OWN_STANDSTILL (the box's range) unless it is that
        fixed rule of the scenario's, not a driver's parameter."""
        if self.bounds is None:
            return _standstill_off(v, lane_index)
        if (is_kind(v, MergeHDV) and v.retry_stopped_merge and tuple(lane_index) == scenario.MERGE_LANE):
            return MERGE_STANDSTILL_DISTANCE
        return OWN_STANDSTILL

    def select_neighbours(self, base, lanes: set[int], arrays: RoadArrays, lane_of: list[int], ego_k: int) -> list:
        """The N nearest vehicles, by longitudinal distance, within the perception distance, the
        nearest one ahead on each of `lanes`, and the nearest one ahead changing onto it, always among them.

        The observation's rule (the ego's lane and the adjacent ones), extended
        to the lanes that the candidate actions lead to: a merging ego must see
        the traffic beside the lane it merges into. The leaders come first: an unmodelled
        vehicle is bounded over the horizon but has no terminal condition, so a leader left
        out for nearer cars beside could end a certified plan too close behind it (a merge-lane
        queue 35 m ahead, behind five cars beside, was rear-ended so). `lanes`: the ego's and its targets';
        `arrays`, `lane_of` (each road vehicle's `scenario.lane_number`) and the ego's index
        `ego_k` are the snapshot's.
        """
        ego, n, vehicles = base.vehicle, self.n_neighbours, base.road.vehicles
        xs, ys = arrays._x, arrays._y  # road vehicles first, in road order
        near_lanes = _lanes_beside(lanes)
        x_e, y_e = xs[ego_k], ys[ego_k]
        near = [k for k, lane in enumerate(lane_of)
                if k != ego_k and math.sqrt((xs[k] - x_e) ** 2 + (ys[k] - y_e) ** 2) < base.PERCEPTION_DISTANCE
                and lane in near_lanes]
        along = along_lane(ego.lane)  # ordered as by ego.lane_distance_to
        s_e = along(x_e, y_e)
        offset = {k: along(xs[k], ys[k]) - s_e for k in near}
        near.sort(key=lambda k: abs(offset[k]))
        leaders, joining = [], []
        for lane in sorted(lanes):
            ahead = [k for k in near if lane_of[k] == lane and offset[k] >= 0]
            # and the nearest changing onto it, after the leaders: once there it is a leader too (a car
            # creeping off a queue into the lane ahead was side-swiped, unmodelled, by a plan that drove past it)
            onto = [k for k in near if lane_of[k] != lane and offset[k] >= 0
                    and scenario.lane_number(vehicles[k].target_lane_index) == lane]
            leaders += ahead[:1]  # near is in order of distance
            joining += onto[:1]
        leaders = list(dict.fromkeys(leaders + joining))[:n]
        rest = [k for k in near if k not in leaders][:n - len(leaders)]
        chosen = sorted(leaders + rest, key=lambda k: abs(offset[k]))
        return [vehicles[k] for k in chosen] + [None] * (n - len(chosen))

    def predict(self, snap: Snapshot, actions: list[int], corrections: np.ndarray | None = None,
                jacobians: bool = False) -> list[Prediction]:
        """Roll out each action (then IDLE, targets held) with its correction column u.

        With `jacobians`, each prediction also carries the gap and acceleration
        Jacobians with respect to u at that correction.
        """
        k, t = len(actions), self.spec.horizon
        u = np.zeros((t, k)) if corrections is None else np.asarray(corrections, dtype=float).reshape(t, k)
        # The cut-in branches, in the same call, for the candidates that have them (a branch equal
        # to the main roll-out would change nothing).
        owned = [(c, b) for c, a in enumerate(actions) for b in snap.branches(a)]
        owner = [c for c, _ in owned]  # the candidate of each branch column
        branch_params = [b for _, b in owned]
        columns = list(actions) + [actions[c] for c in owner]
        p = np.array([snap.params] * k + branch_params).T  # (n_p, columns)
        for c, a in enumerate(columns):
            p[0, c], p[1, c] = snap.ego_targets[a][:2]
        if owner:
            u = u[:, list(range(k)) + owner]
        preds = self._rollouts(snap.z0, p, u)
        for c, branch in zip(owner, preds[k:]):
            preds[c].branches.append(branch)
        if jacobians:
            self.attach_jacobians(preds[:k], snap.z0[:4, None], p[:len(EGO_PARAMS), :k], u[:, :k])
        gaps = unmodelled_gaps(np.stack([pred.traj[0] for pred in preds[:k]]), snap.unmodelled, self.spec.dt,
                               self.spec.lateral_margin)
        for pred, gap in zip(preds[:k], gaps):
            pred.unmodelled_gap = gap
            pred.unmodelled_end = unmodelled_end(pred.traj[0], pred.ego_lane_y, snap.unmodelled,
                                                 self.spec.lateral_margin)
        return preds[:k]

    def _rollouts(self, z0: np.ndarray, p: np.ndarray, u: np.ndarray) -> list[Prediction]:
        """Roll out each column of p and u from z0; columns without a second lane change on the cheaper
        function, and with driver bounds each on its world's (NEIGHBOUR_PARAMS' `upper`)."""
        second = second_change_columns(p, self.n_neighbours)
        upper = (neighbour_rows(p, self.n_neighbours, "upper")[0] > 0.5 if self.bounds is not None and self.n_neighbours
                 else np.zeros(p.shape[1], dtype=bool))
        preds = [None] * p.shape[1]
        groups = [(name + suffix, np.flatnonzero(cols & world))
                  for suffix, world in (("", ~upper), ("_upper", upper))
                  for name, cols in (("rollout", second), ("rollout_one_change", ~second))]
        for name, cols in groups:
            if cols.size:
                every = cols.size == p.shape[1]  # the usual case: no copies needed
                outs = mapped(self.fns, name, cols.size)(z0[:, None], p if every else p[:, cols],
                                                         u if every else u[:, cols])
                for c, pred in zip(cols, split_rollouts(outs, cols.size, self.n_neighbours + 1, self.spec.n_steps)):
                    preds[c] = pred
        return preds

    def _ego_inputs(self, snap: Snapshot, actions: list[int], corrections: np.ndarray):
        """The ego-only functions' inputs for these actions: its state, its EGO_PARAMS and u (one column each)."""
        k = len(actions)
        u = np.asarray(corrections, dtype=float).reshape(self.spec.horizon, k)
        p = np.array([snap.ego_targets[a][:len(EGO_PARAMS)] for a in actions]).T
        return snap.z0[:4, None], p, u  # the state broadcasts to every column

    def add_jacobians(self, snap: Snapshot, preds: list[Prediction], actions: list[int],
                      corrections: np.ndarray) -> None:
        """Give predictions made without `jacobians` their Jacobians (the same as `predict` would)."""
        self.attach_jacobians(preds, *self._ego_inputs(snap, actions, corrections))

    def attach_jacobians(self, preds: list[Prediction], z_ego, p_ego, u) -> None:
        """The ego's sensitivities; a prediction's branches share them: the ego's roll-out is the
        same in every branch, and so is each object's side of the ego at the start (neighbours
        held on their paths, attach_sensitivities)."""
        outs = mapped(self.fns, "sensitivity", len(preds))(z_ego, p_ego, u)
        attach_sensitivities(preds, outs, self.spec.horizon)
        for pred in preds:
            for b in pred.branches:
                b.jac_gaps, b.jac_a, b.jac_v_ego = pred.jac_gaps, pred.jac_a, pred.jac_v_ego
