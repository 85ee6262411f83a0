"""SAC-Discrete: the losses against the paper's equations, tiny training runs, checkpoints and resume."""

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from agents import checkpoint  # noqa: E402
from agents.sacd import SACD, ReplayBuffer, SACDConfig  # noqa: E402
from agents.train import TrainConfig, main as train_main, train  # noqa: E402


def test_losses_match_the_papers_equations():
    torch.manual_seed(0)
    cfg = SACDConfig(hidden=8, target_entropy_ratio=0.7, gamma=0.9)
    model = SACD(3, 4, cfg)
    with torch.no_grad():
        model.log_alpha.fill_(math.log(0.3))
        for p in model.q1_target.parameters():  # targets differ from the online critics
            p.add_(0.1)
    g = torch.Generator().manual_seed(1)
    batch = {"obs": torch.randn(6, 3, generator=g), "next_obs": torch.randn(6, 3, generator=g),
             "actions": torch.tensor([0, 1, 2, 3, 1, 0]), "rewards": torch.randn(6, generator=g),
             "terminated": torch.tensor([0.0, 0, 1, 0, 0, 1])}
    out = model.losses(batch)

    def np_(t):
        return t.detach().numpy().astype(np.float64)

    alpha = 0.3
    logits, next_logits = np_(model.actor(batch["obs"])), np_(model.actor(batch["next_obs"]))
    pi = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    pi_next = np.exp(next_logits) / np.exp(next_logits).sum(-1, keepdims=True)
    q_next = np.minimum(np_(model.q1_target(batch["next_obs"])), np_(model.q2_target(batch["next_obs"])))
    v_next = (pi_next * (q_next - alpha * np.log(pi_next))).sum(-1)  # Eq. (1)
    y = np_(batch["rewards"]) + 0.9 * (1 - np_(batch["terminated"])) * v_next
    a = batch["actions"].numpy()
    q1, q2 = np_(model.q1(batch["obs"])), np_(model.q2(batch["obs"]))
    rows = np.arange(6)
    q_loss = 0.5 * (np.mean((q1[rows, a] - y) ** 2) + np.mean((q2[rows, a] - y) ** 2))
    pi_loss = np.mean((pi * (alpha * np.log(pi) - np.minimum(q1, q2))).sum(-1))  # Eq. (3)
    h_bar = 0.7 * math.log(4)
    alpha_loss = np.mean((pi * (-alpha * (np.log(pi) + h_bar))).sum(-1))  # Eq. (2)
    assert out["q"].item() == pytest.approx(q_loss, rel=1e-5)
    assert out["pi"].item() == pytest.approx(pi_loss, rel=1e-5)
    assert out["alpha"].item() == pytest.approx(alpha_loss, rel=1e-5)
    # The temperature's gradient has the sign that moves the entropy towards its target.
    model.alpha_opt.zero_grad()
    out["alpha"].backward()
    entropy = -(pi * np.log(pi)).sum(-1).mean()
    assert np.sign(float(model.log_alpha.grad)) == np.sign(entropy - h_bar)


@pytest.mark.parametrize("algo", ["sacd", "ppo", "a2c", "acktr"])
@pytest.mark.parametrize("shield, workers", [("none", 1), ("heuristic", 1), ("optimisation", 2)])
def test_tiny_training_saves_and_loads(tmp_path, algo, shield, workers):
    cfg = TrainConfig(algo=algo, shield=shield, mode="easy", steps=300, seed=1, out=str(tmp_path),
                      eval_every_episodes=2, eval_episodes=1, checkpoint_every=100, workers=workers,
                      sacd=SACDConfig(start_steps=50, batch_size=32, target_update_every=100))
    result = train(cfg, progress=False)
    assert result["step"] == 300
    saved = checkpoint.load(tmp_path / "checkpoint.pt")
    assert saved["step"] == 300 and len(saved["worker_episodes"]) == workers
    # Every finished episode is one train row, and the workers started at least that many.
    train_rows = [l for l in (tmp_path / "metrics.csv").read_text().splitlines() if l.startswith("train,")]
    assert len(train_rows) == result["episode"] <= sum(saved["worker_episodes"])
    for name in ("config.json", "metrics.csv", "model.pt", "checkpoint.pt"):
        assert (tmp_path / name).exists()
    policy = checkpoint.load_policy(tmp_path / "model.pt")
    action = policy(None, np.random.default_rng(0), np.zeros((5, 5), np.float32))
    assert action in range(5)
    lines = (tmp_path / "metrics.csv").read_text().splitlines()
    assert lines[0].startswith("kind,step,episode") and any(l.startswith("eval,") for l in lines[1:])
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["shield"] == shield and config["workers"] == workers
    assert config["seed_streams"]["train"]["purpose"] == "train" and len(config["seed_streams"]["eval"]["seeds"]) == 1


