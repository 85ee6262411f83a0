"""shieldopt: an optimisation-based safety shield for RL drivers on a highway on-ramp.

    import shieldopt

    env = shieldopt.ShieldWrapper(shieldopt.make_env("hard", seed=0), shieldopt.Shield("optimisation"))

`Shield`, `ShieldSettings`, `ShieldWrapper`, `ACTIONS` and `MODES` are imported on first
use (module `__getattr__`): the shield pulls in CasADi, OSQP and highway-env, and a
program that only wants the registered env id should not pay for them at import.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

import gymnasium

if TYPE_CHECKING:
    from shieldopt.scenario import ACTIONS, MODES
    from shieldopt.shield import Shield, ShieldSettings
    from shieldopt.wrapper import ShieldWrapper

__version__ = "0.1.0"
ENV_ID = "shieldopt/Merge-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="shieldopt.env:MergeEnv")

# Public name -> the module that defines it, imported when the name is first looked up.
_LAZY = {
    "Shield": "shieldopt.shield",
    "ShieldSettings": "shieldopt.shield",
    "ShieldWrapper": "shieldopt.wrapper",
    "ACTIONS": "shieldopt.scenario",
    "MODES": "shieldopt.scenario",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'shieldopt' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_LAZY})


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


__all__ = ["ACTIONS", "ENV_ID", "MODES", "Shield", "ShieldSettings", "ShieldWrapper", "make_env", "__version__"]
