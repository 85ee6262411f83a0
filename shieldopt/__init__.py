"""shieldopt: an optimisation-based safety shield for RL drivers on a highway on-ramp."""

from __future__ import annotations

import gymnasium

from shieldopt.scenario import ACTIONS, MODES

__version__ = "0.1.0"
ENV_ID = "shieldopt/Merge-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="shieldopt.env:MergeEnv")


def make_env(mode: str = "easy", seed: int | None = None, render_mode: str | None = None,
             **config_overrides) -> gymnasium.Env:
    """The merging environment in traffic `mode` ("easy", "medium" or "hard").

    `seed` seeds the first `reset()`; `config_overrides` are validated keys of
    `shieldopt.config.SETTINGS`. An unknown mode or key raises ValueError.
    """
    env = gymnasium.make(ENV_ID, mode=mode, seed=seed, render_mode=render_mode, **config_overrides)
    if seed is not None:
        env.action_space.seed(seed)
    return env


__all__ = ["ACTIONS", "ENV_ID", "MODES", "make_env", "__version__"]
