"""A trained actor as plain weights, evaluated in numpy: the shipped agent needs no torch.

The shipped Safe SACD agent (`shieldopt/data/safe_sacd.npz`) is the actor of a
SAC-Discrete checkpoint written by `agents.train` (`scripts/export_policy.py` converts
one): a multilayer perceptron with ReLU between its linear layers, whose deterministic
action is the most probable one, the argmax of its logits (softmax is monotonic).

The file is an `.npz` of arrays only, read with `allow_pickle=False`: unlike a torch
checkpoint, loading one cannot run code.
"""

from __future__ import annotations

import io
import os
import zipfile
from pathlib import Path

import numpy as np

from shieldopt.io import atomic_write_bytes

FORMAT = "shieldopt-mlp-v1"


class PolicyError(ValueError):
    """A weights file that is missing, unreadable or not one of ours."""


class MLPPolicy:
    """policy(env, rng, obs) -> action: the argmax of an MLP's logits on the flattened observation.

    `layers` are (weight (out, in), bias (out,)) pairs, in torch's `nn.Linear` layout,
    with ReLU between them. The forward pass runs in float64: the action matches the
    float32 torch actor's except where two logits tie to within float32 rounding.
    """

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
        if not layers:
            raise PolicyError("a policy needs at least one layer")
        self.layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in layers]
        for i, (w, b) in enumerate(self.layers):
            if w.ndim != 2 or b.shape != (w.shape[0],):
                raise PolicyError(f"layer {i}: weight {w.shape} and bias {b.shape} do not fit")
            if i and w.shape[1] != self.layers[i - 1][0].shape[0]:
                raise PolicyError(f"layer {i} takes {w.shape[1]} inputs, layer {i - 1} gives {self.layers[i - 1][0].shape[0]}")
            if not (np.isfinite(w).all() and np.isfinite(b).all()):
                raise PolicyError(f"layer {i} has NaN or infinite weights")
        self.obs_dim = self.layers[0][0].shape[1]
        self.n_actions = self.layers[-1][0].shape[0]

    @classmethod
    def load(cls, path: str | os.PathLike) -> "MLPPolicy":
        """Read an `.npz` written by `save`; a missing or malformed file raises PolicyError."""
        path = Path(path)
        if not path.is_file():
            raise PolicyError(f"policy weights not found: {path}")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise PolicyError(f"cannot read policy weights {path}: {type(exc).__name__}") from None
        if str(arrays.get("format", "")) != FORMAT:
            raise PolicyError(f"{path} is not a {FORMAT} weights file")
        n = int(arrays.get("n_layers", 0))
        try:
            layers = [(arrays[f"w{i}"], arrays[f"b{i}"]) for i in range(n)]
        except KeyError as exc:
            raise PolicyError(f"{path}: missing array {exc.args[0]}") from None
        try:
            return cls(layers)
        except PolicyError as exc:
            raise PolicyError(f"{path}: {exc}") from None

    def save(self, path: str | os.PathLike) -> None:
        """Write the layers as float32 arrays (the training precision), atomically.

        An `.npz` as `np.savez` writes it, but with fixed zip timestamps: the same weights give
        the same bytes, so re-exporting a policy leaves a checkout clean.
        """
        arrays: dict[str, np.ndarray] = {"format": np.array(FORMAT), "n_layers": np.array(len(self.layers))}
        for i, (w, b) in enumerate(self.layers):
            arrays[f"w{i}"], arrays[f"b{i}"] = w.astype(np.float32), b.astype(np.float32)
        buffer = io.BytesIO()
        with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
            for name, array in arrays.items():
                with archive.open(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)), "w") as f:
                    np.lib.format.write_array(f, array, allow_pickle=False)
        atomic_write_bytes(path, buffer.getvalue())

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """(batch, n_actions) logits of (batch, obs_dim) observations, or (n_actions,) of one."""
        x = np.asarray(obs, np.float64)
        single = x.ndim == 1 or (x.ndim == 2 and x.size == self.obs_dim)
        x = x.reshape(1 if single else x.shape[0], -1)
        if x.shape[1] != self.obs_dim:
            raise ValueError(f"the policy takes {self.obs_dim} observation entries, got {x.shape[1]}")
        for i, (w, b) in enumerate(self.layers):
            x = x @ w.T + b
            if i < len(self.layers) - 1:
                np.maximum(x, 0.0, out=x)
        return x[0] if single else x

    def probabilities(self, obs: np.ndarray) -> np.ndarray:
        """(n_actions,) softmax of one observation's logits: the stochastic policy a training worker samples."""
        z = self.logits(np.asarray(obs, np.float64).reshape(-1))
        p = np.exp(z - z.max())
        return p / p.sum()

    def sample(self, obs: np.ndarray, rng: np.random.Generator) -> int:
        """An action drawn from `probabilities(obs)`."""
        p = self.probabilities(obs)
        return int(rng.choice(len(p), p=p))

    def act(self, obs: np.ndarray) -> int:
        """The most probable action; a NaN or infinite observation raises ValueError."""
        x = np.asarray(obs, np.float64)
        if not np.isfinite(x).all():
            raise ValueError("the observation has NaN or infinite entries")
        return int(np.argmax(self.logits(x.reshape(-1))))

    def __call__(self, env, rng: np.random.Generator, obs: np.ndarray) -> int:
        return self.act(obs)


def actor_layers(state_dict, prefix: str = "actor.") -> list[tuple[np.ndarray, np.ndarray]]:
    """The (weight, bias) pairs of an `nn.Sequential` under `prefix`, in layer order.

    Takes torch tensors or arrays (anything `np.asarray` reads), so it needs no torch itself.
    """
    index = sorted({int(k[len(prefix):].split(".")[0]) for k in state_dict
                    if k.startswith(prefix) and k.endswith(".weight")})
    if not index:
        raise PolicyError(f"no {prefix}*.weight entries in the state dict")
    return [(np.asarray(state_dict[f"{prefix}{i}.weight"], np.float32),
             np.asarray(state_dict[f"{prefix}{i}.bias"], np.float32)) for i in index]
