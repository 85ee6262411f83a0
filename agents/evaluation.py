"""Test metrics under the SPEC §1 protocol: a fixed, recorded list of seeds and a Wilson interval on every rate."""

from __future__ import annotations

import numpy as np

from shieldopt.stats import wilson_interval

from agents import checkpoint

TEST_SEED_BASE = 20_000_000  # test episode i uses seed TEST_SEED_BASE + i; training and evaluation seeds lie below


def run_episodes(act, env, seeds) -> list[dict]:
    """One record per episode of `act(obs) -> action` on `env`, reset with each of `seeds`."""
    per_episode = []
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        done, ret, speeds, interventions = False, 0.0, [], 0
        while not done:
            obs, reward, terminated, truncated, info = env.step(act(obs))
            ret += float(reward)
            speeds.append(float(info["speed"]))
            interventions += int(info.get("shield", {}).get("intervened", False))
            done = terminated or truncated
        per_episode.append({"seed": seed, "return": ret, "length": len(speeds),
                            "avg_speed": float(np.mean(speeds)), "speed_sum": float(np.sum(speeds)),
                            "crashed": bool(info["crashed"]), "success": bool(info["success"]),
                            "interventions": interventions})
    return per_episode


def test_policy(model_path, make_env, episodes: int, seed_base: int = TEST_SEED_BASE) -> dict:
    """Run the checkpoint's greedy policy for `episodes` episodes of `make_env()` and summarise them."""
    policy = checkpoint.load_policy(model_path)
    env = make_env()
    rng = np.random.default_rng(0)
    per_episode = run_episodes(lambda obs: policy(env, rng, obs), env, range(seed_base, seed_base + episodes))
    env.close()
    return summarise(per_episode)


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