@pytest.mark.parametrize("penalty", [0.0, 1.5])
def test_a_replaced_proposal_is_also_learnt_from_with_the_penalty(tmp_path, penalty):
    """With an intervention penalty, each replaced proposal follows its executed twin in the buffer:
    the same observations, the proposed action, the reward less the penalty; without one, nothing extra."""
    cfg = TrainConfig(algo="sacd", shield="heuristic", mode="hard", steps=200, seed=4, out=str(tmp_path),
                      eval_every_episodes=1000, eval_episodes=1, checkpoint_every=200, workers=1,
                      sacd=SACDConfig(start_steps=200, batch_size=32, intervention_penalty=penalty))
    train(cfg, progress=False)
    saved = checkpoint.load(tmp_path / "checkpoint.pt")
    buffer = ReplayBuffer(1000, 25)
    buffer.load_state_dict(saved["buffer"])
    n = buffer.size
    extra = [k for k in range(1, n) if np.array_equal(buffer.obs[k], buffer.obs[k - 1])
             and np.array_equal(buffer.next_obs[k], buffer.next_obs[k - 1])]
    if penalty == 0:
        assert n == 200 and not extra
        return
    assert n > 200 and len(extra) == n - 200  # every extra row is a twin
    for k in extra:
        assert buffer.actions[k] != buffer.actions[k - 1]
        assert buffer.rewards[k] == pytest.approx(buffer.rewards[k - 1] - penalty)
        assert buffer.terminated[k] == buffer.terminated[k - 1]


def test_the_teacher_term_pulls_the_policy_to_the_teachers_actions_and_decays():
    """Kickstarting: with a teacher weight the policy loss adds the cross-entropy to the labelled actions
    (and only theirs); at weight 0, or with no labels, it is Eq. (3) alone."""
    torch.manual_seed(0)
    model = SACD(6, 5, SACDConfig(hidden=16, lr=1e-2))
    obs = torch.randn(64, 6)
    teacher = torch.full((64,), 3, dtype=torch.int64)
    teacher[::2] = -1  # unlabelled transitions take no part
    batch = {"obs": obs, "next_obs": obs, "actions": torch.zeros(64, dtype=torch.int64),
             "rewards": torch.zeros(64), "terminated": torch.zeros(64), "teacher": teacher}
    plain = model.losses(batch)
    unlabelled = model.losses({**batch, "teacher": torch.full((64,), -1)}, 5.0)
    assert float(plain["teacher_ce"]) == 0 and float(unlabelled["pi"]) == pytest.approx(float(plain["pi"]))
    with_teacher = model.losses(batch, 2.0)
    _, logp = model.probabilities(obs[1::2])
    ce = float(-logp[:, 3].mean())
    assert float(with_teacher["teacher_ce"]) == pytest.approx(ce, rel=1e-5)
    assert float(with_teacher["pi"]) == pytest.approx(float(plain["pi"]) + 2.0 * ce, rel=1e-5)
    for _ in range(300):
        model.update(batch, 5.0)
    probs, _ = model.probabilities(obs[1::2])
    assert bool((probs.argmax(-1) == 3).all())
    decaying = SACDConfig(teacher="rule", teacher_weight=2.0, teacher_decay_steps=100)
    assert [decaying.teacher_weight_at(k) for k in (0, 50, 100, 500)] == [2.0, 1.0, 0.0, 0.0]
    assert SACDConfig(teacher="rule", teacher_weight=2.0).teacher_weight_at(10**6) == 2.0
    buffer, again = ReplayBuffer(10, 6), ReplayBuffer(10, 6)
    for k in range(4):
        buffer.add(np.full(6, k, np.float32), 1, 0.0, np.full(6, k + 1, np.float32), False, [3, -1, 0, 4][k])
    again.load_state_dict(buffer.state_dict())
    assert again.teacher[:4].tolist() == [3, -1, 0, 4]


def test_the_workers_numpy_actor_gives_the_learners_probabilities():
    """An env worker samples from shieldopt's MLPPolicy, a numpy copy of the actor: the same distribution as torch's."""
    import torch

    from shieldopt.policy import MLPPolicy, actor_layers

    torch.manual_seed(3)
    model = SACD(25, 5, SACDConfig())
    obs = np.random.default_rng(0).normal(size=(20, 25)).astype(np.float32)
    expected, _ = model.probabilities(torch.from_numpy(obs))
    actor = MLPPolicy(actor_layers(model.state_dict()))
    got = np.stack([actor.probabilities(o) for o in obs])
    assert np.allclose(got, expected.detach().numpy(), atol=1e-6)
    assert np.allclose(got.sum(axis=1), 1.0)


