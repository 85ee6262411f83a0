"""The shipped agent as plain weights: numpy's actions are the torch actor's, and loading is safe."""

import json
from pathlib import Path

import numpy as np
import pytest

import shieldopt
from shieldopt.policy import FORMAT, MLPPolicy, PolicyError, actor_layers
from shieldopt.verify import SHIPPED_POLICIES

ROOT = Path(__file__).resolve().parents[1]
WEIGHTS = SHIPPED_POLICIES["safe-sacd"]


@pytest.fixture(scope="module")
def shipped() -> MLPPolicy:
    return MLPPolicy.load(WEIGHTS)


def observations(n_env: int = 300, n_uniform: int = 5000) -> np.ndarray:
    """States of random-policy episodes in every mode, and uniform draws in [-1, 1]."""
    rng = np.random.default_rng(1)
    rows = [np.zeros((0, 25), np.float32)]
    for mode in ("easy", "medium", "hard") if n_env else ():
        env = shieldopt.make_env(mode, seed=11)
        obs, _ = env.reset()
        for _ in range(n_env // 3):
            rows.append(np.asarray(obs, np.float32).reshape(-1))
            obs, _, terminated, truncated, _ = env.step(int(rng.integers(5)))
            if terminated or truncated:
                obs, _ = env.reset()
        env.close()
    uniform = rng.uniform(-1, 1, size=(n_uniform, 25)).astype(np.float32)
    return np.concatenate([np.vstack(rows), uniform])


def test_the_shipped_weights_load_without_torch(shipped):
    assert (shipped.obs_dim, shipped.n_actions) == (25, 5)
    assert [w.shape for w, _ in shipped.layers] == [(256, 25), (256, 256), (5, 256)]
    meta = json.loads(WEIGHTS.with_suffix(".json").read_text())
    assert meta["weights"]["file"] == WEIGHTS.name and meta["weights"]["format"] == FORMAT


@pytest.mark.parametrize("n_env, n_uniform", [(0, 500), pytest.param(300, 5000, marks=pytest.mark.slow)])
def test_numpy_actions_equal_the_torch_actors(shipped, n_env, n_uniform):
    torch = pytest.importorskip("torch")
    sacd = pytest.importorskip("agents.sacd")
    model = sacd.SACD(25, 5, sacd.SACDConfig())
    state = {f"{2 * i}.{k}": torch.from_numpy(np.asarray(a, np.float32))
             for i, (w, b) in enumerate(shipped.layers) for k, a in (("weight", w), ("bias", b))}
    model.actor.load_state_dict(state)
    model.eval()
    obs = observations(n_env, n_uniform)
    rng = np.random.default_rng(0)
    expected = np.array([model.act(o, rng, deterministic=True) for o in obs])
    got = np.array([shipped.act(o) for o in obs])
    assert len(obs) == n_env + n_uniform
    assert (got == expected).all(), f"{int((got != expected).sum())} of {len(obs)} actions differ"
    assert len(set(got.tolist())) > 1  # the states are varied enough to call for different actions


def test_the_weights_are_the_source_checkpoints_actor(shipped):
    pytest.importorskip("torch")
    checkpoint = pytest.importorskip("agents.checkpoint")
    meta = json.loads(WEIGHTS.with_suffix(".json").read_text())["weights"]
    source = ROOT / meta["exported_from"]
    if not source.exists():
        pytest.skip(f"the source checkpoint {source} is not in this checkout")
    layers = actor_layers(checkpoint.load(source)["model"])
    assert len(layers) == len(shipped.layers)
    for (w, b), (w2, b2) in zip(layers, shipped.layers):
        assert np.array_equal(w.astype(np.float64), w2) and np.array_equal(b.astype(np.float64), b2)


def test_save_and_load_round_trip(tmp_path, shipped):
    path = tmp_path / "p.npz"
    shipped.save(path)
    shipped.save(tmp_path / "q.npz")
    assert path.read_bytes() == (tmp_path / "q.npz").read_bytes()  # re-exporting leaves a checkout clean
    with np.load(path, allow_pickle=False) as plain:  # an ordinary .npz
        assert str(plain["format"]) == FORMAT
    again = MLPPolicy.load(path)
    obs = np.random.default_rng(2).uniform(-1, 1, size=(200, 25))
    assert np.array_equal(again.logits(obs), shipped.logits(obs))
    assert shipped.logits(obs).shape == (200, 5) and shipped.logits(obs[0]).shape == (5,)


def test_a_nan_observation_raises(shipped):
    obs = np.zeros(25)
    obs[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        shipped.act(obs)


def _write(path, **arrays):
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize("case, fragment", [
    ("missing", "not found"),
    ("garbage", "cannot read"),
    ("pickled", "cannot read"),
    ("no_format", "not a shieldopt-mlp-v1"),
    ("missing_array", "missing array"),
    ("bad_shapes", "do not fit"),
])
def test_a_bad_weights_file_is_a_one_line_policy_error(tmp_path, case, fragment):
    path = tmp_path / "w.npz"
    w, b = np.zeros((5, 25), np.float32), np.zeros(5, np.float32)
    if case == "garbage":
        path.write_bytes(b"PK\x03\x04 not really a zip")
    elif case == "pickled":  # an object array is stored pickled; loading must not unpickle it
        _write(path, format=np.array(FORMAT), n_layers=np.array(1), w0=np.array([print], dtype=object), b0=b)
    elif case == "no_format":
        _write(path, n_layers=np.array(1), w0=w, b0=b)
    elif case == "missing_array":
        _write(path, format=np.array(FORMAT), n_layers=np.array(2), w0=w, b0=b)
    elif case == "bad_shapes":
        _write(path, format=np.array(FORMAT), n_layers=np.array(1), w0=w, b0=np.zeros(4, np.float32))
    with pytest.raises(PolicyError, match=fragment) as info:
        MLPPolicy.load(path)
    assert "\n" not in str(info.value)
