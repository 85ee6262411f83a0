"""The drivers' physics, written once for both sides of the predictor.

Each function here takes `ops`, a small table of the operations it needs: `NUMERIC`
evaluates it on Python floats (the snapshot's MOBIL decisions, `shieldopt.snapshot`),
`SYMBOLIC` builds it as a CasADi expression (the roll-out, `shieldopt.model`). Both
apply the same IEEE operations in the same order, so the two sides agree to the
last bit on the same inputs (`tests/test_physics.py`). The independent check of all
of it is `shieldopt.recheck`, which runs highway-env's own code.

* `idm`: `IDMVehicle.acceleration` for one driver;
* `idm_bounds`: the lowest and the highest IDM acceleration over every driver
  whose parameters lie in a `DriverBounds` box (SPEC §6.3), by interval arithmetic;
* `refuses_change`: the keeps-clear rule, MOBIL refusing a change that leaves its new
  leader or follower within KEEP_CLEAR_GAP, bumper to bumper (`traffic.MergeHDV`);
* `refuses_unsafe_entry`: the safe-entry rule, refusing a change after which the driver or its new
  follower could not stop in time if the car ahead braked as hard as it can.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import casadi as ca
from highway_env.vehicle.behavior import IDMVehicle

NOT_ZERO = 1e-2  # highway_env.utils.not_zero's epsilon
IDM_DELTA = IDMVehicle.DELTA
# Where a standstill distance is a driver's own (a `DriverBounds` box's range), not a fixed one.
OWN_STANDSTILL = -1.0
KEEP_CLEAR_GAP = 1.0  # [m] the bumper gap a keeps-clear driver leaves to its new leader and follower
# The safe-entry rule's braking (refuses_unsafe_entry) [m/s²]: the car ahead may brake at highway-env's
# physical limit ACC_MAX; the driver itself as a follower brakes as hard, a new follower it cuts in front
# of is relied on for less, so that the ego's braking continuation (shieldopt.plan) is covered.
ENTRY_LEADER_BRAKING = 6.0
ENTRY_OWN_BRAKING = 6.0
ENTRY_FOLLOWER_BRAKING = 5.0


class _Numeric:
    if_else = staticmethod(lambda c, a, b: a if c else b)
    fmax = staticmethod(max)
    fmin = staticmethod(min)
    fabs = staticmethod(abs)
    sqrt = staticmethod(math.sqrt)


class _Symbolic:
    if_else = staticmethod(ca.if_else)
    fmax = staticmethod(ca.fmax)
    fmin = staticmethod(ca.fmin)
    fabs = staticmethod(ca.fabs)
    sqrt = staticmethod(ca.sqrt)


NUMERIC, SYMBOLIC = _Numeric(), _Symbolic()


@dataclass(frozen=True)
class Driver:
    """One driver's IDM parameters, in highway-env's names (b = -comfort_acc_min > 0)."""

    comfort_acc_max: float = IDMVehicle.COMFORT_ACC_MAX
    comfort_acc_min: float = IDMVehicle.COMFORT_ACC_MIN
    distance_wanted: float = IDMVehicle.DISTANCE_WANTED
    time_wanted: float = IDMVehicle.TIME_WANTED


NOMINAL_DRIVER = Driver()


@dataclass(frozen=True)
class DriverBounds:
    """A box of human-driver parameters: every HDV's lie in it (SPEC §6.3). (lo, hi) each.

    The shield certifies against every driver in the box and reads no HDV's own
    parameters. `ACC_MAX` (6 m/s², highway-env's physical clip) holds for all of them.
    """

    time_wanted: tuple[float, float]  # IDM time headway T [s]
    distance_wanted: tuple[float, float]  # IDM standstill distance, centre to centre [m]
    comfort_acc_max: tuple[float, float]  # IDM maximum acceleration a [m/s²]
    comfort_acc_min: tuple[float, float]  # minus IDM's comfortable deceleration b [m/s²]
    politeness: tuple[float, float]  # MOBIL politeness
    lane_change_min_acc_gain: tuple[float, float]  # MOBIL's gain threshold [m/s²]
    lane_change_max_braking_imposed: tuple[float, float]  # MOBIL's safety limit [m/s²]
    lane_change_delay: tuple[float, float]  # time between MOBIL evaluations [s]
    target_speed: tuple[float, float]  # desired speed, before the lane's speed limit caps it [m/s]
    # Whether every driver also keeps clear (`refuses_change`): the family-clear drivers' box.
    keeps_clear: bool = False
    # Whether every driver also enters a lane only where braking can still stop every car in time
    # (`refuses_unsafe_entry`): the family-safe drivers' box (it keeps clear too).
    safe_entries: bool = False

    @classmethod
    def of(cls, family: dict) -> "DriverBounds":
        """From a table of highway-env attribute names to ranges (`traffic.DRIVER_FAMILY`)."""
        return cls(**{name.lower(): (float(lo), float(hi)) for name, (lo, hi) in family.items()})

    def ranges(self) -> dict[str, tuple[float, float]]:
        """The parameter ranges, by name (everything but the rules `keeps_clear` and `safe_entries`)."""
        return {name: r for name, r in asdict(self).items() if name not in ("keeps_clear", "safe_entries")}

    def __post_init__(self) -> None:
        for name, (lo, hi) in self.ranges().items():
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"driver bounds: bad range for {name}: ({lo}, {hi})")
        if self.comfort_acc_max[0] <= 0 or self.comfort_acc_min[1] >= 0 or self.target_speed[0] <= 0:
            raise ValueError("driver bounds: IDM's a and b must be positive, and so the desired speed")

    def contains(self, vehicle) -> bool:
        """Whether a highway-env vehicle's own parameters lie in the box (for tests and reports)."""
        return all(lo <= float(getattr(vehicle, name.upper() if name != "target_speed" else name)) <= hi
                   for name, (lo, hi) in self.ranges().items())

    def to_dict(self) -> dict:
        return {**{name: list(r) for name, r in self.ranges().items()}, "keeps_clear": self.keeps_clear,
                "safe_entries": self.safe_entries}


def not_zero(ops, v):
    """highway_env.utils.not_zero."""
    return ops.if_else(ops.fabs(v) > NOT_ZERO, v, ops.if_else(v >= 0, NOT_ZERO, -NOT_ZERO))


def idm(ops, v, v0, d, v_front, has_leader, standstill=None, driver: Driver = NOMINAL_DRIVER):
    """`IDMVehicle.acceleration` at speed v towards the desired speed v0 (already capped by the lane's
    limit), behind a leader d metres ahead (centre to centre) at v_front along my heading, if
    `has_leader`. `standstill` replaces the driver's DISTANCE_WANTED (MergeHDV's shorter one)."""
    a = driver.comfort_acc_max
    s0 = driver.distance_wanted if standstill is None else standstill
    free = a * (1 - (ops.fmax(v, 0.0) / ops.fabs(not_zero(ops, v0))) ** IDM_DELTA)
    ab = -a * driver.comfort_acc_min
    d_star = s0 + v * driver.time_wanted + v * (v - v_front) / (2 * math.sqrt(ab))
    braking = a * (d_star / not_zero(ops, d)) ** 2
    return free - ops.if_else(has_leader, braking, 0.0)


def idm_bounds(ops, box: DriverBounds, speed_limit: float, v, d, v_front, has_leader, standstill=OWN_STANDSTILL,
               desired: tuple | None = None, side: int | None = None):
    """(lowest, highest) `IDMVehicle.acceleration` over every driver in `box`, at speed v >= 0 behind
    a leader d >= 0 ahead at v_front (if `has_leader`); the desired speed is the box's, capped at
    `speed_limit`. `standstill`: OWN_STANDSTILL for the box's range, else that fixed distance;
    `desired`: a known (lo, hi) desired speed instead of the box's (the ego's, judged by MOBIL);
    `side` 0 or 1: only the lowest or the highest, for half the work.

    Exact, not an interval estimate. With s = √a, c = s0 + v·T and q = v·Δv / (2√b), IDM is
        a·F − (a/d²)·(c + q/s)² = s²·F − (s·c + q)² / d²,   F = 1 − (v/v0)^δ,
    rising with v0 (F's only entry) and, for each s, extreme at the ends of c's and q's ranges
    (where s·c + q is nearest to 0 for the highest, farthest for the lowest). What is left is a
    quadratic in s, piecewise where s·c + q changes sign: its extremes lie at the ends of s's
    range, at those sign changes, or where a piece is stationary, and all of these are tried.
    """
    s_lo, s_hi = math.sqrt(box.comfort_acc_max[0]), math.sqrt(box.comfort_acc_max[1])
    root_b_lo, root_b_hi = math.sqrt(-box.comfort_acc_min[1]), math.sqrt(-box.comfort_acc_min[0])
    v0_lo, v0_hi = (min(v, speed_limit) for v in (box.target_speed if desired is None else desired))
    vp = ops.fmax(v, 0.0)
    f_lo = 1 - (vp / v0_lo) ** IDM_DELTA
    f_hi = 1 - (vp / v0_hi) ** IDM_DELTA
    # The free road, a·F alone: a's end by F's sign.
    free_lowest = f_lo * ops.if_else(f_lo < 0, s_hi * s_hi, s_lo * s_lo)
    free_highest = f_hi * ops.if_else(f_hi < 0, s_lo * s_lo, s_hi * s_hi)
    if has_leader is False:
        return free_lowest, free_highest
    fixed = standstill >= 0
    c_lo = ops.if_else(fixed, standstill, box.distance_wanted[0]) + vp * box.time_wanted[0]
    c_hi = ops.if_else(fixed, standstill, box.distance_wanted[1]) + vp * box.time_wanted[1]
    closing = v * (v - v_front)
    q_lo = ops.if_else(closing >= 0, closing / (2 * root_b_hi), closing / (2 * root_b_lo))
    q_hi = ops.if_else(closing >= 0, closing / (2 * root_b_lo), closing / (2 * root_b_hi))
    gap = not_zero(ops, d)
    d2 = gap * gap

    def clipped(x):
        return ops.fmin(ops.fmax(x, s_lo), s_hi)

    def stationary(f, c, q):  # where s²·f − (s·c + q)²/d² has zero slope
        curvature = f - c * c / d2
        safe = ops.if_else(ops.fabs(curvature) > 1e-12, curvature, 1e-12)
        return clipped(ops.if_else(ops.fabs(curvature) > 1e-12, c * q / d2 / safe, s_lo))

    def highest_at(s):  # the nearest of s·c + q to 0, squared
        near = ops.fmax(ops.fmax(s * c_lo + q_lo, 0.0), -(s * c_hi + q_hi))
        return s * s * f_hi - near * near / d2

    lowest = highest = None
    if side != 0:
        tries = [s_lo, s_hi, clipped(-q_lo / c_lo), clipped(-q_hi / c_hi),
                 stationary(f_hi, c_lo, q_lo), stationary(f_hi, c_hi, q_hi)]
        highest = highest_at(tries[0])
        for s in tries[1:]:
            highest = ops.fmax(highest, highest_at(s))
        highest = ops.if_else(has_leader, highest, free_highest)
    if side != 1:
        for c, q in ((c_lo, q_lo), (c_hi, q_hi)):  # the farthest of s·c + q from 0 is at one of its ends
            for s in (s_lo, s_hi, stationary(f_lo, c, q)):
                w = s * c + q
                value = s * s * f_lo - w * w / d2
                lowest = value if lowest is None else ops.fmin(lowest, value)
        lowest = ops.if_else(has_leader, lowest, free_lowest)
    return (lowest, highest) if side is None else (lowest if side == 0 else highest)


def refuses_change(ops, along, length: float, other_length, margin: float = 0.0):
    """Whether a keeps-clear driver of `length` refuses a lane change that puts another vehicle `along`
    metres ahead of it (negative: behind), centre to centre along the new lane: the bumper gap
    would be KEEP_CLEAR_GAP or less. `margin` [m] narrows the refusal: the model refuses only
    where a position it knows within `margin` makes the change impossible."""
    return ops.fabs(along) <= (length + other_length) / 2 + KEEP_CLEAR_GAP - margin


def refuses_unsafe_entry(ops, along, length: float, other_length, v_me, v_other, margin: float = 0.0):
    """Whether a safe-entry driver of `length` at speed `v_me` refuses a change that puts another vehicle
    at `v_other` `along` metres ahead of it (negative: behind), centre to centre along the new lane.

    It enters only with more than KEEP_CLEAR_GAP to spare beyond what braking needs, RSS's safe
    distance: behind a new leader that may brake at ENTRY_LEADER_BRAKING, it can stop braking at
    ENTRY_OWN_BRAKING; in front of a new follower, that one can stop braking at ENTRY_FOLLOWER_BRAKING
    if the driver itself brakes at ENTRY_LEADER_BRAKING. `margin` [m] narrows the refusal, as in
    `refuses_change`.
    """
    gap = ops.fabs(along) - (length + other_length) / 2
    behind_it = v_me * v_me / (2 * ENTRY_OWN_BRAKING) - v_other * v_other / (2 * ENTRY_LEADER_BRAKING)
    in_front = v_other * v_other / (2 * ENTRY_FOLLOWER_BRAKING) - v_me * v_me / (2 * ENTRY_LEADER_BRAKING)
    return gap <= ops.if_else(along > 0, behind_it, in_front) + KEEP_CLEAR_GAP - margin


def largest_desired_gap(box: DriverBounds, v: float, dv: float) -> float:
    """The largest `IDMVehicle.desired_gap` over the box, at speed v >= 0 closing at dv (numeric)."""
    a_lo, a_hi = box.comfort_acc_max
    b_lo, b_hi = -box.comfort_acc_min[1], -box.comfort_acc_min[0]
    root_ab = math.sqrt(a_lo * b_lo) if v * dv >= 0 else math.sqrt(a_hi * b_hi)
    return box.distance_wanted[1] + v * box.time_wanted[1] + v * dv / (2 * root_ab)


def representative_speed(box: DriverBounds) -> float:
    """The desired speed the main prediction assumes for a driver of the box: the middle of its range."""
    return 0.5 * (box.target_speed[0] + box.target_speed[1])
