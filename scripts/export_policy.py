"""Export a SAC-Discrete training checkpoint's actor as plain weights for `shieldopt.policy`.

    python scripts/export_policy.py [--checkpoint PATH] [--out shieldopt/data/safe_sacd.npz] [--check N]

The default checkpoint is the `source` that `shieldopt/data/safe_sacd.json` names (the run
`scripts/ship_default_policy.py` picked). Needs torch (the agents extra); the exported
file does not. Before it writes, it checks that the numpy policy chooses the torch
actor's deterministic action on N observations (states of random-policy episodes in
every mode, and uniform draws in [-1, 1]); any difference is an error. On success it
records the file's sha256 and the source in the `.json` beside it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "shieldopt" / "data"


def observations(n: int, seed: int = 0) -> np.ndarray:
    """(n, 25) observations: half from random-policy episodes in each mode, half uniform in [-1, 1]."""
    import shieldopt

    rng = np.random.default_rng(seed)
    rows: list[np.ndarray] = []
    per_mode = n // 2 // 3 + 1
    for m, mode in enumerate(("easy", "medium", "hard")):
        env = shieldopt.make_env(mode, seed=seed + m)
        obs, _ = env.reset()
        taken = 0
        while taken < per_mode:
            rows.append(np.asarray(obs, np.float32).reshape(-1))
            taken += 1
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                obs, _ = env.reset()
        env.close()
    env_obs = np.stack(rows)[: n // 2]
    uniform = rng.uniform(-1, 1, size=(n - len(env_obs), env_obs.shape[1])).astype(np.float32)
    return np.concatenate([env_obs, uniform])


def torch_actions(payload: dict, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The agents code's own deterministic actions (`SACD.act`)."""
    from agents.sacd import SACD, SACDConfig

    model = SACD(payload["obs_dim"], payload["n_actions"], SACDConfig(**payload["config"]["sacd"]))
    model.load_state_dict(payload["model"])
    model.eval()
    return np.array([model.act(o, rng, deterministic=True) for o in obs])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, default=None,
                   help="a sacd model.pt or checkpoint.pt (default: the source named in safe_sacd.json)")
    p.add_argument("--out", type=Path, default=DATA / "safe_sacd.npz")
    p.add_argument("--check", type=int, default=20_000, help="observations to compare the two policies on")
    args = p.parse_args(argv)

    from agents.checkpoint import load  # torch is needed to read the checkpoint, not the export

    from shieldopt.policy import MLPPolicy, actor_layers

    meta_path = args.out.with_suffix(".json")
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    source = args.checkpoint or (ROOT / meta["source"] if "source" in meta else None)
    if source is None:
        print("export_policy: error: no --checkpoint given and no source in " + str(meta_path), file=sys.stderr)
        return 2
    payload = load(source)
    if payload.get("algo") != "sacd":
        print(f"export_policy: error: {source} is a {payload.get('algo')!r} checkpoint; only sacd actors export",
              file=sys.stderr)
        return 2
    policy = MLPPolicy(actor_layers(payload["model"]))

    obs = observations(args.check)
    expected = torch_actions(payload, obs, np.random.default_rng(0))
    got = np.array([policy.act(o) for o in obs])
    differ = int((expected != got).sum())
    if differ:
        print(f"export_policy: error: the numpy policy differs from the torch actor on {differ} of {len(obs)} "
              "observations", file=sys.stderr)
        return 1

    policy.save(args.out)
    digest = hashlib.sha256(args.out.read_bytes()).hexdigest()
    source_digest = hashlib.sha256(Path(source).read_bytes()).hexdigest()
    rel = Path(source).resolve()
    rel = rel.relative_to(ROOT) if rel.is_relative_to(ROOT) else rel
    meta["weights"] = {"file": args.out.name, "format": "shieldopt-mlp-v1", "sha256": digest,
                       "exported_from": str(rel), "exported_from_sha256": source_digest,
                       "checked_observations": len(obs), "command": "python scripts/export_policy.py"}
    from shieldopt.io import atomic_write_json

    atomic_write_json(meta_path, meta)
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes) from {rel}: "
          f"the same action as the torch actor on all {len(obs)} observations")
    return 0


if __name__ == "__main__":
    sys.exit(main())
