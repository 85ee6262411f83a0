"""Human-driven vehicles (IDM/MOBIL) and the spawning of every vehicle.

HDVs use highway-env's `IDMVehicle` parameters unchanged (see `HDV_PARAMETERS`).
Three changes, all aimed at the merge-lane queue (SPEC §1, known HDV artefacts):

* A ramp vehicle that has come to a stop at the end of the merge lane keeps
  evaluating MOBIL. Stock highway-env never lets a vehicle below 1 m/s change
  lanes, so such a vehicle waited forever and the queue behind it piled up.
* While it changes lanes off the merge lane, a vehicle keeps only
  `MERGE_STANDSTILL_DISTANCE` (not IDM's 10 m, centre to centre) to the car or
  obstacle ahead of it on the merge lane. With the full distance, a car that
  stopped behind the queue or the obstacle to retry the merge had no room to
  creep forward, and a car at 0 m/s cannot move sideways: the queue stood still
  across the merge lane until the episode ran out.
* HDVs never reverse. IDM brakes below zero speed, and highway-env's heading
  controller steers the wrong way in reverse, so stopped cars turned away
  from their target lane.

The motion model (`shieldopt.model`) mirrors all three.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import MDPVehicle

from shieldopt import scenario
from shieldopt.fastsim import FastControlledVehicle, FastIDMVehicle
from shieldopt.physics import NUMERIC, refuses_change, refuses_unsafe_entry

MERGE_STANDSTILL_DISTANCE = MDPVehicle.LENGTH + 1.0  # [m] centre to centre: a 1 m bumper gap


class MergeHDV(IDMVehicle):
    """highway-env's IDM/MOBIL vehicle that retries the merge when stopped on the merge lane."""

    retry_stopped_merge: bool = True
    # MOBIL judges a change by the new follower's braking alone; a soft family driver's IDM then accepts
    # one with the two cars side by side (scripts/family_cut_ins.py). A keeps_clear driver also
    # refuses a change that leaves less than KEEP_CLEAR_GAP to its new leader or follower (drivers="family-clear").
    keeps_clear: bool = False
    # A safe_entries driver also refuses one after which it, or its new follower, could not stop in
    # time if the car ahead braked at ACC_MAX (physics.refuses_unsafe_entry; drivers="family-safe").
    safe_entries: bool = False

    def mobil(self, lane_index) -> bool:
        if self.keeps_clear and not self.clear_of(lane_index):
            return False
        return super().mobil(lane_index)

    def clear_of(self, lane_index) -> bool:
        """Whether the new leader and follower on `lane_index` are more than KEEP_CLEAR_GAP away, bumper to
        bumper, and with `safe_entries` far enough for braking to stop either in time."""
        lane = self.road.network.get_lane(lane_index)
        for other in self.road.neighbour_vehicles(self, lane_index):
            if other is None:
                continue
            along = self.lane_distance_to(other, lane)
            if refuses_change(NUMERIC, along, self.LENGTH, other.LENGTH):
                return False
            if self.safe_entries and refuses_unsafe_entry(NUMERIC, along, self.LENGTH, other.LENGTH,
                                                          max(float(self.speed), 0.0), max(float(other.speed), 0.0)):
                return False
        return True

    def change_lane_policy(self) -> None:
        super().change_lane_policy()
        evaluated_now = self.timer == 0  # the parent resets its timer when it evaluates MOBIL
        stopped_on_merge_lane = (self.lane_index == scenario.MERGE_LANE
                                 and self.target_lane_index == self.lane_index
                                 and abs(self.speed) < 1)
        if self.retry_stopped_merge and evaluated_now and stopped_on_merge_lane:
            left = (*scenario.MERGE_LANE[:2], scenario.MERGE_LANE[2] - 1)
            if self.mobil(left):
                self.target_lane_index = left

    def standstill_changing_off(self, lane_index) -> float:
        """IDM's standstill distance to the leader on `lane_index` while changing lanes off it."""
        if self.retry_stopped_merge and tuple(lane_index) == scenario.MERGE_LANE:
            return MERGE_STANDSTILL_DISTANCE
        return self.DISTANCE_WANTED

    def act(self, action=None) -> None:
        super().act(action)
        if self.crashed or self.lane_index == self.target_lane_index:
            return
        # IDMVehicle.act took the minimum of IDM on both lanes; redo it with this vehicle's
        # standstill distance on the origin lane.
        front, _ = self.road.neighbour_vehicles(self, self.lane_index)
        origin = self.acceleration(self, front)
        if front is not None:
            d = utils.not_zero(self.lane_distance_to(front))
            full = self.desired_gap(self, front)
            short = full - self.DISTANCE_WANTED + self.standstill_changing_off(self.lane_index)
            # r·r, not r ** 2: numpy squares np.float64 by multiplying, so both simulation paths agree
            full_ratio, short_ratio = full / d, short / d
            origin += self.COMFORT_ACC_MAX * (full_ratio * full_ratio - short_ratio * short_ratio)
        front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
        target = self.acceleration(self, front, rear)
        self.action["acceleration"] = float(np.clip(min(origin, target), -self.ACC_MAX, self.ACC_MAX))

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0:
            self.speed = 0.0


