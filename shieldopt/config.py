"""Validated configuration of the merging environment.

highway-env keeps its config in a plain dict and silently ignores misspelt
keys. Here every key has a default, a one-line description with its unit and
a check; an unknown key or a bad value raises a ValueError that names it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

from shieldopt import scenario


@dataclass(frozen=True)
class Setting:
    default: Any
    help: str
    check: Callable[[Any], bool]
    expects: str


def _number(lo=-math.inf, hi=math.inf, strict_lo=False) -> Callable[[Any], bool]:
    def check(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return False
        return (v > lo if strict_lo else v >= lo) and v <= hi
    return check


def _integer(lo: int) -> Callable[[Any], bool]:
    return lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= lo


def _is_bool(v) -> bool:
    return isinstance(v, bool)


def _range_pair(v) -> bool:
    return (isinstance(v, (list, tuple)) and len(v) == 2 and all(_number()(x) for x in v)
            and v[0] <= v[1])


def _lengths(v) -> bool:
    return (isinstance(v, (list, tuple)) and len(v) == 4
            and all(_number(0, strict_lo=True)(x) for x in v))


def _speeds(v) -> bool:
    return (isinstance(v, (list, tuple)) and len(v) >= 2 and all(_number(0)(x) for x in v)
            and all(a < b for a, b in zip(v, v[1:])))


def _weights(v) -> bool:
    return (isinstance(v, dict) and set(v) == set(REWARD_TERMS)
            and all(_number(0)(x) for x in v.values()))


def _hdv_count(v) -> bool:
    return v is None or _integer(0)(v)


def _features_range(v) -> bool:
    return (isinstance(v, dict) and set(v) <= {"x", "y", "vx", "vy"}
            and all(_range_pair(r) and r[0] < r[1] for r in v.values()))


REWARD_TERMS = ("collision", "speed", "merge", "headway", "lane_change")

SETTINGS: dict[str, Setting] = {
    "mode": Setting("easy", "traffic mode, which sets the HDV count range", lambda v: v in scenario.MODES,
                    f"one of {sorted(scenario.MODES)}"),
    "hdv_count": Setting(None, "fixed number of HDVs; None draws it from the mode's range", _hdv_count,
                         "None or an integer >= 0"),
    "segment_lengths": Setting(list(scenario.SEGMENT_LENGTHS),
                               "road segments before/converging/merge/after [m]", _lengths,
                               "four positive lengths"),
    "speed_limit": Setting(30.0, "speed limit of every lane, which caps the IDM target speed [m/s]",
                           _number(0, strict_lo=True), "a positive number"),
    "initial_speed_range": Setting([25.0, 27.0], "uniform range of every vehicle's initial speed [m/s]",
                                   _range_pair, "[low, high]"),
    "spawn_spacing": Setting(40.0, "distance between spawn slots along a lane [m]",
                             _number(10, 100), "a number in [10, 100]"),
    "spawn_noise": Setting(1.5, "uniform offset of each spawn position, +/- [m]", _number(0, 10),
                           "a number in [0, 10]"),
    "target_speeds": Setting(list(scenario.TARGET_SPEEDS), "the ego's discrete target speeds [m/s]",
                             _speeds, "an increasing list of speeds"),
    "reward_weights": Setting({"collision": 200.0, "speed": 1.0, "merge": 4.0, "headway": 4.0,
                               "lane_change": 1.0}, "weights w_c, w_s, w_m, w_h, w_l of Eq. (3)",
                              _weights, f"a dict with keys {list(REWARD_TERMS)}"),
    "reward_speed_range": Setting([10.0, 30.0], "v_min, v_max of the speed term [m/s]",
                                  lambda v: _range_pair(v) and v[0] < v[1], "[v_min, v_max]"),
    "headway_time": Setting(1.2, "time-headway threshold t_h of the headway term [s]",
                            _number(0, strict_lo=True), "a positive number"),
    "headway_cap": Setting(60.0, "cap on the headway distance d_head [m]", _number(0, strict_lo=True),
                           "a positive number"),
    "success_distance": Setting(60.0, "distance past the merge-lane end that counts as success [m]",
                                _number(0), "a number >= 0"),
    "finish_ttc": Setting(1.5, "success waits while any overlapping vehicle is this close in time [s]",
                          _number(0), "a number >= 0"),
    "max_steps": Setting(1000, "policy steps before truncation", _integer(1), "an integer >= 1"),
    "simulation_frequency": Setting(15, "simulation rate [Hz]", _integer(1), "an integer >= 1"),
    "policy_frequency": Setting(5, "policy rate [Hz]; must divide the simulation rate", _integer(1),
                                "an integer >= 1"),
    "observation_vehicles": Setting(5, "rows of the observation, the ego included", _integer(1),
                                    "an integer >= 1"),
    "perception_distance": Setting(150.0, "range within which neighbours are observed [m]",
                                   _number(0, strict_lo=True), "a positive number"),
    "features_range": Setting({"x": [-200.0, 200.0], "y": [-12.0, 12.0], "vx": [-80.0, 80.0],
                               "vy": [-80.0, 80.0]},
                              "normalisation ranges of the observation features", _features_range,
                              "a dict of [min, max] for x, y, vx, vy"),
    "fast_observation": Setting(True, "use the pandas-free observation (same values)", _is_bool,
                                "true or false"),
    "drivers": Setting("nominal", "HDV parameters: highway-env's defaults, or drawn per vehicle from "
                       "shieldopt.traffic.DRIVER_FAMILY at spawn (family-clear: the same drivers, whose MOBIL "
                       "never changes onto a lane beside a car it would overlap; family-safe: those drivers, who also enter "
                       "a lane only where braking can stop every car in time)", lambda v: v in scenario.DRIVER_KINDS,
                       f"one of {list(scenario.DRIVER_KINDS)}"),
    "fast_simulation": Setting(True, "simulate with shieldopt.fastsim's float physics (the same episodes)",
                               _is_bool, "true or false"),
    "connected_leaders": Setting(True, "IDM sees leaders on the connected lane segment", _is_bool,
                                 "true or false"),
    "retry_stopped_merge": Setting(True, "a ramp HDV stopped at the merge-lane end retries MOBIL, and "
                                   "keeps a 1 m bumper gap ahead while it merges off the merge lane",
                                   _is_bool, "true or false"),
    # Rendering, passed through to highway-env's viewer.
    "screen_width": Setting(900, "render width [px]", _integer(16), "an integer >= 16"),
    "screen_height": Setting(180, "render height [px]", _integer(16), "an integer >= 16"),
    "scaling": Setting(4.0, "render scale [px/m]", _number(0, strict_lo=True), "a positive number"),
    "centering_position": Setting([0.3, 0.5], "ego position on screen, as a fraction", _range_pair,
                                  "[x, y]"),
    "show_trajectories": Setting(False, "draw vehicle trails when rendering", _is_bool, "true or false"),
}


def validate(overrides: dict) -> dict:
    """Return a copy of `overrides`, raising ValueError on an unknown key or a bad value."""
    unknown = sorted(set(overrides) - set(SETTINGS))
    if unknown:
        raise ValueError(f"unknown config key(s) {unknown}; known keys: {sorted(SETTINGS)}")
    for key, value in overrides.items():
        setting = SETTINGS[key]
        if not setting.check(value):
            raise ValueError(f"bad value for config key {key!r}: {value!r} (expected {setting.expects})")
    return dict(overrides)


def defaults() -> dict:
    return {key: _copy(s.default) for key, s in SETTINGS.items()}


def _copy(v):
    if isinstance(v, dict):
        return {k: _copy(x) for k, x in v.items()}
    if isinstance(v, list):
        return list(v)
    return v