@pytest.mark.parametrize("rollout_steps", [1, 5])
def test_sacd_with_two_workers_is_reproducible_and_its_actions_are_the_round_actors(tmp_path, rollout_steps):
    """Two runs of one config fill the same buffer, whatever the machine's timing: each worker samples its
    actions from a stream of its episode's seed, with the actor sent at its round's start."""
    buffers = []
    for k in range(2):
        cfg = TrainConfig(algo="sacd", shield="none", mode="easy", steps=240, seed=5, out=str(tmp_path / str(k)),
                          eval_every_episodes=1000, eval_episodes=1, checkpoint_every=240, workers=2,
                          sacd=SACDConfig(start_steps=40, batch_size=16, update_every=2, rollout_steps=rollout_steps))
        assert train(cfg, progress=False)["step"] == 240
        buffer = ReplayBuffer(240, 25)
        buffer.load_state_dict(checkpoint.load(tmp_path / str(k) / "checkpoint.pt")["buffer"])
        buffers.append(buffer)
    assert buffers[0].size == 240
    for name in ("obs", "next_obs", "actions", "rewards", "terminated"):
        assert np.array_equal(getattr(buffers[0], name), getattr(buffers[1], name))
    assert len(set(buffers[0].actions[40:].tolist())) > 1  # the learnt actor acts, not a constant


def _processes_mentioning(text: str) -> list[int]:
    """Live processes whose command line contains `text` (forked workers keep their learner's)."""
    found = []
    for entry in os.listdir("/proc"):
        try:
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                if text.encode() in f.read() and os.getpid() != int(entry):
                    with open(f"/proc/{entry}/stat") as st:
                        if st.read().rsplit(")", 1)[1].split()[0] != "Z":  # not a zombie
                            found.append(int(entry))
        except (OSError, ValueError):
            continue
    return found


def test_resume_after_kill_reproduces_the_step_counter(tmp_path):
    """Kill a run with two env workers after a checkpoint; --resume continues its counters and its buffer."""
    args = [sys.executable, "-m", "agents.train", "--shield", "none", "--mode", "easy", "--steps", "600",
            "--seed", "2", "--out", str(tmp_path), "--checkpoint-every", "100", "--start-steps", "50",
            "--eval-every-episodes", "3", "--eval-episodes", "1", "--batch-size", "32"]
    proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpt = tmp_path / "checkpoint.pt"
    deadline = time.time() + 240
    while time.time() < deadline and not ckpt.exists():
        time.sleep(0.2)
    assert ckpt.exists(), "no checkpoint was written"
    time.sleep(0.5)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    # Its env workers notice that the learner is gone and end too.
    deadline = time.time() + 30
    while time.time() < deadline and _processes_mentioning(str(tmp_path)):
        time.sleep(0.5)
    assert not _processes_mentioning(str(tmp_path)), "orphaned worker processes"
    state = checkpoint.load(ckpt)  # never half-written
    killed_at = state["step"]
    # Saved at the end of the first round (each worker's rollout_steps) to reach a multiple of 100.
    assert killed_at % 100 < 2 * SACDConfig.rollout_steps and 0 < killed_at < 600
    saved = ReplayBuffer(600, 25)
    saved.load_state_dict(state["buffer"])
    assert saved.size == killed_at
    assert train_main(args[3:] + ["--resume"]) == 0
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["resumed_at_step"] == killed_at
    final = checkpoint.load(ckpt)
    assert final["step"] == 600
    resumed = ReplayBuffer(600, 25)
    resumed.load_state_dict(final["buffer"])
    assert resumed.size == 600  # the resumed run appended to the saved buffer, which it kept as it was
    for name in ("obs", "next_obs", "actions", "rewards", "terminated"):
        assert np.array_equal(getattr(resumed, name)[:killed_at], getattr(saved, name)[:killed_at])
    # Each worker went on with its next episode seed: no episode counter went back.
    assert all(a >= b for a, b in zip(final["worker_episodes"], state["worker_episodes"]))
    assert final["episode"] >= state["episode"]
    steps = [int(l.split(",")[1]) for l in (tmp_path / "metrics.csv").read_text().splitlines()[1:]]
    assert steps == sorted(steps)
    # Training time counts on across the kill: the first sitting's time is kept, none counted twice.
    with open(tmp_path / "metrics.csv") as f:
        walls = [float(r["wall_s"]) for r in csv.DictReader(f) if r["kind"] == "train"]
    assert walls == sorted(walls) and walls[-1] >= state["wall_s"] > 0
    # The evaluations asked for before the kill are all recorded (a pending one is re-run on resume).
    evals = {int(l.split(",")[2]) for l in (tmp_path / "metrics.csv").read_text().splitlines() if l.startswith("eval,")}
    assert {e for e in range(3, final["episode"] + 1, 3)} <= evals


