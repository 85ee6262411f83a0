"""Render one episode of the built-in rule-based driver to a GIF, headless."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from shieldopt.io import atomic_write_bytes


def render_episode(mode: str, seed: int, out: Path, max_steps: int = 300, fps: int = 5) -> dict:
    """Run the rule-based driver for one episode and write its frames to `out` as a GIF."""
    # highway-env disables its viewer under the "dummy" driver; SDL's "offscreen" one needs no screen.
    if os.environ.get("SDL_VIDEODRIVER") in (None, "", "dummy"):
        os.environ["SDL_VIDEODRIVER"] = "offscreen"
    import imageio.v3 as iio

    from shieldopt import make_env
    from shieldopt.drivers import rule_based

    env = make_env(mode, seed=seed, render_mode="rgb_array", max_steps=max_steps)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset()
    frames = [env.render()]
    info, done, steps = {}, False, 0
    while not done:
        obs, _, terminated, truncated, info = env.step(rule_based(env, rng, obs))
        frames.append(env.render())
        steps += 1
        done = terminated or truncated
    env.close()
    data = iio.imwrite("<bytes>", np.stack(frames), extension=".gif", duration=int(1000 / fps), loop=0)
    atomic_write_bytes(out, data)
    return {"steps": steps, "frames": len(frames), "crashed": info.get("crashed", False),
            "success": info.get("success", False), "out": str(out)}
