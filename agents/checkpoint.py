"""Checkpoints: atomic writes, safe reads, and clear one-line errors on a missing, corrupt or foreign file.

Reading uses `torch.load(weights_only=True)`: the unpickler builds tensors,
plain containers, numbers, strings and bytes, plus the few numpy types in
`SAFE_NUMPY` that checkpoints written before this module stored (numpy arrays
of the replay buffer, numpy integers such as `Discrete.n`). Anything else, a
pickled callable above all, is refused before it can run. New checkpoints hold
only tensors and plain containers (`plain` converts), so they need no
allow-list at all.

Of `agents` this module imports only `agents.policies`, which imports no
trainer: train, evaluation and experiments depend on it, never the reverse.
"""

from __future__ import annotations

import io
import os
import pickle
import re
from pathlib import Path

import numpy as np
import torch

from shieldopt.io import atomic_write_bytes

from agents.policies import PolicyError, policy_from_payload

FORMAT = "shieldopt-agent-v1"


def _numpy_globals() -> list:
    """The numpy reconstructors that old checkpoints reference: arrays, dtypes and scalars, nothing callable."""
    core = getattr(np, "_core", None) or np.core
    multiarray = core.multiarray
    return [np.ndarray, np.dtype, multiarray._reconstruct, multiarray.scalar,
            *{type(np.dtype(t)) for t in ("f2", "f4", "f8", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "?")}]


SAFE_NUMPY = _numpy_globals()


class CheckpointError(ValueError):
    """A checkpoint that is missing, unreadable, unsafe or not one of ours."""


def plain(obj):
    """`obj` with numpy arrays turned into tensors and numpy scalars into Python numbers, recursively."""
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(plain(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


def save(path: str | os.PathLike, payload: dict) -> None:
    """Write `payload` with torch.save, atomically: a reader sees the old file or the new one."""
    buffer = io.BytesIO()
    torch.save(plain({"format": FORMAT, **payload}), buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load(path: str | os.PathLike) -> dict:
    """The payload of a checkpoint written by `save` (or by this project before), read without running code."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        with torch.serialization.safe_globals(SAFE_NUMPY):
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's message runs to several paragraphs; the one global it refused is what the user needs.
        refused = re.search(r"GLOBAL ([\w.]+)", str(exc))
        if refused:
            raise CheckpointError(f"refusing checkpoint {path}: it holds a pickled object that is not plain "
                                  f"data ({refused.group(1)}), and loading it could run code") from None
        raise CheckpointError(f"cannot read checkpoint {path}: {type(exc).__name__}") from None
    except Exception as exc:  # torch raises many types on a corrupt file
        raise CheckpointError(f"cannot read checkpoint {path}: {type(exc).__name__}") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a shieldopt agent checkpoint")
    return payload


def load_policy(path: str | os.PathLike):
    """A policy(env, rng, obs) -> action from a checkpoint: the trained actor's most likely action."""
    try:
        return policy_from_payload(load(path), str(path))
    except PolicyError as exc:
        raise CheckpointError(str(exc)) from None