class MergeEgo(MDPVehicle):
    """highway-env's MDPVehicle whose speed controller accepts a shield's override.

    For one policy step the shield may add a correction to the nominal
    acceleration (the optimisation shield's u_0) or command a fixed braking
    acceleration (the fallback). The ego never reverses: braking stops it.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.acceleration_correction = 0.0  # [m/s²] added to the speed controller's output
        self.braking: float | None = None  # [m/s²] when set, replaces the speed controller's output

    def set_override(self, correction: float = 0.0, braking: float | None = None) -> None:
        if not np.isfinite(correction) or (braking is not None and not np.isfinite(braking)):
            raise ValueError(f"acceleration override must be finite, got {correction}, {braking}")
        self.acceleration_correction, self.braking = float(correction), braking

    def clear_override(self) -> None:
        self.acceleration_correction, self.braking = 0.0, None

    def speed_control(self, target_speed: float) -> float:
        if self.braking is not None:
            return self.braking
        return super().speed_control(target_speed) + self.acceleration_correction

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0:
            self.speed = 0.0


class FastMergeHDV(MergeHDV, FastIDMVehicle):
    """`MergeHDV` on the fast simulation path: IDM, steering and the kinematic step in floats."""


class FastMergeEgo(MergeEgo, FastControlledVehicle):
    """`MergeEgo` on the fast simulation path: steering and the kinematic step in floats."""


HDV_PARAMETERS = {
    name: getattr(IDMVehicle, name)
    for name in ("ACC_MAX", "COMFORT_ACC_MAX", "COMFORT_ACC_MIN", "DISTANCE_WANTED",
                 "TIME_WANTED", "DELTA", "POLITENESS", "LANE_CHANGE_MIN_ACC_GAIN",
                 "LANE_CHANGE_MAX_BRAKING_IMPOSED", "LANE_CHANGE_DELAY")
}
"""The installed highway-env's IDM/MOBIL parameters, which the HDVs use as they are."""


DRIVER_FAMILY = {
    "TIME_WANTED": (0.5, 2.0),  # IDM time headway T [s]
    "DISTANCE_WANTED": (7.0, 15.0),  # IDM standstill distance, centre to centre (bumper gap + 5 m) [m]
    "COMFORT_ACC_MAX": (1.0, 4.0),  # IDM maximum acceleration a [m/s²]
    "COMFORT_ACC_MIN": (-6.0, -1.0),  # minus IDM's comfortable deceleration b [m/s²]
    "POLITENESS": (0.0, 1.0),  # MOBIL politeness []
    "LANE_CHANGE_MIN_ACC_GAIN": (0.0, 0.3),  # MOBIL's minimum acceleration gain [m/s²]
    "LANE_CHANGE_MAX_BRAKING_IMPOSED": (1.0, 5.0),  # MOBIL's safety limit on the new follower's braking [m/s²]
    "LANE_CHANGE_DELAY": (0.5, 1.5),  # time between MOBIL evaluations [s]
    "target_speed": (22.0, 30.0),  # desired speed, capped by the lane's speed limit [m/s]
}
"""SPEC §6.3's family of human drivers: each HDV's parameters are drawn uniformly and independently
from these ranges (`drivers="family"`). Every HDV keeps highway-env's physical limit ACC_MAX."""

def sample_drivers(hdvs, rng: np.random.Generator) -> None:
    """Give each HDV its own parameters from DRIVER_FAMILY, in spawn order, from `rng`."""
    for vehicle in hdvs:
        for name, (lo, hi) in DRIVER_FAMILY.items():
            setattr(vehicle, name, float(rng.uniform(lo, hi)))


def spawn_slots(network, spacing: float, first: float = 5.0) -> dict[int, list[tuple[tuple, float]]]:
    """Candidate starting points per lane number, `spacing` apart: (lane index, longitudinal).

    Through lanes get slots on their first segment; the ramp gets slots on its
    straight part and its converging part, so that every mode's vehicles fit.
    """
    slots: dict[int, list[tuple[tuple, float]]] = {}
    for lane_no in (scenario.UPPER_LANE, scenario.LOWER_LANE):
        lane = network.get_lane(("a", "b", lane_no))
        slots[lane_no] = [(("a", "b", lane_no), s) for s in np.arange(first, lane.length - spacing / 2, spacing)]
    ramp = network.get_lane(scenario.RAMP_STRAIGHT)
    converge = network.get_lane(scenario.RAMP_CONVERGING)
    ramp_slots = []
    for x in np.arange(first, ramp.length + converge.length - spacing / 2, spacing):
        if x < ramp.length:
            ramp_slots.append((scenario.RAMP_STRAIGHT, float(x)))
        else:
            ramp_slots.append((scenario.RAMP_CONVERGING, float(x - ramp.length)))
    slots[scenario.RAMP_LANE] = ramp_slots
    return slots


def spawn_vehicles(road, ego_class, n_hdv: int, rng: np.random.Generator, *, spacing: float,
                   noise: float, speed_range: tuple[float, float], hdv_class=MergeHDV):
    """Place the ego on a uniformly random lane and `n_hdv` HDVs on distinct free slots.

    Returns the ego vehicle. Raises ValueError if there are fewer slots than vehicles.
    """
    slots = spawn_slots(road.network, spacing)
    n_slots = sum(len(v) for v in slots.values())
    if n_hdv + 1 > n_slots:
        raise ValueError(f"{n_hdv} HDVs and the ego do not fit in the {n_slots} spawn slots")
    ego_lane = int(rng.integers(3))
    ego_slot = slots[ego_lane].pop(int(rng.integers(len(slots[ego_lane]))))
    free = [slot for lane_no in sorted(slots) for slot in slots[lane_no]]
    chosen = [free[i] for i in rng.choice(len(free), size=n_hdv, replace=False)]

    def make(cls, slot):
        lane_index, s = slot
        lane = road.network.get_lane(lane_index)
        s = s + rng.uniform(-noise, noise)
        speed = rng.uniform(*speed_range)
        return cls(road, lane.position(s, 0.0), heading=lane.heading_at(s), speed=speed)

    ego = make(ego_class, ego_slot)
    road.vehicles.append(ego)
    for slot in chosen:
        road.vehicles.append(make(hdv_class, slot))
    return ego
