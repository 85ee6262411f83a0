"""The fast simulation path gives the stock path's episodes (shieldopt.fastsim).

Fast and stock envs run in lockstep from the same seed under the same actions,
and every vehicle is compared after every simulation step.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from highway_env import utils

import shieldopt
from shieldopt import fastsim, scenario
from shieldopt.road import build_network
from shieldopt.shield import Shield
from shieldopt.wrapper import ShieldWrapper

TOLERANCE = 1e-9  # [m, m/s, rad] the bound; on this machine the paths agree bit for bit


def _record_every_simulation_step(env) -> list:
    """Make the env's road append every vehicle's state to the returned list after each of its steps."""
    road, states = env.unwrapped.road, []
    step = road.step

    def recording_step(dt):
        step(dt)
        states.append([(*v.position.tolist(), float(v.speed), float(v.heading), v.crashed,
                        tuple(v.lane_index), tuple(v.target_lane_index)) for v in road.vehicles])

    road.step = recording_step
    return states


def _untimed(obj):
    if isinstance(obj, dict):
        return {k: _untimed(v) for k, v in obj.items() if not k.endswith("_ms")}
    if isinstance(obj, list):
        return [_untimed(v) for v in obj]
    return obj


def _policy(name: str, rng: np.random.Generator) -> int:
    return {"random": lambda: int(rng.integers(5)), "faster": lambda: 3,
            "lanes": lambda: int(rng.choice([0, 2, 1]))}[name]()


def run_lockstep(mode: str, seed: int, policy: str, episodes: int = 1, shield: str | None = None,
                 **config) -> dict:
    """Run fast and stock envs side by side; return the largest state difference and what the episodes held."""
    pair = [shieldopt.make_env(mode, seed=seed, fast_simulation=fast, **config) for fast in (True, False)]
    if shield is not None:
        pair = [ShieldWrapper(env, Shield(shield, 7)) for env in pair]
    rng = np.random.default_rng(seed)
    seen = {"worst": 0.0, "steps": 0, "ego_crash": False, "hdv_collision": False, "merge_queue": False}
    for _ in range(episodes):
        observations = [env.reset()[0] for env in pair]
        np.testing.assert_array_equal(*observations)
        recorded = [_record_every_simulation_step(env) for env in pair]
        done = False
        while not done:
            action = _policy(policy, rng)
            results = [env.step(action) for env in pair]
            fast, stock = recorded
            assert len(fast) == len(stock)
            for fast_step, stock_step in zip(fast, stock):
                assert len(fast_step) == len(stock_step)
                for f, s in zip(fast_step, stock_step):
                    diff = max(abs(a - b) for a, b in zip(f[:4], s[:4]))
                    seen["worst"] = max(seen["worst"], diff)
                    assert diff <= TOLERANCE, (mode, seed, seen["steps"], f, s)
                    assert f[4:] == s[4:], (mode, seed, seen["steps"], f, s)  # crash flag, lane, target lane
            fast.clear()
            stock.clear()
            (obs_f, reward_f, term_f, trunc_f, info_f), (obs_s, reward_s, term_s, trunc_s, info_s) = results
            np.testing.assert_array_equal(obs_f, obs_s)
            assert (reward_f, term_f, trunc_f) == (reward_s, term_s, trunc_s)
            assert info_f["hdv_collisions"] == info_s["hdv_collisions"]
            if shield is not None:  # the same certificate, less its timings
                assert _untimed(info_f["shield"]) == _untimed(info_s["shield"])
            road = pair[0].unwrapped.road
            seen["steps"] += 1
            seen["ego_crash"] |= info_f["crashed"]
            seen["hdv_collision"] |= info_f["hdv_collisions"] > 0
            seen["merge_queue"] |= sum(1 for v in road.vehicles[1:] if tuple(v.lane_index) == scenario.MERGE_LANE
                                       and v.speed < 1.0) >= 2
            done = term_f or trunc_f
    return seen


def test_the_fast_paths_functions_give_numpy_values_here():
    """The fast path's premise: its scalar functions return numpy's values on this machine (math's where
    they agree, numpy's where numpy's SIMD code differs), on other arguments than those it chose by."""
    x = np.random.default_rng(1).uniform(-40.0, 40.0, 20_000)
    small = np.random.default_rng(2).uniform(-1.0, 1.0, 20_000)
    for np_f, fast_f in ((np.sin, fastsim.sin), (np.cos, fastsim.cos), (np.tan, fastsim.tan),
                         (np.arctan, fastsim.atan)):
        assert all(np_f(v) == fast_f(float(v)) for v in np.concatenate([x, small])), np_f.__name__
        assert type(fast_f(0.5)) is float  # floats stay floats: numpy scalars would slow the step
    assert all(np.arcsin(v) == fastsim.asin(float(v)) for v in small)
    speeds = np.abs(x) / 20
    assert all(np.power(v, 4.0) == fastsim.power(float(v), 4.0) for v in speeds)  # IDM's (v / v0)^δ
    assert all(utils.wrap_to_pi(np.float64(v)) == fastsim.wrap_to_pi(float(v)) for v in x)
    pairs = x.reshape(-1, 2)
    assert all(np.sqrt(abs(v)) == math.sqrt(abs(float(v))) for v in x)
    assert all(np.linalg.norm(p) == math.sqrt(p[0] * p[0] + p[1] * p[1]) for p in pairs)
    assert all(np.dot(p, q) == p[0] * q[0] + p[1] * q[1] for p, q in zip(pairs[::2], pairs[1::2]))


def test_fast_lanes_give_stock_geometry():
    stock_net, _ = build_network(scenario.SEGMENT_LENGTHS, 30.0)
    fast_net, _ = build_network(scenario.SEGMENT_LENGTHS, 30.0, fast=True)
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-20, 500, 3000), rng.uniform(-4, 22, 3000)])
    headings = rng.uniform(-1, 1, 3000)
    indices = [(f, t, i) for f in stock_net.graph for t in stock_net.graph[f] for i in range(len(stock_net.graph[f][t]))]
    for index in indices:
        stock, fast = stock_net.get_lane(index), fast_net.get_lane(index)
        assert isinstance(fast, type(stock)) and type(fast) is not type(stock)
        for p, h in zip(points, headings):
            assert fast.local_coordinates(p) == stock.local_coordinates(p)
            s = stock.local_coordinates(p)[0]
            assert fast.heading_at(s) == stock.heading_at(s)
            assert fast.on_lane(p, margin=1) == stock.on_lane(p, margin=1)
            assert fast.is_reachable_from(p) == stock.is_reachable_from(p)
            assert fast.after_end(p) == stock.after_end(p)
            assert fast.distance_with_heading(p, h) == stock.distance_with_heading(p, h)
    for p, h in zip(points, headings):
        expected = stock_net.get_closest_lane_index(p, h)
        assert fast_net.get_closest_lane_index(p, h) == expected
        hint = indices[int(rng.integers(len(indices)))]  # a vehicle's current lane, close or not
        assert fast_net.get_closest_lane_index(p, h, hint=hint) == expected
    nan = np.array([np.nan, 1.0])
    assert fast_net.get_closest_lane_index(nan, 0.0) == stock_net.get_closest_lane_index(nan, 0.0)


def test_pair_filter_never_skips_what_highway_env_would_flag():
    """`_apart` may skip a pair only where highway-env's polygon test finds no intersection, present or coming."""
    base = shieldopt.make_env("easy", seed=0).unwrapped
    base.reset()
    a, b = base.road.vehicles[0], base.road.vehicles[1]
    rng = np.random.default_rng(2)
    dt, skipped, flagged = 1 / 15, 0, 0
    for _ in range(4000):
        a.position = np.array([100.0, 4.0])
        b.position = a.position + rng.uniform([-9, -6], [9, 6])
        a.heading, b.heading = rng.uniform(-0.6, 0.6, 2)
        a.speed, b.speed = rng.uniform(0, 30, 2)
        intersecting, will_intersect, _ = utils.are_polygons_intersecting(
            a.polygon(), b.polygon(), a.velocity * dt, b.velocity * dt)
        apart = fastsim._apart(fastsim._swept_box(a, dt), fastsim._swept_box(b, dt))
        skipped += apart
        flagged += intersecting or will_intersect
        assert not (apart and (intersecting or will_intersect))
    assert skipped > 1000 and flagged > 500  # the filter works, and the test met real contacts


