"""Test metrics under the SPEC §1 protocol: a fixed, recorded seed stream and a Wilson interval on every rate."""

from __future__ import annotations

import multiprocessing

import numpy as np

from shieldopt import seeds as seed_streams
from shieldopt.stats import wilson_interval

from agents import checkpoint
from agents.workers import run_episodes

# Base seeds of the evaluation and test streams (shieldopt.seeds, purposes "eval" and "test"): the same
# for every run and method, so that their curves and test metrics are measured on the same episodes.
EVAL_SEED = 0
TEST_SEED = 0

__all__ = ["EVAL_SEED", "TEST_SEED", "run_episodes", "evaluate_stream", "summarise", "test_policy"]


def test_policy(model_path, make_env, episodes: int, mode: str, seed: int = TEST_SEED, workers: int = 1) -> dict:
    """Run the checkpoint's greedy policy for `episodes` test episodes of `make_env()` (traffic `mode`)."""
    return evaluate_stream(checkpoint.load_policy(model_path), make_env, "test", mode, episodes, seed, workers)


def evaluate_stream(policy, make_env, purpose: str, mode: str, episodes: int, seed: int, workers: int = 1) -> dict:
    """Summary of `policy(env, rng, obs)` on the first `episodes` episodes of the (purpose, mode, seed) stream.

    With `workers` > 1 the episodes are shared out, in contiguous blocks, to that many forked
    processes, each with its own env. Every episode starts from its own seed, so the records are
    the ones one process makes, for a policy that does not draw on `rng` (greedy actors and the
    rule-based drivers do not; `random` does, and is evaluated in one process).
    """
    seeds = seed_streams.episode_seeds(purpose, mode, seed, episodes)
    if workers > 1 and len(seeds) > 1:
        per_episode = _in_processes(policy, make_env, seeds, workers)
    else:
        per_episode = _episodes(policy, make_env, seeds)
    return {**summarise(per_episode), "seed_stream": seed_streams.describe(purpose, mode, seed)}


def _episodes(policy, make_env, seeds) -> list[dict]:
    env = make_env()
    rng = np.random.default_rng(0)
    try:
        return run_episodes(lambda obs: policy(env, rng, obs), env, seeds)
    finally:
        env.close()


_FORKED_JOB = None  # (policy, make_env) for forked workers: inherited, so neither needs to pickle


def _forked_block(seeds) -> list[dict]:
    return _episodes(*_FORKED_JOB, seeds)


def _in_processes(policy, make_env, seeds, workers: int) -> list[dict]:
    global _FORKED_JOB
    blocks = [list(b) for b in np.array_split(np.asarray(seeds, dtype=np.int64), min(workers, len(seeds)))]
    _FORKED_JOB = (policy, make_env)
    try:
        with multiprocessing.get_context("fork").Pool(len(blocks)) as pool:
            return [record for block in pool.map(_forked_block, blocks) for record in block]
    finally:
        _FORKED_JOB = None


def summarise(per_episode: list[dict]) -> dict:
    n = len(per_episode)
    crashes = sum(e["crashed"] for e in per_episode)
    successes = sum(e["success"] for e in per_episode)
    steps = sum(e["length"] for e in per_episode)
    interventions = sum(e["interventions"] for e in per_episode)
    returns = np.array([e["return"] for e in per_episode])
    speeds = np.array([e["avg_speed"] for e in per_episode])
    return {
        "episodes": n, "seeds": [per_episode[0]["seed"], per_episode[-1]["seed"]] if n else [],
        "collisions": crashes, "collision_rate": crashes / n, "collision_ci95": list(wilson_interval(crashes, n)),
        # Average speed over all steps of all test episodes (the paper's metric); sd across episodes.
        "avg_speed": sum(e["speed_sum"] for e in per_episode) / steps, "speed_sd": float(speeds.std(ddof=1)) if n > 1 else 0.0,
        "return": float(returns.mean()), "return_sd": float(returns.std(ddof=1)) if n > 1 else 0.0,
        "successes": successes, "success_rate": successes / n, "success_ci95": list(wilson_interval(successes, n)),
        "mean_length": steps / n, "decisions": steps, "interventions": interventions,
        "intervention_rate": interventions / steps, "per_episode": per_episode,
    }
