"""Checkpoints: atomic writes, clear errors on a missing or corrupt file, and policies for verify."""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
import torch

from shieldopt.io import atomic_write_bytes

FORMAT = "shieldopt-agent-v1"


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable or not one of ours."""


def save(path: str | os.PathLike, payload: dict) -> None:
    """Write `payload` with torch.save, atomically: a reader sees the old file or the new one."""
    buffer = io.BytesIO()
    torch.save({"format": FORMAT, **payload}, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load(path: str | os.PathLike) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types on a corrupt file
        raise CheckpointError(f"cannot read checkpoint {path}: {type(exc).__name__}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a shieldopt agent checkpoint")
    return payload


def load_policy(path: str | os.PathLike):
    """A policy(env, rng, obs) -> action from a checkpoint: the trained actor's most likely action."""
    from agents.sacd import SACD, SACDConfig

    payload = load(path)
    if payload.get("algo") in ("ppo", "a2c"):
        from agents.train import sb3_class

        try:
            model = sb3_class(payload["algo"]).load(io.BytesIO(payload["sb3_zip"]), device="cpu")
        except Exception as exc:  # SB3 raises many types on bad archives
            raise CheckpointError(f"{path}: cannot restore the {payload['algo']} model ({type(exc).__name__})") from None
        return lambda env, rng, obs: int(model.predict(obs, deterministic=True)[0])
    if payload.get("algo") == "acktr":
        from agents.acktr import ACKTR, ACKTRConfig

        model = ACKTR(payload["obs_dim"], payload["n_actions"], ACKTRConfig(**payload["config"]["acktr"]))
    elif payload.get("algo") == "sacd":
        model = SACD(payload["obs_dim"], payload["n_actions"], SACDConfig(**payload["config"]["sacd"]))
    else:
        raise CheckpointError(f"{path}: policies of algo {payload.get('algo')!r} are not supported")
    try:
        model.load_state_dict(payload["model"])
    except (RuntimeError, KeyError) as exc:
        raise CheckpointError(f"{path}: the weights do not fit the network ({type(exc).__name__})") from None
    model.eval()

    def policy(env, rng, obs) -> int:
        return model.act(np.asarray(obs, np.float32).reshape(-1), rng, deterministic=True)

    return policy
