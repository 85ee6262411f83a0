"""Facts of the on-ramp merging scenario (SPEC §1), in one place.

Everything here is a default; `shieldopt.env.MergeEnv.default_config` exposes
the tunable ones as validated config keys.
"""

from __future__ import annotations

from highway_env.road.road import LaneIndex

# Traffic modes: inclusive range of the number of human-driven vehicles (HDVs).
MODES: dict[str, tuple[int, int]] = {
    "easy": (6, 8),
    "medium": (9, 12),
    "hard": (13, 15),
}
# HDV parameters: highway-env's defaults, or drawn per vehicle (SPEC §6.3); "family-clear": the family's
# parameters, and MOBIL also refuses a change whose new leader or follower it would overlap (traffic.MergeHDV);
# "family-safe": those drivers, who also enter a lane only where braking can still stop every car in time.
DRIVER_KINDS = ("nominal", "family", "family-clear", "family-safe")
# Whom a shield's certificates hold for (ShieldSettings.drivers): every driver of the family's box, those of
# them that keep clear (the drivers of "family-clear") or that also enter safely ("family-safe"), or the
# nominal one.
BOUND_KINDS = ("family", "family-clear", "family-safe", "nominal")
# The default: the whole box admits drivers that change lanes onto the ego side by side, which no plan
# escapes (results/shield/family_cut_ins.md), and drivers that cut in where no braking can save either
# car, which leave certified plans in dead ends (results/shield/dead_ends/); the claim is for those of
# them that keep clear and enter safely.
DEFAULT_BOUNDS = "family-safe"

# Road segments along x: before, converging, merge, after [m]. 480 m in all.
SEGMENT_LENGTHS = (150.0, 80.0, 80.0, 170.0)
LANE_WIDTH = 4.0  # [m]
RAMP_Y = 14.5  # ramp centreline, measured from the upper lane's centreline [m]
RAMP_AMPLITUDE = 3.25  # amplitude of the sine-shaped converging section [m]

# Discrete actions (highway-env's DiscreteMetaAction order).
ACTIONS = {0: "LANE_LEFT", 1: "IDLE", 2: "LANE_RIGHT", 3: "FASTER", 4: "SLOWER"}
TARGET_SPEEDS = (10.0, 15.0, 20.0, 25.0, 30.0)  # ego target speeds [m/s]

# Lane numbers reported in info["lane"].
UPPER_LANE, LOWER_LANE, RAMP_LANE = 0, 1, 2

# highway-env lane indices (from-node, to-node, id) of the road network.
RAMP_STRAIGHT: LaneIndex = ("j", "k", 0)
RAMP_CONVERGING: LaneIndex = ("k", "b", 0)
MERGE_LANE: LaneIndex = ("b", "c", 2)
RAMP_LANES = frozenset({RAMP_STRAIGHT, RAMP_CONVERGING, MERGE_LANE})


def lane_number(lane_index: LaneIndex) -> int:
    """0 for the upper through lane, 1 for the lower one, 2 for the ramp or merge lane."""
    if tuple(lane_index) in RAMP_LANES:
        return RAMP_LANE
    return int(lane_index[2])


def merge_end_x(segment_lengths=SEGMENT_LENGTHS) -> float:
    """x where the merge lane ends and the obstacle stands [m]."""
    return float(sum(segment_lengths[:3]))