@pytest.mark.parametrize("argv, fragment", [
    (["--algo", "trpo", "--out", "x"], "not implemented yet"),
    (["--mode", "extreme", "--out", "x"], "mode"),
    (["--steps", "0", "--out", "x"], "steps"),
    (["--workers", "0", "--out", "x"], "workers"),
    (["--batch-size", "0", "--out", "x"], "batch-size"),
    (["--target-update-every", "0", "--out", "x"], "target-update-every"),
    (["--rollout-steps", "0", "--out", "x"], "rollout-steps"),
    (["--intervention-penalty", "-1", "--out", "x"], "intervention-penalty"),
    (["--intervention-penalty", "nan", "--out", "x"], "intervention-penalty"),
    (["--gamma", "0", "--out", "x"], "gamma"),
    (["--teacher-weight", "-1", "--teacher", "rule", "--out", "x"], "teacher-weight"),
    (["--teacher-weight", "1", "--out", "x"], "needs a --teacher"),
    (["--teacher", "expert", "--teacher-weight", "1", "--out", "x"], "--teacher must be one of"),
    (["--teacher-decay-steps", "-5", "--out", "x"], "teacher-decay-steps"),
    (["--init-from", "/no/such.pt", "--out", "OUT", "--steps", "1"], "checkpoint not found"),
])
def test_bad_training_arguments_are_one_line_exit_2(tmp_path, argv, fragment):
    argv = [str(tmp_path / "run") if a == "OUT" else a for a in argv]
    out = subprocess.run([sys.executable, "-m", "agents.train", *argv], capture_output=True, text=True,
                         cwd=tmp_path, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert out.returncode == 2 and fragment in out.stderr and len(out.stderr.strip().splitlines()) == 1


def test_a_corrupt_checkpoint_is_a_clear_error(tmp_path):
    bad = tmp_path / "model.pt"
    bad.write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match="cannot read"):
        checkpoint.load_policy(bad)


def test_kfac_preconditioner_matches_the_exact_fisher_block_inverse():
    from agents.kfac import KFAC

    torch.manual_seed(3)
    layer = torch.nn.Linear(3, 2)
    kfac = KFAC(layer, damping=0.1, stat_decay=0.0)
    x = torch.randn(1, 3)

    def loss_of(inputs):
        y = layer(inputs)  # one forward pass: K-FAC pairs each output gradient with its input
        return (y ** 2).sum() + y[0, 0]

    kfac.accumulate(loss_of(x), layer)
    A, G = kfac.A[layer].double().numpy(), kfac.G[layer].double().numpy()
    # One sample: the exact Fisher block of vec([W | b]) is the outer product of its gradient,
    # and K-FAC's A ⊗ G equals it (column-major vec).
    layer.zero_grad()
    loss_of(x).backward()
    grad = torch.cat([layer.weight.grad, layer.bias.grad[:, None]], dim=1).double().numpy()
    g_vec = grad.reshape(-1, order="F")
    assert np.allclose(np.kron(A, G), np.outer(g_vec, g_vec), atol=1e-6)
    nat = kfac.precondition(layer, torch.as_tensor(grad, dtype=torch.float32)).double().numpy()
    exact = np.linalg.solve(np.outer(g_vec, g_vec) + 0.1 * np.eye(len(g_vec)), g_vec)
    assert np.allclose(nat.reshape(-1, order="F"), exact, atol=1e-4)
    # Several samples: the preconditioner is the exact inverse of the damped Kronecker block.
    xs = torch.randn(7, 3)
    kfac.accumulate((layer(xs) ** 2).mean(), layer)
    A, G = kfac.A[layer].double().numpy(), kfac.G[layer].double().numpy()
    nat = kfac.precondition(layer, torch.as_tensor(grad, dtype=torch.float32)).double().numpy()
    exact = np.linalg.solve(np.kron(A, G) + 0.1 * np.eye(len(g_vec)), g_vec)
    assert np.allclose(nat.reshape(-1, order="F"), exact, atol=1e-4)
