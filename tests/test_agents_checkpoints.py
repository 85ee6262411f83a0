"""Checkpoints: weights-only loading that refuses pickled code, old files that still load, a lossless compact buffer."""

import glob
import io
import os
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from agents import checkpoint  # noqa: E402
from agents.sacd import ReplayBuffer  # noqa: E402
from agents.train import main as train_main  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class Payload:
    """An object whose unpickling would run code: the kind of checkpoint a weights-only load must refuse."""

    def __reduce__(self):
        return (os.system, ("echo pwned",))


@pytest.fixture
def evil(tmp_path):
    path = tmp_path / "evil.pt"
    torch.save({"format": checkpoint.FORMAT, "algo": "sacd", "model": {}, "hook": Payload()}, path)
    return path


def test_a_checkpoint_carrying_a_pickled_callable_is_refused(evil):
    with pytest.raises(checkpoint.CheckpointError) as exc:
        checkpoint.load(evil)
    message = str(exc.value)
    assert "refusing checkpoint" in message and "system" in message and "\n" not in message
    with pytest.raises(checkpoint.CheckpointError, match="refusing"):
        checkpoint.load_policy(evil)


def test_the_cli_refuses_it_with_one_line_and_exit_2(evil, tmp_path, capsys):
    status = train_main(["--init-from", str(evil), "--out", str(tmp_path / "run"), "--steps", "1", "--workers", "1"])
    err = capsys.readouterr().err
    assert status == 2 and "refusing checkpoint" in err and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_new_checkpoints_need_no_allow_list(tmp_path):
    rng = np.random.default_rng(3)
    buffer = ReplayBuffer(10, 4)
    buffer.add(np.ones(4), 2, 0.5, np.zeros(4), False)
    payload = {"n_actions": np.int64(5), "weights": np.arange(3.0), "rng": rng.bit_generator.state,
               "buffer": buffer.state_dict(), "rows": [{"kind": "train", "return": np.float64(1.5)}]}
    checkpoint.save(tmp_path / "c.pt", payload)
    raw = torch.load(tmp_path / "c.pt", weights_only=True)  # torch's own allow-list is enough
    assert raw["n_actions"] == 5 and type(raw["n_actions"]) is int and isinstance(raw["weights"], torch.Tensor)
    loaded = checkpoint.load(tmp_path / "c.pt")
    restored = np.random.default_rng()
    restored.bit_generator.state = loaded["rng"]
    assert restored.integers(1 << 60) == rng.integers(1 << 60)


OLD = sorted(glob.glob(str(ROOT / "results" / "**" / "*.pt"), recursive=True)) + \
    sorted(glob.glob(str(ROOT / "shieldopt" / "data" / "*.pt")))


@pytest.mark.slow
@pytest.mark.skipif(not OLD, reason="no committed checkpoints in this checkout")
def test_the_committed_checkpoints_still_load():
    for path in OLD:
        payload = checkpoint.load(path)
        if "model" in payload or "sb3_zip" in payload:
            policy = checkpoint.load_policy(path)
            assert policy(None, np.random.default_rng(0), np.zeros((5, 5), np.float32)) in range(5)
        if "buffer" in payload:  # the uncompressed arrays of older runs
            buffer = ReplayBuffer(payload["buffer"]["capacity"], 25)
            buffer.load_state_dict(payload["buffer"])
            assert buffer.size == payload["buffer"]["size"] > 0


def _filled(capacity: int, transitions: int, seed: int = 0) -> ReplayBuffer:
    """A buffer filled like training fills it: next_obs is the following obs except at episode ends."""
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(capacity, 25)
    obs = rng.uniform(-1, 1, 25).astype(np.float32)
    for i in range(transitions):
        nxt = np.clip(obs + rng.normal(0, 0.05, 25), -1, 1).astype(np.float32)
        done = i % 40 == 39
        buffer.add(obs, int(rng.integers(5)), float(rng.normal()), nxt, done)
        obs = rng.uniform(-1, 1, 25).astype(np.float32) if done else nxt
    return buffer


@pytest.mark.parametrize("capacity, transitions", [(500, 300), (200, 450)])  # part filled, and wrapped round
def test_the_replay_buffer_round_trips_exactly(capacity, transitions):
    buffer = _filled(capacity, transitions)
    state = buffer.state_dict()
    again = ReplayBuffer(capacity, 25)
    again.load_state_dict(state)
    assert (again.size, again.pos) == (buffer.size, buffer.pos)
    for name in ("obs", "next_obs", "actions", "rewards", "terminated"):
        assert np.array_equal(getattr(again, name), getattr(buffer, name))


def test_the_replay_buffer_stores_each_observation_about_once():
    buffer = _filled(4000, 4000)
    raw = sum(getattr(buffer, n).nbytes for n in ("obs", "next_obs", "actions", "rewards", "terminated"))
    packed = len(buffer.state_dict()["npz"])
    # Random float32 observations do not compress: what is saved is the sharing of obs and next_obs.
    assert packed < 0.6 * raw


def test_a_saved_buffer_larger_than_the_capacity_is_a_clear_error():
    state = _filled(100, 100).state_dict()
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(50, 25).load_state_dict(state)
