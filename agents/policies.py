"""Policies from checkpoint payloads: the networks each algorithm saves, rebuilt for acting.

Shared by `agents.checkpoint.load_policy` (files), the evaluation worker
(payloads sent over a pipe) and the trainers (`sb3_class`). It imports no
checkpoint or training code, so that none of them forms an import cycle.
"""

from __future__ import annotations

import io
from typing import Callable

import numpy as np

SB3_ALGOS = ("ppo", "a2c")
Policy = Callable[[object, np.random.Generator, np.ndarray], int]


class PolicyError(ValueError):
    """A payload whose algorithm or weights cannot be turned into a policy."""


def sb3_class(algo: str):
    """The Stable-Baselines3 class that trains `algo` ("ppo" or "a2c")."""
    import stable_baselines3

    return {"ppo": stable_baselines3.PPO, "a2c": stable_baselines3.A2C}[algo]


def policy_from_payload(payload: dict, where: str = "checkpoint") -> Policy:
    """A greedy policy(env, rng, obs) -> action from a model payload (what model.pt holds)."""
    algo = payload.get("algo")
    if algo in SB3_ALGOS:
        try:
            model = sb3_class(algo).load(io.BytesIO(payload["sb3_zip"]), device="cpu")
        except Exception as exc:  # SB3 raises many types on bad archives
            raise PolicyError(f"{where}: cannot restore the {algo} model ({type(exc).__name__})") from None
        return lambda env, rng, obs: int(model.predict(obs, deterministic=True)[0])
    if algo == "acktr":
        from agents.acktr import ACKTR, ACKTRConfig

        model = ACKTR(payload["obs_dim"], payload["n_actions"], ACKTRConfig(**payload["config"]["acktr"]))
    elif algo == "sacd":
        from agents.sacd import SACD, SACDConfig

        model = SACD(payload["obs_dim"], payload["n_actions"], SACDConfig.from_dict(payload["config"]["sacd"]))
    else:
        raise PolicyError(f"{where}: policies of algo {algo!r} are not supported")
    try:
        model.load_state_dict(payload["model"])
    except (RuntimeError, KeyError) as exc:
        raise PolicyError(f"{where}: the weights do not fit the network ({type(exc).__name__})") from None
    model.eval()

    def policy(env, rng, obs) -> int:
        return model.act(np.asarray(obs, np.float32).reshape(-1), rng, deterministic=True)

    return policy