@pytest.mark.parametrize("mode", sorted(scenario.MODES))
def test_fast_and_stock_episodes_are_identical(mode):
    seen = run_lockstep(mode, seed=11, policy="random")
    assert seen["steps"] > 0 and seen["worst"] <= TOLERANCE


def test_fast_path_renders_the_same_frames():
    pair = [shieldopt.make_env("hard", seed=1, render_mode="rgb_array", fast_simulation=fast) for fast in (True, False)]
    for env in pair:
        env.reset()
    for _ in range(5):
        for env in pair:
            env.step(3)
    np.testing.assert_array_equal(*(env.render() for env in pair))


def test_fast_and_stock_episodes_are_identical_with_family_drivers():
    assert run_lockstep("hard", seed=12, policy="lanes", drivers="family")["steps"] > 0


@pytest.mark.slow
@pytest.mark.parametrize("mode", sorted(scenario.MODES))
def test_fast_and_stock_episodes_are_identical_over_many_seeds(mode):
    """Over 3 policies x 6 seeds per mode, with ego crashes and the merge-lane queue among them."""
    seen_any = {"ego_crash": False, "merge_queue": False}
    for policy in ("random", "faster", "lanes"):
        for seed in range(100, 106):
            seen = run_lockstep(mode, seed, policy)
            for key in seen_any:
                seen_any[key] |= seen[key]
    assert seen_any["ego_crash"] and seen_any["merge_queue"], seen_any


@pytest.mark.slow
@pytest.mark.parametrize(("mode", "seed"), [("hard", 8), ("medium", 75)])
def test_fast_and_stock_episodes_are_identical_through_an_hdv_collision(mode, seed):
    """Seeds found by a search of random-policy episodes for an HDV-HDV collision."""
    assert run_lockstep(mode, seed, "random")["hdv_collision"]


@pytest.mark.slow
@pytest.mark.parametrize("shield", ["heuristic", "optimisation"])
def test_fast_and_stock_episodes_are_identical_under_the_shields(shield):
    for mode in ("easy", "hard"):
        seen = run_lockstep(mode, seed=21, policy="random", shield=shield)
        assert seen["steps"] > 0
